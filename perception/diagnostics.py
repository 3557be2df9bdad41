"""Filter consistency diagnostics: can this execution's APE be believed? (no ground truth)

APE (Eq. 10) is the filter's belief about its own error, so it is only as good as the filter is
*consistent*: its innovations must look like the noise its model predicts. The classic tests
(Bar-Shalom, Li and Kirubarajan 2001, "Estimation with Applications to Tracking and
Navigation", Sec. 5.4) need no ground truth, only the innovations ``e = z - H x⁻`` and their
predicted covariance ``S = H P⁻ Hᵀ + R`` (``run_akf(..., innovations=True)``):

* **NIS**, the normalised innovation squared ``eᵀ S⁻¹ e``, is χ²(m) for a consistent filter:
  its mean is m, and the sum over n updates is χ²(n m) (two-sided test). A mean far above m
  means the filter is over-confident (its P, hence APE, too small); far below, pessimistic.
  ``nis_log_ratio = |ln(mean NIS / m)|`` is the consistency cost of Chen et al. 2018 ("Weak in
  the NEES?: Auto-tuning Kalman filters with Bayesian optimization"); they show that NIS alone
  is a *weak* test (a wrong Q can be offset by a wrong R), so the set below adds whiteness,
  a local (windowed) NIS and the gaps, which NIS cannot see.
* **Windowed NIS**: the share of windows of ``window`` consecutive updates whose mean NIS lies
  outside the two-sided 95 % χ² band; it finds a filter that is consistent on average but not
  in one phase of the motion (e.g. over-confident only while driving fast).
* **Whiteness**: a consistent filter's innovations are white. The innovations are whitened by
  the Cholesky factor of S (``ν = L⁻¹ e``, ``S = L Lᵀ``), then the normalised autocorrelation
  ``ρ_k`` per axis at lags ``k = 1..L`` over the sequence of updates, and the Ljung-Box
  statistic ``n (n + 2) Σ_k ρ_k² / (n - k)`` summed over axes, χ²(m L) (its p-value). A filter
  that lags the truth (too little Q, too much R) has positively correlated innovations.
* **Consistency under sub-sampling** (``variance_ratio``): the whitened innovations summed
  over non-overlapping blocks of ``block`` updates have covariance ``block · I`` for a
  consistent filter; the ratio of their mean squared norm to ``block · m`` is the NIS of the
  sub-sampled sequence (the variance-ratio test of Lo and MacKinlay 1988, per axis pooled).
  Errors that persist over many updates (slow drifts) push it above 1 even where the
  lag-1 autocorrelation is small.
* **Gaps**: APE accumulated while the filter predicts without observations is the model's
  guess, not a measurement. ``silent_ape_share`` is the share of the APE integral over filter
  steps without an observation; ``gap_ape_share`` only over *gaps*, silent stretches longer
  than ``max(min_gap_s, gap_factor × the median interval between updates)`` (a sensor's
  ordinary period is not a gap); ``longest_gap_s`` the longest silent stretch.

Every function works on plain arrays; :func:`diagnostics` gives one execution's figures as a
dict of floats, :func:`aggregate_diagnostics` a trial's.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import stats

from perception.akf import FilterTrace

#: The keys of :func:`diagnostics`, all dimensionless except ``longest_gap_s`` (s).
DIAGNOSTIC_NAMES: tuple[str, ...] = (
    "n_innovations",
    "nis_mean",
    "nis_ratio",
    "nis_log_ratio",
    "nis_p",
    "nis_window_outside",
    "rho1",
    "rho_max",
    "ljung_box_p",
    "variance_ratio",
    "silent_ape_share",
    "gap_ape_share",
    "longest_gap_s",
)


def normalised_innovation_squared(innovation: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """NIS ``eᵀ S⁻¹ e`` of innovations ``innovation`` (..., m) with covariances ``cov``
    (..., m, m); NaN where the innovation is NaN (no observation)."""
    e = np.asarray(innovation, dtype=float)
    S = np.asarray(cov, dtype=float)
    ok = np.isfinite(e).all(axis=-1)
    out = np.full(e.shape[:-1], np.nan)
    if ok.any():
        sol = np.linalg.solve(S[ok], e[ok][..., None])[..., 0]
        out[ok] = np.einsum("...i,...i->...", e[ok], sol)
    return out


def whitened_innovations(innovation: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """``ν = L⁻¹ e`` with ``S = L Lᵀ`` for the updates only: (n, m) from (T, m), (T, m, m);
    N(0, I) and white for a consistent filter."""
    e = np.asarray(innovation, dtype=float)
    ok = np.isfinite(e).all(axis=-1)
    if not ok.any():
        return np.zeros((0, e.shape[-1]))
    L = np.linalg.cholesky(np.asarray(cov, dtype=float)[ok])
    return np.linalg.solve(L, e[ok][..., None])[..., 0]


def nis_test(nis: np.ndarray, m: int) -> tuple[float, float]:
    """Mean NIS of ``nis`` (n,) values and the two-sided χ²(n m) p-value of their sum."""
    nis = np.asarray(nis, dtype=float)
    nis = nis[np.isfinite(nis)]
    n = nis.size
    if n == 0:
        return float("nan"), float("nan")
    total, dof = float(nis.sum()), n * m
    p = 2.0 * min(stats.chi2.cdf(total, dof), stats.chi2.sf(total, dof))
    return total / n, float(min(1.0, p))


def windowed_nis_outside(nis: np.ndarray, m: int, window: int = 20, level: float = 0.95) -> float:
    """Share of non-overlapping windows of ``window`` NIS values whose mean lies outside the
    two-sided ``level`` band of χ²(window·m)/window; NaN with fewer values than one window."""
    nis = np.asarray(nis, dtype=float)
    nis = nis[np.isfinite(nis)]
    k = nis.size // window
    if k == 0:
        return float("nan")
    means = nis[: k * window].reshape(k, window).mean(axis=1)
    dof = window * m
    lo, hi = (stats.chi2.ppf(q, dof) / window for q in ((1 - level) / 2, (1 + level) / 2))
    return float(np.mean((means < lo) | (means > hi)))


def autocorrelation(nu: np.ndarray, lags: int) -> np.ndarray:
    """Normalised autocorrelation ``ρ_k`` (lags, m) of a sequence ``nu`` (n, m) at lags 1..lags
    (the sample estimator with the lag-0 sum in the denominator; zero-mean not assumed)."""
    nu = np.asarray(nu, dtype=float)
    n = nu.shape[0]
    c = nu - nu.mean(axis=0)
    denom = np.sum(c**2, axis=0)
    denom = np.where(denom > 0, denom, np.nan)
    return np.stack([np.sum(c[k:] * c[: n - k], axis=0) / denom for k in range(1, lags + 1)])


def ljung_box_p(rho: np.ndarray, n: int) -> float:
    """p-value of the Ljung-Box statistic of ``rho`` (lags, m) from n samples, pooled over the
    m axes (χ²(lags·m)); small values reject whiteness."""
    rho = np.asarray(rho, dtype=float)
    lags = rho.shape[0]
    k = np.arange(1, lags + 1)[:, None]
    q = n * (n + 2) * np.nansum(rho**2 / (n - k))
    return float(stats.chi2.sf(q, lags * rho.shape[1]))


def variance_ratio(nu: np.ndarray, block: int = 10) -> float:
    """Mean squared norm of the sums of ``nu`` (n, m) over non-overlapping blocks of ``block``
    rows, divided by ``block · m``: 1 for white N(0, I) rows; NaN with fewer than two blocks."""
    nu = np.asarray(nu, dtype=float)
    k = nu.shape[0] // block
    if k < 2:
        return float("nan")
    sums = nu[: k * block].reshape(k, block, -1).sum(axis=1)
    return float(np.mean(np.sum(sums**2, axis=-1)) / (block * nu.shape[1]))


def silent_stretches(mask: np.ndarray) -> list[tuple[int, int]]:
    """Runs of consecutive False in ``mask`` (T,), as ``(first, end)`` step indices (end
    exclusive)."""
    m = np.r_[True, np.asarray(mask, dtype=bool), True]
    edges = np.flatnonzero(np.diff(m.astype(np.int8)))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def gap_stats(
    t: np.ndarray,
    mask: np.ndarray,
    p_trace: np.ndarray,
    gap_factor: float = 3.0,
    min_gap_s: float = 0.1,
) -> dict[str, float]:
    """APE shares through silence and gaps, and the longest silent stretch (s), of one
    execution: clock ``t`` (T,) s, update ``mask`` (T,), APE integrand ``p_trace`` (T,)."""
    t = np.asarray(t, dtype=float)
    mask = np.asarray(mask, dtype=bool)
    p = np.asarray(p_trace, dtype=float)
    dt = float(t[1] - t[0])
    total = float(np.trapezoid(p, t))
    runs = silent_stretches(mask)
    # a run of k silent steps is a stretch of (k + 1) dt between the updates around it
    lengths = np.array([(b - a + 1) * dt for a, b in runs])
    longest = float(lengths.max()) if lengths.size else 0.0
    updates = np.flatnonzero(mask)
    median = float(np.median(np.diff(updates)) * dt) if updates.size > 1 else np.inf
    threshold = max(min_gap_s, gap_factor * median)
    in_gap = np.zeros_like(mask)
    for (a, b), length in zip(runs, lengths, strict=True):
        if length > threshold:
            in_gap[a:b] = True
    share = {}
    for name, sel in (("silent_ape_share", ~mask), ("gap_ape_share", in_gap)):
        share[name] = float(np.trapezoid(np.where(sel, p, 0.0), t) / total) if total > 0 else 0.0
    return {**share, "longest_gap_s": longest}


def diagnostics(
    trace: FilterTrace,
    t: np.ndarray,
    lags: int = 5,
    window: int = 20,
    gap_factor: float = 3.0,
    min_gap_s: float = 0.1,
) -> dict[str, float]:
    """Consistency diagnostics of one execution (a trace with B = 1 and innovations kept) on
    the filter clock ``t`` (T,) s; keys :data:`DIAGNOSTIC_NAMES`, NaN where undefined."""
    if trace.innovation is None or trace.innovation_cov is None:
        raise ValueError("diagnostics need the innovations: run_akf(..., innovations=True)")
    if trace.x.shape[0] != 1:
        raise ValueError(f"diagnostics take one execution (B = 1), got {trace.x.shape[0]}")
    e, S = trace.innovation[0], trace.innovation_cov[0]
    m = e.shape[-1]
    nis = normalised_innovation_squared(e, S)
    mean, p = nis_test(nis, m)
    nu = whitened_innovations(e, S)
    n = nu.shape[0]
    if n > lags + 1:
        rho = autocorrelation(nu, lags)
        rho1, rho_max, lb = float(np.nanmean(rho[0])), float(np.nanmax(np.abs(rho))), ljung_box_p(
            rho, n
        )
    else:
        rho1 = rho_max = lb = float("nan")
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = mean / m
        log_ratio = float(abs(np.log(ratio))) if ratio > 0 else float("nan")
    mask = np.isfinite(e).all(axis=-1)
    out = {
        "n_innovations": float(n),
        "nis_mean": mean,
        "nis_ratio": float(ratio),
        "nis_log_ratio": log_ratio,
        "nis_p": p,
        "nis_window_outside": windowed_nis_outside(nis, m, window),
        "rho1": rho1,
        "rho_max": rho_max,
        "ljung_box_p": lb,
        "variance_ratio": variance_ratio(nu),
        **gap_stats(t, mask, trace.p_trace[0], gap_factor, min_gap_s),
    }
    return {k: out[k] for k in DIAGNOSTIC_NAMES}


def diagnostics_batch(trace: FilterTrace, t: np.ndarray, **options: float) -> list[dict]:
    """:func:`diagnostics` of every execution of a batch trace."""
    return [diagnostics(trace.rows(i), t, **options) for i in range(trace.x.shape[0])]


def aggregate_diagnostics(executions: Sequence[dict[str, float]], m: int = 3) -> dict[str, float]:
    """A trial's diagnostics from its executions': NIS pooled over every update (the χ² test on
    the pooled sum), p-values of the other tests combined by Fisher's method (executions are
    independent), ``longest_gap_s`` the maximum, everything else the mean over executions."""
    if not executions:
        raise ValueError("a trial needs at least one execution's diagnostics")
    col = {k: np.array([d[k] for d in executions], dtype=float) for k in DIAGNOSTIC_NAMES}
    n = col["n_innovations"]
    out = {k: float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
           for k, v in col.items()}
    total_n = float(n.sum())
    out["n_innovations"] = total_n
    if total_n > 0:
        ok = n > 0
        nis_sum = float(np.sum(col["nis_mean"][ok] * n[ok]))
        out["nis_mean"] = nis_sum / total_n
        out["nis_ratio"] = out["nis_mean"] / m
        out["nis_log_ratio"] = (
            float(abs(np.log(out["nis_ratio"]))) if out["nis_ratio"] > 0 else float("nan")
        )
        dof = total_n * m
        p = 2.0 * min(stats.chi2.cdf(nis_sum, dof), stats.chi2.sf(nis_sum, dof))
        out["nis_p"] = float(min(1.0, p))
    lb = col["ljung_box_p"][np.isfinite(col["ljung_box_p"])]
    if lb.size:
        out["ljung_box_p"] = float(stats.combine_pvalues(np.maximum(lb, 1e-300)).pvalue)
    out["longest_gap_s"] = float(np.nanmax(col["longest_gap_s"]))
    return out
