"""Filter windows and acceleration bounds chosen from the data, without ground truth (the
paper's future work).

The AKF's windows ``W_Q``, ``W_R`` (updates averaged by Eqs. 11-12) trade noise against
tracking, and the best trade depends on the sensor and the context. This picks them per
system and context from a few *pilot* executions, by the filter's own predictive fit: the
mean log-likelihood of each observation under the predicted innovation covariance (AOL,
pooled over the pilot executions), the classical maximum-likelihood criterion for noise
parameters (Mehra 1970). No SSE is used. Windows are equal (``W_Q = W_R``) to keep the
search to one dimension.

With ``alpha`` the choice falls back to the fixed default unless the data give evidence
against it: a candidate replaces the default only when its gain in per-execution AOL over
the default, on the same pilot executions, is positive in a paired one-sided t-test at level
``alpha`` (Bonferroni over the other candidates). Where the likelihood cannot tell the
windows apart the fixed windows are kept, so such a study ranks exactly as with them.

The acceleration bound (``AKFConfig.max_accel``, the Q band's floor and cap and the gaps'
prediction) is chosen the same way, as a scale of the system's declared bound, after the
windows (:func:`choose_filter`): the declared bound is what the robot can do, but how much of
it the filter should allow between two observations is a property of the data.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy import stats

from perception.akf import AKFConfig
from perception.odometry import MemoBackend
from tuner.systems import System

#: Candidate windows (updates); 20 is the fixed default.
CANDIDATES: tuple[int, ...] = (10, 20, 40)
DEFAULT_WINDOW = 20
#: Candidate scales of the declared acceleration bound; 1 is the declared bound itself.
ACCEL_SCALES: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
#: The evidence gate's level for :func:`choose_filter` (Bonferroni within each search).
ALPHA = 0.01
#: The pilot of :func:`choose_filter` when the caller gives none: θ drawn uniformly in
#: [-1, 1] from the seed, each run this many times (20 executions, filtered 7 times).
PILOT_TRIALS = 5
PILOT_EXECUTIONS = 4


def choose_windows(
    system: System,
    pilot_thetas: np.ndarray,
    executions: int,
    seed: int = 0,
    candidates: Sequence[int] = CANDIDATES,
    alpha: float | None = None,
    default: int = DEFAULT_WINDOW,
    p_values: dict[int, float] | None = None,
) -> tuple[int, dict[int, float]]:
    """The window with the highest pooled AOL (nats) over ``pilot_thetas`` (P, dim, θ in
    [-1, 1]) × ``executions`` executions (the same executions for every candidate), and every
    candidate's AOL. ``system`` must have an ``akf`` field (sim, vo, lo). With ``alpha``
    (module doc) the best candidate must also beat ``default`` significantly, else
    ``default``; ``p_values`` (if given) receives each candidate's one-sided p-value."""
    base: AKFConfig = system.akf  # type: ignore[attr-defined]
    pilot, executions = _pilot(system, executions, seed)
    return _choose(pilot, pilot_thetas, executions, seed,
                   lambda w: replace(base, window_q=int(w), window_r=int(w)),
                   [int(w) for w in candidates], int(default), alpha, p_values)


def choose_accel(
    system: System,
    pilot_thetas: np.ndarray,
    executions: int,
    seed: int = 0,
    candidates: Sequence[float] = ACCEL_SCALES,
    alpha: float | None = None,
    p_values: dict[float, float] | None = None,
) -> tuple[float, dict[float, float]]:
    """The scale of ``system.akf.max_accel`` with the highest pooled AOL (nats), as
    :func:`choose_windows` chooses a window; the reference of the gate is the scale 1 (the
    declared bound)."""
    pilot, executions = _pilot(system, executions, seed)
    return _choose(pilot, pilot_thetas, executions, seed,
                   _accel_variant(system.akf),  # type: ignore[attr-defined]
                   [float(k) for k in candidates], 1.0, alpha, p_values)


@dataclass(frozen=True)
class FilterChoice:
    """What :func:`choose_filter` chose, and the evidence: the pooled pilot AOL (nats) and the
    gate's one-sided p-value of every candidate window (updates) and bound scale."""

    akf: AKFConfig
    window: int
    accel_scale: float
    window_aol: dict[int, float]
    window_p: dict[int, float]
    accel_aol: dict[float, float]
    accel_p: dict[float, float]

    def as_dict(self) -> dict[str, object]:
        """For JSON summaries (keys as strings)."""
        return {"window": self.window, "accel_scale": self.accel_scale,
                "max_accel": list(self.akf.max_accel),
                "window_aol_nats": {str(k): v for k, v in self.window_aol.items()},
                "window_p": {str(k): v for k, v in self.window_p.items()},
                "accel_aol_nats": {str(k): v for k, v in self.accel_aol.items()},
                "accel_p": {str(k): v for k, v in self.accel_p.items()}}

    def describe(self) -> str:
        """One line for a person: what was chosen, against which defaults."""
        accel = ", ".join(f"{a:g}" for a in self.akf.max_accel)
        return (f"filter chosen from the pilot's likelihood: W_Q = W_R = {self.window} updates "
                f"(default {DEFAULT_WINDOW}); acceleration bound ×{self.accel_scale:g} the "
                f"declared one, now {accel} per axis (m/s², rad/s²)")


