"""Adaptive executions: the policy, the racing rule and a campaign that races its trials."""

from __future__ import annotations

import numpy as np
import pytest

from perception.metrics import ExecutionMetrics
from perception.params import SIM_SPACE
from tuner.campaign import Campaign
from tuner.executions import ExecutionPolicy
from tuner.systems import System
from tuner.tuning import executions_used, run_campaign


class NoisyBowl(System):
    """APE = (1e-3 + |θ|²) × log-normal noise (20 % per execution); cheap and seeded."""

    name = "fake"
    context = "bowl"
    space = SIM_SPACE
    has_ground_truth = True

    def run(self, values, executions, rng, progress=None) -> ExecutionMetrics:
        thetas = np.atleast_2d(values)
        gens = [rng] * len(thetas) if isinstance(rng, np.random.Generator) else list(rng)
        r2 = np.sum(thetas**2, axis=1, keepdims=True)
        noise = np.stack([g.lognormal(0.0, 0.2, executions) for g in gens])
        ape = (1e-3 + r2) * noise
        return ExecutionMetrics(sse=ape * 1.1, ape=ape, sol=-ape, aol=-ape,
                                n_obs=np.full_like(ape, 100.0))


def test_policy_parses_the_spec_and_defaults_to_fixed() -> None:
    assert ExecutionPolicy.parse(None, 10).as_dict() == {"policy": "fixed", "n": 10}
    assert ExecutionPolicy.parse(7).first == 7
    p = ExecutionPolicy.parse({"policy": "adaptive", "min": 2, "max": 10})
    assert p.adaptive and p.first == 2 and p.max == 10 and p.z == 1.0


@pytest.mark.parametrize("spec", [
    {"policy": "adaptive", "min": 0, "max": 10}, {"policy": "adaptive", "min": 5, "max": 4},
    {"policy": "adaptive", "race": "sometimes"}, {"policy": "fixed", "race": "decided"},
    {"policy": "racing"}, {"policy": "adaptive", "n": 3}, {"policy": "fixed", "min": 2},
    {"policy": "adaptive", "min": "2"}, {"policy": "adaptive", "min": True},
    {"policy": "adaptive", "z": -1}, {"policy": "adaptive", "z": float("nan")},
    {"policy": "adaptive", "maxx": 3}, "adaptive", [2, 10], {"policy": "fixed", "n": 0},
])
def test_bad_policies_are_refused_with_a_clear_message(spec) -> None:
    with pytest.raises(ValueError, match="execution"):
        ExecutionPolicy.parse(spec)


def test_racing_rule_doubles_while_the_trial_could_be_best() -> None:
    p = ExecutionPolicy("adaptive", 2, 10, 1.0)
    assert p.more(2, -3.0, 0.1, None) == 2            # no incumbent: keep going
    assert p.more(8, -3.0, 0.1, None) == 2            # capped at max
    assert p.more(10, -3.0, 0.1, None) == 0
    assert p.more(2, -2.0, 0.1, (-3.0, 0.05)) == 0    # worse beyond both intervals
    assert p.more(2, -2.9, 0.1, (-3.0, 0.05)) == 2    # intervals overlap: could be best
    assert p.more(4, -3.5, 0.1, (-3.0, 0.05)) == 4    # looks better: runs to max
    assert p.more(2, -3.5, 0.1, None, dropped=True) == 0
    assert ExecutionPolicy("fixed", 2, 10).more(2, -3.5, 0.1, None) == 0


def test_decided_race_also_stops_a_trial_that_is_clearly_better() -> None:
    p = ExecutionPolicy.parse({"policy": "adaptive", "min": 1, "max": 10, "race": "decided"})
    assert p.first == 1 and p.as_dict()["race"] == "decided"
    assert ExecutionPolicy.parse(p.as_dict()) == p
    assert p.more(1, -3.0, 0.1, None) == 1             # no incumbent: 1 -> 2 -> 4 -> 8 -> 10
    assert p.more(1, -2.0, 0.1, (-3.0, 0.05)) == 0     # worse beyond both intervals
    assert p.more(1, -4.0, 0.1, (-3.0, 0.05)) == 0     # better beyond both: rank settled
    assert p.more(2, -3.1, 0.1, (-3.0, 0.05)) == 2     # overlapping: could go either way
    assert ExecutionPolicy("adaptive", 1, 10).more(4, -4.0, 0.1, (-3.0, 0.05)) == 4  # worse


