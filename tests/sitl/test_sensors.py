"""Sensor models: noise statistics of long seeded runs, clipping, rates, latencies, the ISA, determinism."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from typing import TypeVar

import numpy as np
import pytest
from numpy.typing import NDArray

from companion.geometry import GRAVITY_M_S2
from companion.measurements import BaroSample, ImuSample
from sitl.interfaces import TruthState
from sitl.sensors import (
    Barometer,
    BaroParams,
    Imu,
    ImuParams,
    SampledSensor,
)

T = TypeVar("T")
Z3 = np.zeros(3)
Q_LEVEL = np.array([1.0, 0.0, 0.0, 0.0])
F_HOVER = np.array([0.0, 0.0, -GRAVITY_M_S2])


def truth_at(
    t_s: float,
    omega: NDArray[np.float64] = Z3,
    f: NDArray[np.float64] = F_HOVER,
    altitude_m: float = 0.0,
) -> TruthState:
    """A truth state at rest except for the given rates, specific force and altitude."""
    return TruthState(t_s, np.array([0.0, 0.0, -altitude_m]), Z3, Q_LEVEL, omega, f)


def without_bias(params: ImuParams) -> ImuParams:
    """``params`` with no bias (initial or walking), so that the sample std is the noise's alone."""
    return replace(
        params,
        gyro_initial_bias_std_rad_s=0.0,
        accel_initial_bias_std_m_s2=0.0,
        gyro_bias_random_walk_rad_s2_rt_hz=0.0,
        accel_bias_random_walk_m_s3_rt_hz=0.0,
    )


def noiseless(params: ImuParams) -> ImuParams:
    """``params`` without any random error (bias, noise, vibration): what is left is the offset."""
    return replace(
        without_bias(params),
        gyro_noise_density_rad_s_rt_hz=0.0,
        accel_noise_density_m_s2_rt_hz=0.0,
        vibration_accel_std_frd_m_s2=(0.0, 0.0, 0.0),
        vibration_gyro_std_frd_rad_s=(0.0, 0.0, 0.0),
    )


def drive(
    sensor: SampledSensor[T],
    duration_s: float,
    physics_hz: float,
    make_truth: Callable[[float], TruthState] = truth_at,
) -> list[tuple[float, T]]:
    """Push the truth at the physics rate for ``duration_s``; (delivery time, sample) pairs."""
    out: list[tuple[float, T]] = []
    for k in range(round(duration_s * physics_hz) + 1):
        t = k / physics_hz
        sensor.push(make_truth(t))
        out.extend((t, s) for s in sensor.ready(t))
    return out


def imu_arrays(pairs: list[tuple[float, ImuSample]]) -> tuple[NDArray[np.float64], ...]:
    """Stamps, gyro (n, 3) and accel (n, 3) of the delivered IMU samples."""
    t = np.array([s.t_s for _, s in pairs])
    g = np.array([s.gyro_frd_rad_s for _, s in pairs])
    a = np.array([s.accel_frd_m_s2 for _, s in pairs])
    return t, g, a


def allan_variance(y: NDArray[np.float64], m: int) -> NDArray[np.float64]:
    """Overlapping Allan variance, per column, of the samples ``y`` for clusters of ``m`` samples."""
    c = np.concatenate([np.zeros((1, y.shape[1])), np.cumsum(y, axis=0)])
    means = (c[m:] - c[:-m]) / m
    d = means[m:] - means[:-m]
    return np.asarray(0.5 * np.mean(d * d, axis=0))


def noise_and_walk(y: NDArray[np.float64], rate_hz: float, m_long: int) -> tuple[float, float]:
    """(N, K) solving σ²(τ) = N²/τ + K²τ/3 at τ = 1/rate and τ = m_long/rate, axes pooled."""
    t1, t2 = 1.0 / rate_hz, m_long / rate_hz
    A = np.array([[1.0 / t1, t1 / 3.0], [1.0 / t2, t2 / 3.0]])
    b = np.array([allan_variance(y, 1).mean(), allan_variance(y, m_long).mean()])
    n2, k2 = np.linalg.solve(A, b)
    return math.sqrt(n2), math.sqrt(k2)


