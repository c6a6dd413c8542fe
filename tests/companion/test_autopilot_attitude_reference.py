"""The autopilot's attitude in the estimator (issue 19, finding 4): its tilt error ε, fused, biases
the drag velocity by g·sin ε / k; its heading alone does not.

Physics: hovering still and level, the accelerometer reads −g along body z and nothing across
(no velocity, no drag). An estimator held to a tilt ε off that predicts a horizontal acceleration
g·sin ε that the drag measurement f_xy = −k V + b_a contradicts; in straight flight a tilt error
and an accelerometer bias look alike, so the filter settles with the bias taking the difference
and the velocity off by up to g·sin ε / k. PX4's EKF2 over SIH was 2.2° off in roll in flight.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.assemble import ekf_config
from companion.config import AttitudeReference, GuardSection, VehicleConfig
from companion.estimation import Ekf
from companion.geometry import GRAVITY_M_S2, euler_to_quat
from companion.measurements import ImuSample

K_1_S = 1.0  # SIH's drag, SIH_KDV / SIH_MASS
TILT_ERROR_RAD = math.radians(2.2)  # PX4's roll against SIH's truth, in flight
VEHICLE = VehicleConfig(mass_kg=1.0, hover_throttle=0.5, rotor_drag_1_s=K_1_S, vertical_drag_1_s=K_1_S)


def _hover_lateral_velocity(reference: AttitudeReference, seconds: float = 40.0) -> float:
    """The estimator's lateral velocity after ``seconds`` of a still, level hover, told by the
    autopilot that it is rolled by TILT_ERROR_RAD (50 Hz), started on the truth (level)."""
    rng = np.random.default_rng(4)
    ekf = Ekf(ekf_config(VEHICLE, GuardSection(), None, reference), 0.0, euler_to_quat(0.0, 0.0, 0.0))
    q_autopilot = euler_to_quat(TILT_ERROR_RAD, 0.0, 0.0)
    for k in range(1, round(seconds * 200) + 1):
        t = k / 200
        accel = np.array([0.0, 0.0, -GRAVITY_M_S2]) + rng.normal(0.0, 0.05, 3)
        ekf.step_imu(ImuSample(t, rng.normal(0.0, 1e-3, 3), accel))
        if k % 4 == 0:
            ekf.update_autopilot_attitude(t, q_autopilot)
    return float(ekf.state().v_ned_m_s[1])


def test_that_the_autopilots_tilt_error_fused_biases_the_drag_velocity_by_g_sin_eps_over_k() -> None:
    v = _hover_lateral_velocity(AttitudeReference.TILT_AND_HEADING)
    bias = GRAVITY_M_S2 * math.sin(TILT_ERROR_RAD) / K_1_S  # 0.38 m/s
    assert abs(v) > 0.5 * bias  # the hover is still: all of it is the autopilot's error


def test_that_the_autopilots_heading_alone_leaves_the_hover_still() -> None:
    v = _hover_lateral_velocity(AttitudeReference.HEADING)
    assert v == pytest.approx(0.0, abs=0.05)  # a tenth of g·sin ε / k


def test_that_started_in_the_air_on_the_heading_alone_the_tilt_starts_as_sure_as_on_the_ground() -> None:
    """The in-air start takes the autopilot's attitude with the sigmas it is fused with: a tilt
    fused loosely (90°) must not start 90° unsure, which let the filter run off to 98 m/s in 5 s."""
    cfg = ekf_config(VEHICLE, GuardSection(), None, AttitudeReference.HEADING)
    ekf = Ekf.seeded_in_flight(cfg, 0.0, euler_to_quat(TILT_ERROR_RAD, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert max(ekf.state().attitude_std_rad[:2]) <= cfg.initial_tilt_std_rad + 1e-12
    rng = np.random.default_rng(5)
    for k in range(1, 10 * 200 + 1):
        accel = np.array([0.0, 0.0, -GRAVITY_M_S2]) + rng.normal(0.0, 0.5, 3)  # SIH-like noise
        ekf.step_imu(ImuSample(k / 200, rng.normal(0.0, 0.02, 3), accel))
    assert float(np.linalg.norm(ekf.state().v_ned_m_s)) < 0.3
