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


def test_a_declared_systems_campaign_exports_with_its_system_file(tmp_path: Path) -> None:
    """floor_vo lives in a TOML file: reading its campaign from the database needs that file
    (the README's step 7 reads the server's database); without it, one line saying so."""
    from datetime import UTC, datetime

    from service.storage.records import NewCampaign
    from service.storage.tables import TrialModel
    from tuner.registry import SYSTEMS
    from tuner.system_file import load_system_file

    toml = Path(__file__).resolve().parents[2] / "examples" / "floor_vo" / "floor_vo.toml"
    space = load_system_file(toml).space
    url = f"sqlite:///{tmp_path / 'f.db'}"
    store = SqlStore(url)
    try:
        c = store.create_campaign(NewCampaign(
            name="floor_vo by APE", system="floor_vo", context="warehouse", objective="ape",
            strategy="random", budget=1, executions_per_trial=1, parallel_trials=1, seed=0))
        params = space.to_physical([0.1] * space.dim)
        now = datetime(2026, 12, 20, tzinfo=UTC)
        with store.db.write() as s:
            s.add(TrialModel(campaign_id=c.id, seq=1, theta=[0.1] * space.dim, params=params,
                             state="completed", objective_value=1e-4,
                             metrics={"sse": None, "ape": 1e-4, "sol": 5.0, "aol": 0.1,
                                      "n_obs": 300.0}, dropped=False, created_at=now,
                             updated_at=now, completed_at=now))
    finally:
        store.close()
    run = CliRunner()
    was_known = "floor_vo" in SYSTEMS.names()
    SYSTEMS.unregister("floor_vo")
    try:
        for command in (["export"], ["report", "--out", str(tmp_path / "r.html")]):
            bare = run.invoke(app, [*command, "--campaign", str(c.id), "--db", url])
            lines = [ln for ln in bare.output.splitlines() if ln.strip()]
            assert bare.exit_code == 1 and len(lines) == 1, bare.output
            assert "unknown system 'floor_vo'" in lines[0] and "--systems FILE" in lines[0]
        out = tmp_path / "floor_vo.yaml"
        ros2 = run.invoke(app, ["export", "--campaign", str(c.id), "--db", url, "--systems",
                                str(toml), "--format", "ros2", "--node", "/floor_vo",
                                "--out", str(out)])
        assert ros2.exit_code == 0, ros2.output
        assert yaml.safe_load(out.read_text())["/floor_vo"]["ros__parameters"] == params
        page = run.invoke(app, ["report", "--campaign", str(c.id), "--db", url, "--systems",
                                str(toml), "--out", str(tmp_path / "r.html")])
        assert page.exit_code == 0, page.output
        assert "lk_window" in (tmp_path / "r.html").read_text()
        broken = tmp_path / "broken.toml"
        broken.write_text("[system]\nname = 3\n")
        bad = run.invoke(app, ["export", "--campaign", str(c.id), "--db", url, "--systems",
                               str(broken)])
        assert bad.exit_code == 2 and "broken.toml" in bad.output
    finally:
        SYSTEMS.unregister("floor_vo")
        if was_known:
            SYSTEMS.register(load_system_file(toml))