def choose_filter(
    system: System,
    pilot_thetas: np.ndarray | None = None,
    executions: int = PILOT_EXECUTIONS,
    seed: int = 0,
    windows: Sequence[int] = CANDIDATES,
    accel_scales: Sequence[float] = ACCEL_SCALES,
    alpha: float | None = ALPHA,
) -> FilterChoice:
    """Windows, then the acceleration bound at the chosen windows, each by the pilot's pooled
    AOL behind the evidence gate (module doc); the pilot's executions are the same for every
    candidate. Coordinate-wise rather than a joint grid: 3 + 4 filter runs instead of 12.
    Without ``pilot_thetas``, ``PILOT_TRIALS`` θ drawn from ``seed``."""
    if pilot_thetas is None:
        pilot_thetas = np.random.default_rng(seed).uniform(-1, 1, (PILOT_TRIALS, system.space.dim))
    base: AKFConfig = system.akf  # type: ignore[attr-defined]
    # One pilot pool for both searches, and its pipeline run once per (execution, θ): only
    # the filter differs between the 3 + 4 runs.
    pilot, executions = _pilot(system, executions, seed, memo=True)
    wp: dict[int, float] = {}
    w, w_aol = _choose(pilot, pilot_thetas, executions, seed,
                       lambda c: replace(base, window_q=int(c), window_r=int(c)),
                       [int(c) for c in windows], DEFAULT_WINDOW, alpha, wp)
    windowed = replace(base, window_q=w, window_r=w)
    ap: dict[float, float] = {}
    k, a_aol = _choose(pilot, pilot_thetas, executions, seed, _accel_variant(windowed),
                       [float(c) for c in accel_scales], 1.0, alpha, ap)
    return FilterChoice(_accel_variant(windowed)(k), w, k, w_aol, wp, a_aol, ap)


def _accel_variant(base: AKFConfig) -> Callable[[float], AKFConfig]:
    return lambda k: replace(base, max_accel=tuple(float(k) * a for a in base.max_accel))


def _pilot(system: System, executions: int, seed: int, memo: bool = False
           ) -> tuple[System, int]:
    """``system`` for the pilot and its executions per θ. Simulated odometry gets a pool of
    its own (recorded with ``seed``, shared by every candidate), so the caller's pool (the
    study's executions) is left as it was; logged recordings (``record=False``) are all the
    data there is, so the pilot replays the first ``executions`` of them (fewer if fewer were
    logged). With ``memo`` the pipeline's observations are kept (``MemoBackend``)."""
    if not hasattr(system, "ensure_recordings"):
        return system, executions
    backend = {"backend": MemoBackend(system.backend)} if memo else {}  # type: ignore[attr-defined]
    if not system.record:  # type: ignore[attr-defined]
        logged = list(system.recordings)  # type: ignore[attr-defined]
        return replace(system, recordings=logged, **backend), min(executions, len(logged))  # type: ignore[type-var]
    pilot = replace(system, recordings=None, **backend)  # type: ignore[type-var]
    pilot.ensure_recordings(executions, np.random.default_rng(seed))  # type: ignore[attr-defined]
    return pilot, executions


def _choose(
    system: System,
    pilot_thetas: np.ndarray,
    executions: int,
    seed: int,
    variant: Callable[[Any], AKFConfig],
    candidates: list[Any],
    default: Any,
    alpha: float | None,
    p_values: dict[Any, float] | None,
) -> tuple[Any, dict[Any, float]]:
    """The candidate whose filter (``variant(candidate)``) has the highest pooled pilot AOL,
    behind the evidence gate against ``default`` when ``alpha`` is given."""
    if not candidates:
        raise ValueError("need at least one candidate")
    # System.run takes physical values; θ in [-1, 1] is the sim's own values only
    values = system.space.to_values(np.atleast_2d(pilot_thetas))
    scores: dict[Any, float] = {}
    per_execution: dict[Any, np.ndarray] = {}
    for c in dict.fromkeys([*candidates, *([default] if alpha is not None else [])]):
        trial = replace(system, akf=variant(c))  # type: ignore[type-var]
        m = trial.run(values, executions, np.random.default_rng(seed))
        n = np.asarray(m.n_obs, dtype=float)
        scores[c] = float(np.sum(m.sol) / max(np.sum(n), 1.0))
        per_execution[c] = np.ravel(np.asarray(m.aol, dtype=float))
    best = max(candidates, key=lambda c: scores[c])
    if alpha is None:
        return best, scores
    others = [c for c in scores if c != default]
    for c in others:
        gain = per_execution[c] - per_execution[default]
        gain = gain[np.isfinite(gain)]
        p = (float(stats.ttest_1samp(gain, 0.0, alternative="greater").pvalue)
             if gain.size > 1 and np.std(gain) > 0 else (0.0 if gain.size and gain.min() > 0
                                                         else 1.0))
        if p_values is not None:
            p_values[c] = p
        if c == best and p > alpha / max(1, len(others)):
            best = default
    return best, scores
