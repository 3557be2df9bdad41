"""``apetune demo``'s arguments: refused before anything starts (the run itself is
tests/e2e/test_demo.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from service.cli import app


@pytest.mark.parametrize(("args", "message"), [
    (["--replicates", "0"], "--replicates"),
    (["--replicates", "11"], "--replicates"),
    (["--replicates", "three"], "--replicates"),
    (["--budget", "1"], "--budget"),
    (["--http", "nowhere"], "nowhere"),
])
def test_bad_demo_arguments_exit_2_with_the_option_named(
    tmp_path: Path, args: list[str], message: str
) -> None:
    out = tmp_path / "report.html"
    result = CliRunner().invoke(app, ["demo", "--no-browser", "--out", str(out), *args])
    assert result.exit_code == 2, result.output
    assert message in " ".join(result.output.split()) and "Traceback" not in result.output
    assert not out.exists() and list(tmp_path.iterdir()) == []  # nothing started or written
