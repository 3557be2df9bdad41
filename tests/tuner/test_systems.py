"""SimSystem: executions per θ, and common random numbers with one generator per θ."""

from __future__ import annotations

import numpy as np
import pytest

from tuner.systems import SimSystem


def _gen(seed: int) -> np.random.Generator:
    return np.random.default_rng(seed)


def test_one_generator_per_theta_reproduces_that_theta_alone() -> None:
    system = SimSystem(model="DNRC", chunk=5)  # 5 executions per chunk: rows split across chunks
    thetas = np.random.default_rng(1).uniform(-0.8, 0.8, (3, 6))
    together = system.run(thetas, 2, [_gen(10), _gen(11), _gen(12)])
    for k in range(3):
        alone = system.run(thetas[k : k + 1], 2, _gen(10 + k))
        np.testing.assert_array_equal(together.sse[k], alone.sse[0])
        np.testing.assert_array_equal(together.ape[k], alone.ape[0])
        np.testing.assert_array_equal(together.n_obs[k], alone.n_obs[0])


def test_equal_generators_give_common_random_numbers() -> None:
    system = SimSystem(model="DN")
    near = np.zeros((2, 6))
    near[1, 0] = 0.05
    common = system.run(near, 3, [_gen(4), _gen(4)])
    independent = system.run(near, 3, [_gen(4), _gen(5)])
    # Same draws: the tiny change of θ changes SSE a little and in the same direction for all
    # executions; independent draws scatter it both ways.
    d_common = common.sse[1] - common.sse[0]
    d_indep = independent.sse[1] - independent.sse[0]
    assert np.all(d_common > 0)
    assert np.std(d_common) < np.std(d_indep)
    same = system.run(np.zeros((2, 6)), 3, [_gen(4), _gen(4)])
    np.testing.assert_array_equal(same.sse[0], same.sse[1])


def test_generator_count_must_match_thetas() -> None:
    with pytest.raises(ValueError, match="2 generators for 3 parameter sets"):
        SimSystem(model="DN").run(np.zeros((3, 6)), 1, [_gen(0), _gen(1)])
