"""The EKF on an IMU as noisy as PX4 SIH's armed one: its noise measured, the drag update accepted.

The flight: steady and level-ish at a constant NED velocity, so that truth is exact — the tilt
(pitch −1.7°) balances the rotor drag (0.39 1/s) at 0.75 m/s, the accelerometer reads the specific
force ``−g Rᵀ e3`` (its x/y the drag ``−k V``) plus noise, the gyro zero plus noise. The noise is
SIH's armed figures per sample (0.5 / 1.7 / 1.4 m/s², x/y/z) at SIH's 250 Hz loop: 70 % of each
axis's variance white, 30 % a vibration tone (83, 97, 71 Hz: rotor harmonics aliased); the gyro
0.01 rad/s per sample. The autopilot's attitude (exact) and the barometer arrive at 50 Hz.

The bound on the velocity error, from the noise: for one horizontal axis the filter is
``v̇ = w`` (``w``: the unmodelled horizontal accelerations it assumes, ``q`` = 0.05² m²/s³) observed
through ``f = −k v + n`` (``n``: ``σ`` per sample at ``fs``, a density ``r = σ²/fs``), whose steady
state sigma is ``√(√(q r)/k)``: 0.064 m/s on x, 0.12 m/s on y. The attitude only adds information,
so the filter's own sigma and its error must both stay within that.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pytest
from numpy.typing import NDArray

from companion.estimation import Ekf, EkfConfig, EkfState, ImuNoiseMode
from companion.estimation.state_history import quat_to_matrix
from companion.geometry import GRAVITY_M_S2, euler_to_quat
from companion.measurements import BaroSample, ImuSample

RATE_HZ = 250.0
SIH_ACCEL_STD_M_S2 = np.array([0.5, 1.7, 1.4])
QUIET_ACCEL_STD_M_S2 = np.full(3, EkfConfig().accel_noise_density_m_s2_rt_hz * math.sqrt(200.0))
GYRO_STD_RAD_S = 0.01
QUIET_GYRO_STD_RAD_S = EkfConfig().gyro_noise_density_rad_s_rt_hz * math.sqrt(200.0)
TONE_SHARE = 0.3
TONE_HZ = np.array([83.0, 97.0, 71.0])
PITCH_RAD = -0.03
K_1_S = EkfConfig().rotor_drag_1_s
NO_BIAS = np.zeros(3)
DEFAULT = EkfConfig()

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Steady:
    """A steady flight's attitude, specific force and NED velocity."""

    q: Array
    f_frd_m_s2: Array
    v_ned_m_s: Array


def steady(roll_rad: float = 0.0, pitch_rad: float = PITCH_RAD) -> Steady:
    """The constant velocity the tilt holds against the drag: ``R a_b + g e3 = 0`` with
    ``a_b = (−k V_x, −k V_y, f_z)``, level (``v_d = 0``)."""
    q = np.array(euler_to_quat(roll_rad, pitch_rad, 0.0))
    R = np.array(quat_to_matrix((float(q[0]), float(q[1]), float(q[2]), float(q[3]))))
    down_body = R.T @ np.array([0.0, 0.0, 1.0])
    f = -GRAVITY_M_S2 * down_body
    V = np.zeros(3)
    V[:2] = GRAVITY_M_S2 * down_body[:2] / K_1_S
    V[2] = -(R[2, 0] * V[0] + R[2, 1] * V[1]) / R[2, 2]
    return Steady(q, f, R @ V)


@dataclass(frozen=True)
class Flown:
    """The filter after the flight, and its velocity error and state once a second."""

    ekf: Ekf
    t_s: Array
    v_err_ned_m_s: Array  # after every sample
    states: list[EkfState]  # once a second


def fly(
    config: EkfConfig,
    seconds: float,
    accel_std: Array = SIH_ACCEL_STD_M_S2,
    seed: int = 0,
    accel_bias_frd_m_s2: Array = NO_BIAS,
    bias_from_s: float = 0.0,
    autopilot_attitude: bool = True,
    v0_ned_m_s: Array | None = None,
    flight: Steady | None = None,
    gyro_std_rad_s: float = GYRO_STD_RAD_S,
) -> Flown:
    """Fly the steady flight, the EKF started in the air on the true attitude and velocity."""
    rng = np.random.default_rng(seed)
    s = steady() if flight is None else flight
    config = dataclasses.replace(config, fuse_autopilot_attitude=autopilot_attitude)
    v0 = s.v_ned_m_s if v0_ned_m_s is None else v0_ned_m_s
    ekf = Ekf(config, 0.0, s.q, v0_ned_m_s=v0, down0_m=-2.0)
    white = accel_std * math.sqrt(1.0 - TONE_SHARE)
    tone = accel_std * math.sqrt(2.0 * TONE_SHARE)
    phase = rng.uniform(0.0, 2.0 * math.pi, 3)
    n = round(seconds * RATE_HZ)
    t = np.arange(1, n + 1) / RATE_HZ
    err = np.zeros((n, 3))
    states = []
    for i in range(n):
        bias = accel_bias_frd_m_s2 if t[i] >= bias_from_s else NO_BIAS
        vibration = white * rng.normal(size=3) + tone * np.sin(2 * math.pi * TONE_HZ * t[i] + phase)
        accel = s.f_frd_m_s2 + bias + vibration
        ekf.step_imu(ImuSample(float(t[i]), rng.normal(0.0, gyro_std_rad_s, 3), accel))
        if (i + 1) % 5 == 0:
            ekf.update_baro(BaroSample(float(t[i]), 101325.0 - 12.0 * 2.0 + rng.normal(0.0, 1.2), 15.0))
            if autopilot_attitude:
                ekf.update_autopilot_attitude(float(t[i]), s.q)
        state = ekf.state()
        err[i] = state.v_ned_m_s - s.v_ned_m_s
        if (i + 1) % round(RATE_HZ) == 0:
            states.append(state)
    return Flown(ekf, t, err, states)


