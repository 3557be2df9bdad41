"""The best trial's trajectories as TUM files: evo reads them, associates them with the ground
truth on the bag's clock, and its aligned APE tells good parameters from bad ones."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from evo.core import metrics, sync
from evo.tools import file_interface

from perception.lo.backend import LOBackend
from perception.params import LO_SPACE
from perception.poses import planar_body_velocity
from perception.recording import Recording
from perception.trajectory import MotionProfile
from tuner.formats import VelocityTrack, read_tum
from tuner.odometry import replay_system
from tuner.trajectories import export_trajectories, filter_trajectory, odometry_trajectory

SHORT = MotionProfile(stationary_s=0.3, forward_distance=0.4, turn_angle=1.0)
T0 = 1_700_000_000.0  # an imported bag's first stamp (s, Unix time)
#: The LO study's best trial (docs/BENCHMARKS.md, laser odometry), and the middle of Table I.
GOOD = {"voxel_width": 0.0239, "icp_max_iterations": 95, "icp_max_corr_dist": 0.0544,
        "icp_max_error": 0.96, "ransac_iterations": 72, "ransac_inlier_threshold": 0.76}
MIDDLE = LO_SPACE.to_physical([0.0] * 6)


@pytest.fixture(scope="module")
def recordings() -> list[Recording]:
    """Two drives of a logged room, the second 100 s later on the bag's clock; the second
    without motion capture."""
    backend = LOBackend("clear")
    recs = [backend.record(np.random.default_rng(i), SHORT) for i in range(2)]
    recs = [dataclasses.replace(r, context="warehouse",
                                meta={**r.meta, "t0": T0 + 100 * i, "source": {"bag": f"b{i}"}})
            for i, r in enumerate(recs)]
    recs[1] = dataclasses.replace(recs[1], mocap_t=None, mocap_pose=None)
    return recs


def aligned_rmse(truth: Path, estimate: Path) -> tuple[float, int]:
    """What ``evo_ape tum truth estimate -a`` prints as rmse (m), and the poses it matched."""
    ref = file_interface.read_tum_trajectory_file(str(truth))
    est = file_interface.read_tum_trajectory_file(str(estimate))
    ref, est = sync.associate_trajectories(ref, est)
    est.align(ref)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    return float(ape.get_statistic(metrics.StatisticsType.rmse)), ref.num_poses


def test_evo_reads_the_export_and_its_ape_tells_good_from_bad(recordings, tmp_path: Path) -> None:
    system = replay_system(recordings)
    good = export_trajectories(system, GOOD, tmp_path / "good", label="campaign 7")
    names = sorted(p.name for p in good)
    assert names == ["execution-000.filter.tum", "execution-000.odometry.tum",
                     "execution-000.truth.tum", "execution-001.filter.tum",
                     "execution-001.odometry.tum"]  # no motion capture, no truth file
    folder = tmp_path / "good"
    truth = file_interface.read_tum_trajectory_file(str(folder / "execution-000.truth.tum"))
    est = file_interface.read_tum_trajectory_file(str(folder / "execution-000.filter.tum"))
    # on the bag's clock, at the filter's rate over the recording
    assert truth.timestamps[0] == pytest.approx(T0) and est.timestamps[0] == pytest.approx(T0)
    assert np.allclose(np.diff(est.timestamps), 1 / 200, atol=1e-6)
    assert est.timestamps[-1] <= T0 + recordings[0].duration + 1e-6
    assert est.num_poses == int(recordings[0].duration * 200 + 1e-6) + 1
    np.testing.assert_allclose(truth.positions_xyz[:, :2], recordings[0].mocap_pose[:, :2])
    second = file_interface.read_tum_trajectory_file(str(folder / "execution-001.filter.tum"))
    assert second.timestamps[0] == pytest.approx(T0 + 100)
    assert "campaign 7" in (folder / "execution-000.filter.tum").read_text().splitlines()[0]
    # evo_ape -a: the good parameters follow 0.4 m of driving within a few mm; the middle of
    # Table I (a 0.1 m voxel) misses by centimetres, in the filter and the odometry alike
    export_trajectories(system, MIDDLE, tmp_path / "middle")
    length = truth.path_length
    for kind in ("filter", "odometry"):
        rmse_good, matched = aligned_rmse(folder / "execution-000.truth.tum",
                                          folder / f"execution-000.{kind}.tum")
        rmse_mid, _ = aligned_rmse(folder / "execution-000.truth.tum",
                                   tmp_path / "middle" / f"execution-000.{kind}.tum")
        assert matched > 30
        assert rmse_good < 0.05 * length, (kind, rmse_good)
        assert rmse_mid > 3 * rmse_good, (kind, rmse_mid, rmse_good)


def test_the_filter_trajectory_is_the_filter_state_integrated() -> None:
    # a filter that holds a constant velocity draws a straight line and a circle exactly
    t = np.arange(201) * 0.005
    x = np.tile([0.5, 0.0, 0.0], (201, 1))
    line = filter_trajectory(t, x, t0=10.0)
    assert line.t[0] == 10.0 and line.position[-1, 0] == pytest.approx(0.5)
    x[:, 2] = np.pi  # half a turn per second: a half circle of radius 0.5 / π
    arc = filter_trajectory(t, x)
    assert arc.position[-1, :2] == pytest.approx([0.0, 1 / np.pi], abs=1e-5)
    # reading poses as the command backend does and integrating them again is lossless
    _, v = planar_body_velocity(arc.t, arc.planar())
    again = VelocityTrack(arc.t[1:], v).to_trajectory(arc.t[0])
    np.testing.assert_allclose(again.position, arc.position, atol=1e-12)


def test_odometry_without_observations_is_its_start_pose() -> None:
    track = odometry_trajectory(np.array([0.1, 0.2]), np.full((2, 3), np.nan), start=0.0, t0=5.0)
    assert len(track) == 1 and track.t[0] == 5.0


def test_bad_exports_are_one_line_errors(recordings, tmp_path: Path) -> None:
    system = replay_system(recordings)
    with pytest.raises(ValueError, match="voxel_width"):
        export_trajectories(system, {**GOOD, "voxel_width": -1.0}, tmp_path / "x")
    with pytest.raises(ValueError, match=r"missing|unknown"):
        export_trajectories(system, {"voxel_width": 0.05}, tmp_path / "x")
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with pytest.raises(OSError):
        export_trajectories(system, GOOD, blocker / "inside")
    empty = replay_system(recordings)
    empty.recordings = []
    with pytest.raises(ValueError, match="no recordings"):
        export_trajectories(empty, GOOD, tmp_path / "y")
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
    # what was written is our own format too, strictly read
    export_trajectories(system, GOOD, tmp_path / "ok")
    assert len(read_tum(tmp_path / "ok" / "execution-000.filter.tum")) > 100
