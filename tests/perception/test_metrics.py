from __future__ import annotations

import numpy as np
import pytest

from perception.akf import FilterTrace
from perception.metrics import ExecutionMetrics, aggregate, compute_metrics, sse, time_average


def test_time_average_is_trapezoid_over_duration() -> None:
    t = np.array([0.0, 1.0, 3.0])
    v = np.array([[0.0, 2.0, 2.0]])
    # (0+2)/2*1 + (2+2)/2*2 = 1 + 4 = 5 over 3 s
    assert time_average(t, v)[0] == pytest.approx(5.0 / 3.0)


def test_hand_computed_metrics() -> None:
    t = np.array([0.0, 0.5, 1.0])
    x = np.zeros((1, 3, 2))
    truth = np.array([[[1.0, 0.0], [1.0, 1.0], [0.0, 0.0]]])  # squared errors 1, 2, 0
    p_trace = np.array([[1.0, 1.0, 3.0]])
    loglik = np.array([[np.nan, -1.0, 3.0]])
    m = compute_metrics(t, FilterTrace(x, p_trace, loglik), truth)
    assert m.sse[0] == pytest.approx((0.25 * (1 + 2) + 0.25 * (2 + 0)) / 1.0)
    assert m.ape[0] == pytest.approx(0.25 * 2 + 0.25 * 4)
    assert m.sol[0] == pytest.approx(2.0)
    assert m.aol[0] == pytest.approx(1.0)
    assert m.n_obs[0] == 2


def test_no_observation_gives_nan_aol_and_no_truth_gives_nan_sse() -> None:
    t = np.linspace(0, 1, 5)
    trace = FilterTrace(np.zeros((1, 5, 3)), np.ones((1, 5)), np.full((1, 5), np.nan))
    m = compute_metrics(t, trace)
    assert np.isnan(m.aol[0]) and np.isnan(m.sse[0]) and m.n_obs[0] == 0 and m.sol[0] == 0


def test_sse_against_coarser_truth_uses_last_estimate_at_or_before() -> None:
    t = np.array([0.0, 0.1, 0.2, 0.3])
    x = np.array([[[0.0], [1.0], [2.0], [3.0]]])
    truth_t = np.array([0.0, 0.3])
    truth = np.array([[[0.0], [2.0]]])  # estimate held: 0 at 0.0, 3 at 0.3 -> errors 0, 1
    assert sse(t, x, truth, truth_t)[0] == pytest.approx(0.5)


def test_aggregate_marks_trials_with_an_empty_execution_dropped() -> None:
    per = ExecutionMetrics(
        sse=np.array([[1.0, 3.0], [2.0, 2.0]]),
        ape=np.array([[1.0, 1.0], [2.0, 4.0]]),
        sol=np.array([[10.0, 0.0], [4.0, 6.0]]),
        aol=np.array([[5.0, np.nan], [2.0, 3.0]]),
        n_obs=np.array([[2, 0], [2, 2]]),
    )
    tm = aggregate(per)
    assert tm.dropped.tolist() == [True, False]
    assert np.isnan(tm.aol[0]) and tm.aol[1] == pytest.approx(2.5)
    assert tm.sse.tolist() == [2.0, 2.0] and tm.ape[1] == pytest.approx(3.0)
    assert tm.executions == 2
