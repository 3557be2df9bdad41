"""The spread of a trial's executions and its outlying ones (studentised, leave-one-out)."""

from __future__ import annotations

import numpy as np
import pytest

from tuner.spread import ALPHA, execution_spread, threshold


def test_a_poisoned_execution_is_flagged() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        honest = list(0.03 + 0.001 * rng.standard_normal(5))
        poisoned = honest[:2] + [1e-6] + honest[3:]
        s = execution_spread(poisoned)
        assert s.outliers == (2,), poisoned
        assert s.mean_without == pytest.approx(np.mean(honest[:2] + honest[3:]))
        assert s.t[2] < -threshold(5)


@pytest.mark.parametrize("n", [3, 5, 10])
def test_honest_normal_noise_is_flagged_at_most_alpha_of_the_time(n: int) -> None:
    rng = np.random.default_rng(n)
    runs = 4000
    flagged = sum(bool(execution_spread(list(0.03 + 0.001 * rng.standard_normal(n))).outliers)
                  for _ in range(runs))
    # Binomial(4000, 0.01): 3 standard deviations are 0.5 percentage points.
    assert flagged / runs < ALPHA + 0.005


def test_equal_values_small_samples_and_undefined_values() -> None:
    same = execution_spread([0.5, 0.5, 0.5, 0.5])
    assert same.outliers == () and same.mad == 0 and same.relative_range == 0
    # The others all equal: any different value is outlying.
    s = execution_spread([0.5, 0.5, 0.5, 0.5, 9.0])
    assert s.outliers == (4,) and s.t[4] == float("inf")
    # Two values cannot say which one is odd.
    two = execution_spread([0.01, 9.0])
    assert two.outliers == () and two.limit is None and two.t == (None, None)
    # Undefined executions (None, NaN) are skipped, their t is None.
    s = execution_spread([0.03, None, 0.031, float("nan"), 0.0305, 0.0302, 5.0])
    assert s.outliers == (6,) and s.t[1] is None and s.t[3] is None
    assert execution_spread([None, float("nan")]) is None
    assert execution_spread([]) is None
