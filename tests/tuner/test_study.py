from __future__ import annotations

import numpy as np
import pytest

from tuner.study import run_study, summarize
from tuner.systems import SimSystem


def test_reduced_study_end_to_end() -> None:
    calls: list[tuple[int, int]] = []
    result = run_study(
        SimSystem(model="DNRC"), trials=20, local_trials=5, executions=3, seed=0,
        progress=lambda d, t: calls.append((d, t)),
    )
    assert result.thetas.shape == (25, 6) and result.per_execution.sse.shape == (25, 3)
    assert calls[-1] == (25, 25)
    # The local phase lies within ±0.1 of the best global trial by mean SSE.
    best = result.thetas[:20][np.argmin(result.trials.sse[:20])]
    assert np.all(np.abs(result.thetas[20:] - best) <= 0.1 + 1e-12)
    s = summarize(result, resamples=5, ns=(1, 3))
    assert s["trials_run"] == 25 and s["trials_dropped"] == 0
    assert set(s["kendall_tau"]) == {"ape", "sol", "aol"}
    assert s["kendall_tau"]["ape"] > 0.5
    assert set(s["bootstrap"]) == {"1", "3"}
    assert s["partition"]["0.00"]["sse"] == pytest.approx(s["partition"]["0.00"]["ape"])
    assert s["best_trial"]["rms"] ** 2 == pytest.approx(s["best_trial"]["sse"])


def test_same_seed_same_study() -> None:
    a = run_study(SimSystem(model="DN"), trials=4, local_trials=2, executions=2, seed=3)
    b = run_study(SimSystem(model="DN"), trials=4, local_trials=2, executions=2, seed=3)
    np.testing.assert_array_equal(a.thetas, b.thetas)
    np.testing.assert_array_equal(a.per_execution.ape, b.per_execution.ape)


def test_whole_execution_is_scored_by_default_and_the_standing_second_optionally_not() -> None:
    rng = np.random.default_rng(0)
    thetas = rng.uniform(-1, 1, (3, 6))
    scored_all = SimSystem(model="DN").run(thetas, 2, np.random.default_rng(1))
    motion = SimSystem(model="DN", score_from=None).run(thetas, 2, np.random.default_rng(1))
    # 200 standing-still observations (1 s at 200 Hz) are left out; the rest are the same.
    np.testing.assert_array_equal(scored_all.n_obs - motion.n_obs, 200)
    assert np.all(motion.aol < scored_all.aol)  # the standing-still observations are the best
