from __future__ import annotations

import numpy as np
import pytest

from tuner.systems import SimSystem
from tuner.windows import ACCEL_SCALES, choose_accel, choose_filter, choose_windows


def test_choice_is_the_best_pooled_likelihood_and_repeatable() -> None:
    system = SimSystem(model="DNR")
    pilot = np.random.default_rng(1).uniform(-1, 1, (2, 6))
    w, scores = choose_windows(system, pilot, 2, seed=3, candidates=(5, 20))
    assert set(scores) == {5, 20} and w == max(scores, key=scores.get)
    assert all(np.isfinite(v) for v in scores.values())
    assert choose_windows(system, pilot, 2, seed=3, candidates=(5, 20)) == (w, scores)
    assert system.akf.window_q == 20  # the caller's system is left as it was
    with pytest.raises(ValueError):
        choose_windows(system, pilot, 2, candidates=())


def test_the_gate_keeps_the_default_without_evidence_and_follows_strong_evidence() -> None:
    system = SimSystem(model="DNR")
    pilot = np.random.default_rng(1).uniform(-1, 1, (2, 6))
    p: dict[int, float] = {}
    # W = 2 adapts Q and R from two updates: clearly worse, so 20 stays; a window of 19 is
    # indistinguishable from 20 on 4 executions, so the gate keeps 20 even if 19 scores higher
    w, scores = choose_windows(system, pilot, 2, seed=3, candidates=(2, 19, 20), alpha=0.01,
                               p_values=p)
    assert w == 20 and set(p) == {2, 19}
    assert p[2] > 0.5  # its "gain" is a loss
    # without a gate the raw maximum wins; with a gate so loose that any gain passes, too
    raw, _ = choose_windows(system, pilot, 2, seed=3, candidates=(2, 19, 20))
    assert choose_windows(system, pilot, 2, seed=3, candidates=(2, 19, 20), alpha=1.0)[0] == raw
    # the default need not be among the candidates: it is run as the reference anyway
    w, scores = choose_windows(system, pilot, 2, seed=3, candidates=(2,), alpha=0.01)
    assert w == 20 and set(scores) == {2, 20}


def test_the_acceleration_bound_is_chosen_after_the_windows_with_its_evidence() -> None:
    """On DNR the pilot's likelihood asks for twice the declared bound, with p ≈ 1e-4 (the
    benchmark's figure), and keeps the windows; the caller's system is left as it was."""
    system = SimSystem(model="DNR")
    choice = choose_filter(system, seed=100)
    assert choice.window == 20 and choice.accel_scale == 2.0
    assert choice.akf.max_accel == tuple(2 * a for a in system.akf.max_accel)
    assert choice.accel_p[2.0] < 0.01 / 3
    assert set(choice.accel_aol) == set(ACCEL_SCALES) and set(choice.window_aol) == {10, 20, 40}
    assert system.akf.max_accel == (2.0, 2.0, 4.0)
    assert "×2" in choice.describe() and "m/s²" in choice.describe()
    assert choose_filter(system, seed=100) == choice  # the same pilot, the same choice
    # without the gate the raw maximum is taken; with an impossible gate the declared bound
    k, scores = choose_accel(system, np.random.default_rng(100).uniform(-1, 1, (5, 6)), 4,
                             seed=100, alpha=1e-12)
    assert k == 1.0 and max(scores, key=scores.get) == 2.0
