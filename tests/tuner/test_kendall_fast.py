"""``tuner.analysis.kendall_tau``'s fast path agrees with ``scipy.stats.kendalltau`` exactly."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import kendalltau

from tuner import analysis


@pytest.mark.parametrize("seed", range(5))
def test_fast_tau_b_equals_scipy_with_and_without_ties(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for trial in range(300):
        n = int(rng.integers(2, 80))
        # Integer draws make ties in one, the other or both orderings.
        x = rng.integers(0, 5, n).astype(float) if trial % 3 == 0 else rng.random(n)
        y = rng.integers(0, 4, n).astype(float) if trial % 2 == 0 else rng.random(n)
        fast = analysis.kendall_tau(x, y)
        ref = kendalltau(x, y, variant="b").statistic
        assert (np.isnan(fast) and np.isnan(ref)) or fast == pytest.approx(ref, abs=1e-12)


def test_fast_tau_b_edge_cases() -> None:
    assert np.isnan(analysis.kendall_tau(np.ones(5), np.arange(5.0)))  # x all tied
    assert analysis.kendall_tau(np.arange(5.0), np.arange(5.0)) == pytest.approx(1.0)
    assert analysis.kendall_tau(np.arange(5.0), -np.arange(5.0)) == pytest.approx(-1.0)
    # Non-finite pairs are dropped before ranking, as before.
    x = np.array([1.0, 2.0, np.nan, 4.0])
    assert analysis.kendall_tau(x, np.array([1.0, 2.0, 3.0, np.inf])) == pytest.approx(1.0)
