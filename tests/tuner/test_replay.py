"""Tuning the built-in LO pipeline on logged recordings of a room it does not simulate:
``apetune study --recordings DIR``, the replay backend of ``apetune agent --robot replay``, and
what a careless user hands them."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from perception.lo.backend import LOBackend
from perception.params import LO_SPACE
from perception.trajectory import MotionProfile
from robot_agent.backends import ReplayBackend
from service.cli import app
from tuner.odometry import load_recordings, replay_system

SHORT = MotionProfile(stationary_s=0.3, forward_distance=0.2, turn_angle=0.6)


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three recorded drives of a room, filed under the user's own context name."""
    folder = tmp_path_factory.mktemp("warehouse")
    backend = LOBackend("clutter")
    for i in range(3):
        rec = backend.record(np.random.default_rng(10 + i), SHORT)
        dataclasses.replace(rec, context="warehouse").save(folder / f"drive-{i}.npz")
    return folder


def test_study_replays_the_logs(tmp_path: Path, logs: Path) -> None:
    out = tmp_path / "study"
    result = CliRunner().invoke(app, [
        "study", "--system", "lo", "--recordings", str(logs), "--trials", "4",
        "--local-trials", "0", "--executions", "2", "--resamples", "3", "--out", str(out)])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["system"] == "lo" and summary["context"] == "warehouse"
    assert summary["trials_run"] == 4


def test_replay_backend_runs_the_job_params_on_the_seeds_recording(logs: Path) -> None:
    backend = ReplayBackend(load_recordings(logs))
    caps = backend.capabilities()
    assert caps.systems == ["lo"] and caps.contexts == {"lo": ["warehouse"]}
    assert caps.has_ground_truth
    params = LO_SPACE.to_physical([0.0] * 6)
    a = backend.run_execution(params, [0.0] * 6, 4, system="lo", context="warehouse")
    b = backend.run_execution(params, [0.0] * 6, 7, system="lo", context="warehouse")  # 7 % 3
    assert a == b and a["n_obs"] > 0  # seeds 4 and 7 replay the same drive
    c = backend.run_execution(params, [0.0] * 6, 5, system="lo", context="warehouse")
    assert c != a
    with pytest.raises(ValueError, match="not lo/clear"):
        backend.run_execution(params, [0.0] * 6, 4, system="lo", context="clear")


def test_careless_input_is_one_line(tmp_path: Path, logs: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no recordings"):
        load_recordings(tmp_path / "empty")
    with pytest.raises(ValueError, match="not a folder"):
        load_recordings(tmp_path / "nothing-here")
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "a.npz").write_bytes(b"not a zip file at all")
    with pytest.raises(ValueError, match="not an apetune recording"):
        load_recordings(junk)
    with pytest.raises(ValueError, match="4 executions per trial need 4 recordings; 3"):
        system = replay_system(load_recordings(logs))
        system.run(LO_SPACE.to_values([[0.0] * 6]), 4, np.random.default_rng(0))
    result = CliRunner().invoke(app, ["study", "--system", "vo", "--recordings", str(logs),
                                      "--out", str(tmp_path / "s")])
    assert result.exit_code == 2
    assert "holds lo recordings, not vo" in result.output and "Traceback" not in result.output


def test_tune_and_study_export_the_best_trials_trajectories(tmp_path: Path, logs: Path) -> None:
    run = CliRunner()
    tuned = run.invoke(app, [
        "tune", "--system", "lo", "--recordings", str(logs), "--strategy", "random",
        "--budget", "2", "--executions", "2", "--json", str(tmp_path / "t.json"),
        "--export-trajectories", str(tmp_path / "tuned")])
    assert tuned.exit_code == 0, tuned.output
    best = json.loads((tmp_path / "t.json").read_text())["best"]["params"]
    # every recording of the folder, replayed with the best trial's parameters
    names = sorted(p.name for p in (tmp_path / "tuned").iterdir())
    assert names == [f"execution-00{i}.{k}.tum" for i in range(3)
                     for k in ("filter", "odometry", "truth")]
    header = (tmp_path / "tuned" / "execution-000.filter.tum").read_text().splitlines()[0]
    assert "best trial of a ape campaign" in header and str(best) in header
    studied = run.invoke(app, [
        "study", "--system", "lo", "--recordings", str(logs), "--trials", "2",
        "--local-trials", "0", "--executions", "2", "--resamples", "2",
        "--out", str(tmp_path / "s"), "--export-trajectories", str(tmp_path / "studied")])
    assert studied.exit_code == 0, studied.output
    assert len(list((tmp_path / "studied").glob("*.tum"))) == 9


def test_an_unwritable_trajectory_folder_fails_before_the_work(tmp_path: Path,
                                                               logs: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    for command in (["tune", "--budget", "50"], ["study", "--trials", "50", "--out",
                                                 str(tmp_path / "s")]):
        result = CliRunner().invoke(app, [
            *command, "--system", "lo", "--recordings", str(logs),
            "--export-trajectories", str(blocker / "traj")])
        lines = [ln for ln in result.output.splitlines() if ln.strip()]
        assert result.exit_code == 2, result.output
        assert lines == [lines[0]] and "cannot create" in lines[0] and "Traceback" not in lines[0]


def test_study_chooses_the_filter_on_the_logs_themselves(tmp_path: Path, logs: Path) -> None:
    """Logged drives are all the data there is: the pilot replays them (3 here, fewer than
    its 4 executions), and the logs' folder is left as it was."""
    out = tmp_path / "study"
    before = sorted(p.name for p in logs.iterdir())
    result = CliRunner().invoke(app, [
        "study", "--system", "lo", "--recordings", str(logs), "--trials", "3",
        "--local-trials", "0", "--executions", "2", "--resamples", "2", "--choose-filter",
        "--out", str(out)])
    assert result.exit_code == 0, result.output
    chosen = json.loads((out / "summary.json").read_text())["chosen_filter"]
    assert chosen["window"] in (10, 20, 40) and chosen["accel_scale"] in (0.5, 1.0, 2.0, 4.0)
    assert set(chosen["window_aol_nats"]) == {"10", "20", "40"}
    assert "filter chosen from the pilot's likelihood" in " ".join(result.output.split())
    assert sorted(p.name for p in logs.iterdir()) == before