# --- IMU noise -------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("rate_hz", [100.0, 200.0, 400.0])
def test_that_white_noise_density_matches_the_default_config_at_any_rate(rate_hz: float) -> None:
    params = ImuParams(rate_hz=rate_hz)
    imu = Imu(params, np.random.default_rng(7))
    _, g, a = imu_arrays(drive(imu, 60.0, 400.0))
    # 6000..24000 samples, 3 axes pooled: the std of the estimate is < 0.6 %, 5 % is > 8σ. The bias
    # random walk adds K²τ²/(3N²) < 1e-6 of the variance at these τ.
    for m in (1, 8):
        tau = m / rate_hz
        n_gyro = math.sqrt(allan_variance(g, m).mean() * tau)
        n_accel = math.sqrt(allan_variance(a, m).mean() * tau)
        print(f"rate {rate_hz} Hz τ={tau:.3f} s: gyro N={n_gyro:.3e}, accel N={n_accel:.3e}")
        assert n_gyro == pytest.approx(params.gyro_noise_density_rad_s_rt_hz, rel=0.05)
        assert n_accel == pytest.approx(params.accel_noise_density_m_s2_rt_hz, rel=0.05)
    # The per-sample std is density·√rate.
    expected_std = params.gyro_noise_density_rad_s_rt_hz * math.sqrt(rate_hz)
    assert np.diff(g, axis=0).std() / math.sqrt(2.0) == pytest.approx(expected_std, rel=0.05)


@pytest.mark.slow
def test_that_bias_random_walk_matches_the_config() -> None:
    # A walk strong enough to dominate from τ ≈ 0.2 s, so 1500 s resolve it: over 20 seeds the
    # estimate of K at τ = 2 s had a std of 2.3 % (3 axes pooled), so 10 % is > 4σ.
    params = ImuParams(
        rate_hz=100.0,
        gyro_noise_density_rad_s_rt_hz=1e-3,
        gyro_bias_random_walk_rad_s2_rt_hz=1e-2,
        accel_noise_density_m_s2_rt_hz=2e-3,
        accel_bias_random_walk_m_s3_rt_hz=2e-2,
        latency_s=0.0,
    )
    imu = Imu(params, np.random.default_rng(11))
    _, g, a = imu_arrays(drive(imu, 1500.0, 100.0, lambda t: truth_at(t, f=Z3)))
    n_g, k_g = noise_and_walk(g, 100.0, 200)
    n_a, k_a = noise_and_walk(a, 100.0, 200)
    print(f"gyro N={n_g:.4e} K={k_g:.4e}; accel N={n_a:.4e} K={k_a:.4e}")
    assert n_g == pytest.approx(1e-3, rel=0.05)
    assert k_g == pytest.approx(1e-2, rel=0.10)
    assert n_a == pytest.approx(2e-3, rel=0.05)
    assert k_a == pytest.approx(2e-2, rel=0.10)


def test_that_the_initial_bias_has_the_configured_spread() -> None:
    params = ImuParams()
    biases = [Imu(params, np.random.default_rng(seed)).bias() for seed in range(400)]
    g = np.array([b[0] for b in biases])
    a = np.array([b[1] for b in biases])
    # 1200 draws each: the std of a std estimate is 1/√2400 ≈ 2 %.
    assert g.std() == pytest.approx(params.gyro_initial_bias_std_rad_s, rel=0.08)
    assert a.std() == pytest.approx(params.accel_initial_bias_std_m_s2, rel=0.08)


@pytest.mark.slow
def test_that_measurements_are_truth_plus_the_true_bias_plus_noise() -> None:
    params = ImuParams(gyro_noise_density_rad_s_rt_hz=0.0, accel_noise_density_m_s2_rt_hz=0.0)
    imu = Imu(params, np.random.default_rng(3))
    omega = np.array([0.3, -0.2, 0.1])
    for k in range(5000):  # crosses a block boundary
        s = imu.sample(truth_at(k / 200.0, omega=omega))
        b_g, b_a = imu.bias()
        np.testing.assert_allclose(s.gyro_frd_rad_s, omega + b_g, rtol=0, atol=1e-15)
        np.testing.assert_allclose(s.accel_frd_m_s2, F_HOVER + b_a, rtol=0, atol=1e-14)


