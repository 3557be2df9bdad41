"""Filter windows chosen from the data, without ground truth (the paper's future work).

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
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from scipy import stats

from perception.akf import AKFConfig
from tuner.systems import System

#: Candidate windows (updates); 20 is the fixed default.
CANDIDATES: tuple[int, ...] = (10, 20, 40)
DEFAULT_WINDOW = 20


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
    [-1, 1]) ×
    ``executions`` executions (the same executions for every candidate), and every
    candidate's AOL. ``system`` must have an ``akf`` field (sim, vo, lo). With ``alpha``
    (module doc) the best candidate must also beat ``default`` significantly, else
    ``default``; ``p_values`` (if given) receives each candidate's one-sided p-value."""
    if not candidates:
        raise ValueError("need at least one candidate window")
    base: AKFConfig = system.akf  # type: ignore[attr-defined]
    if hasattr(system, "ensure_recordings"):
        # replayed odometry: a pilot pool of its own, shared by every candidate, so the
        # caller's pool (the study's executions) is left as it was
        system = replace(system, recordings=None)
        system.ensure_recordings(executions, np.random.default_rng(seed))  # type: ignore[attr-defined]
    # System.run takes physical values; θ in [-1, 1] is the sim's own values only
    values = system.space.to_values(np.atleast_2d(pilot_thetas))
    scores: dict[int, float] = {}
    per_execution: dict[int, np.ndarray] = {}
    for w in dict.fromkeys([*candidates, *([default] if alpha is not None else [])]):
        trial = replace(system, akf=replace(base, window_q=int(w), window_r=int(w)))
        m = trial.run(values, executions, np.random.default_rng(seed))
        n = np.asarray(m.n_obs, dtype=float)
        scores[int(w)] = float(np.sum(m.sol) / max(np.sum(n), 1.0))
        per_execution[int(w)] = np.ravel(np.asarray(m.aol, dtype=float))
    best = max((int(w) for w in candidates), key=lambda w: scores[w])
    if alpha is None:
        return best, scores
    others = [w for w in scores if w != default]
    for w in others:
        gain = per_execution[w] - per_execution[default]
        gain = gain[np.isfinite(gain)]
        p = (float(stats.ttest_1samp(gain, 0.0, alternative="greater").pvalue)
             if gain.size > 1 and np.std(gain) > 0 else (0.0 if gain.size and gain.min() > 0
                                                         else 1.0))
        if p_values is not None:
            p_values[w] = p
        if w == best and p > alpha / max(1, len(others)):
            best = default
    return best, scores
