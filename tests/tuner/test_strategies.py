"""Strategies: the ask/tell contract, exact rebuilds, the paper protocol and GP-BO quality."""

from __future__ import annotations

import json
import random
import re
import time
from typing import Any

import numpy as np
import pytest

from tuner.strategies import STRATEGY_NAMES, Strategy, make_strategy, rebuild
from tuner.strategies.base import canonical_order, first_unused_draw
from tuner.strategies.functions import HARTMANN6_MIN, hartmann6
from tuner.strategies.paper import PaperStrategy

DIM = 6
# Small paper phases keep the tests fast while still crossing into the local phase.
OPTIONS: dict[str, dict[str, Any]] = {
    "gp-bo": {},
    "random": {},
    "paper": {"n_global": 8, "n_local": 5},
}


def _make(name: str, seed: int = 0) -> Strategy:
    return make_strategy(name, seed, **OPTIONS[name])


def _assert_distinct_in_bounds(points: list[np.ndarray]) -> None:
    arr = np.array(points)
    assert arr.shape == (len(points), DIM)
    assert all(p.dtype == np.float64 and p.shape == (DIM,) for p in points)
    assert np.all(arr >= -1.0) and np.all(arr <= 1.0)
    gaps = np.abs(arr[:, None, :] - arr[None, :, :]).max(axis=2)
    np.fill_diagonal(gaps, np.inf)
    assert gaps.min() > 1e-6


def _drive(s: Strategy, n_tells: int) -> None:
    """Mixed batch asks and partial tells, as a service with parallel trials would do."""
    while len(s.history) < n_tells:
        batch = s.ask(3)
        for theta in batch[:2]:
            s.tell(theta, hartmann6(theta))
    for theta in s.pending:  # finish the stragglers so nothing is pending
        s.tell(theta, hartmann6(theta))


@pytest.mark.parametrize("name", STRATEGY_NAMES)
def test_batch_ask_is_distinct_inside_bounds_and_pending(name: str) -> None:
    s = _make(name)
    _drive(s, 12)  # gp-bo: past its 10-point design; paper: into the local phase
    told = [theta for theta, _ in s.history]
    first = s.ask(4)
    second = s.ask(3)  # asking again without telling must avoid the pending points
    _assert_distinct_in_bounds(told + first + second)
    assert len(s.pending) == 7
    s.tell(first[1], 0.5)
    assert len(s.pending) == 6
    assert all(not np.array_equal(p, first[1]) for p in s.pending)


@pytest.mark.parametrize("name", STRATEGY_NAMES)
def test_rebuild_proposes_what_the_live_strategy_proposes(name: str) -> None:
    live = _make(name, seed=3)
    _drive(live, 15)
    assert not live.pending and len(live.history) >= 15
    # The history goes through a database as JSON and comes back in another order.
    stored = json.loads(json.dumps([(t.tolist(), v) for t, v in live.history]))
    random.Random(0).shuffle(stored)
    rebuilt = rebuild(name, 3, stored, **OPTIONS[name])
    assert len(rebuilt.history) == len(live.history)
    assert np.array_equal(rebuilt.ask()[0], live.ask()[0])
    # ... and they stay in step through a batch with one point still pending.
    a, b = live.ask(3), rebuilt.ask(3)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    for s in (live, rebuilt):
        s.tell(a[0], hartmann6(a[0]))
        s.tell(a[2], hartmann6(a[2]))
    again = rebuild(name, 3, live.history, pending=live.pending, **OPTIONS[name])
    nxt = live.ask()[0]
    assert np.array_equal(rebuilt.ask()[0], nxt)
    assert np.array_equal(again.ask()[0], nxt)


@pytest.mark.parametrize("name", STRATEGY_NAMES)
def test_seed_matters(name: str) -> None:
    assert not np.array_equal(_make(name, 1).ask()[0], _make(name, 2).ask()[0])


