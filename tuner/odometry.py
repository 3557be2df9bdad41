"""Visual and laser odometry as study/campaign systems: recordings -> pipeline -> AKF -> metrics.

A pipeline backend (``perception.vo.backend.VOBackend``, ``perception.lo.backend.LOBackend``, or a
real robot's adapter) turns one recorded execution and a set of physical parameters into timed
body-velocity observations. This module puts them on the filter clock, runs the AKF over all
executions of a trial at once, and scores them against the motion-capture truth (10 Hz).

Executions are replayed from a pool of recordings: either given, or recorded once on first use
(``executions`` of them) and reused for every θ, as a user replays logged robot data. The
sensor data of an open-loop execution does not depend on θ, so this is the paper's protocol
with the renderer's cost paid once.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from perception.akf import AKFConfig, FilterTrace, run_akf
from perception.metrics import ExecutionMetrics, compute_metrics
from perception.mocap import body_velocity_from_poses
from perception.params import ParamSpace
from perception.recording import Recording
from perception.trajectory import MotionProfile
from tuner.systems import Progress, System, score_start


class OdometryBackend(Protocol):
    """What a VO/LO pipeline (or a real robot adapter) provides."""

    kind: str
    context: str
    space: ParamSpace

    def record(self, rng: np.random.Generator, profile: MotionProfile) -> Recording:
        """Simulate (or capture) one execution's sensor data with motion-capture poses."""
        ...

    def observe(
        self, recording: Recording, params: dict[str, int | float]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Run the pipeline: observation times (M,) in s and body velocities (M, 3)."""
        ...


def observations_on_clock(
    times: np.ndarray, values: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Place timed observations on the filter clock ``t`` (T,): each goes to the first step at
    or after its time. Returns ``obs`` (T, m) and ``mask`` (T,). Two observations on one step
    (5 ms apart at most): the later one wins, since it carries the newer information."""
    times = np.asarray(times, dtype=float)
    values = np.asarray(values, dtype=float).reshape(len(times), -1)
    dt = t[1] - t[0]
    obs = np.zeros((len(t), values.shape[1] if values.size else 3))
    mask = np.zeros(len(t), dtype=bool)
    if len(times):
        idx = np.ceil((times - t[0]) / dt - 1e-9).astype(int)
        ok = (idx >= 0) & (idx < len(t)) & np.isfinite(values).all(axis=1)
        obs[idx[ok]] = values[ok]
        mask[idx[ok]] = True
    return obs, mask


def filter_recordings(
    backend: OdometryBackend,
    recordings: list[Recording],
    params: dict[str, int | float],
    akf: AKFConfig,
) -> tuple[np.ndarray, FilterTrace]:
    """Replay ``recordings`` (N) through ``backend`` with ``params`` and filter all of them at
    once: the filter clock ``t`` (T,) in s, covering the longest recording, and the trace."""
    t = np.arange(int(np.floor(max(r.duration for r in recordings) / akf.dt)) + 1) * akf.dt
    dense = [observations_on_clock(*backend.observe(r, params), t) for r in recordings]
    trace = run_akf(np.stack([d[0] for d in dense]), np.stack([d[1] for d in dense]), akf)
    return t, trace


def score_recordings(
    t: np.ndarray,
    trace: FilterTrace,
    recordings: list[Recording],
    start: float | None = None,
) -> ExecutionMetrics:
    """Metrics (N,) of a :func:`filter_recordings` trace, SSE against each recording's
    differentiated motion capture (NaN without it), scored from ``start`` s on."""
    out = []
    for i, rec in enumerate(recordings):
        if rec.has_ground_truth:
            tv, v = body_velocity_from_poses(rec.mocap_t, rec.mocap_pose)
            keep = tv <= t[-1]
            out.append(compute_metrics(t, trace.rows(i), v[None, keep], tv[keep], start=start))
        else:
            out.append(compute_metrics(t, trace.rows(i), start=start))
    return ExecutionMetrics.stack(out)


def evaluate_recordings(
    backend: OdometryBackend,
    recordings: list[Recording],
    params: dict[str, int | float],
    akf: AKFConfig,
    start: float | None = None,
) -> ExecutionMetrics:
    """Metrics (N,) of replaying ``recordings`` through ``backend`` with ``params``, scored
    from ``start`` seconds on (None: the whole execution)."""
    t, trace = filter_recordings(backend, recordings, params, akf)
    return score_recordings(t, trace, recordings, start)


@dataclass
class OdometrySystem(System):
    """A VO or LO pipeline on a pool of recordings (recorded on first use when not given)."""

    backend: OdometryBackend
    akf: AKFConfig = field(default_factory=AKFConfig)
    recordings: list[Recording] | None = None
    profile: MotionProfile = field(default_factory=MotionProfile)
    #: score from this time (s). 0: the whole execution as recorded (Sec. IV-D: recording
    #: starts before the standing second); None: from the end of the standing second
    score_from: float | None = 0.0

    def __post_init__(self) -> None:
        self.name = self.backend.kind
        self.context = self.backend.context
        self.space = self.backend.space
        if self.recordings:
            self.has_ground_truth = all(r.has_ground_truth for r in self.recordings)

    def ensure_recordings(self, count: int, rng: np.random.Generator) -> list[Recording]:
        """The first ``count`` recordings of the pool, recording missing ones with ``rng``."""
        pool = self.recordings if self.recordings is not None else []
        while len(pool) < count:
            pool.append(self.backend.record(rng, self.profile))
        self.recordings = pool
        return pool[:count]

    def run(
        self,
        thetas: np.ndarray,
        executions: int,
        rng: np.random.Generator,
        progress: Progress | None = None,
    ) -> ExecutionMetrics:
        thetas = np.atleast_2d(np.asarray(thetas, dtype=float))
        if executions < 1:
            raise ValueError("executions must be at least 1")
        recs = self.ensure_recordings(executions, rng)
        parts = []
        start = score_start(self.score_from, self.profile)
        for k, theta in enumerate(thetas):
            params = self.space.to_physical(theta)
            parts.append(evaluate_recordings(self.backend, recs, params, self.akf, start=start))
            if progress is not None:
                progress((k + 1) * executions, len(thetas) * executions)
        return ExecutionMetrics.stack(parts).reshape(len(thetas), executions)


def make_backend(system: str, context: str) -> OdometryBackend:
    """The simulated VO ('carpet', 'concrete') or LO ('clear', 'clutter') backend."""
    if system == "vo":
        from perception.vo.backend import VOBackend

        return VOBackend(context)
    if system == "lo":
        from perception.lo.backend import LOBackend

        return LOBackend(context)
    raise ValueError(f"unknown odometry system '{system}'; choose vo or lo")


def make_odometry_system(system: str, context: str, **options: object) -> OdometrySystem:
    return OdometrySystem(backend=make_backend(system, context), **options)  # type: ignore[arg-type]
