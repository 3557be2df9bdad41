from __future__ import annotations

import numpy as np
import pytest

from tuner.systems import SimSystem
from tuner.windows import choose_windows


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