def test_one_execution_trials_borrow_the_campaigns_variance() -> None:
    """A trial of 1 execution has no sample variance: its noise is the campaign's median
    per-execution variance over 1, not 0 (which would make it look certain)."""
    system = NoisyBowl()
    c = run_campaign(system, "ape", "random", budget=12, executions=10, seed=4,
                     policy={"policy": "adaptive", "min": 1, "max": 10, "race": "decided"})
    ones = [r for r in c.records if r.executions == 1]
    assert ones and c.records[0].executions == 10  # no incumbent yet: the first runs to max
    floor = c._var_floor()
    assert floor > 0
    for r in ones:
        assert c.model_noise(r) == pytest.approx(floor)
    assert executions_used(c) < 0.5 * 12 * 10


def test_adaptive_campaign_spends_fewer_executions_on_hopeless_trials() -> None:
    system = NoisyBowl()
    fixed = run_campaign(system, "ape", "random", budget=20, executions=10, seed=3)
    adaptive = run_campaign(system, "ape", "random", budget=20, executions=10, seed=3,
                            policy={"policy": "adaptive", "min": 2, "max": 10})
    counts = [r.executions for r in adaptive.records]
    assert executions_used(fixed) == 200
    assert set(counts) <= {2, 4, 8, 10} and min(counts) == 2
    assert executions_used(adaptive) < 0.6 * executions_used(fixed)
    # The choice always rests on max executions, and the same θ were proposed (random).
    assert adaptive.best().executions == 10
    assert all(np.array_equal(a.theta, b.theta)
               for a, b in zip(adaptive.records, fixed.records, strict=True))
    # Every early stop was clearly worse than the incumbent of its time.
    for i, r in enumerate(adaptive.records):
        if r.executions < 10:
            best = min(x.metrics["ape"] for x in adaptive.records[:i])
            assert r.metrics["ape"] > best


def test_adaptive_gp_campaign_tells_the_gp_each_trials_noise() -> None:
    c = run_campaign(NoisyBowl(), "ape", "gp-bo", budget=12, executions=10, seed=0,
                     policy={"policy": "adaptive", "min": 2, "max": 10},
                     n_initial_points=5, acq_n_points=500)
    s = c._strategy()
    noise = s._told_noise(np.array([r.theta for r in c.records]))
    short = [n for n, r in zip(noise, c.records, strict=True) if r.executions == 2]
    full = [n for n, r in zip(noise, c.records, strict=True) if r.executions == 10]
    assert short and full and min(short) > max(full) > 0


def test_fixed_campaign_tells_no_noise_and_records_its_spread() -> None:
    c = run_campaign(NoisyBowl(), "ape", "gp-bo", budget=3, executions=4, seed=0)
    assert c._strategy()._told_noise(np.zeros((1, 6))) is None
    r = c.records[0]
    assert r.executions == 4 and r.variance["ape"] > 0


def test_campaign_refuses_a_bad_executions_option() -> None:
    with pytest.raises(ValueError, match="min"):
        Campaign("ape", executions={"policy": "adaptive", "min": 0})


def test_baseline_runs_first_outside_the_budget_and_is_the_reference() -> None:
    base = np.full(6, 0.8)
    c = run_campaign(NoisyBowl(), "ape", "random", budget=5, executions=3, seed=1,
                     baseline=base)
    assert c.records[0].role == "baseline" and np.array_equal(c.records[0].theta, base)
    assert len(c.trials) == 5 and len(c.records) == 6 and c.done
    imp = c.improvement()
    assert imp["ape"] == pytest.approx(c.records[0].metrics["ape"] / c.best().metrics["ape"])
    assert imp["ape"] > 1.0


def test_campaign_refuses_a_baseline_outside_the_box() -> None:
    for bad in ([2.0] * 6, [0.0] * 5, ["a"] * 6, [float("nan")] * 6):
        with pytest.raises(ValueError, match="baseline"):
            Campaign("ape", baseline=bad)


