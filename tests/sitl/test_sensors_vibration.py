"""The IMU's vibration, the autopilot's residual offset and attitude error, and the PX4 SIH preset."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from numpy.typing import NDArray

from companion.geometry import euler_to_quat, quat_to_rotation, rotation_to_euler
from sitl.sensors import (
    AttitudeParams,
    AutopilotAttitude,
    Imu,
    ImuParams,
    ImuPreset,
    imu_preset,
)
from tests import px4_sih
from tests.sitl.test_sensors import F_HOVER, truth_at, without_bias

N_SAMPLES = 20_000  # a std to 1/√(2N) = 0.5 %


def errors(
    params: ImuParams, thrust_per_weight: float, n: int = N_SAMPLES, seed: int = 1
) -> NDArray[np.float64]:
    """(n, 6) errors (gyro, accel) of ``n`` samples at rest in level hover, at this thrust (weights)."""
    imu = Imu(params, np.random.default_rng(seed))
    out = np.empty((n, 6))
    for k in range(n):
        s = imu.sample(truth_at(k / params.rate_hz), thrust_per_weight)
        out[k, :3] = s.gyro_frd_rad_s
        out[k, 3:] = s.accel_frd_m_s2 - F_HOVER
    return out


def within_sampling_error(measured: NDArray[np.float64], expected: NDArray[np.float64], n: int) -> bool:
    """Whether sample stds of ``n`` Gaussian samples are within 4 of their standard errors of ``expected``."""
    return bool(np.all(np.abs(measured / expected - 1.0) < 4.0 / math.sqrt(2.0 * n)))


@pytest.mark.parametrize("thrust_per_weight", [0.0, 1.0])
def test_that_per_axis_noise_matches_the_px4_sih_preset_within_sampling_error(
    thrust_per_weight: float,
) -> None:
    """At hover (one weight of thrust) SIH's armed vibration on each axis; with the motors stopped its
    quiet disarmed level, the same on every axis."""
    params = without_bias(imu_preset(ImuPreset.PX4_SIH))
    e = errors(params, thrust_per_weight)
    gyro_std, accel_std = params.std_per_sample(thrust_per_weight)
    assert within_sampling_error(e[:, :3].std(axis=0), gyro_std, N_SAMPLES)
    assert within_sampling_error(e[:, 3:].std(axis=0), accel_std, N_SAMPLES)
    if thrust_per_weight > 0.0:  # y is SIH's noisiest axis, three times x
        assert accel_std[1] > 3.0 * accel_std[0]
    else:
        assert np.ptp(accel_std) == 0.0 and np.ptp(gyro_std) == 0.0


def test_that_the_preset_has_the_noise_density_real_sih_sent() -> None:
    """The preset, at its own rate, has the noise density of the recorded HIGHRES_IMU of the real SIH
    (std of first differences / √2, blind to the slow motion of hovering) within sampling error."""
    params = imu_preset(ImuPreset.PX4_SIH)
    for phase, thrust in (("rest", 0.0), ("hover", 1.0)):
        t_s, gyro, accel = px4_sih.highres_imu(phase)
        rate_hz = 1.0 / float(np.median(np.diff(t_s)))
        gyro_std, accel_std = params.std_per_sample(thrust)
        for measured, preset in ((gyro, gyro_std), (accel, accel_std)):
            sigma = np.diff(measured, axis=0).std(axis=0) / math.sqrt(2.0)
            density_measured = sigma / math.sqrt(rate_hz)
            density_preset = preset / math.sqrt(params.rate_hz)
            # first differences of n samples: about 1.2× the standard error of a plain std
            assert within_sampling_error(density_measured, density_preset, len(measured) // 2), phase


def test_that_the_default_imu_stays_the_quiet_mems_imu() -> None:
    """No vibration whatever the thrust, no offset: the samples of the IMU every flight flew so far."""
    params = ImuParams()
    assert not params.vibrates and params.accel_offset_frd_m_s2 == (0.0, 0.0, 0.0)
    assert imu_preset(ImuPreset.QUIET_MEMS) == params
    np.testing.assert_array_equal(errors(params, 1.0, n=500), errors(params, 0.0, n=500))
    gyro_std, accel_std = params.std_per_sample(1.0)
    assert np.all(accel_std < 0.01) and np.all(gyro_std < 0.001)  # the datasheet's white noise only


def test_that_vibration_leaves_the_imu_own_noise_and_bias_as_they_were() -> None:
    """A vibrating IMU with the motors stopped draws the very samples of the same IMU without vibration
    (the vibration has a random stream of its own)."""
    quiet = ImuParams()
    shaking = replace(quiet, vibration_accel_std_frd_m_s2=(1.0, 1.0, 1.0))
    np.testing.assert_array_equal(errors(quiet, 0.0, n=500), errors(shaking, 0.0, n=500))


def test_that_vibration_rises_with_thrust_as_its_exponent_says() -> None:
    """Exponent 1: the vibration's std is proportional to the thrust; none with the motors stopped."""
    vib = (0.4, 1.2, 0.8)
    params = without_bias(
        replace(
            ImuParams(),
            vibration_accel_std_frd_m_s2=vib,
            vibration_exponent=1.0,
            accel_noise_density_m_s2_rt_hz=0.0,
        )
    )
    for thrust in (0.5, 1.0, 1.5):
        std = errors(params, thrust)[:, 3:].std(axis=0)
        assert within_sampling_error(std, thrust * np.array(vib), N_SAMPLES)
    assert np.all(errors(params, 0.0, n=100)[:, 3:] == 0.0)


