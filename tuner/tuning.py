"""An in-process tuning campaign (no server): ask θ, run a trial, tell, repeat; then validate.

The service drives the same :class:`tuner.campaign.Campaign`; this module is the loop for one
process with a :class:`tuner.systems.System` at hand. Validation runs fresh executions of the
chosen θ with ground truth, so that a campaign tuned without it can be checked against it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats

from perception.metrics import ExecutionMetrics, aggregate, aggregate_optional
from perception.params import ParamSpace
from tuner import objectives
from tuner.campaign import Campaign, StopRule, TrialRecord
from tuner.executions import ExecutionPolicy
from tuner.systems import System

#: ``progress(trials_done, budget, best_raw_value_or_None)``
CampaignProgress = Callable[[int, int, float | None], None]


@dataclass(frozen=True)
class Validation:
    """SSE of ``executions`` fresh executions: mean and 95% t-interval of the mean."""

    sse_mean: float
    sse_ci95: tuple[float, float]
    executions: int
    sse: np.ndarray

    def as_dict(self) -> dict:
        return {
            "sse_mean": self.sse_mean,
            "sse_ci95": list(self.sse_ci95),
            "executions": self.executions,
        }


def trial_record(theta: np.ndarray, metrics_kn: ExecutionMetrics) -> TrialRecord:
    """A :class:`TrialRecord` from one trial's metrics shaped (1, N): means (with the pooled
    consistency diagnostics when computed), the count N and the per-execution sample
    variance of each core metric (raw units; NaN-free metrics only)."""
    tm = aggregate(metrics_kn)
    fields = ("sse", "ape", "sol", "aol", "n_obs")
    means = {f: float(getattr(tm, f)[0]) for f in fields}
    n = int(tm.executions)
    if metrics_kn.extras:  # the consistency diagnostics, pooled as the service pools them
        extras = {k: np.ravel(v) for k, v in metrics_kn.extras.items()}
        means.update(aggregate_optional(
            [{k: float(v[i]) for k, v in extras.items()} for i in range(n)]))
    variance: dict[str, float] = {}
    if n >= 2:
        for f in fields:
            v = np.asarray(getattr(metrics_kn, f), dtype=float).ravel()
            if np.all(np.isfinite(v)):
                variance[f] = float(np.var(v, ddof=1))
    return TrialRecord(np.asarray(theta, dtype=float), means, bool(tm.dropped[0]), n, variance)


def join_executions(a: ExecutionMetrics, b: ExecutionMetrics) -> ExecutionMetrics:
    """One trial's executions (1, N_a) followed by more of them (1, N_b) -> (1, N_a + N_b)."""
    both = ExecutionMetrics.stack([a, b])
    return both.reshape(1, -1)


def run_campaign(
    system: System,
    objective: str,
    strategy: str = "gp-bo",
    budget: int = 30,
    executions: int = 10,
    seed: int = 0,
    batch: int = 1,
    progress: CampaignProgress | None = None,
    policy: ExecutionPolicy | Mapping[str, Any] | None = None,
    baseline: Sequence[float] | np.ndarray | None = None,
    warm_start: Sequence[Sequence[float] | np.ndarray] = (),
    stop: StopRule | Mapping[str, Any] | None = None,
    drop_untrusted: bool = False,
    prior: Sequence[TrialRecord] = (),
    **strategy_options: object,
) -> Campaign:
    """Run ``budget`` trials of ``executions`` executions each; ``batch`` θ per ask.

    A batch is run in one ``system.run`` call (vectorised for the simulator); a batch asked
    before earlier results are told is what a service with ``batch`` robots would see.
    ``policy`` (``tuner.executions``; None: ``executions`` each), ``baseline`` (θ),
    ``warm_start`` (θ list, see ``tuner.campaign.warm_thetas``), ``prior`` (earlier
    campaigns' records for the GP), ``stop`` and ``drop_untrusted`` are the campaign's
    options (``tuner.campaign``).
    """
    obj = objectives.parse_objective(objective)
    objectives.require_ground_truth(obj, system.has_ground_truth)
    _check_executions(executions)
    _check_batch(batch)
    campaign = Campaign(
        obj.value, strategy, seed, budget, system.space.dim,
        strategy_options=dict(strategy_options),
        executions=policy if policy is not None else executions,
        baseline=baseline, warm_start=list(warm_start), stop=stop, prior=list(prior),
        drop_untrusted=drop_untrusted,
    )
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))

    def report(_done: int, _total: int) -> None:
        if progress is not None:
            best = campaign.best()
            progress(len(campaign.trials), budget, None if best is None else best.raw(obj))

    run_campaigns(system, [campaign], executions, rng, batch=batch, progress=report)
    return campaign


