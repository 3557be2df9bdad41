"""Odometry on recordings: the pipeline contract and the one path from observations to metrics.

A pipeline backend (``perception.vo.backend.VOBackend``, ``perception.lo.backend.LOBackend``, or a
real robot's adapter) implements :class:`OdometryBackend`: it turns one recorded execution and a
set of physical parameters into timed body-velocity observations. The functions here put them
on the filter clock (:func:`observations_on_clock`), run the AKF over all executions of a trial
at once (:func:`filter_recordings`) and score them against the motion-capture truth
(:func:`score_recordings`, its velocity derived at every 200 Hz pose by
``perception.mocap.reference_velocity``). Numerics only: recordings arrive in memory.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from perception.akf import AKFConfig, FilterTrace, run_akf
from perception.metrics import ExecutionMetrics, compute_metrics
from perception.mocap import reference_velocity
from perception.params import ParamSpace
from perception.recording import Recording
from perception.trajectory import MotionProfile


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


class MemoBackend:
    """A backend whose observations are kept per (recording, parameters): the pipeline does
    not depend on the filter, so filter variants (presets, windows, bounds) of the same
    executions pay for the pipeline once. Keyed by the recording object (held here, so its
    id is not reused) and the parameters' values; memory grows with what was asked."""

    def __init__(self, backend: OdometryBackend) -> None:
        self.inner = backend.inner if isinstance(backend, MemoBackend) else backend
        self.kind, self.context, self.space = backend.kind, backend.context, backend.space
        self._memo: dict[tuple[int, tuple[tuple[str, float], ...]],
                         tuple[Recording, tuple[np.ndarray, np.ndarray]]] = {}

    def record(self, rng: np.random.Generator, profile: MotionProfile) -> Recording:
        return self.inner.record(rng, profile)

    def observe(
        self, recording: Recording, params: dict[str, int | float]
    ) -> tuple[np.ndarray, np.ndarray]:
        key = (id(recording), tuple(sorted((k, float(v)) for k, v in params.items())))
        hit = self._memo.get(key)
        if hit is None:
            hit = self._memo[key] = (recording, self.inner.observe(recording, params))
        return hit[1]


def observations_on_clock(
    times: np.ndarray, values: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Place timed observations on the filter clock ``t`` (T,): each goes to the first step at
    or after its time. Returns ``obs`` (T, m) and ``mask`` (T,). Two observations on one step
    (5 ms apart at most): the later one wins, since it carries the newer information."""
    times = np.asarray(times, dtype=float)
    values = np.asarray(values, dtype=float)
    # a pipeline that never tracked returns no observation at all (reshape cannot infer the
    # width of an empty array): a trial with n_obs = 0, dropped, not a crash
    values = (values.reshape(len(times), -1) if values.size
              else np.zeros((len(times), values.shape[-1] if values.ndim == 2 else 3)))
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
    innovations: bool = False,
) -> tuple[np.ndarray, FilterTrace]:
    """Replay ``recordings`` (N) through ``backend`` with ``params`` and filter all of them at
    once: the filter clock ``t`` (T,) in s, covering the longest recording, and the trace
    (with its innovations when ``innovations``)."""
    t = np.arange(int(np.floor(max(r.duration for r in recordings) / akf.dt)) + 1) * akf.dt
    dense = [observations_on_clock(*backend.observe(r, params), t) for r in recordings]
    trace = run_akf(np.stack([d[0] for d in dense]), np.stack([d[1] for d in dense]), akf,
                    innovations=innovations)
    return t, trace


def score_recordings(
    t: np.ndarray,
    trace: FilterTrace,
    recordings: list[Recording],
    start: float | None = None,
    diagnostics: bool = False,
) -> ExecutionMetrics:
    """Metrics (N,) of a :func:`filter_recordings` trace, SSE against each recording's
    differentiated motion capture (NaN without it), scored from ``start`` s on; with
    ``diagnostics`` also the consistency diagnostics (the trace must keep its innovations)."""
    out = []
    for i, rec in enumerate(recordings):
        if rec.has_ground_truth:
            tv, v = reference_velocity(rec.mocap_t, rec.mocap_pose)
            keep = tv <= t[-1]
            out.append(compute_metrics(t, trace.rows(i), v[None, keep], tv[keep], start=start,
                                       diagnostics=diagnostics))
        else:
            out.append(compute_metrics(t, trace.rows(i), start=start, diagnostics=diagnostics))
    return ExecutionMetrics.stack(out)


def evaluate_recordings(
    backend: OdometryBackend,
    recordings: list[Recording],
    params: dict[str, int | float],
    akf: AKFConfig,
    start: float | None = None,
    diagnostics: bool = False,
) -> ExecutionMetrics:
    """Metrics (N,) of replaying ``recordings`` through ``backend`` with ``params``, scored
    from ``start`` seconds on (None: the whole execution), with the consistency diagnostics
    when ``diagnostics``."""
    t, trace = filter_recordings(backend, recordings, params, akf, innovations=diagnostics)
    return score_recordings(t, trace, recordings, start, diagnostics)