def test_rebuild_without_pending_reproposes_lost_points() -> None:
    live = make_strategy("random", 5)
    a, b, c = live.ask(3)
    live.tell(b, 1.0)
    # a and c were asked but never stored: a rebuild offers them again, in stream order
    rebuilt = rebuild("random", 5, live.history)
    assert [p.tolist() for p in rebuilt.ask(3)] == [a.tolist(), c.tolist(), live.ask()[0].tolist()]


def test_rebuild_checks_a_history_as_tell_checks_each_pair() -> None:
    # rebuild checks the whole history at once; it must keep exactly what telling each pair keeps
    rng = np.random.default_rng(0)
    history: list[tuple[Any, Any]] = [(list(x), float(y)) for x, y in
                                      zip(rng.uniform(-1, 1, (20, DIM)), rng.normal(size=20),
                                          strict=True)]
    history += [([1.0 + 1e-10] * DIM, 3), (np.full(DIM, -1.0, dtype=np.float32), np.float32(0.5))]
    told = make_strategy("random", 1)
    for theta, value in history:
        told.tell(theta, value)
    rebuilt = rebuild("random", 1, history)
    assert [(x.tolist(), y) for x, y in rebuilt.history] == [
        (x.tolist(), y) for x, y in told.history]
    assert all(type(y) is float for _, y in rebuilt.history)
    assert rebuild("random", 1, []).history == []


@pytest.mark.parametrize("bad", [
    ([0.0] * (DIM - 1), 1.0), ([[0.0] * DIM], 1.0), ([0.0] * (DIM - 1) + [float("nan")], 1.0),
    ([0.0] * (DIM - 1) + [1.5], 1.0), (["x"] * DIM, 1.0), ([0.0] * DIM, True),
    ([0.0] * DIM, float("inf")), ([0.0] * DIM, "1.0"), ([0.0] * DIM, 1 + 2j),
    ([0.0] * DIM, 10**400),
], ids=["short", "nested", "nan", "outside", "text", "bool", "inf", "text-value", "complex",
        "huge"])
def test_rebuild_refuses_an_invalid_pair_as_tell_does(bad: tuple[Any, Any]) -> None:
    good = [([0.1] * DIM, 1.0)] * 3
    with pytest.raises((ValueError, TypeError, OverflowError)) as told:
        make_strategy("random", 0).tell(*bad)
    with pytest.raises(type(told.value), match=re.escape(str(told.value))):
        rebuild("random", 0, [*good, bad, *good])


def test_random_point_k_is_draw_k_of_the_seeded_stream() -> None:
    batch = make_strategy("random", 7).ask(10)
    one_by_one = make_strategy("random", 7)
    for expected in batch:
        theta = one_by_one.ask()[0]
        assert np.array_equal(theta, expected)
        one_by_one.tell(theta, float(np.sum(theta**2)))


def test_base_replaces_colliding_proposals() -> None:
    class Stubborn(Strategy):
        def _propose(
            self, told_x: np.ndarray, told_y: np.ndarray, pending: np.ndarray
        ) -> np.ndarray:
            return np.zeros(self.dim)

    s = Stubborn(seed=0, dim=3)
    pts = s.ask(4)
    assert np.array_equal(pts[0], np.zeros(3))
    arr = np.array(pts)
    gaps = np.abs(arr[:, None] - arr[None]).max(axis=2) + np.eye(4)
    assert gaps.min() > 1e-6
    assert np.array_equal(pts[1], first_unused_draw(0, 1_000_003, 3, arr[:1]))


def test_paper_protocol_global_then_local() -> None:
    s = PaperStrategy(seed=11, n_global=20, n_local=6)
    assert s.protocol_size == 26
    globals_ = s.ask(20)
    # the global phase is the random strategy's stream
    assert all(
        np.array_equal(g, r)
        for g, r in zip(globals_, make_strategy("random", 11).ask(20), strict=True)
    )
    for theta in globals_:
        s.tell(theta, hartmann6(theta))
    best = min(s.history, key=lambda tv: tv[1])[0]
    local = s.ask(6) + s.ask(2)  # beyond n_local the local box keeps being sampled
    _assert_distinct_in_bounds(globals_ + local)
    lo, hi = np.maximum(-1.0, best - 0.1), np.minimum(1.0, best + 0.1)
    for theta in local:
        assert np.all(theta >= lo) and np.all(theta <= hi)
    # uniform in the box, not piled up at the centre
    spread = np.ptp(np.array(local), axis=0)
    assert np.all(spread > 0.05)