def run_campaigns(
    system: System,
    campaigns: Sequence[Campaign],
    executions: int,
    rng: np.random.Generator,
    batch: int | Sequence[int] = 1,
    progress: Callable[[int, int], None] | None = None,
    trial_rng: Callable[[int, int], np.random.Generator] | None = None,
) -> None:
    """Advance several campaigns on one system in lockstep until every one is done.

    Each round, every unfinished campaign asks up to its ``batch`` θ (one int for all, or one
    per campaign), and all of them run in a *single* ``system.run`` call before any is told.
    For a vectorised system (the simulator) that is far cheaper than one call per trial; each
    trial still gets its own fresh executions, so a campaign sees exactly what it would see
    alone, only with other random draws. Campaigns are modified in place.
    ``progress(trials_done, trials_total)`` is called after each round.

    ``trial_rng(c, i)``, if given, is the generator of trial ``i`` of campaign ``campaigns[c]``
    (``rng`` is then unused) and the system must accept one generator per θ
    (:class:`~tuner.systems.SimSystem` does). Campaigns handed equal generators for equal ``i``
    run their i-th trials on the same executions (common random numbers), so that a
    comparison of objectives or strategies is not decided by which executions each drew.
    """
    _check_executions(executions)
    batches = [batch] * len(campaigns) if isinstance(batch, int) else list(batch)
    if len(batches) != len(campaigns):
        raise ValueError(f"got {len(batches)} batch sizes for {len(campaigns)} campaigns")
    for b in batches:
        _check_batch(b)
    for c in campaigns:
        objectives.require_ground_truth(c.objective, system.has_ground_truth)
        if c.dim != system.space.dim:
            raise ValueError(f"campaign has dim {c.dim}, system {system.label} has "
                             f"{system.space.dim}")
    total = sum(c.budget for c in campaigns)
    while True:
        asked = [(j, c, len(c.records), c.ask(b))
                 for j, (c, b) in enumerate(zip(campaigns, batches, strict=True)) if not c.done]
        asked = [a for a in asked if a[3]]
        if not asked:
            break
        # One running trial per asked θ: (campaign, θ, generator or None, executions so far).
        running: list[tuple[Campaign, np.ndarray, Any, ExecutionMetrics | None]] = [
            (c, theta, None if trial_rng is None else trial_rng(j, first + i), None)
            for j, c, first, thetas in asked for i, theta in enumerate(thetas)]
        wants = [c.policy.first if c.policy.adaptive else executions for c, *_ in running]
        while any(wants):
            # Racing stages: every trial that wants k more runs them in one call per k.
            for k in sorted({w for w in wants if w}):
                rows = [i for i, w in enumerate(wants) if w == k]
                values = system.space.to_values([running[i][1] for i in rows])
                streams = rng if trial_rng is None else [running[i][2] for i in rows]
                metrics = system.run(values, k, streams)  # type: ignore[arg-type]
                for r, i in enumerate(rows):
                    c, theta, g, so_far = running[i]
                    new = metrics.trial(r)
                    running[i] = (c, theta, g, new if so_far is None else
                                  join_executions(so_far, new))
            wants = [c.more_executions(trial_record(theta, m)) if m is not None else 0
                     for c, theta, _, m in running]
        for c, theta, _, m in running:
            c.tell(trial_record(theta, m))
        if progress is not None:
            progress(sum(len(c.trials) for c in campaigns), total)


