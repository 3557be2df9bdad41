from __future__ import annotations

import math

import numpy as np
import pytest

from perception.trajectory import MotionProfile, RobotDynamics, integrate_pose, true_velocity


def test_paper_profile_duration_and_command() -> None:
    p = MotionProfile()
    assert p.duration == pytest.approx(1.0 + 2.0 + math.pi)
    v = p.commanded(np.array([0.5, 1.5, 4.0, 6.2]))
    np.testing.assert_allclose(v, [[0, 0, 0], [0.5, 0, 0], [0, 0, 1.0], [0, 0, 0]])


def test_truth_has_bounded_acceleration_and_follows_the_command() -> None:
    p, d = MotionProfile(), RobotDynamics(accel_noise=(0.0, 0.0, 0.0))
    t = p.time_grid()
    v = true_velocity(p, d, t, np.random.default_rng(0), batch=2)
    acc = np.abs(np.diff(v, axis=1)) / (t[1] - t[0])
    assert np.all(acc <= np.asarray(d.max_accel) + 1e-9)
    pose = integrate_pose(t, v[0])
    assert pose[-1, 0] == pytest.approx(1.0, abs=0.02)  # drove about a metre
    # Turned about half a turn: the ramp-up lag (ω_max / a_max / 2 = 0.125 rad) is not made up,
    # because the open-loop profile ends when the command does.
    assert pose[-1, 2] == pytest.approx(math.pi - 0.125, abs=0.02)


def test_profile_rejects_nonsense() -> None:
    with pytest.raises(ValueError):
        MotionProfile(forward_speed=0)