def test_paper_local_box_is_clipped_to_the_bounds() -> None:
    s = PaperStrategy(seed=2, n_global=10, n_local=20, radius=0.5)
    gl = s.ask(10)
    corner = max(gl, key=lambda t: float(np.sum(t)))
    for theta in gl:  # make the point nearest the (1, ..., 1) corner the best
        s.tell(theta, -float(np.sum(theta)))
    local = np.array(s.ask(20))
    lo, hi = np.maximum(-1.0, corner - 0.5), np.minimum(1.0, corner + 0.5)
    assert np.all(local >= lo) and np.all(local <= hi)
    assert np.all(local <= 1.0)


def test_paper_local_phase_before_all_globals_are_told() -> None:
    s = PaperStrategy(seed=4, n_global=5, n_local=3)
    gl = s.ask(5)
    s.tell(gl[0], 2.0)
    s.tell(gl[3], -1.0)  # best so far
    s.tell(gl[4], 0.0)
    local = s.ask()[0]
    assert np.abs(local - gl[3]).max() <= 0.1
    # nothing told at all: the local box sits at the centre of the space
    empty = PaperStrategy(seed=4, n_global=0, n_local=3)
    assert np.abs(empty.ask()[0]).max() <= 0.1


def test_gp_bo_starts_with_a_latin_hypercube() -> None:
    s = make_strategy("gp-bo", 0, n_initial_points=8)
    pts = np.array(s.ask(8))
    strata = np.floor((pts + 1.0) / 2.0 * 8).astype(int)
    for j in range(DIM):  # one point per stratum in every coordinate
        assert sorted(strata[:, j]) == list(range(8))
    assert np.array_equal(pts, s.initial_design)  # type: ignore[attr-defined]


def test_gp_bo_first_batch_larger_than_the_design() -> None:
    s = make_strategy("gp-bo", 0, n_initial_points=4)
    pts = s.ask(7)  # 4 design points, then uniform draws: nothing told, no GP yet
    assert np.array_equal(np.array(pts[:4]), s.initial_design)  # type: ignore[attr-defined]
    _assert_distinct_in_bounds(pts)


@pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")
def test_fast_std_matches_skopt_predict() -> None:
    from skopt.learning import GaussianProcessRegressor
    from skopt.utils import cook_estimator

    from tuner.strategies.gp_bo import FastStdGPR

    rng = np.random.default_rng(0)
    x = rng.uniform(0.0, 1.0, (60, DIM))
    y = np.sin(3.0 * x.sum(axis=1)) + 0.05 * rng.normal(size=60)
    kernel = cook_estimator("GP", space=[(-1.0, 1.0)] * DIM, random_state=0).kernel
    ref = GaussianProcessRegressor(
        kernel=kernel, normalize_y=True, noise="gaussian", random_state=0
    )
    fast = FastStdGPR(kernel=kernel, normalize_y=True, noise="gaussian", random_state=0)
    ref.fit(x, y)
    fast.fit(x, y)
    q = np.concatenate([rng.uniform(0.0, 1.0, (500, DIM)), x[:5]])
    (m_ref, s_ref), (m_fast, s_fast) = ref.predict(q, return_std=True), fast.predict(q, True)
    np.testing.assert_allclose(m_fast, m_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(s_fast, s_ref, rtol=1e-8, atol=1e-10)
    assert s_ref[:500].min() > s_ref[500:].max()  # random queries are off the data


def test_gp_bo_options() -> None:
    for acq in ("EI", "gp_hedge", "LCB"):
        s = make_strategy("gp-bo", 1, n_initial_points=4, acq_func=acq)
        for theta in s.ask(4):
            s.tell(theta, hartmann6(theta))
        _assert_distinct_in_bounds([t for t, _ in s.history] + s.ask(2))
    with pytest.raises(ValueError, match="unknown acq_func 'UCB'; choose one of EI, gp_hedge"):
        make_strategy("gp-bo", 0, acq_func="UCB")
    with pytest.raises(ValueError, match="n_initial_points must be an integer >= 0"):
        make_strategy("gp-bo", 0, n_initial_points=-1)


def test_gp_bo_reaches_hartmann_optimum() -> None:
    s = make_strategy("gp-bo", 0, acq_func="EI")
    best = np.inf
    t0 = time.perf_counter()
    for _ in range(60):
        theta = s.ask()[0]
        value = hartmann6(theta)
        best = min(best, value)
        s.tell(theta, value)
    elapsed = time.perf_counter() - t0
    print(f"gp-bo Hartmann-6 seed 0: best {best:.4f} after 60 evaluations in {elapsed:.1f} s")
    assert HARTMANN6_MIN - 1e-6 <= best <= -3.0


def test_unknown_strategy_and_options() -> None:
    with pytest.raises(
        ValueError, match="unknown strategy 'tpe'; choose one of gp-bo, random, paper"
    ):
        make_strategy("tpe", 0)
    with pytest.raises(ValueError, match="unknown strategy"):
        rebuild("tpe", 0, [])
    with pytest.raises(ValueError, match=r"unknown option\(s\) for strategy 'random': n_global"):
        make_strategy("random", 0, n_global=3)
    with pytest.raises(ValueError, match="seed must be a non-negative integer"):
        make_strategy("random", -1)
    with pytest.raises(ValueError, match="n_local must be an integer >= 0"):
        make_strategy("paper", 0, n_local=2.5)


@pytest.mark.parametrize("name", STRATEGY_NAMES)
@pytest.mark.parametrize("n", [0, -2, 1.5, True, "3"])
def test_ask_rejects_bad_n(name: str, n: object) -> None:
    with pytest.raises(ValueError, match=r"ask\(n\) needs an integer n >= 1"):
        _make(name).ask(n)  # type: ignore[arg-type]


@pytest.mark.parametrize("name", STRATEGY_NAMES)
def test_tell_rejects_bad_arguments(name: str) -> None:
    s = _make(name)
    with pytest.raises(ValueError, match=r"theta must have shape \(6,\), got \(5,\)"):
        s.tell(np.zeros(5), 1.0)
    with pytest.raises(ValueError, match=r"theta must have shape \(6,\), got \(6, 1\)"):
        s.tell(np.zeros((6, 1)), 1.0)
    with pytest.raises(ValueError, match="theta must lie in"):
        s.tell(np.full(6, 1.5), 1.0)
    with pytest.raises(ValueError, match="theta must be finite"):
        s.tell(np.full(6, np.nan), 1.0)
    for bad in (np.nan, np.inf, None, "1.0"):
        with pytest.raises(ValueError, match="value must be"):
            s.tell(np.zeros(6), bad)  # type: ignore[arg-type]
    assert s.history == []


def test_discard_forgets_a_pending_point() -> None:
    s = make_strategy("random", 0)
    a, b = s.ask(2)
    assert s.discard(a) is True
    assert s.discard(a) is False
    assert [p.tolist() for p in s.pending] == [b.tolist()]
    assert np.array_equal(s.ask()[0], a)  # a is free again


# -- gp-bo's local model above its threshold (issue 18) ---------------------------------------
# A small threshold and subset keep these fast; the default threshold is 150 told points.
LOCAL = {"local_threshold": 20, "local_size": 12}


def _uniform_history(seed: int, n: int) -> list[tuple[np.ndarray, float]]:
    xs = np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n, DIM))
    return [(x, hartmann6(x)) for x in xs]