def steady_state_velocity_std_m_s(accel_std_m_s2: float, config: EkfConfig = DEFAULT) -> float:
    """``√(√(q r)/k)`` of the module docstring."""
    q = config.horizontal_accel_noise_m_s2_rt_hz**2
    r = accel_std_m_s2**2 / RATE_HZ
    return math.sqrt(math.sqrt(q * r) / config.rotor_drag_1_s)


@pytest.fixture(scope="module")
def sih() -> Flown:
    return fly(EkfConfig(), 30.0)


def test_that_with_sih_level_noise_the_drag_update_passes_its_gate_as_often_as_the_gate_implies(
    sih: Flown,
) -> None:
    """The gate (5 sigma, two degrees of freedom) rejects 5.7e-7 of consistent innovations; with the
    noise measured to within 10 % (d² read at most 1.21× too large) still under 1e-5: of 7,500
    samples, none. The first samples, before the noise is measured, may be rejected: a few."""
    counts = sih.ekf.counters.accel
    assert counts.accepted + counts.gated == len(sih.t_s)
    assert counts.gated <= 3
    assert sih.ekf.counters.gate_overrides == 0


def test_that_believing_the_datasheet_rejects_nearly_every_drag_update() -> None:
    """The finding, with the noise fixed at the ICM-42688-P's: the filter and its gate against SIH."""
    flown = fly(EkfConfig(imu_noise=ImuNoiseMode.FIXED), 10.0)
    counts = flown.ekf.counters.accel
    assert counts.gated > 0.9 * len(flown.t_s)


def test_that_the_filter_uses_the_noise_it_measured_per_axis(sih: Flown) -> None:
    """The tone reads high by second differences (×1.48 of its variance at 83 Hz, ≈ ×1.14 of the
    axis's): the filter's figure is between the truth and 20 % above it, per axis, and it is the one
    measured (refreshed every 16 samples: within the 2 % the estimate moves in 64 ms)."""
    used = sih.ekf.state().accel_noise_std_frd_m_s2
    assert ((used >= 0.97 * SIH_ACCEL_STD_M_S2) & (used <= 1.2 * SIH_ACCEL_STD_M_S2)).all(), used
    measured = sih.ekf.imu_noise
    assert measured is not None and measured.samples == len(sih.t_s) - 2  # second differences
    np.testing.assert_allclose(used, measured.accel_std_frd_m_s2, rtol=0.02)


def test_that_the_velocity_error_stays_within_the_bound_the_noise_sets(sih: Flown) -> None:
    """After the first 5 s: each horizontal axis's RMS error below the steady-state sigma of the
    module docstring, its worst below three of them, and the filter's own sigma below it too (and
    not below the error it makes: the filter is not sure of what it does not know)."""
    late = sih.t_s >= 5.0
    for axis in (0, 1):
        bound = steady_state_velocity_std_m_s(float(SIH_ACCEL_STD_M_S2[axis]))
        err = sih.v_err_ned_m_s[late, axis]
        rms = float(np.sqrt(np.mean(err**2)))
        assert rms <= bound, (axis, rms, bound)
        assert float(np.max(np.abs(err))) <= 3.0 * bound
        sigma = float(sih.ekf.state().v_std_ned_m_s[axis])
        assert rms <= sigma <= bound, (axis, rms, sigma, bound)


def test_that_a_noise_beyond_the_ceiling_is_not_believed() -> None:
    """Beyond ``max_accel_noise_std_m_s2`` it is not noise but a broken sensor: the filter takes the
    ceiling, and its gate sees the rest."""
    flown = fly(EkfConfig(), 3.0, accel_std=np.full(3, 20.0))
    assert (flown.ekf.state().accel_noise_std_frd_m_s2 == EkfConfig().max_accel_noise_std_m_s2).all()


def test_that_a_quiet_imu_leaves_the_filter_at_its_configured_noise() -> None:
    """The datasheet's noise is the floor: measuring it changes nothing but the sampling scatter of
    the estimate above it (a few percent of the accelerometer's share of R, itself a fifth of R),
    and the velocity follows the fixed-noise filter's to within 2 mm/s (a fifteenth of the 0.03 m/s
    that issue 19's 10 % on the distance allows at v* = 0.3 m/s)."""
    quiet = {"accel_std": QUIET_ACCEL_STD_M_S2, "gyro_std_rad_s": QUIET_GYRO_STD_RAD_S}
    estimated = fly(EkfConfig(), 10.0, **quiet)  # type: ignore[arg-type]
    fixed = fly(EkfConfig(imu_noise=ImuNoiseMode.FIXED), 10.0, **quiet)  # type: ignore[arg-type]
    used = estimated.ekf.state().accel_noise_std_frd_m_s2
    assert ((used >= QUIET_ACCEL_STD_M_S2) & (used <= 1.1 * QUIET_ACCEL_STD_M_S2)).all(), used
    assert (fixed.ekf.state().accel_noise_std_frd_m_s2 == QUIET_ACCEL_STD_M_S2).all()
    assert float(np.max(np.abs(estimated.v_err_ned_m_s - fixed.v_err_ned_m_s))) <= 2e-3
    assert estimated.ekf.counters.accel.gated == fixed.ekf.counters.accel.gated == 0
