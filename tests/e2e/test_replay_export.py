"""A campaign on logged recordings, through a real server and a replay agent over Zenoh, then
``apetune export --format tum``: the best trial's trajectories for evo, from the running server
and from its database afterwards; and the careless calls (an unknown campaign, a campaign
without a completed trial, the wrong recordings, an unwritable folder)."""

from __future__ import annotations

import dataclasses
import socket
import threading
from pathlib import Path

import httpx
import numpy as np
import pytest
from evo.core import metrics, sync
from evo.tools import file_interface
from typer.testing import CliRunner

from perception.lo.backend import LOBackend
from perception.trajectory import MotionProfile
from robot_agent.agent import Agent, AgentOptions
from robot_agent.backends import ReplayBackend
from service.cli import app
from service.server import EmbeddedServer
from service.settings import Settings
from tests.support import wait_for
from tuner.odometry import load_recordings

SHORT = MotionProfile(stationary_s=0.3, forward_distance=0.3, turn_angle=0.8)
T0 = 1_750_000_000.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _logs(folder: Path, context: str, seeds: range) -> Path:
    folder.mkdir()
    backend = LOBackend("clutter")
    for i in seeds:
        rec = backend.record(np.random.default_rng(i), SHORT)
        dataclasses.replace(rec, context=context,
                            meta={**rec.meta, "t0": T0 + 60 * i}).save(folder / f"drive-{i}.npz")
    return folder


def _one_line(result, status: int, message: str) -> None:
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert result.exit_code == status, result.output
    assert len(lines) == 1 and message in lines[0], result.output
    assert "Traceback" not in result.output


@pytest.mark.slow
def test_the_best_trial_of_a_served_campaign_exports_as_tum(tmp_path: Path) -> None:
    logs = _logs(tmp_path / "warehouse", "warehouse", range(2))
    db = f"sqlite:///{tmp_path / 'replay.db'}"
    zport = _free_port()
    settings = Settings(database_url=db, http_port=_free_port(),
                        zenoh_listen=[f"tcp/127.0.0.1:{zport}"], engine_tick_seconds=0.05,
                        agent_backoff_min_seconds=0.05)
    run = CliRunner()
    with EmbeddedServer(settings) as server:
        agent = Agent(ReplayBackend(load_recordings(logs)), AgentOptions(
            name="replay-1", connect=[f"tcp/127.0.0.1:{zport}"], backoff_min=0.02,
            backoff_max=0.2))
        thread = threading.Thread(target=agent.run, daemon=True)
        thread.start()
        try:
            with httpx.Client(base_url=server.url, timeout=10) as http:
                spec = {"name": "lo by APE", "system": "lo", "context": "warehouse",
                        "objective": "ape", "strategy": "random", "budget": 3,
                        "executions_per_trial": 2, "seed": 2}
                created: list[int] = []

                def create() -> bool:
                    r = http.post("/api/campaigns", json=spec)
                    if r.status_code == 201:
                        created.append(r.json()["id"])
                    return bool(created)

                # the logged context exists once the replay agent has registered
                assert wait_for(create, timeout=60, step=0.2)
                cid = created[0]
                assert wait_for(
                    lambda: http.get(f"/api/campaigns/{cid}").json()["status"] == "completed",
                    timeout=180)
                best = http.get(f"/api/campaigns/{cid}").json()["best"]
                agent.stop()
                thread.join(20)
                # a second campaign that no agent runs: no completed trial to export
                idle = http.post("/api/campaigns", json={**spec, "name": "idle"})
                assert idle.status_code == 201, idle.text
                idle_id = idle.json()["id"]
            out = tmp_path / "from-server"
            served = run.invoke(app, ["export", "--campaign", str(cid), "--url", server.url,
                                      "--format", "tum", "--recordings", str(logs),
                                      "--out", str(out)])
            assert served.exit_code == 0, served.output
            _one_line(run.invoke(app, ["export", "--campaign", str(idle_id), "--url",
                                       server.url, "--format", "tum", "--recordings",
                                       str(logs), "--out", str(tmp_path / "idle")]),
                      1, "no best trial yet")
            _one_line(run.invoke(app, ["export", "--campaign", "999", "--url", server.url,
                                       "--format", "tum", "--recordings", str(logs),
                                       "--out", str(tmp_path / "none")]),
                      1, "not found")
        finally:
            agent.stop()
            thread.join(20)
    files = sorted(p.name for p in out.iterdir())
    assert files == [f"execution-00{i}.{k}.tum" for i in (0, 1)
                     for k in ("filter", "odometry", "truth")]
    header = (out / "execution-000.filter.tum").read_text().splitlines()[0]
    assert f"campaign {cid} best trial {best['seq']}" in header and "lo/warehouse" in header
    # evo_ape -a on the exported filter estimate against the motion capture: a sane error
    ref = file_interface.read_tum_trajectory_file(str(out / "execution-001.truth.tum"))
    est = file_interface.read_tum_trajectory_file(str(out / "execution-001.filter.tum"))
    assert est.timestamps[0] == pytest.approx(T0 + 60)
    ref, est = sync.associate_trajectories(ref, est)
    est.align(ref)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    assert ref.num_poses > 100
    assert 0 < ape.get_statistic(metrics.StatisticsType.rmse) < ref.path_length
    # the same export from the database once the server is gone: the same files
    again = tmp_path / "from-db"
    offline = run.invoke(app, ["export", "--campaign", str(cid), "--db", db, "--format", "tum",
                               "--recordings", str(logs), "--out", str(again)])
    assert offline.exit_code == 0, offline.output
    for name in files:
        assert (again / name).read_text() == (out / name).read_text()
    # the wrong recordings (another context), and --out under a file
    other = _logs(tmp_path / "dock", "loading-dock", range(1))
    _one_line(run.invoke(app, ["export", "--campaign", str(cid), "--db", db, "--format", "tum",
                               "--recordings", str(other), "--out", str(tmp_path / "o")]),
              1, f"campaign {cid} tuned lo/warehouse")
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    _one_line(run.invoke(app, ["export", "--campaign", str(cid), "--db", db, "--format", "tum",
                               "--recordings", str(logs), "--out", str(blocker / "x")]),
              2, "cannot create")