def test_gp_bo_local_rebuild_matches_the_live_strategy() -> None:
    live = make_strategy("gp-bo", 3, **LOCAL)
    _drive(live, 26)  # crosses the threshold with batches and pending points
    assert not live.pending and len(live.history) > LOCAL["local_threshold"]
    stored = json.loads(json.dumps([(t.tolist(), v) for t, v in live.history]))
    random.Random(1).shuffle(stored)
    rebuilt = rebuild("gp-bo", 3, stored, **LOCAL)
    a, b = live.ask(3), rebuilt.ask(3)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    _assert_distinct_in_bounds([t for t, _ in live.history] + a)
    live.tell(a[1], hartmann6(a[1]))
    again = rebuild("gp-bo", 3, live.history, pending=live.pending, **LOCAL)
    assert np.array_equal(again.ask()[0], live.ask()[0])


def test_gp_bo_local_threshold_keeps_the_exact_path_below_it() -> None:
    history = _uniform_history(0, 21)
    exact = {"local_threshold": None}
    at = [rebuild("gp-bo", 0, history[:20], **o).ask(2) for o in (LOCAL, exact)]
    assert all(np.array_equal(x, y) for x, y in zip(*at, strict=True))  # 20 told: same code
    above = [rebuild("gp-bo", 0, history, **o).ask()[0] for o in (LOCAL, exact)]
    assert not np.array_equal(*above)  # 21 told: the local model takes over


def test_gp_bo_bounds_proposals_stay_in_the_bounding_box() -> None:
    from tuner.strategies.gp_bo import LOCAL_MARGIN, _local_subset, _to_unit

    history = _uniform_history(4, 60)
    x = np.array([t for t, _ in history])
    y = np.array([v for _, v in history])
    order = canonical_order(x, y)  # as _propose sees them
    x, y = x[order], y[order]
    keep, (lo, hi) = _local_subset(_to_unit(x), y, 12)
    # The 12 nearest to the incumbent, by brute force, in canonical order.
    dist = np.linalg.norm(x - x[np.argmin(y)], axis=1)
    assert keep.tolist() == sorted(np.argsort(dist)[:12].tolist())
    assert np.argmin(y) in keep and dist[keep].max() <= np.sort(dist)[12]
    u = _to_unit(x[keep])
    width = u.max(axis=0) - u.min(axis=0)
    np.testing.assert_allclose(lo, np.clip(u.min(axis=0) - LOCAL_MARGIN * width, 0, 1))
    np.testing.assert_allclose(hi, np.clip(u.max(axis=0) + LOCAL_MARGIN * width, 0, 1))
    s = rebuild("gp-bo", 4, history, local_region="bounds", **LOCAL)
    for theta in s.ask(3):
        assert np.all(_to_unit(theta) >= lo - 1e-12) and np.all(_to_unit(theta) <= hi + 1e-12)


def test_gp_bo_neighbour_region_is_a_cube_on_the_incumbent() -> None:
    from tuner.strategies.gp_bo import LOCAL_HALF_WIDTH, _neighbour_region, _to_unit

    history = _uniform_history(5, 60)
    x = np.array([t for t, _ in history])
    y = np.array([v for _, v in history])
    order = canonical_order(x, y)
    x, y = x[order], y[order]
    u = _to_unit(x)
    lo, hi = _neighbour_region(u, y, 2 * DIM)
    best = u[np.argmin(y)]
    half = np.sort(np.linalg.norm(u - best, axis=1))[2 * DIM]  # index 0 is the incumbent
    assert half > LOCAL_HALF_WIDTH[1]  # 60 points spread over 6-D: the largest cube
    half = LOCAL_HALF_WIDTH[1]
    np.testing.assert_allclose(lo, np.clip(best - half, 0, 1))
    np.testing.assert_allclose(hi, np.clip(best + half, 0, 1))
    # Told points gathered on the incumbent shrink it to the smallest half side.
    tight = np.vstack([u, best + 1e-6 * np.arange(1, 20)[:, None]])
    lo2, hi2 = _neighbour_region(tight, np.concatenate([y, np.full(19, y.max())]), 2 * DIM)
    np.testing.assert_allclose(hi2 - lo2, np.minimum(best + LOCAL_HALF_WIDTH[0], 1)
                               - np.maximum(best - LOCAL_HALF_WIDTH[0], 0))
    s = rebuild("gp-bo", 5, history, local_region="neighbours", **LOCAL)
    for theta in s.ask(3):
        assert np.all(_to_unit(theta) >= lo - 1e-12) and np.all(_to_unit(theta) <= hi + 1e-12)
    with pytest.raises(ValueError, match="local_region"):
        make_strategy("gp-bo", 0, local_region="box")


