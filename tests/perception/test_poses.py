"""Body velocities from poses: integrate a known twist, differentiate it back."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from perception.mocap import body_velocity_from_poses
from perception.poses import (
    body_twist,
    integrate_planar,
    integrate_twist,
    normalize_quaternions,
    planar_body_velocity,
    quat_from_matrix,
    quat_from_rotation_vector,
    quat_from_yaw,
    quat_multiply,
    quat_to_matrix,
    rotation_vector,
    yaw_from_quaternions,
)

finite = st.floats(-2.0, 2.0, allow_nan=False)
twists = st.lists(finite, min_size=6, max_size=6).map(np.array)


def integrate_constant_twist(twist: np.ndarray, dt: float, n: int, q0: np.ndarray, p0: np.ndarray):
    """Exact SE(3) poses of a body moving with a constant body twist: p, q at k * dt."""
    v, w = twist[:3], twist[3:]
    step_q = quat_from_rotation_vector(w * dt)
    # displacement over one step in the start frame, V(w dt) v dt, by fine numerical
    # integration (independent of the left-Jacobian formula under test)
    sub = 2000
    h = dt / sub
    mids = (np.arange(sub) + 0.5)[:, None] * h * w[None, :]
    disp = (quat_to_matrix(quat_from_rotation_vector(mids)) @ v).sum(axis=0) * h
    p, q = [p0], [q0]
    for _ in range(n - 1):
        p.append(p[-1] + quat_to_matrix(q[-1]) @ disp)
        q.append(quat_multiply(q[-1], step_q))
    return np.array(p), np.array(q)


@settings(max_examples=40, deadline=None)
@given(twist=twists, yaw0=st.floats(-3.0, 3.0), dt=st.floats(0.005, 0.2))
def test_log_method_recovers_a_constant_twist(twist, yaw0, dt):
    q0 = quat_from_rotation_vector(np.array([0.3, -0.2, yaw0]))
    p, q = integrate_constant_twist(twist, dt, 6, q0, np.array([1.0, -2.0, 0.5]))
    t = 100.0 + dt * np.arange(6)
    t_mid, got = body_twist(t, p, q, method="log")
    np.testing.assert_allclose(t_mid, t[:-1] + dt / 2)
    np.testing.assert_allclose(got, np.tile(twist, (5, 1)), atol=1e-6)


@settings(max_examples=40, deadline=None)
@given(twist=twists, dt=st.floats(0.005, 0.2))
def test_midpoint_method_is_exact_along_the_axis_and_sinc_short_across(twist, dt):
    p, q = integrate_constant_twist(twist, dt, 4, np.array([0, 0, 0, 1.0]), np.zeros(3))
    _, got = body_twist(np.arange(4) * dt, p, q)
    w = twist[3:]
    np.testing.assert_allclose(got[:, 3:], np.tile(w, (3, 1)), atol=1e-9)
    angle = np.linalg.norm(w) * dt
    axis = w / np.linalg.norm(w) if angle > 0 else np.zeros(3)
    along = axis * (axis @ twist[:3])
    across = (twist[:3] - along) * np.sinc(angle / (2 * np.pi))
    np.testing.assert_allclose(got[:, :3], np.tile(along + across, (3, 1)), atol=1e-6)


@settings(max_examples=30, deadline=None)
@given(twist=twists, seed=st.integers(0, 2**31 - 1))
def test_quaternion_sign_flips_change_nothing(twist, seed):
    p, q = integrate_constant_twist(twist, 0.05, 8, np.array([0, 0, 0, 1.0]), np.zeros(3))
    flips = np.random.default_rng(seed).choice([-1.0, 1.0], size=(8, 1))
    _, a = body_twist(np.arange(8) * 0.05, p, q, method="log")
    _, b = body_twist(np.arange(8) * 0.05, p, q * flips, method="log")
    np.testing.assert_allclose(a, b, atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(vx=finite, vy=finite, w=finite, yaw0=st.floats(-3.1, 3.1), method=st.sampled_from(
    ["midpoint", "log"]))
def test_six_dof_on_planar_motion_equals_planar(vx, vy, w, yaw0, method):
    twist = np.array([vx, vy, 0.0, 0.0, 0.0, w])
    p, q = integrate_constant_twist(twist, 0.1, 5, quat_from_yaw(np.array(yaw0)), np.zeros(3))
    t = np.arange(5) * 0.1
    _, six = body_twist(t, p, q, method=method)
    _, planar = planar_body_velocity(t, np.column_stack([p[:, :2], yaw_from_quaternions(q)]),
                                     method=method)
    np.testing.assert_allclose(six[:, [0, 1, 5]], planar, atol=1e-9)
    np.testing.assert_allclose(six[:, 2:5], 0.0, atol=1e-9)
    if method == "log":
        np.testing.assert_allclose(planar, np.tile([vx, vy, w], (4, 1)), atol=1e-6)


def test_planar_matches_the_motion_capture_path():
    rng = np.random.default_rng(3)
    t = np.arange(400) * 0.005
    pose = np.column_stack([np.cumsum(rng.normal(0, 1e-3, 400)), np.cumsum(rng.normal(0, 1e-3,
                            400)), np.cumsum(rng.normal(0, 0.02, 400))])
    pose[:, 2] = np.angle(np.exp(1j * pose[:, 2]))  # wrapped, as a tracker reports it
    want = body_velocity_from_poses(t, pose, rate=10.0)
    got = planar_body_velocity(t, pose, rate=10.0)
    np.testing.assert_allclose(got[0], want[0])
    np.testing.assert_allclose(got[1], want[1])
    assert len(got[0]) == 19  # 200 Hz -> every 20th sample


def test_downsampling_to_a_rate_keeps_every_nth_sample():
    t = np.arange(101) * 0.01
    p = np.column_stack([t, np.zeros(101), np.zeros(101)])
    q = np.tile([0, 0, 0, 1.0], (101, 1))
    t_mid, v = body_twist(t, p, q, rate=10.0)
    np.testing.assert_allclose(t_mid, np.arange(10) * 0.1 + 0.05)
    np.testing.assert_allclose(v[:, 0], 1.0)


@settings(max_examples=50, deadline=None)
@given(phi=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3).map(np.array))
def test_quaternion_matrix_and_rotation_vector_round_trip(phi):
    if np.linalg.norm(phi) >= np.pi:
        phi = phi / np.linalg.norm(phi) * 3.0
    q = quat_from_rotation_vector(phi)
    np.testing.assert_allclose(rotation_vector(q), phi, atol=1e-9)
    np.testing.assert_allclose(rotation_vector(-q), phi, atol=1e-9)
    back = quat_from_matrix(quat_to_matrix(q)[None])[0]
    np.testing.assert_allclose(back * np.sign(back[3] * q[3] or 1.0), q, atol=1e-9)


@pytest.mark.parametrize(
    ("t", "pose", "match"),
    [
        ([0.0], [[0, 0, 0]], "at least two"),
        ([0.0, 0.0], [[0, 0, 0], [1, 0, 0]], "increase strictly"),
        ([0.0, 1.0], [[0, 0, 0], [np.nan, 0, 0]], "not finite"),
        ([0.0, 1.0], [[0, 0], [1, 0]], "shape"),
    ],
)
def test_bad_planar_input_is_a_clear_error(t, pose, match):
    with pytest.raises(ValueError, match=match):
        planar_body_velocity(np.array(t), np.array(pose, dtype=float))


def test_bad_six_dof_input_is_a_clear_error():
    t, p = np.arange(3.0), np.zeros((3, 3))
    with pytest.raises(ValueError, match="no direction"):
        body_twist(t, p, np.zeros((3, 4)))
    with pytest.raises(ValueError, match="rate"):
        body_twist(t, p, np.tile([0, 0, 0, 1.0], (3, 1)), rate=-1.0)
    with pytest.raises(ValueError, match="one pose left"):
        body_twist(t, p, np.tile([0, 0, 0, 1.0], (3, 1)), rate=0.01)
    with pytest.raises(ValueError, match="method"):
        body_twist(t, p, np.tile([0, 0, 0, 1.0], (3, 1)), method="euler")


# -- integration: the inverse of the midpoint differentiation ----------------------------------


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), yaw0=st.floats(-3.0, 3.0))
def test_integrating_planar_velocities_gives_back_the_poses(seed, yaw0):
    rng = np.random.default_rng(seed)
    t = 5.0 + np.cumsum(rng.uniform(0.002, 0.05, 40))
    pose = np.cumsum(rng.normal(0, 0.02, (40, 3)), axis=0) + [1.0, -2.0, yaw0]
    _, v = planar_body_velocity(t, pose)
    np.testing.assert_allclose(integrate_planar(t, v, start=pose[0]), pose, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_integrating_twists_gives_back_the_poses(seed):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.002, 0.05, 30))
    p = np.cumsum(rng.normal(0, 0.02, (30, 3)), axis=0)
    q = normalize_quaternions(quat_from_rotation_vector(np.cumsum(rng.normal(0, 0.1, (30, 3)),
                                                                  axis=0)))
    _, twist = body_twist(t, p, q)
    pos, quat = integrate_twist(t, twist, p[0], q[0])
    np.testing.assert_allclose(pos, p, atol=1e-9)
    np.testing.assert_allclose(quat * np.sign(quat[:, 3:] * q[:, 3:]), q, atol=1e-9)


def test_a_constant_twist_integrates_to_the_exact_helix():
    twist = np.array([0.4, 0.1, 0.05, 0.1, -0.1, 0.5])
    p, q = integrate_constant_twist(twist, 0.005, 401, np.array([0, 0, 0, 1.0]), np.zeros(3))
    t = np.arange(401) * 0.005
    _, exact = body_twist(t, p, q)  # what a midpoint odometry would report
    pos, quat = integrate_twist(t, exact)
    np.testing.assert_allclose(quat * np.sign(quat[:, 3:] * q[:, 3:]), q, atol=1e-9)
    np.testing.assert_allclose(pos, p, atol=1e-9)
    # and the twist itself (not its midpoint reading) is within the sinc error: 1 mm in 2 m
    pos2, _ = integrate_twist(t, np.tile(twist, (400, 1)))
    assert np.abs(pos2 - p).max() < 1e-3


@pytest.mark.parametrize(
    ("t", "v", "match"),
    [
        ([0.0, 1.0], [[0, 0]], "shape"),
        ([0.0, 1.0, 2.0], [[0, 0, 0]], "shape"),
        ([0.0, 0.0], [[0, 0, 0]], "increase strictly"),
        ([0.0, 1.0], [[np.inf, 0, 0]], "finite"),
        ([], np.zeros((0, 3)), "non-empty"),
    ],
)
def test_bad_integration_input_is_a_clear_error(t, v, match):
    with pytest.raises(ValueError, match=match):
        integrate_planar(np.array(t, dtype=float), np.array(v, dtype=float))
