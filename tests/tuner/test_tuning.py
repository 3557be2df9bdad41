"""In-process tuning: run_campaign / run_campaigns on the simulator, best choice, validation."""

from __future__ import annotations

import numpy as np
import pytest

from perception.metrics import ExecutionMetrics
from perception.params import SIM_SPACE
from tuner import objectives
from tuner.campaign import Campaign
from tuner.systems import SimSystem, System
from tuner.tuning import Validation, best_so_far, run_campaign, run_campaigns, validate

BUDGET = 6
EXECUTIONS = 2


@pytest.fixture(scope="module")
def system() -> SimSystem:
    return SimSystem(model="DNR")


class NoTruthSystem(System):
    """A system without ground truth: deterministic metrics, SSE NaN as on a real robot."""

    name = "fake"
    context = "no-truth"
    space = SIM_SPACE
    has_ground_truth = False

    def run(self, thetas, executions, rng, progress=None) -> ExecutionMetrics:
        thetas = np.atleast_2d(thetas)
        r2 = np.repeat(np.sum(thetas**2, axis=1, keepdims=True), executions, axis=1)
        return ExecutionMetrics(
            sse=np.full_like(r2, np.nan), ape=1e-3 + r2, sol=-r2, aol=-r2,
            n_obs=np.full_like(r2, 100.0),
        )


def _expected_best(campaign: Campaign, objective: str) -> int:
    obj = objectives.parse_objective(objective)
    raws = [r.raw(obj) for r in campaign.records]
    good = [i for i, r in enumerate(campaign.records) if not r.dropped]
    pick = max if obj.maximise else min
    return pick(good, key=lambda i: raws[i])


@pytest.mark.parametrize(("objective", "strategy"), [("ape", "random"), ("sol", "gp-bo")])
def test_campaign_runs_its_budget_and_picks_by_its_own_objective(
    system: SimSystem, objective: str, strategy: str
) -> None:
    seen: list[tuple[int, int, float | None]] = []
    options = {"n_initial_points": 4} if strategy == "gp-bo" else {}
    campaign = run_campaign(
        system, objective, strategy, BUDGET, EXECUTIONS, seed=1,
        progress=lambda d, b, best: seen.append((d, b, best)), **options,
    )
    assert len(campaign.records) == BUDGET and campaign.done and not campaign.pending
    thetas = np.array([r.theta for r in campaign.records])
    assert np.all(np.abs(thetas) <= 1.0)
    assert len({tuple(t) for t in thetas.tolist()}) == BUDGET  # distinct θ
    for r in campaign.records:  # trial means of EXECUTIONS executions, all metrics present
        assert set(r.metrics) >= {"sse", "ape", "sol", "aol", "n_obs"}
        assert r.metrics["ape"] > 0 and r.metrics["sse"] > 0
    best = campaign.best()
    assert best is not None
    assert campaign.best_index() == _expected_best(campaign, objective)  # ape min, sol max
    assert [d for d, _, _ in seen] == list(range(1, BUDGET + 1))
    assert seen[-1][2] == pytest.approx(best.raw(objectives.parse_objective(objective)))


def test_campaign_is_reproducible_and_seeded(system: SimSystem) -> None:
    a = run_campaign(system, "ape", "random", 3, EXECUTIONS, seed=4)
    b = run_campaign(system, "ape", "random", 3, EXECUTIONS, seed=4)
    c = run_campaign(system, "ape", "random", 3, EXECUTIONS, seed=5)
    assert [r.metrics for r in a.records] == [r.metrics for r in b.records]
    assert not np.array_equal(a.records[0].theta, c.records[0].theta)


def test_batch_asks_run_in_rounds(system: SimSystem) -> None:
    calls: list[int] = []

    class Counting(SimSystem):
        def run(self, thetas, executions, rng, progress=None):  # type: ignore[override]
            calls.append(len(thetas))
            return super().run(thetas, executions, rng, progress)

    counting = Counting(model="DNR")
    campaign = run_campaign(counting, "ape", "random", 7, EXECUTIONS, seed=0, batch=3)
    assert calls == [3, 3, 1]  # the last batch is cut to the budget
    assert len(campaign.records) == 7
    with pytest.raises(ValueError, match="batch must be an integer >= 1"):
        run_campaign(system, "ape", "random", 2, EXECUTIONS, batch=0)