def test_that_outputs_clip_at_the_range() -> None:
    params = ImuParams()
    imu = Imu(params, np.random.default_rng(0))
    omega = np.array([50.0, -50.0, 1.0])
    f = np.array([-300.0, 200.0, -9.0])
    s = imu.sample(truth_at(0.0, omega=omega, f=f))
    lg, la = params.gyro_range_rad_s, params.accel_range_m_s2
    assert s.gyro_frd_rad_s[0] == lg and s.gyro_frd_rad_s[1] == -lg
    assert abs(s.gyro_frd_rad_s[2] - 1.0) < 0.05
    assert s.accel_frd_m_s2[0] == -la and s.accel_frd_m_s2[1] == la
    assert abs(s.accel_frd_m_s2[2] + 9.0) < 0.5


# --- rates and latencies ---------------------------------------------------------------------


@pytest.mark.parametrize("physics_hz", [400.0, 250.0, 1000.0 / 7.0])
def test_that_imu_samples_come_at_exactly_the_configured_rate(physics_hz: float) -> None:
    # Noiseless, with rates and specific force ramping in time: interpolated samples read the ramp
    # at their own stamp, so the stamps are the measurement times.
    params = noiseless(ImuParams(rate_hz=200.0, latency_s=0.0))
    slope = np.array([0.1, -0.2, 0.3])
    imu = Imu(params, np.random.default_rng(0))
    pairs = drive(imu, 10.0, physics_hz, lambda t: truth_at(t, omega=slope * t, f=F_HOVER + slope * t))
    t, g, a = imu_arrays(pairs)
    assert len(t) == 2001
    np.testing.assert_allclose(t, np.arange(2001) / 200.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(g, np.outer(t, slope), rtol=0, atol=1e-9)
    np.testing.assert_allclose(a, F_HOVER + np.outer(t, slope), rtol=0, atol=1e-9)


@pytest.mark.parametrize("latency_s", [0.0, 0.005, 0.0033])
def test_that_imu_samples_are_delivered_exactly_after_their_latency(latency_s: float) -> None:
    physics_hz = 400.0
    imu = Imu(ImuParams(rate_hz=200.0, latency_s=latency_s), np.random.default_rng(0))
    pairs = drive(imu, 5.0, physics_hz)
    delay = np.array([t_delivered - s.t_s for t_delivered, s in pairs])
    # Delivery happens at the first physics step at or after stamp + latency.
    assert delay.min() >= latency_s - 1e-9
    assert delay.max() < latency_s + 1.0 / physics_hz - 1e-9
    if latency_s * physics_hz == round(latency_s * physics_hz):
        np.testing.assert_allclose(delay, latency_s, rtol=0, atol=1e-9)
    # Nothing is handed out early, everything exactly on time.
    imu = Imu(ImuParams(latency_s=latency_s), np.random.default_rng(0))
    imu.push(truth_at(0.0))
    assert imu.ready(latency_s - 1e-4) == []
    (s,) = imu.ready(latency_s)
    assert s.t_s == 0.0
    assert imu.ready(10.0) == []


def test_that_barometer_samples_come_at_their_rate_after_their_latency() -> None:
    baro = Barometer(BaroParams(rate_hz=50.0, latency_s=0.01), np.random.default_rng(0))
    pairs = drive(baro, 10.0, 400.0)
    t = np.array([s.t_s for _, s in pairs])
    assert len(t) == 500  # the sample at 10.0 s is due at 10.01 s
    np.testing.assert_allclose(t, np.arange(500) / 50.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose([td - s.t_s for td, s in pairs], 0.01, rtol=0, atol=1e-9)


# --- barometer -------------------------------------------------------------------------------


def noiseless_baro(**kw: float) -> Barometer:
    """A barometer without noise or drift."""
    return Barometer(BaroParams(pressure_noise_std_pa=0.0, drift_std_pa=0.0, **kw), np.random.default_rng(0))


def test_that_the_barometer_reads_the_isa_pressure_at_the_true_altitude() -> None:
    baro = noiseless_baro()
    p0 = baro.sample(truth_at(0.0, altitude_m=0.0)).pressure_pa
    p10 = baro.sample(truth_at(0.02, altitude_m=10.0)).pressure_pa
    assert p0 == pytest.approx(101_325.0, abs=1e-9)
    # Hydrostatics near sea level: Δp ≈ ρ0·g·Δh with ρ0 = 1.225 kg/m³ (to 0.1 % over 10 m).
    assert p0 - p10 == pytest.approx(1.225 * GRAVITY_M_S2 * 10.0, rel=1e-3)
    high = noiseless_baro(origin_altitude_m=1000.0).sample(truth_at(0.0, altitude_m=0.0))
    assert high.pressure_pa == pytest.approx(89_874.6, abs=1.0)
    assert high.temperature_c == pytest.approx(15.0 - 6.5, abs=1e-9)


def test_that_barometer_white_noise_has_the_configured_std() -> None:
    params = BaroParams(pressure_noise_std_pa=1.2, drift_std_pa=0.0)
    baro = Barometer(params, np.random.default_rng(5))
    p = np.array([s.pressure_pa for _, s in drive(baro, 400.0, 50.0)])
    # 20000 samples: std of the std estimate 0.5 %.
    assert (p - 101_325.0).std() == pytest.approx(1.2, rel=0.03)
    assert abs((p - 101_325.0).mean()) < 4 * 1.2 / math.sqrt(len(p))


@pytest.mark.slow
def test_that_barometer_drift_is_gauss_markov_with_the_configured_std_and_time_constant() -> None:
    params = BaroParams(rate_hz=50.0, pressure_noise_std_pa=0.0, drift_std_pa=5.0, drift_tau_s=2.0)
    baro = Barometer(params, np.random.default_rng(9))
    d = np.array([s.pressure_pa for _, s in drive(baro, 3000.0, 50.0)]) - 101_325.0
    lag = 100  # one time constant
    rho = float(np.mean(d[lag:] * d[:-lag]) / np.mean(d * d))
    print(f"drift std {d.std():.3f} Pa (5.0), autocorrelation at τ {rho:.3f} (e⁻¹ = {math.exp(-1):.3f})")
    # 1500 time constants; over 20 seeds the std estimate spread 1.8 % and ρ(τ) 0.016: 4σ bounds.
    assert d.std() == pytest.approx(5.0, rel=0.07)
    assert rho == pytest.approx(math.exp(-1.0), abs=0.06)
    # And the drift decorrelates (ρ(10τ) spread 0.03): a random walk would keep it near 1.
    rho10 = float(np.mean(d[10 * lag :] * d[: -10 * lag]) / np.mean(d * d))
    assert abs(rho10) < 0.15


# --- determinism and validation --------------------------------------------------------------


def imu_run(seed: int) -> NDArray[np.float64]:
    """Thirty seconds of gyro and accel from a seeded IMU, stacked."""
    _, g, a = imu_arrays(drive(Imu(ImuParams(), np.random.default_rng(seed)), 30.0, 400.0))
    return np.hstack([g, a])


@pytest.mark.slow
def test_that_a_seed_reproduces_the_samples() -> None:
    np.testing.assert_array_equal(imu_run(42), imu_run(42))
    assert not np.array_equal(imu_run(42), imu_run(43))

    def baro_run(seed: int) -> list[BaroSample]:
        return [s for _, s in drive(Barometer(BaroParams(), np.random.default_rng(seed)), 100.0, 400.0)]

    assert baro_run(1) == baro_run(1)
    assert baro_run(1) != baro_run(2)


def test_that_the_noise_does_not_depend_on_the_physics_step() -> None:
    # The same seed sampled at 200 Hz from a 400 Hz and a 1000 Hz physics gives the same samples.
    a = imu_arrays(drive(Imu(ImuParams(), np.random.default_rng(4)), 30.0, 400.0))[1]
    b = imu_arrays(drive(Imu(ImuParams(), np.random.default_rng(4)), 30.0, 1000.0))[1]
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (lambda: ImuParams(rate_hz=0.0), "rate_hz"),
        (lambda: ImuParams(gyro_noise_density_rad_s_rt_hz=-1.0), "gyro_noise_density"),
        (lambda: ImuParams(latency_s=math.nan), "latency_s"),
        (lambda: BaroParams(drift_tau_s=0.0), "drift_tau_s"),
        (lambda: BaroParams(pressure_noise_std_pa=-0.1), "pressure_noise_std_pa"),
    ],
)
def test_that_bad_parameters_are_rejected_by_name(make: Callable[[], object], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        make()