def test_gp_bo_default_local_model_at_1000_told_points() -> None:
    history = _uniform_history(7, 1000)
    first = rebuild("gp-bo", 7, history).ask(2)
    second = rebuild("gp-bo", 7, history[::-1]).ask(2)  # another tell order
    assert all(np.array_equal(x, y) for x, y in zip(first, second, strict=True))
    _assert_distinct_in_bounds([t for t, _ in history] + first)


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("local_threshold", 1, "local_threshold must be an integer >= 2"),
        ("local_threshold", 150.0, "local_threshold must be an integer >= 2"),
        ("local_threshold", True, "local_threshold must be an integer >= 2"),
        ("local_threshold", "150", "local_threshold must be an integer >= 2"),
        ("local_size", 0, "local_size must be an integer >= 2"),
        ("local_size", None, "local_size must be an integer >= 2"),
        ("local_size", [100], "local_size must be an integer >= 2"),
    ],
)
def test_gp_bo_rejects_bad_local_options(option: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        make_strategy("gp-bo", 0, **{option: value})


def _noise_fixture() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(5)
    x = rng.uniform(-1, 1, (12, 6))
    y = np.log10(1e-3 + np.sum(x**2, axis=1))
    y[3] -= 2.0  # an outlier: a lucky trial of few executions
    return x, y


def test_gp_noise_zero_changes_nothing_and_large_noise_discounts_a_point() -> None:
    from tuner.strategies.gp_bo import GPBOStrategy

    x, y = _noise_fixture()
    opts = {"n_initial_points": 4, "acq_n_points": 500}
    plain = GPBOStrategy.rebuild(0, list(zip(x, y, strict=True)), dim=6, **opts)
    zero = GPBOStrategy.rebuild(0, list(zip(x, y, strict=True)), dim=6, **opts)
    zero.set_noise(x, np.zeros(len(x)))
    assert np.array_equal(plain.ask(1)[0], zero.ask(1)[0])

    def mean_at_outlier(noise: np.ndarray) -> float:
        s = GPBOStrategy.rebuild(0, list(zip(x, y, strict=True)), dim=6, **opts)
        s.set_noise(x, noise)
        s.ask(1)
        gp, _, told_y, shift, scale = s._last
        unit = (x[3] + 1) / 2
        mu = gp.predict(unit[None, :])[0] * scale + shift
        return float(s._untransform(told_y, np.array([mu]))[0])

    quiet, loud = np.zeros(len(x)), np.zeros(len(x))
    loud[3] = 4.0  # variance of the outlier's model value: 2 decades of sd
    # The GP follows a quiet outlier closely and a noisy one much less.
    assert mean_at_outlier(quiet) < y[3] + 0.5
    assert mean_at_outlier(loud) > mean_at_outlier(quiet) + 0.5


def test_gp_set_noise_refuses_bad_variances() -> None:
    from tuner.strategies.gp_bo import GPBOStrategy

    s = GPBOStrategy(0)
    for var in ([-1.0], [float("nan")], [1.0, 2.0]):
        with pytest.raises(ValueError, match="variance"):
            s.set_noise(np.zeros((1, 6)), var)


def test_gp_last_prediction_is_a_distribution_after_a_model_proposal() -> None:
    from tuner.strategies.gp_bo import GPBOStrategy

    x, y = _noise_fixture()
    s = GPBOStrategy.rebuild(0, list(zip(x, y, strict=True)), dim=6, n_initial_points=4,
                             acq_n_points=500)
    assert s.last_prediction is None
    s.ask(1)
    nodes, weights = s.last_prediction
    assert nodes.shape == weights.shape == (21,) and weights.sum() == pytest.approx(1.0)
    assert np.all(np.diff(nodes) >= 0) and y.min() - 3 < nodes.mean() < y.max() + 3
