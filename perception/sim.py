"""The paper's simulated robot and sensor models DN, DNR and DNR+C (Sec. IV-A, Eqs. 13-16).

The sensor observes the true body velocity with zero-mean Gaussian noise of covariance
``R(κ) I`` at a rate ``f(κ)``, where the *hardness* ``κ = ‖v‖₂ · ‖θ‖₂²`` (Eq. 13) couples the
robot's speed (``v`` includes ω, as in the paper) with the distance of θ from the optimum θ* = 0.

* DN (Eq. 14): ``R = R0 + R̃ (exp(k_R κ) - 1)`` at a fixed 200 Hz. Eq. 14 as printed reads
  ``1 - exp(k_R κ)``, which is negative for ``k_R > 0``; the paper's text says R grows
  exponentially from its minimum R0, so the sign is flipped here.
* DNR (Eq. 15): as DN, with rate ``f = f0 + f̃ exp(k_f κ)`` (200 Hz at κ = 0, 20 Hz as κ → ∞).
* DNR+C (Eq. 16): as DNR, and no observation at all while ``κ > κ_max``.

Observations are produced on the simulation clock (``dt`` = 5 ms): a per-execution phase
accumulator advances by ``f dt`` each step and emits an observation when it crosses 1, so the
instantaneous rate follows ``f(κ(t))`` and the start phase is random. The rate is capped at one
observation per step (``1/dt`` = 200 Hz, the paper's maximum).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from perception.trajectory import DEFAULT_DT, MotionProfile, RobotDynamics, true_velocity


class SensorModel(StrEnum):
    DN = "DN"
    DNR = "DNR"
    DNRC = "DNRC"

    @classmethod
    def parse(cls, name: str) -> SensorModel:
        key = name.upper().replace("+", "")
        try:
            return cls(key)
        except ValueError:
            raise ValueError(
                f"unknown sensor model '{name}'; choose one of DN, DNR, DNRC"
            ) from None


@dataclass(frozen=True)
class SensorConstants:
    """Sec. IV-A constants. R values are per-axis variances ((m/s)², (rad/s)²)."""

    r0: float = 1e-6
    r_tilde: float = 0.25
    k_r: float = 0.25
    f0: float = 20.0
    f_tilde: float = 180.0
    k_f: float = -1.0
    kappa_max: float = 1.5


@dataclass(frozen=True)
class SensorData:
    """Observations of B executions on a uniform clock.

    ``t`` (T,) seconds; ``obs`` (B, T, 3) body-velocity observations (valid where ``mask``);
    ``mask`` (B, T) True where an observation arrived; ``truth`` (B, T, 3) true body velocity,
    or None when there is no ground truth.
    """

    t: np.ndarray
    obs: np.ndarray
    mask: np.ndarray
    truth: np.ndarray | None

    @staticmethod
    def stack(items: list[SensorData]) -> SensorData:
        """Concatenate batches on one clock along the execution axis B."""
        truth = None if any(d.truth is None for d in items) else np.concatenate(
            [d.truth for d in items])  # type: ignore[misc]
        return SensorData(t=items[0].t, obs=np.concatenate([d.obs for d in items]),
                          mask=np.concatenate([d.mask for d in items]), truth=truth)


def hardness(velocity: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Eq. 13: κ = ‖v‖₂ ‖θ‖₂². ``velocity`` (B, T, 3), ``theta`` (B, d) -> (B, T)."""
    theta = np.asarray(theta, dtype=float)
    return np.linalg.norm(velocity, axis=-1) * np.sum(theta**2, axis=-1)[:, None]


def noise_variance(kappa: np.ndarray, c: SensorConstants = SensorConstants()) -> np.ndarray:
    """Eq. 14 (sign corrected): per-axis observation variance for hardness κ."""
    return c.r0 + c.r_tilde * np.expm1(c.k_r * kappa)


def sensor_rate(
    model: SensorModel, kappa: np.ndarray, c: SensorConstants = SensorConstants()
) -> np.ndarray:
    """Observation rate in Hz for hardness κ: 200 Hz (DN), Eq. 15 (DNR), Eq. 16 (DNR+C)."""
    kappa = np.asarray(kappa, dtype=float)
    if model is SensorModel.DN:
        return np.full(kappa.shape, c.f0 + c.f_tilde)
    f = c.f0 + c.f_tilde * np.exp(c.k_f * kappa)
    if model is SensorModel.DNRC:
        f = np.where(kappa > c.kappa_max, 0.0, f)
    return f


@dataclass(frozen=True)
class SimRobot:
    """The simulated robot: motion profile, dynamics, sensor constants and clock."""

    model: SensorModel = SensorModel.DN
    profile: MotionProfile = field(default_factory=MotionProfile)
    dynamics: RobotDynamics = field(default_factory=RobotDynamics)
    constants: SensorConstants = field(default_factory=SensorConstants)
    dt: float = DEFAULT_DT

    def simulate(self, theta: np.ndarray, rng: np.random.Generator) -> SensorData:
        """One execution per row of ``theta`` (B, d); θ may lie outside [-1, 1] (sweeps)."""
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        b = theta.shape[0]
        t = self.profile.time_grid(self.dt)
        truth = true_velocity(self.profile, self.dynamics, t, rng, batch=b)
        kappa = hardness(truth, theta)
        rate = np.minimum(sensor_rate(self.model, kappa, self.constants), 1.0 / self.dt)
        # Phase accumulator: an observation whenever the integrated rate crosses an integer.
        phase = rng.uniform(0.0, 1.0, size=(b, 1)) + np.cumsum(rate * self.dt, axis=1)
        counts = np.floor(phase + 1e-9)
        mask = np.diff(counts, axis=1, prepend=np.floor(phase[:, :1] - rate[:, :1] * self.dt))
        mask = mask > 0
        sigma = np.sqrt(noise_variance(kappa, self.constants))
        obs = truth + sigma[..., None] * rng.standard_normal(truth.shape)
        return SensorData(t=t, obs=obs, mask=mask, truth=truth)
