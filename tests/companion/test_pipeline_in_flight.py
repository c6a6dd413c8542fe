"""A core started in the air: its estimator starts from what the autopilot said, not from rest.

The IMU reads what a vehicle cruising north at 0.44 m/s, pitched to hold that speed against the
rotor drag, reads: ``f_x = −k V_x`` (the EKF's drag, 0.39 1/s) and the thrust on z; the
accelerometer sees no gravity to level from.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.estimation import EkfConfig
from companion.geometry import GRAVITY_M_S2, euler_to_quat, quat_to_rotation
from companion.measurements import ImuSample
from companion.pipeline import InFlightStart, Pipeline, PipelineInputs
from tests.companion.test_pipeline import config

SPEED_M_S = 0.44
K_1_S = EkfConfig().rotor_drag_1_s
PITCH_RAD = -math.atan(K_1_S * SPEED_M_S / GRAVITY_M_S2)  # nose down, the drag balanced
Q_CRUISE = euler_to_quat(0.0, PITCH_RAD, 0.0)


def cruise_imu(t0_s: float, n: int = 40) -> list[ImuSample]:
    """``n`` samples at 200 Hz of the steady cruise: the specific force is ``−g`` rotated into the body."""
    f_body = quat_to_rotation(Q_CRUISE).T @ np.array([0.0, 0.0, -GRAVITY_M_S2])
    return [ImuSample(t0_s + k / 200.0, np.zeros(3), f_body) for k in range(n)]


def velocity_after(start: InFlightStart | None) -> np.ndarray:
    p = Pipeline(config(), [1.0, 0.0, 0.0], start)
    p.step(PipelineInputs(0.2, imu=cruise_imu(0.0)))
    assert p.ekf is not None
    return np.asarray(p.ekf.state().v_ned_m_s)


def test_that_a_core_started_in_the_air_reads_the_autopilots_velocity_at_once() -> None:
    q = tuple(float(c) for c in Q_CRUISE)
    v = velocity_after(InFlightStart((q[0], q[1], q[2], q[3]), (SPEED_M_S, 0.0, 0.0)))
    np.testing.assert_allclose(v, [SPEED_M_S, 0.0, 0.0], atol=0.02)


def test_that_a_core_started_as_on_the_ground_is_off_by_most_of_the_speed() -> None:
    """Levelled and at zero velocity, the drag pulls it in only over seconds (``1/k``)."""
    v = velocity_after(None)
    assert float(np.linalg.norm(v[:2])) < 0.3 * SPEED_M_S


def test_that_without_the_autopilots_velocity_it_starts_at_zero_knowing_it_does_not_know() -> None:
    q = tuple(float(c) for c in Q_CRUISE)
    p = Pipeline(config(), [1.0, 0.0, 0.0], InFlightStart((q[0], q[1], q[2], q[3]), None))
    p.step(PipelineInputs(0.0, imu=cruise_imu(0.0, 1)))
    assert p.ekf is not None
    s = p.ekf.state()
    assert float(np.linalg.norm(s.v_ned_m_s)) == 0.0
    assert s.v_std_ned_m_s[0] == pytest.approx(EkfConfig().recovery_velocity_std_m_s)
