"""Wind: gust statistics of the Gauss–Markov model, determinism for a seed, validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.errors import ConfigError
from sitl.wind import Wind, WindParams

DT_S = 1.0 / 400.0


def _series(params: WindParams, seed: int, seconds: float) -> np.ndarray:
    wind = Wind(params, np.random.default_rng(seed), DT_S)
    return np.array([wind.step() for _ in range(round(seconds / DT_S))])


@pytest.mark.slow
def test_that_gusts_have_the_configured_std_and_correlation_time() -> None:
    std = (1.2, 0.8, 0.4)
    tau = (3.0, 2.0, 1.0)
    params = WindParams(mean_ned_m_s=(4.0, -1.0, 0.0), gust_std_ned_m_s=std, correlation_time_ned_s=tau)
    w = _series(params, seed=7, seconds=3000.0)
    gust = w - np.array(params.mean_ned_m_s)
    for axis in range(3):
        x = gust[:, axis]
        # over T = 3000 s there are T/(2τ) ≥ 500 independent samples: σ̂ is good to ~3.2 % (1 sd)
        # at worst, τ̂ (from the lag-1 AR coefficient, sd √(2τ/T)) to ~4.5 %; the bound is 10 %
        assert np.std(x) == pytest.approx(std[axis], rel=0.1)
        phi = float(np.dot(x[:-1], x[1:]) / np.dot(x[:-1], x[:-1]))
        assert -DT_S / math.log(phi) == pytest.approx(tau[axis], rel=0.1)
    # the mean is the configured wind (gust mean error σ·√(2τ/T) ≈ 0.05 m/s on north)
    np.testing.assert_allclose(w.mean(axis=0), params.mean_ned_m_s, atol=0.25)


def test_that_the_autocorrelation_decays_as_exp_minus_lag_over_tau() -> None:
    params = WindParams.isotropic((0.0, 0.0, 0.0), 1.0, 0.5)
    x = _series(params, seed=3, seconds=400.0)[:, 0]
    lag = round(0.5 / DT_S)
    rho = float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x))
    # at a lag of one τ the correlation is e⁻¹; 400 s = 400 τ, so ρ̂ is good to ~0.05
    assert rho == pytest.approx(math.exp(-1.0), abs=0.07)


def test_that_a_seed_gives_the_same_wind_and_another_seed_does_not() -> None:
    params = WindParams.isotropic((1.0, 2.0, 0.0), 0.7, 2.0)
    a = _series(params, seed=11, seconds=5.0)
    b = _series(params, seed=11, seconds=5.0)
    c = _series(params, seed=12, seconds=5.0)
    np.testing.assert_array_equal(a, b)
    assert np.max(np.abs(a - c)) > 0.1


def test_that_without_gusts_the_wind_is_the_constant_mean() -> None:
    params = WindParams(mean_ned_m_s=(3.0, -1.0, 0.5))
    w = _series(params, seed=0, seconds=1.0)
    np.testing.assert_array_equal(w, np.tile([3.0, -1.0, 0.5], (len(w), 1)))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"gust_std_ned_m_s": (1.0, -0.1, 0.0)}, "gust_std_ned_m_s[1]"),
        ({"correlation_time_ned_s": (1.0, 1.0, 0.0)}, "correlation_time_ned_s[2]"),
        ({"mean_ned_m_s": (float("nan"), 0.0, 0.0)}, "mean_ned_m_s[0]"),
    ],
)
def test_that_bad_wind_params_name_the_field(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(ConfigError) as err:
        WindParams(**kwargs)  # type: ignore[arg-type]
    assert err.value.field == field


def test_that_the_gusts_take_the_generators_normals_in_order() -> None:
    """Seeded runs stay reproducible: three normals a step, from blocks of the injected generator."""
    std, tau = (1.2, 0.8, 0.4), (3.0, 2.0, 1.0)
    params = WindParams(mean_ned_m_s=(4.0, -1.0, 0.0), gust_std_ned_m_s=std, correlation_time_ned_s=tau)
    steps = 2500  # more than one block of 1024
    wind = _series(params, seed=9, seconds=steps * DT_S)
    rng = np.random.default_rng(9)
    blocks = np.concatenate([rng.standard_normal((1024, 3)) for _ in range(3)])
    phi = np.array([math.exp(-DT_S / t) for t in tau])
    a = np.array([s * math.sqrt(1.0 - p * p) for s, p in zip(std, phi, strict=True)])
    x = np.array(std) * blocks[0]
    expected = []
    for k in range(1, steps + 1):
        x = phi * x + a * blocks[k]
        expected.append(np.array(params.mean_ned_m_s) + x)
    np.testing.assert_array_equal(wind, np.array(expected))
