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
    system = SimSystem(model="DNRC")
    # The simulator's draws do not depend on θ: equal generator states, equal true motions.
    a = system.robot.simulate(np.zeros((3, 6)), _gen(4))
    b = system.robot.simulate(np.full((3, 6), 0.4), _gen(4))
    np.testing.assert_array_equal(a.truth, b.truth)
    assert not np.array_equal(a.obs, b.obs)  # but θ changes what the sensor makes of them
    same = system.run(np.zeros((2, 6)), 3, [_gen(4), _gen(4)])
    np.testing.assert_array_equal(same.sse[0], same.sse[1])
    other = system.run(np.zeros((2, 6)), 3, [_gen(4), _gen(5)])
    assert not np.array_equal(other.sse[0], other.sse[1])


def test_generator_count_must_match_thetas() -> None:
    with pytest.raises(ValueError, match="2 generators for 3 parameter sets"):
        SimSystem(model="DN").run(np.zeros((3, 6)), 1, [_gen(0), _gen(1)])
