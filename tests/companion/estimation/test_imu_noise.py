"""The IMU noise measured from its samples: at rest, in flight, its warm-up, outliers, a rising noise.

The figures are PX4 SIH's armed accelerometer noise (0.5 / 1.7 / 1.4 m/s² per sample, x/y/z) at
250 Hz, SIH's loop rate; the gyro's are chosen an order apart per axis, to see each axis alone.
The estimate averages squared residuals over ``τ`` = 1 s: its own scatter is about ``√(dt/τ)`` of the
variance (6 % at 250 Hz, a little more for the first differences, which are correlated), 3–4 % of
the sigma; the tolerances below are about four of those.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.estimation import ImuNoiseEstimator
from companion.geometry import GRAVITY_M_S2

RATE_HZ = 250.0
DT_S = 1.0 / RATE_HZ
SIH_ACCEL_STD_M_S2 = np.array([0.5, 1.7, 1.4])
GYRO_STD_RAD_S = np.array([0.002, 0.02, 0.2])
TOLERANCE = 0.15  # of the sigma: four of the estimate's own scatter


def feed(
    est: ImuNoiseEstimator,
    rng: np.random.Generator,
    seconds: float,
    at_rest: bool,
    t0_s: float = 0.0,
    accel_std: np.ndarray = SIH_ACCEL_STD_M_S2,
) -> None:
    """White noise about a signal: constant at rest; in flight a drag that ramps at 0.4 m/s³ and a
    manoeuvre of 1 m/s² at 0.5 Hz (what the signal of a flight does within a sample is ≪ the noise)."""
    for i in range(round(seconds * RATE_HZ)):
        t = t0_s + i * DT_S
        signal = np.array([0.0, 0.0, -GRAVITY_M_S2])
        if not at_rest:
            signal = signal + np.array([-0.4 * t, math.sin(math.pi * t), 0.3 * math.cos(math.pi * t)])
        gyro = GYRO_STD_RAD_S * rng.normal(size=3) + (0.0 if at_rest else 0.3 * math.sin(math.pi * t))
        accel = signal + accel_std * rng.normal(size=3)
        est.add(tuple(gyro.tolist()), tuple(accel.tolist()), DT_S, at_rest)  # type: ignore[arg-type]


@pytest.mark.parametrize("at_rest", [True, False], ids=["at rest", "in flight"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_that_white_noise_is_measured_per_axis_at_rest_and_in_flight(at_rest: bool, seed: int) -> None:
    est = ImuNoiseEstimator(time_constant_s=1.0)
    feed(est, np.random.default_rng(seed), 10.0, at_rest)
    noise = est.estimate()
    np.testing.assert_allclose(noise.accel_std_frd_m_s2, SIH_ACCEL_STD_M_S2, rtol=TOLERANCE)
    np.testing.assert_allclose(noise.gyro_std_frd_rad_s, GYRO_STD_RAD_S, rtol=TOLERANCE)
    assert noise.sample_interval_s == pytest.approx(DT_S, rel=1e-9)
    # the density the process noise takes: σ √dt (SIH's y axis: 1.7 m/s² at 250 Hz → 0.11 m/s²/√Hz)
    assert noise.accel_density_m_s2_rt_hz(1) == pytest.approx(1.7 / math.sqrt(RATE_HZ), rel=TOLERANCE)


def test_that_the_first_figure_is_there_within_a_few_samples() -> None:
    """While it warms up the average is the plain mean of the samples seen: after 32 samples each
    axis's sigma is within 40 % (its χ² scatter with ~32 degrees of freedom: 13 %, three of those)."""
    est = ImuNoiseEstimator(time_constant_s=1.0)
    assert est.estimate().samples == 0 and math.isnan(est.estimate().accel_std_frd_m_s2[0])
    feed(est, np.random.default_rng(3), 34 * DT_S, at_rest=False)
    noise = est.estimate()
    assert noise.samples == 32
    np.testing.assert_allclose(noise.accel_std_frd_m_s2, SIH_ACCEL_STD_M_S2, rtol=0.4)


def test_that_one_outlier_moves_the_estimate_by_a_bounded_fraction() -> None:
    """A residual is clipped at 6 sigma: one spike of any size adds at most α·36 = 14 % to the
    variance (α = dt/τ = 0.004), 7 % to the sigma."""
    est = ImuNoiseEstimator(time_constant_s=1.0)
    rng = np.random.default_rng(4)
    feed(est, rng, 5.0, at_rest=False)
    before = est.estimate().accel_std_frd_m_s2
    est.add((0.0, 0.0, 0.0), (1e4, -1e4, 1e4), DT_S, at_rest=False)
    after = est.estimate().accel_std_frd_m_s2
    assert all(1.0 <= a / b <= math.sqrt(1.0 + 0.004 * 36.0) for a, b in zip(after, before, strict=True))


