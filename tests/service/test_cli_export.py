"""``apetune export``: a campaign's best parameters as JSON, YAML or a ROS 2 parameters file,
from a database; and the one-line errors of a careless call."""

from __future__ import annotations

import json
from pathlib import Path

import yaml
from typer.testing import CliRunner

from service.cli import app
from service.storage import SqlStore
from tests.browser.conftest import insert_completed_campaign


def _db(tmp_path: Path) -> tuple[str, int]:
    url = f"sqlite:///{tmp_path / 'e.db'}"
    store = SqlStore(url)
    try:
        cid = insert_completed_campaign(store, 12, 2, seed=3)
        best = store.best_trial(cid)
    finally:
        store.close()
    return url, cid, best  # type: ignore[return-value]


def test_export_writes_the_best_parameters_in_every_format(tmp_path: Path) -> None:
    url, cid, best = _db(tmp_path)
    run = CliRunner()
    as_json = run.invoke(app, ["export", "--campaign", str(cid), "--db", url])
    assert as_json.exit_code == 0, as_json.output
    data = json.loads(as_json.stdout)
    assert data["params"] == best.params and data["trial_seq"] == best.seq
    out = tmp_path / "vo.yaml"
    ros2 = run.invoke(app, ["export", "--campaign", str(cid), "--db", url, "--format", "ros2",
                            "--node", "/vo_node", "--out", str(out)])
    assert ros2.exit_code == 0, ros2.output
    loaded = yaml.safe_load(out.read_text())
    assert loaded["/vo_node"]["ros__parameters"] == best.params


def test_export_errors_are_one_line(tmp_path: Path) -> None:
    url, cid, _ = _db(tmp_path)
    run = CliRunner()
    cases = [
        (["--campaign", "99", "--db", url], 1, "campaign 99 not found"),
        (["--campaign", str(cid), "--db", url, "--format", "xml"], 2, "--format must be"),
        (["--campaign", str(cid), "--db", url, "--format", "ros2", "--node", "vo node"], 1,
         "node"),
        (["--campaign", str(cid), "--db", f"sqlite:///{tmp_path / 'none.db'}"], 1,
         "no database at"),
        (["--campaign", str(cid), "--db", url, "--url", "http://x"], 2, "not both"),
        (["--campaign", str(cid), "--db", url, "--format", "tum", "--out", str(tmp_path)], 2,
         "--format tum needs --recordings DIR"),
        (["--campaign", str(cid), "--db", url, "--format", "tum", "--recordings",
          str(tmp_path)], 2, "--format tum needs --out DIR"),
        (["--campaign", str(cid), "--db", url, "--recordings", str(tmp_path)], 2,
         "--recordings goes with --format tum"),
        # the campaign is read before the recordings: a sim campaign has none to replay
        (["--campaign", "99", "--db", url, "--format", "tum", "--recordings", str(tmp_path),
          "--out", str(tmp_path / "t")], 1, "campaign 99 not found"),
        (["--campaign", str(cid), "--db", url, "--format", "tum", "--recordings",
          str(tmp_path), "--out", str(tmp_path / "t")], 1, "no recordings (*.npz)"),
    ]
    for args, status, message in cases:
        result = run.invoke(app, ["export", *args])
        assert result.exit_code == status, (args, result.output)
        lines = [ln for ln in result.output.splitlines() if ln.strip()]
        assert len(lines) == 1 and message in lines[0] and "Traceback" not in result.output