def test_warm_start_thetas_open_the_initial_design_and_count_as_this_campaigns() -> None:
    from tuner.campaign import warm_thetas

    earlier = run_campaign(NoisyBowl(), "ape", "random", budget=8, executions=2, seed=4)
    warm = warm_thetas([earlier], 3)
    ranked = sorted(earlier.records, key=lambda r: r.metrics["ape"])
    assert all(np.array_equal(w, r.theta) for w, r in zip(warm, ranked[:3], strict=True))
    c = run_campaign(NoisyBowl(), "ape", "gp-bo", budget=6, executions=2, seed=0,
                     warm_start=warm, baseline=np.zeros(6), n_initial_points=4,
                     acq_n_points=200)
    assert np.array_equal(c.records[0].theta, np.zeros(6))  # baseline first
    assert all(np.array_equal(c.records[1 + i].theta, w) for i, w in enumerate(warm))
    assert len(c.trials) == 6  # the earlier campaign's 8 trials are not this one's


def test_warm_thetas_refuses_a_bad_size() -> None:
    from tuner.campaign import warm_thetas

    for k in (-1, 1.5, True):
        with pytest.raises(ValueError, match="warm-start size"):
            warm_thetas([], k)


def test_stop_rule_ends_a_campaign_early_and_says_why() -> None:
    c = run_campaign(NoisyBowl(), "ape", "gp-bo", budget=25, executions=2, seed=0,
                     stop={"ei_fraction": 0.9, "patience": 2}, n_initial_points=4,
                     acq_n_points=300)
    assert c.stopped is not None and len(c.trials) < 25 and c.done
    assert "below 0.9 of the best ape for 2 proposals" in c.stopped
    # The evidence: the last two recorded EIs were below the fraction.
    assert len(c.ei_trace) >= 2 and max(c.ei_trace[-2:]) < 0.9
    assert all(e >= 0 for e in c.ei_trace)
    never = run_campaign(NoisyBowl(), "ape", "gp-bo", budget=8, executions=2, seed=0,
                         stop={"ei_fraction": 1e-9, "patience": 2}, n_initial_points=4,
                         acq_n_points=300)
    assert never.stopped is None and len(never.trials) == 8


@pytest.mark.parametrize("spec", [{"ei_fraction": 0}, {"ei_fraction": 1.5},
                                  {"patience": 0}, {"patience": 2.5}, {"k": 3}, "soon",
                                  {"ei_fraction": True}])
def test_bad_stop_rules_are_refused(spec) -> None:
    with pytest.raises((ValueError, TypeError), match="stop"):
        Campaign("ape", stop=spec)


def test_a_prior_from_an_earlier_campaign_shapes_the_gp_but_is_not_this_campaigns() -> None:
    system = NoisyBowl()
    earlier = run_campaign(system, "ape", "random", budget=15, executions=3, seed=5)
    cold = Campaign("ape", "gp-bo", 6, 3, system.space.dim)
    warm = Campaign("ape", "gp-bo", 6, 3, system.space.dim, prior=earlier.records)
    # Cold, the first θ is the seed's initial design; with 15 prior points it is a model
    # proposal, pulled towards the prior's best region.
    design = cold._strategy().initial_design
    first_cold, first_warm = cold.ask(1)[0], warm.ask(1)[0]
    assert np.allclose(first_cold, design[0])
    assert not any(np.allclose(first_warm, d) for d in design)
    best_prior = earlier.best().theta
    assert np.linalg.norm(first_warm - best_prior) < np.linalg.norm(first_cold - best_prior)
    pairs, noise = warm.prior_history()
    assert len(pairs) == 15 and len(set(noise)) == 1 and noise[0] > 0
    # Never this campaign's: not in its records, its budget or its best.
    assert warm.records == [] and warm.remaining == 2 and warm.best() is None
    # A θ this campaign measured itself supersedes the prior's point there.
    warm.discard(first_warm)
    again = Campaign("ape", "gp-bo", 6, 3, system.space.dim, prior=earlier.records,
                     warm_start=[best_prior])
    assert np.array_equal(again.ask(1)[0], best_prior)
    assert len(again.prior_history()[0]) == 14
    with pytest.raises(ValueError, match="per-point noise"):
        Campaign("ape", "random", 0, 3, system.space.dim, prior=earlier.records)