def test_lockstep_campaigns_share_system_calls(system: SimSystem) -> None:
    calls: list[int] = []

    class Counting(SimSystem):
        def run(self, thetas, executions, rng, progress=None):  # type: ignore[override]
            calls.append(len(thetas))
            return super().run(thetas, executions, rng, progress)

    campaigns = [
        Campaign("ape", "random", 0, 4),
        Campaign("sse", "paper", 0, 5, strategy_options={"n_global": 3, "n_local": 2}),
    ]
    run_campaigns(Counting(model="DN"), campaigns, EXECUTIONS, np.random.default_rng(0),
                  batch=[4, 3])
    # round 1: 4 random + 3 global paper points; round 2: the 2 local paper points
    assert calls == [7, 2]
    assert [len(c.records) for c in campaigns] == [4, 5]
    # the local points sit within 0.1 of the best global point by SSE
    paper = campaigns[1]
    centre = paper.records[min(range(3), key=lambda i: paper.records[i].metrics["sse"])].theta
    for r in paper.records[3:]:
        assert np.abs(r.theta - centre).max() <= 0.1 + 1e-12
    with pytest.raises(ValueError, match="2 batch sizes for 1 campaigns"):
        run_campaigns(system, [Campaign("ape", "random", 0, 2)], 1, np.random.default_rng(0),
                      batch=[1, 2])


def test_best_so_far_tracks_the_running_best(system: SimSystem) -> None:
    campaign = run_campaign(system, "ape", "random", 5, EXECUTIONS, seed=2)
    so_far = best_so_far(campaign)
    apes = [r.metrics["ape"] for r in campaign.records]
    assert so_far == [int(np.argmin(apes[: k + 1])) for k in range(5)]
    assert so_far[-1] == campaign.best_index()


def test_validate_gives_an_interval_around_the_mean(system: SimSystem) -> None:
    v = validate(system, np.zeros(6), executions=5, seed=3)
    assert isinstance(v, Validation)
    assert v.executions == 5 and v.sse.shape == (5,)
    assert v.sse_mean == pytest.approx(float(np.mean(v.sse)))
    lo, hi = v.sse_ci95
    assert lo < v.sse_mean < hi
    assert hi - lo < 10 * v.sse_mean  # a real interval, not a blow-up
    assert v.as_dict() == {"sse_mean": v.sse_mean, "sse_ci95": [lo, hi], "executions": 5}
    # the same seed means the same executions; a worse θ validates worse
    assert validate(system, np.zeros(6), 5, 3).sse_mean == v.sse_mean
    assert validate(system, np.full(6, 0.4), 5, 3).sse_mean > v.sse_mean
    with pytest.raises(ValueError, match="at least 2 executions"):
        validate(system, np.zeros(6), executions=1)


def test_sse_needs_ground_truth() -> None:
    fake = NoTruthSystem()
    with pytest.raises(ValueError, match="needs ground truth, but this system has none"):
        run_campaign(fake, "sse", "random", 3, 1)
    with pytest.raises(ValueError, match="no ground truth to validate against"):
        validate(fake, np.zeros(6), 5)
    # ground-truth-free objectives work on it
    campaign = run_campaign(fake, "ape", "random", 3, 1)
    assert len(campaign.records) == 3


def test_bad_arguments_are_clear(system: SimSystem) -> None:
    with pytest.raises(ValueError, match=r"budget must be an integer >= 1, got 0"):
        run_campaign(system, "ape", "random", budget=0)
    with pytest.raises(ValueError, match="unknown objective 'xyz'; choose one of ape, sse"):
        run_campaign(system, "xyz", "random", budget=2)
    with pytest.raises(ValueError, match="unknown strategy 'nope'"):
        run_campaign(system, "ape", "nope", budget=2)
    with pytest.raises(ValueError, match="executions must be an integer >= 1"):
        run_campaign(system, "ape", "random", budget=2, executions=0)


def test_trial_rng_runs_equal_trials_on_equal_executions(system: SimSystem) -> None:
    # random proposes the same θ for a seed whatever the values, so with common random
    # numbers the i-th trials of an APE and an SSE campaign are the very same executions.
    def campaigns() -> list[Campaign]:
        return [Campaign("ape", "random", 3, 4), Campaign("sse", "random", 3, 4)]

    common = campaigns()
    run_campaigns(system, common, EXECUTIONS, np.random.default_rng(0),
                  trial_rng=lambda c, i: np.random.default_rng([7, i]))
    for a, b in zip(*(c.records for c in common), strict=True):
        np.testing.assert_array_equal(a.theta, b.theta)
        assert a.metrics == b.metrics
    fresh = campaigns()
    run_campaigns(system, fresh, EXECUTIONS, np.random.default_rng(0))
    assert all(a.metrics != b.metrics for a, b in zip(*(c.records for c in fresh), strict=True))
