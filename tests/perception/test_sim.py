from __future__ import annotations

import numpy as np
import pytest

from perception.sim import (
    SensorConstants,
    SensorModel,
    SimRobot,
    hardness,
    noise_variance,
    sensor_rate,
)

C = SensorConstants()


def test_hardness_is_speed_times_squared_theta_norm() -> None:
    v = np.array([[[3.0, 0.0, 4.0]]])
    theta = np.array([[1.0, 1.0, 0, 0, 0, 0]])
    assert hardness(v, theta)[0, 0] == pytest.approx(5.0 * 2.0)


def test_noise_grows_from_r0() -> None:
    kappa = np.array([0.0, 0.5, 1.0, 4.0])
    r = noise_variance(kappa)
    assert r[0] == pytest.approx(C.r0)
    assert np.all(np.diff(r) > 0)
    assert r[2] == pytest.approx(C.r0 + C.r_tilde * (np.exp(C.k_r) - 1))


def test_rates_follow_eqs_15_and_16() -> None:
    kappa = np.array([0.0, 1.0, 1.5, 1.51, 10.0])
    assert np.all(sensor_rate(SensorModel.DN, kappa) == 200.0)
    dnr = sensor_rate(SensorModel.DNR, kappa)
    np.testing.assert_allclose(dnr, 20 + 180 * np.exp(-kappa))
    dnrc = sensor_rate(SensorModel.DNRC, kappa)
    np.testing.assert_allclose(dnrc[:3], dnr[:3])
    assert dnrc[3] == 0 and dnrc[4] == 0


@pytest.mark.parametrize("kappa_theta", [0.0, 0.5, 1.2])
def test_simulated_rate_matches_model_while_driving_forward(kappa_theta: float) -> None:
    robot = SimRobot(model=SensorModel.DNR)
    theta = np.zeros((40, 6))
    theta[:, 0] = np.sqrt(kappa_theta)
    data = robot.simulate(theta, np.random.default_rng(0))
    kappa = hardness(data.truth, theta)
    expected = (sensor_rate(SensorModel.DNR, kappa) * robot.dt).sum(axis=1)
    counts = data.mask.sum(axis=1)
    assert np.all(np.abs(counts - expected) <= 1.0)


def test_cutout_produces_no_observation_above_kappa_max() -> None:
    robot = SimRobot(model=SensorModel.DNRC)
    theta = np.full((5, 6), 0.9)  # |θ|² = 4.86: cut out as soon as |v| > 0.31
    data = robot.simulate(theta, np.random.default_rng(1))
    kappa = hardness(data.truth, theta)
    assert not data.mask[kappa > C.kappa_max].any()
    assert data.mask[kappa == 0].all()  # standing still: perfect sensor at 200 Hz


def test_observation_noise_matches_r() -> None:
    robot = SimRobot(model=SensorModel.DN)
    theta = np.zeros((200, 6))
    theta[:, 0] = 1.0
    data = robot.simulate(theta, np.random.default_rng(2))
    kappa = hardness(data.truth, theta)
    err = (data.obs - data.truth) / np.sqrt(noise_variance(kappa))[..., None]
    assert err.std() == pytest.approx(1.0, rel=0.02)


def test_seeded_and_reproducible() -> None:
    robot = SimRobot(model=SensorModel.DNRC)
    a = robot.simulate(np.zeros((2, 6)), np.random.default_rng(7))
    b = robot.simulate(np.zeros((2, 6)), np.random.default_rng(7))
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_array_equal(a.mask, b.mask)


def test_bad_model_name() -> None:
    with pytest.raises(ValueError, match="choose one of DN, DNR, DNRC"):
        SensorModel.parse("XYZ")
    assert SensorModel.parse("dnr+c") is SensorModel.DNRC
