"""Per-execution evaluation metrics (paper Sec. IV-C) and their per-trial aggregates.

For an execution of duration D on the filter clock ``t``:

* **SSE** (Eq. 7): ``(1/D) ∫ ‖x_true(t) - x̂(t)‖² dt`` — ground truth needed. Units (m/s)²
  mixed with (rad/s)², as in the paper.
* **APE** (Eq. 10): ``(1/D) ∫ tr P⁺(t) dt`` — the approximate posterior error, no ground truth.
* **SOL**: the sum of the observations' log-likelihoods under the filter's predicted innovation
  covariance ``S = H P⁻ Hᵀ + R``.
* **AOL**: SOL divided by the number of observations (NaN when there are none).

Integrals use the trapezoid rule. By default (``start=None``, and the systems' default
``score_from=0.0``) the whole recorded execution is scored, the standing second included;
``start`` restricts scoring to ``t >= start`` (e.g. 1.0 to skip the second in which the robot
stands still "to initialize the AKF", Sec. IV-D; docs/METHOD.md, "Scoring window", says why
this matters for SOL and AOL). When ground truth lives on its own clock (the motion-capture
velocity, perception.mocap), the estimate is taken at each truth time as the last filter
output at or before it (what the robot would have reported then).

A trial is the set of executions that share one θ; its metrics are the means over executions.
A trial in which any execution received no observation is *dropped* (Sec. IV-D): its means are
still reported, but it is flagged and excluded from rankings.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from perception.akf import FilterTrace
from perception.diagnostics import DIAGNOSTIC_NAMES, aggregate_diagnostics, diagnostics_batch


@dataclass(frozen=True)
class MetricSpec:
    """One metric of an execution, as every layer needs to know it.

    ``unit`` is shown with every value; ``direction`` says which way is better; a metric with
    ``needs_ground_truth`` exists only where the robot measures the truth (SSE). ``minimum`` /
    ``maximum`` bound its domain (None: unbounded), ``integer`` says it counts something.
    ``objective`` marks the metrics a campaign may optimise (Sec. IV-C); ``core`` the ones an
    execution always reports (the wire's required fields), the others are optional extras
    (e.g. consistency diagnostics) that travel and are stored the same way.
    """

    name: str
    label: str
    unit: str
    direction: str  # "minimize" | "maximize"
    description: str
    needs_ground_truth: bool = False
    minimum: float | None = None
    maximum: float | None = None
    integer: bool = False
    objective: bool = False
    core: bool = True

    @property
    def maximise(self) -> bool:
        return self.direction == "maximize"

    def check(self, value: float) -> str | None:
        """Why ``value`` (finite) is outside this metric's domain, or None if it is inside."""
        if self.integer and value != int(value):
            return f"{self.name} must be an integer, got {value!r}"
        if self.minimum is not None and value < self.minimum:
            return f"{self.name} must be >= {self.minimum:g}, got {value!r}"
        if self.maximum is not None and value > self.maximum:
            return f"{self.name} must be <= {self.maximum:g}, got {value!r}"
        return None


#: The unit of SSE and APE: a squared velocity error, mixing axes as the paper does.
VELOCITY_ERROR_UNIT = "(m/s)² + (rad/s)²"

#: The metrics registry: every metric an execution can report, by name, in display order.
METRICS: dict[str, MetricSpec] = {m.name: m for m in (
    MetricSpec("sse", "SSE", VELOCITY_ERROR_UNIT, "minimize",
               "time-averaged squared error of the filter's velocity against ground truth (Eq. 7)",
               needs_ground_truth=True, minimum=0.0, objective=True),
    MetricSpec("ape", "APE", VELOCITY_ERROR_UNIT, "minimize",
               "approximate posterior error: time-averaged trace of the posterior covariance "
               "(Eq. 10)", minimum=0.0, objective=True),
    MetricSpec("sol", "SOL", "nats", "maximize",
               "sum of the observations' log-likelihoods under the innovation covariance",
               objective=True),
    MetricSpec("aol", "AOL", "nats", "maximize", "SOL / n_obs: average log-likelihood",
               objective=True),
    MetricSpec("n_obs", "observations", "observations", "maximize",
               "observations the filter received (a trial with a 0 is dropped)",
               minimum=0.0, maximum=1e9, integer=True),
    # Consistency diagnostics (perception.diagnostics), optional: computed from the same
    # filter run, no ground truth; a trial's are pooled by aggregate_optional. "direction"
    # only orders a table: none of them is an objective.
    MetricSpec("n_innovations", "updates", "updates", "maximize",
               "filter updates (observations) the diagnostics were computed from",
               minimum=0.0, maximum=1e9, integer=True, core=False),
    MetricSpec("nis_mean", "NIS", "dimensionless", "minimize",
               "mean normalised innovation squared eᵀ S⁻¹ e (χ²(m): m for a consistent filter)",
               minimum=0.0, core=False),
    MetricSpec("nis_ratio", "NIS / m", "dimensionless", "minimize",
               "mean NIS over its expectation m: 1 when consistent, > 1 over-confident "
               "(APE under-reports), < 1 pessimistic", minimum=0.0, core=False),
    MetricSpec("nis_log_ratio", "|ln NIS/m|", "dimensionless", "minimize",
               "consistency cost of Chen et al. 2018: |ln(NIS / m)|", minimum=0.0, core=False),
    MetricSpec("nis_p", "NIS p", "probability", "maximize",
               "two-sided χ²(n·m) p-value of the summed NIS", minimum=0.0, maximum=1.0,
               core=False),
    MetricSpec("nis_window_outside", "NIS windows out", "share", "minimize",
               "share of 20-update windows whose mean NIS is outside the 95 % χ² band",
               minimum=0.0, maximum=1.0, core=False),
    MetricSpec("rho1", "ρ₁", "dimensionless", "minimize",
               "lag-1 autocorrelation of the whitened innovations (mean over axes); "
               "0 for a consistent filter, > 0 when it lags", minimum=-1.0, maximum=1.0,
               core=False),
    MetricSpec("rho_max", "max |ρ|", "dimensionless", "minimize",
               "largest |autocorrelation| of the whitened innovations at lags 1-5",
               minimum=0.0, maximum=1.0, core=False),
    MetricSpec("ljung_box_p", "Ljung-Box p", "probability", "maximize",
               "p-value of the Ljung-Box whiteness test (lags 1-5, axes pooled)",
               minimum=0.0, maximum=1.0, core=False),
    MetricSpec("variance_ratio", "variance ratio", "dimensionless", "minimize",
               "NIS of the whitened innovations summed over blocks of 10 updates, over its "
               "expectation (1 when consistent; > 1 for slow, persistent errors)",
               minimum=0.0, core=False),
    MetricSpec("silent_ape_share", "APE silent", "share", "minimize",
               "share of the APE integral over filter steps without an observation",
               minimum=0.0, maximum=1.0, core=False),
    MetricSpec("gap_ape_share", "APE in gaps", "share", "minimize",
               "share of the APE integral through gaps (silent stretches longer than "
               "max(0.1 s, 3× the median update interval))", minimum=0.0, maximum=1.0,
               core=False),
    MetricSpec("longest_gap_s", "longest gap", "s", "minimize",
               "longest stretch without an observation", minimum=0.0, core=False),
)}

#: The optional metrics an execution may also report, in display order.
OPTIONAL_METRIC_NAMES: tuple[str, ...] = tuple(n for n, m in METRICS.items() if not m.core)

#: Names of the metrics :func:`compute_metrics` produces, in that order.
METRIC_NAMES: tuple[str, ...] = ("sse", "ape", "sol", "aol", "n_obs")


@dataclass(frozen=True)
class ExecutionMetrics:
    """Metrics of a set of executions; every field has the same shape (e.g. (B,) or (K, N)).

    ``sse`` is NaN where there was no ground truth; ``aol`` is NaN where ``n_obs == 0``.
    ``extras`` holds optional metrics of :data:`METRICS` (the consistency diagnostics), each
    of the same shape, when they were computed (``compute_metrics(..., diagnostics=True)``).
    """

    sse: np.ndarray
    ape: np.ndarray
    sol: np.ndarray
    aol: np.ndarray
    n_obs: np.ndarray
    extras: Mapping[str, np.ndarray] = field(default_factory=dict)

    def _map(self, fn) -> ExecutionMetrics:
        return ExecutionMetrics(*(fn(getattr(self, f)) for f in METRIC_NAMES),
                                extras={k: fn(v) for k, v in self.extras.items()})

    def reshape(self, *shape: int) -> ExecutionMetrics:
        return self._map(lambda a: np.reshape(a, shape))

    def trial(self, k: int) -> ExecutionMetrics:
        """Trial ``k`` of a (K, N) set, kept two-dimensional: shape (1, N)."""
        return self._map(lambda a: np.asarray(a)[k : k + 1])

    def row(self, i: int) -> dict[str, float]:
        """Execution ``i`` of a flat (B,) set as plain floats (for JSON and storage), the
        extras included."""
        out = {f: float(getattr(self, f)[i]) for f in METRIC_NAMES}
        out.update({k: float(v[i]) for k, v in self.extras.items()})
        return out

    @staticmethod
    def stack(items: list[ExecutionMetrics]) -> ExecutionMetrics:
        """Concatenate flat (B_i,) sets along the first axis; extras only when every part
        has them."""
        common = set.intersection(*(set(m.extras) for m in items)) if items else set()
        return ExecutionMetrics(
            *(np.concatenate([np.ravel(getattr(m, f)) for m in items]) for f in METRIC_NAMES),
            extras={k: np.concatenate([np.ravel(m.extras[k]) for m in items])
                    for k in OPTIONAL_METRIC_NAMES if k in common},
        )


def time_average(t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Trapezoid integral of ``values`` (..., T) over ``t`` (T,), divided by the duration."""
    t = np.asarray(t, dtype=float)
    duration = t[-1] - t[0]
    if duration <= 0:
        raise ValueError("need at least two distinct sample times")
    return np.trapezoid(values, t, axis=-1) / duration


#: Two times closer than this (s) are the same instant when a truth sample is matched to the
#: filter step at or before it: stamps from bags and clocks carry sub-microsecond rounding
#: (an epoch in float seconds has a 0.24 µs step), which must not shift a whole 5 ms step.
SAME_INSTANT_S = 1e-6


def sample_and_hold(t_filter: np.ndarray, x: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Filter output ``x`` (B, T, n) on ``t_filter`` (T,), held to times ``t_query`` (Q,)."""
    idx = np.searchsorted(t_filter, np.asarray(t_query) + SAME_INSTANT_S, side="right") - 1
    return x[:, np.clip(idx, 0, len(t_filter) - 1)]


def sse(
    t: np.ndarray,
    x: np.ndarray,
    truth: np.ndarray,
    truth_t: np.ndarray | None = None,
) -> np.ndarray:
    """Time-averaged SSE (Eq. 7) of estimates ``x`` (B, T, n) against ``truth`` (B, Q, n).

    ``truth_t`` (Q,) gives the truth's own times when it is not on the filter clock ``t``.
    """
    if truth_t is None:
        err = truth - x
        return time_average(t, np.sum(err**2, axis=-1))
    held = sample_and_hold(t, x, truth_t)
    return time_average(truth_t, np.sum((truth - held) ** 2, axis=-1))


def compute_metrics(
    t: np.ndarray,
    trace: FilterTrace,
    truth: np.ndarray | None = None,
    truth_t: np.ndarray | None = None,
    start: float | None = None,
    diagnostics: bool = False,
) -> ExecutionMetrics:
    """All metrics of B executions from their filter ``trace`` and optional ground truth.

    By default the whole execution is scored. ``start`` (s) scores only ``t >= start``; what
    comes before (e.g. the standing second that initialises the AKF, Sec. IV-D) is then
    filtered but not scored. ``diagnostics=True`` also computes the consistency diagnostics
    (``perception.diagnostics``, over the same scored steps) into ``extras``; the trace must
    then keep its innovations (``run_akf(..., innovations=True)``).
    """
    if start is not None and start > t[0]:
        keep = t >= start - 1e-9
        e, S = trace.innovation, trace.innovation_cov
        trace = FilterTrace(trace.x[:, keep], trace.p_trace[:, keep], trace.loglik[:, keep],
                            None if e is None else e[:, keep],
                            None if S is None else S[:, keep])
        t = t[keep]
        if truth is not None and truth_t is None:
            truth = truth[:, keep]
        elif truth is not None:
            tkeep = truth_t >= start - 1e-9
            truth, truth_t = truth[:, tkeep], truth_t[tkeep]
    has_obs = np.isfinite(trace.loglik)
    n_obs = has_obs.sum(axis=1)
    sol = np.where(has_obs, trace.loglik, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        aol = np.where(n_obs > 0, sol / np.maximum(n_obs, 1), np.nan)
    ape = time_average(t, trace.p_trace)
    err = (
        sse(t, trace.x, truth, truth_t)
        if truth is not None
        else np.full(trace.x.shape[0], np.nan)
    )
    extras: dict[str, np.ndarray] = {}
    if diagnostics:
        rows = diagnostics_batch(trace, t)
        extras = {k: np.array([r[k] for r in rows], dtype=float) for k in DIAGNOSTIC_NAMES}
    return ExecutionMetrics(sse=err, ape=ape, sol=sol, aol=aol, n_obs=n_obs, extras=extras)


def aggregate_optional(executions: Sequence[Mapping[str, float | None]]) -> dict[str, float]:
    """A trial's optional metrics from its executions' reports (None or NaN: undefined).

    The consistency diagnostics are pooled as :func:`perception.diagnostics.
    aggregate_diagnostics` does (NIS over every update, p-values by Fisher's method, the
    longest gap the maximum) when every execution reported the whole set; any other optional
    metric (or a diagnostic of an agent that reports only some of them) is the plain mean
    when every execution reported a finite value. Undefined results are left out.
    """
    def num(v: object) -> float:
        return float("nan") if v is None else float(v)  # type: ignore[arg-type]

    out: dict[str, float] = {}
    pooled_set = bool(executions) and all(all(k in r for k in DIAGNOSTIC_NAMES)
                                          for r in executions)
    if pooled_set:
        rows = [{k: num(r[k]) for k in DIAGNOSTIC_NAMES} for r in executions]
        # m (the observation's dimension) as the executions computed it: NIS / (NIS / m)
        dims = [r["nis_mean"] / r["nis_ratio"] for r in rows
                if np.isfinite(r["nis_mean"]) and r["nis_ratio"] > 0]
        pooled = aggregate_diagnostics(rows, m=round(dims[0]) if dims else 3)
        out.update({k: v for k, v in pooled.items() if np.isfinite(v)})
    for name, spec in METRICS.items():
        if spec.core or (pooled_set and name in DIAGNOSTIC_NAMES):
            continue
        vals = [num(r.get(name)) for r in executions]
        if vals and all(np.isfinite(vals)):
            out[name] = float(np.mean(vals))
    return out


@dataclass(frozen=True)
class TrialMetrics:
    """Means over a trial's executions; arrays of shape (K,) for K trials."""

    sse: np.ndarray
    ape: np.ndarray
    sol: np.ndarray
    aol: np.ndarray
    n_obs: np.ndarray
    dropped: np.ndarray
    executions: int


def aggregate(per_execution: ExecutionMetrics) -> TrialMetrics:
    """Trial means of metrics shaped (K, N): K trials of N executions.

    ``dropped[k]`` is True when an execution of trial k received no observation; its AOL mean
    is then NaN (never an average over the executions that happened to work).
    """
    n_obs = np.asarray(per_execution.n_obs)
    if n_obs.ndim != 2:
        raise ValueError("aggregate expects metrics shaped (trials, executions)")
    dropped = (n_obs == 0).any(axis=1)
    mean = {f: np.mean(getattr(per_execution, f), axis=1) for f in ("sse", "ape", "sol", "n_obs")}
    aol = np.where(dropped, np.nan, np.mean(np.nan_to_num(per_execution.aol), axis=1))
    return TrialMetrics(
        sse=mean["sse"],
        ape=mean["ape"],
        sol=mean["sol"],
        aol=aol,
        n_obs=mean["n_obs"],
        dropped=dropped,
        executions=n_obs.shape[1],
    )
