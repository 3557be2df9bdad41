"""An in-process tuning campaign (no server): ask θ, run a trial, tell, repeat; then validate.

The service drives the same :class:`tuner.campaign.Campaign`; this module is the loop for one
process with a :class:`tuner.systems.System` at hand. Validation runs fresh executions of the
chosen θ with ground truth, so that a campaign tuned without it can be checked against it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import stats

from perception.metrics import ExecutionMetrics, aggregate
from tuner import objectives
from tuner.campaign import Campaign, TrialRecord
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
    """A :class:`TrialRecord` from one trial's metrics shaped (1, N)."""
    tm = aggregate(metrics_kn)
    means = {f: float(getattr(tm, f)[0]) for f in ("sse", "ape", "sol", "aol", "n_obs")}
    return TrialRecord(np.asarray(theta, dtype=float), means, bool(tm.dropped[0]))


def run_campaign(
    system: System,
    objective: str,
    strategy: str = "gp-bo",
    budget: int = 30,
    executions: int = 10,
    seed: int = 0,
    batch: int = 1,
    progress: CampaignProgress | None = None,
    **strategy_options: object,
) -> Campaign:
    """Run ``budget`` trials of ``executions`` executions each; ``batch`` θ per ask."""
    obj = objectives.parse_objective(objective)
    objectives.require_ground_truth(obj, system.has_ground_truth)
    if executions < 1:
        raise ValueError(f"executions must be an integer >= 1, got {executions!r}")
    campaign = Campaign(
        obj.value, strategy, seed, budget, system.space.dim,
        strategy_options=dict(strategy_options),
    )
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    while not campaign.done:
        thetas = campaign.ask(batch)
        metrics = system.run(np.array(thetas), executions, rng)
        for k, theta in enumerate(thetas):
            campaign.tell(trial_record(theta, metrics.trial(k)))
        if progress is not None:
            best = campaign.best()
            progress(len(campaign.records), budget, None if best is None else best.raw(obj))
    return campaign


def validate(
    system: System, theta: np.ndarray, executions: int = 50, seed: int = 0
) -> Validation:
    """SSE of ``executions`` fresh executions of ``theta`` (needs ground truth)."""
    if not system.has_ground_truth:
        raise ValueError(f"system {system.label} has no ground truth to validate against")
    if executions < 2:
        raise ValueError("validation needs at least 2 executions for an interval")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 2]))
    sse = np.asarray(system.run(np.atleast_2d(theta), executions, rng).sse).ravel()
    return validation_from(sse)


def validation_from(sse: np.ndarray) -> Validation:
    """Mean and 95% Student-t interval of per-execution SSE values."""
    sse = np.asarray(sse, dtype=float)
    mean = float(sse.mean())
    half = float(stats.t.ppf(0.975, len(sse) - 1) * sse.std(ddof=1) / np.sqrt(len(sse)))
    return Validation(mean, (mean - half, mean + half), len(sse), sse)
