"""LO pipeline numerics: known-displacement recovery, rejector, mount transform, edge parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from perception.lo.lidar import URG_04LX, LidarMount, simulate_scans
from perception.lo.pipeline import (
    LOParams,
    body_displacement,
    displacement_from_velocity,
    points_from_ranges,
    register,
    rigid_fit_2d,
    run_pipeline,
    sample_consensus,
    se2,
    se2_params,
    velocity_from_displacement,
    voxel_filter,
)
from perception.lo.rooms import make_room
from perception.mocap import body_velocity_from_poses
from perception.params import LO_SPACE

#: Mid-range parameters: well inside Table I, close to the paper's Table III.
GOOD = LOParams(
    voxel_width=0.03,
    icp_max_iterations=50,
    icp_max_corr_dist=0.3,
    icp_max_error=0.1,
    ransac_iterations=60,
    ransac_inlier_threshold=0.1,
)
ORIGIN = LidarMount("probe", 0.0, 0.0, 0.0, 0.0)


def _scan_from(context: str, sensor_pose: tuple[float, float, float], seed: int) -> np.ndarray:
    """Points (N, 2) of one static scan from a sensor at world ``sensor_pose``."""
    t = np.array([0.0, 0.2])
    pose = np.tile(np.asarray(sensor_pose, dtype=float), (2, 1))
    _, _, ranges = simulate_scans(
        make_room(context), t, pose, np.random.default_rng(seed), mounts=(ORIGIN,)
    )
    return points_from_ranges(ranges[0], URG_04LX.angles())


@pytest.mark.parametrize("context", ["clear", "clutter"])
@pytest.mark.parametrize(
    "motion", [(0.05, 0.0, 0.0), (0.03, -0.02, math.radians(3.0)), (0.01, 0.0, -0.1)]
)
def test_recovers_a_known_scan_displacement(
    context: str, motion: tuple[float, float, float]
) -> None:
    """Ray-cast a static scan, move the sensor by a known rigid displacement, register: the
    transform (newer scan -> older frame) is the displacement within 1 cm and 0.5°."""
    start = (0.5, 0.1, 0.2)
    moved = se2(*start) @ se2(*motion)
    old = _scan_from(context, start, seed=1)
    new = _scan_from(context, se2_params(moved), seed=2)
    reg = register(
        voxel_filter(new, GOOD.voxel_width),
        voxel_filter(old, GOOD.voxel_width),
        GOOD,
        np.random.default_rng(0),
    )
    assert reg.ok, reg.reason
    x, y, yaw = se2_params(reg.transform)
    assert math.hypot(x - motion[0], y - motion[1]) < 0.01
    assert abs(math.degrees(yaw - motion[2])) < 0.5
    assert reg.rmse <= GOOD.icp_max_error and reg.inliers >= 20


def test_rigid_fit_and_sample_consensus_reject_outliers() -> None:
    rng = np.random.default_rng(3)
    src = rng.uniform(-3, 3, size=(300, 2))
    T = se2(0.2, -0.1, 0.3)
    dst = src @ T[:2, :2].T + T[:2, 2] + 0.002 * rng.standard_normal(src.shape)
    bad = rng.random(300) < 0.3
    dst[bad] += rng.uniform(0.5, 2.0, size=(bad.sum(), 2))
    inliers = sample_consensus(src, dst, 50, 0.02, rng)
    assert np.array_equal(inliers, ~bad)
    fit = rigid_fit_2d(src[inliers], dst[inliers])
    np.testing.assert_allclose(se2_params(fit), se2_params(T), atol=2e-3)
    # Threshold 0 (the bottom of Table I's range): nothing is an inlier.
    assert not sample_consensus(src, dst, 20, 0.0, rng).any()


def test_velocity_matches_the_motion_capture_convention() -> None:
    """The pipeline's finite difference is the one the ground truth uses (midpoint heading)."""
    t = np.array([0.0, 0.1])
    pose = np.array([[0.3, -0.2, 0.4], [0.34, -0.17, 0.5]])
    _, truth = body_velocity_from_poses(t, pose, rate=10.0)
    body = np.linalg.inv(se2(*pose[0])) @ se2(*pose[1])
    v = velocity_from_displacement(body, 0.1)
    np.testing.assert_allclose(v, truth[0], atol=1e-12)
    np.testing.assert_allclose(displacement_from_velocity(v, 0.1), body, atol=1e-12)