def baseline_theta(space: ParamSpace, params: Mapping[str, float] | None,
                   current: Mapping[str, float] | None = None) -> np.ndarray:
    """θ of a baseline given in physical units: ``params`` over the system's ``current``
    values (either may be None; together they must name every parameter)."""
    merged = {**(current or {}), **(params or {})}
    if not merged:
        raise ValueError("a baseline needs parameter values: this system declares no current "
                         "values, so name every parameter")
    return space.validate_theta(space.to_theta(merged))


def parse_params(text: str) -> dict[str, float]:
    """``"name=value,name=value"`` -> ``{name: value}`` (physical units)."""
    out: dict[str, float] = {}
    for part in (p.strip() for p in text.split(",")):
        name, eq, value = part.partition("=")
        if not part or not eq or not name.strip():
            raise ValueError(f"expected name=value pairs separated by commas, got {text!r}")
        if name.strip() in out:
            raise ValueError(f"parameter {name.strip()!r} is given twice")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise ValueError(f"parameter {name.strip()!r} needs a number, got {value!r}") from None
    return out


def campaign_from_result(payload: object, system: System) -> Campaign:
    """An earlier campaign from a ``apetune tune --json`` result, to warm-start from; it must
    be of the same system (its kind; the context may differ)."""
    if not isinstance(payload, Mapping):
        raise ValueError("a warm-start result must be a JSON object from apetune tune --json")
    if payload.get("system") != system.name:
        raise ValueError(f"a warm-start result must be of system {system.name!r}, got "
                         f"{payload.get('system')!r}")
    history = payload.get("history")
    if not isinstance(history, list) or not history:
        raise ValueError("a warm-start result needs a non-empty 'history' list")
    rows = []
    for i, h in enumerate(history):
        try:
            theta = system.space.validate_theta(h["theta"])
            metrics = {str(k): float(v) for k, v in dict(h["metrics"]).items()
                       if v is not None}
            rows.append((theta, metrics, bool(h.get("dropped", False))))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"warm-start history entry {i} is not a trial: {exc}") from None
    return Campaign.from_rows(str(payload.get("objective", "ape")), "random", 0,
                              len(rows), rows, dim=system.space.dim)


def executions_used(campaign: Campaign, upto: int | None = None) -> int:
    """Executions the first ``upto`` records (all: None) of ``campaign`` ran, baseline included."""
    return sum(r.executions for r in campaign.records[:upto])


def best_so_far(campaign: Campaign) -> list[int | None]:
    """Entry k: index of the best record among the first k + 1, by the campaign's objective.

    ``None`` while every record so far is dropped or invalid. Model values of good records
    do not depend on later records, so a prefix ranks exactly as the prefix campaign would.
    """
    obj = objectives.parse_objective(campaign.objective)
    values = campaign.model_values()
    out: list[int | None] = []
    best: int | None = None
    for i, r in enumerate(campaign.records):
        good = not r.dropped and objectives.is_valid_raw(obj, r.raw(obj))
        if good and (best is None or values[i] < values[best]):
            best = i
        out.append(best)
    return out


def _check_executions(executions: object) -> None:
    if isinstance(executions, bool) or not isinstance(executions, int) or executions < 1:
        raise ValueError(f"executions must be an integer >= 1, got {executions!r}")


def _check_batch(batch: object) -> None:
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be an integer >= 1, got {batch!r}")


def validate(
    system: System, theta: np.ndarray, executions: int = 50, seed: int = 0
) -> Validation:
    """SSE of ``executions`` fresh executions of ``theta`` (needs ground truth)."""
    if not system.has_ground_truth:
        raise ValueError(f"system {system.label} has no ground truth to validate against")
    if executions < 2:
        raise ValueError("validation needs at least 2 executions for an interval")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 2]))
    values = system.space.to_values(np.atleast_2d(theta))
    sse = np.asarray(system.run(values, executions, rng).sse).ravel()
    return validation_from(sse)


def validation_from(sse: np.ndarray) -> Validation:
    """Mean and 95% Student-t interval of per-execution SSE values."""
    sse = np.asarray(sse, dtype=float)
    mean = float(sse.mean())
    half = float(stats.t.ppf(0.975, len(sse) - 1) * sse.std(ddof=1) / np.sqrt(len(sse)))
    return Validation(mean, (mean - half, mean + half), len(sse), sse)