def test_that_the_residual_offset_is_in_every_sample() -> None:
    """The mean error is the offset, within 4 standard errors of the mean."""
    params = imu_preset(ImuPreset.PX4_SIH)
    e = errors(params, 1.0)
    gyro_std, accel_std = params.std_per_sample(1.0)
    bound = 4.0 / math.sqrt(N_SAMPLES)
    assert np.all(np.abs(e[:, 3:].mean(axis=0) - params.accel_offset_frd_m_s2) < bound * accel_std + 0.01)
    assert np.all(np.abs(e[:, :3].mean(axis=0) - params.gyro_offset_frd_rad_s) < bound * gyro_std + 0.002)


def test_that_the_preset_offset_is_the_residual_measured_on_sih() -> None:
    assert imu_preset(ImuPreset.PX4_SIH).accel_offset_frd_m_s2 == pytest.approx(
        px4_sih.HOVER_ACCEL_RESIDUAL_FRD_M_S2, abs=0.005
    )


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("vibration_accel_std_frd_m_s2", (0.0, -0.1, 0.0)),
        ("vibration_gyro_std_frd_rad_s", (math.nan, 0.0, 0.0)),
        ("accel_offset_frd_m_s2", (0.0, 0.0, math.inf)),
        ("vibration_exponent", -1.0),
    ],
)
def test_that_bad_vibration_and_offset_fields_are_rejected_by_name(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=f"ImuParams.{field} must be finite"):
        ImuParams(**{field: value})  # type: ignore[arg-type]


def test_that_the_autopilot_attitude_is_off_the_truth_by_its_error() -> None:
    """R_est = R_err · R_true: the reported attitude differs from the truth by exactly the error, in NED."""
    error = (math.radians(-0.8), math.radians(-0.9), math.radians(12.4))
    q_true = euler_to_quat(0.1, -0.05, 1.0)
    for params, expected in (
        (AttitudeParams(error_rpy_rad=error), error),
        (AttitudeParams(), (0.0, 0.0, 0.0)),
    ):
        att = AutopilotAttitude(params)
        truth = replace(truth_at(0.0), q_body_to_ned=q_true)
        att.push(truth)
        [(_, q_est)] = att.ready(1.0)
        R_err = quat_to_rotation(q_est) @ quat_to_rotation(q_true).T
        assert rotation_to_euler(R_err) == pytest.approx(expected, abs=1e-9)