def test_that_a_noise_that_rises_is_followed_within_a_fraction_of_a_second() -> None:
    """From the datasheet's 0.01 m/s² to SIH's: each clipped sample multiplies the variance by up to
    1 + α·35 = 1.14, so the first factor of 1,000 (a third of the new sigma, enough for the filter's
    gate: a drag innovation of 3 sigmas per axis is within it) is crossed within 100 samples, and after
    four time constants the estimate is the new figure."""
    est = ImuNoiseEstimator(time_constant_s=1.0)
    rng = np.random.default_rng(5)
    quiet = np.full(3, 0.00976)
    feed(est, rng, 5.0, at_rest=False, accel_std=quiet)
    np.testing.assert_allclose(est.estimate().accel_std_frd_m_s2, quiet, rtol=TOLERANCE)
    feed(est, rng, 100 * DT_S, at_rest=False, t0_s=5.0)
    rise = np.array(est.estimate().accel_std_frd_m_s2) / SIH_ACCEL_STD_M_S2
    assert (rise >= 1.0 / 3.0).all(), rise
    feed(est, rng, 4.0, at_rest=False, t0_s=5.4)
    np.testing.assert_allclose(est.estimate().accel_std_frd_m_s2, SIH_ACCEL_STD_M_S2, rtol=TOLERANCE)


def test_that_a_vibration_tone_reads_exactly_at_rest_and_on_the_safe_side_in_flight() -> None:
    """A tone of amplitude A has variance A²/2. About the mean (at rest) that is what is read; by
    second differences (in flight) a tone at f reads (2 − 2 cos 2πf/fs)²/6 of it: 1.48 at 83 Hz of
    250 Hz, so the filter believes the sensor noisier than it is, never quieter."""
    amplitude, f_hz = 1.0, 83.0
    factor = (2.0 - 2.0 * math.cos(2.0 * math.pi * f_hz / RATE_HZ)) ** 2 / 6.0
    for at_rest, expected in ((True, 1.0), (False, factor)):
        est = ImuNoiseEstimator(time_constant_s=1.0)
        for i in range(round(10.0 * RATE_HZ)):
            a = amplitude * math.sin(2.0 * math.pi * f_hz * i * DT_S + 0.3)
            est.add((0.0, 0.0, 0.0), (a, 0.0, -GRAVITY_M_S2), DT_S, at_rest)
        measured = est.estimate().accel_std_frd_m_s2[0]
        assert measured == pytest.approx(amplitude * math.sqrt(expected / 2.0), rel=0.05)


def test_that_a_gap_restarts_the_differences_instead_of_reading_what_moved_across_it() -> None:
    est = ImuNoiseEstimator(time_constant_s=1.0)
    rng = np.random.default_rng(6)
    feed(est, rng, 5.0, at_rest=False)
    before = est.estimate()
    est.add((5.0, 5.0, 5.0), (50.0, 50.0, 50.0), 0.0, at_rest=False)  # after a gap: dt not given
    after = est.estimate()
    assert after.accel_std_frd_m_s2 == before.accel_std_frd_m_s2 and after.samples == before.samples


def test_that_a_time_constant_must_be_positive() -> None:
    with pytest.raises(ValueError, match="time_constant_s"):
        ImuNoiseEstimator(time_constant_s=0.0)


def test_that_a_slower_stream_is_measured_once_its_interval_is_learnt() -> None:
    """PX4 streams HIGHRES_IMU at 50 Hz until asked for more: intervals four times the mean are gaps
    at first, and the mean interval follows them within a few."""
    est = ImuNoiseEstimator(time_constant_s=1.0)
    rng = np.random.default_rng(7)
    feed(est, rng, 2.0, at_rest=False)
    n = est.estimate().samples
    for _ in range(500):  # 10 s at 50 Hz
        a = SIH_ACCEL_STD_M_S2 * rng.normal(size=3) + (0.0, 0.0, -GRAVITY_M_S2)
        est.add((0.0, 0.0, 0.0), tuple(a.tolist()), 0.02, at_rest=False)  # type: ignore[arg-type]
    noise = est.estimate()
    assert noise.samples >= n + 450
    assert noise.sample_interval_s == pytest.approx(0.02, rel=0.01)
    np.testing.assert_allclose(noise.accel_std_frd_m_s2, SIH_ACCEL_STD_M_S2, rtol=TOLERANCE)
