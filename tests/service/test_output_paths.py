"""``service.output_paths.prepare_output``: bad output locations are refused up front."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.output_paths import prepare_output


def test_creates_missing_parents_and_leaves_no_probe(tmp_path: Path) -> None:
    target = tmp_path / "a" / "b" / "out.json"
    assert prepare_output(target) == target
    assert target.parent.is_dir() and not target.exists()
    assert list(target.parent.iterdir()) == []
    d = tmp_path / "dir" / "sub"
    prepare_output(d, directory=True)
    assert d.is_dir() and list(d.iterdir()) == []


def test_refuses_a_directory_for_a_file_and_a_file_for_a_directory(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="is a directory; give a file name"):
        prepare_output(tmp_path)
    f = tmp_path / "f"
    f.write_text("x")
    with pytest.raises(ValueError, match="exists and is not a directory"):
        prepare_output(f, directory=True)
    with pytest.raises(ValueError, match="exists and is not a directory"):
        prepare_output(f / "out.json")
    assert f.read_text() == "x"


def test_refuses_a_place_where_no_file_can_be_created() -> None:
    # /proc accepts no new files, even for root (permission bits would say otherwise).
    with pytest.raises(ValueError, match="cannot write to /proc"):
        prepare_output(Path("/proc/apetune-out.json"))
