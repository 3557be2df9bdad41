"""The open-loop motion of one execution (paper Sec. IV-D) and the robot's true body velocity.

Body velocity is ``[vx, vy, omega]`` in m/s, m/s and rad/s, expressed in the robot frame.

The commanded profile is piecewise constant: stand still, drive forward, turn in place. A real
point mass with second-order dynamics cannot jump between those speeds, so the *truth* follows
the command through a saturated tracking law (bounded acceleration) plus Gaussian acceleration
noise (Sec. IV-A). This choice matters for the estimator: an AKF with a physically sized process
noise floor (``max_accel * dt`` per filter step, see :mod:`perception.akf`) can follow such a
truth, whereas an instantaneous step in velocity would be an error no filter can track, and SSE
would be dominated by the step instants rather than by the sensor quality that θ controls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Default filter and simulation clock in seconds (200 Hz, the camera's and the sim's rate).
DEFAULT_DT = 1.0 / 200.0


@dataclass(frozen=True)
class MotionProfile:
    """Sec. IV-D: stationary for ``stationary_s``, forward ``forward_distance`` m at
    ``forward_speed`` m/s, then a turn in place of ``turn_angle`` rad at ``turn_rate`` rad/s."""

    stationary_s: float = 1.0
    forward_speed: float = 0.5
    forward_distance: float = 1.0
    turn_rate: float = 1.0
    turn_angle: float = math.pi

    def __post_init__(self) -> None:
        for name in ("stationary_s", "forward_speed", "forward_distance", "turn_rate"):
            if not (getattr(self, name) > 0 and math.isfinite(getattr(self, name))):
                raise ValueError(f"MotionProfile.{name} must be positive and finite")
        if not (self.turn_angle > 0 and math.isfinite(self.turn_angle)):
            raise ValueError("MotionProfile.turn_angle must be positive and finite")

    @property
    def forward_s(self) -> float:
        return self.forward_distance / self.forward_speed

    @property
    def turn_s(self) -> float:
        return self.turn_angle / self.turn_rate

    @property
    def duration(self) -> float:
        """Total duration in seconds (6.14 s for the paper's profile)."""
        return self.stationary_s + self.forward_s + self.turn_s

    def time_grid(self, dt: float = DEFAULT_DT) -> np.ndarray:
        """Sample times ``k * dt`` covering ``[0, duration]``, shape (T,)."""
        steps = int(math.floor(self.duration / dt + 1e-9))
        return np.arange(steps + 1, dtype=float) * dt

    def commanded(self, t: np.ndarray) -> np.ndarray:
        """Commanded body velocity at times ``t`` (s), shape (T,) -> (T, 3)."""
        t = np.asarray(t, dtype=float)
        v = np.zeros(t.shape + (3,))
        t_fwd = self.stationary_s
        t_turn = t_fwd + self.forward_s
        v[..., 0] = np.where((t >= t_fwd) & (t < t_turn), self.forward_speed, 0.0)
        v[..., 2] = np.where((t >= t_turn) & (t < self.duration), self.turn_rate, 0.0)
        return v


@dataclass(frozen=True)
class RobotDynamics:
    """Point mass with second-order dynamics tracking the command (Sec. IV-A).

    ``max_accel`` bounds |acceleration| per axis (m/s², m/s², rad/s²); ``accel_noise`` is the
    standard deviation of the Gaussian acceleration disturbance, held over one step;
    ``tracking_gain`` (1/s) is the proportional gain of the velocity tracking law.
    """

    max_accel: tuple[float, float, float] = (2.0, 2.0, 4.0)
    accel_noise: tuple[float, float, float] = (0.05, 0.05, 0.1)
    tracking_gain: float = 20.0

    def max_step_change(self, dt: float) -> np.ndarray:
        """Largest velocity change over one step of ``dt`` s, shape (3,)."""
        return np.asarray(self.max_accel, dtype=float) * dt


def true_velocity(
    profile: MotionProfile,
    dynamics: RobotDynamics,
    t: np.ndarray,
    rng: np.random.Generator,
    batch: int = 1,
) -> np.ndarray:
    """Simulate the true body velocity of ``batch`` executions on the uniform grid ``t``.

    Returns shape (batch, T, 3). The robot starts at rest. Each step applies
    ``a = clip(gain * (v_cmd - v) + w, -max_accel, max_accel)`` with ``w ~ N(0, accel_noise²)``.
    """
    t = np.asarray(t, dtype=float)
    dt = float(t[1] - t[0]) if t.size > 1 else DEFAULT_DT
    cmd = profile.commanded(t)
    a_max = np.asarray(dynamics.max_accel, dtype=float)
    noise = rng.standard_normal((t.size, batch, 3)) * np.asarray(dynamics.accel_noise, dtype=float)
    v = np.zeros((batch, 3))
    out = np.empty((batch, t.size, 3))
    out[:, 0] = v
    for k in range(1, t.size):
        a = dynamics.tracking_gain * (cmd[k - 1] - v) + noise[k]
        v = v + np.clip(a, -a_max, a_max) * dt
        out[:, k] = v
    return out


def integrate_pose(t: np.ndarray, velocity: np.ndarray) -> np.ndarray:
    """World pose ``[x, y, yaw]`` from body velocity by forward Euler, (..., T, 3) -> (..., T, 3).

    The robot starts at the origin facing +x. Used by the camera and lidar simulators.
    """
    t = np.asarray(t, dtype=float)
    velocity = np.asarray(velocity, dtype=float)
    dt = np.diff(t)
    yaw = np.concatenate(
        [np.zeros(velocity.shape[:-2] + (1,)), np.cumsum(velocity[..., :-1, 2] * dt, axis=-1)],
        axis=-1,
    )
    c, s = np.cos(yaw[..., :-1]), np.sin(yaw[..., :-1])
    vx, vy = velocity[..., :-1, 0], velocity[..., :-1, 1]
    dx = (c * vx - s * vy) * dt
    dy = (s * vx + c * vy) * dt
    zeros = np.zeros(velocity.shape[:-2] + (1,))
    x = np.concatenate([zeros, np.cumsum(dx, axis=-1)], axis=-1)
    y = np.concatenate([zeros, np.cumsum(dy, axis=-1)], axis=-1)
    return np.stack([x, y, yaw], axis=-1)