def test_back_lidar_mount_transform() -> None:
    """A lidar behind the centre, turned by π, sees a pure robot rotation as a rotation plus a
    sideways translation; the mount transform undoes that."""
    mount = se2(-0.2, 0.0, math.pi)
    robot = se2(0.0, 0.0, 0.1)
    sensor = np.linalg.inv(mount) @ robot @ mount
    assert abs(sensor[1, 2]) > 0.01  # the sensor itself moved sideways
    np.testing.assert_allclose(body_displacement(sensor, mount), robot, atol=1e-12)


@pytest.mark.parametrize("lidar", [0, 1])
def test_run_pipeline_gives_body_velocity_for_either_lidar(lidar: int) -> None:
    mounts = [(0.2, 0.0, 0.0), (-0.2, 0.0, math.pi)]
    mount = se2(*mounts[lidar])
    robot_velocity = np.array([0.4, 0.1, 0.5])
    robot = [se2(0.4, 0.0, 0.0)]
    robot.append(robot[0] @ displacement_from_velocity(robot_velocity, 0.1))
    scans = [_scan_from("clear", se2_params(r @ mount), seed=10 + i) for i, r in enumerate(robot)]
    times, v = run_pipeline(np.array([0.3, 0.4]), scans, np.array([lidar, lidar]), mounts, GOOD)
    np.testing.assert_allclose(times, [0.4])
    np.testing.assert_allclose(v[0, :2], robot_velocity[:2], atol=0.1)  # 1 cm over 0.1 s
    assert v[0, 2] == pytest.approx(robot_velocity[2], abs=math.radians(0.5) / 0.1)


def test_a_failed_registration_yields_no_observation() -> None:
    scans = [_scan_from("clear", (0.0, 0.0, 0.0), s) for s in range(3)]
    times = np.array([0.0, 0.1, 0.2])
    lidar = np.zeros(3, dtype=int)
    ok_t, ok_v = run_pipeline(times, scans, lidar, [(0.0, 0.0, 0.0)], GOOD)
    assert len(ok_t) == 2 and np.all(np.abs(ok_v) < 0.1)
    for bad in ({"ransac_inlier_threshold": 0.0}, {"icp_max_error": 1e-4}):
        params = LOParams(**{**GOOD.__dict__, **bad})
        t, v = run_pipeline(times, scans, lidar, [(0.0, 0.0, 0.0)], params)
        assert t.shape == (0,) and v.shape == (0, 3)
    # A scan with too few points (an empty room) is rejected, not a crash.
    empty = [np.zeros((0, 2)), np.zeros((0, 2))]
    t, _ = run_pipeline(times[:2], empty, lidar[:2], [(0.0, 0.0, 0.0)], GOOD)
    assert t.shape == (0,)


def test_parameters_at_the_corners_of_their_ranges_never_crash() -> None:
    rng = np.random.default_rng(4)
    robot = [se2(0.0, 0.0, 0.0), se2(0.05, 0.0, 0.02), se2(0.1, 0.0, 0.04)]
    scans = [_scan_from("clutter", se2_params(r), seed=20 + i) for i, r in enumerate(robot)]
    times, lidar = np.array([0.0, 0.1, 0.2]), np.zeros(3, dtype=int)
    corners = rng.choice([-1.0, 1.0], size=(12, LO_SPACE.dim))
    corners[0], corners[1] = -1.0, 1.0  # all lows and all highs, always
    for theta in corners:
        params = LO_SPACE.to_physical(theta)
        t, v = run_pipeline(times, scans, lidar, [(0.0, 0.0, 0.0)], params)
        assert t.shape == (len(v),) and v.shape[1:] == (3,)
        assert np.isfinite(v).all()
