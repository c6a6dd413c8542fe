"""What the autopilot's attitude error (issue 19, finding 4: PX4 SIH's is 6° in yaw, 0.8° in roll)
does to the core.

The core derotates and integrates with its own estimator's attitude (from the IMU), not the
autopilot's: the autopilot's attitude enters only as the heading the core is built at (its NED
frame's yaw and the forward direction). The autopilot flies each setpoint in its own, equally
rotated frame, so a heading that is off the truth turns the whole problem about the vertical: the
setpoint in the core's frame turns with it and the vehicle does in the body what it would have done.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.geometry import quat_to_rotation, rotvec_to_rotation
from companion.pipeline import Pipeline, PipelineConfig
from tests.companion.test_pipeline import config, flight_inputs

YAW_ERROR_RAD = math.radians(6.0)  # PX4 SIH's heading against the truth


def _fly(yaw_rad: float) -> list:
    base = config()
    cfg = PipelineConfig(base.cameras, base.apertures, base.law, base.thrust_model, yaw_rad=yaw_rad)
    p = Pipeline(cfg, [math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    # the same body-frame inputs for both: the same vehicle, told two headings
    return [p.step(i, at_rest=i.t_s < 0.0) for i in flight_inputs(12)]


def test_that_a_heading_off_the_truth_turns_the_setpoint_about_the_vertical_and_nothing_else() -> None:
    told_true, told_off = _fly(0.0), _fly(YAW_ERROR_RAD)
    a, b = told_true[-1], told_off[-1]
    assert a.setpoint is not None and b.setpoint is not None
    Rz = rotvec_to_rotation([0.0, 0.0, YAW_ERROR_RAD])
    R_a = quat_to_rotation(a.setpoint.q_body_to_ned)
    R_b = quat_to_rotation(b.setpoint.q_body_to_ned)
    # the commanded attitude relative to the heading is the same: in the body, the same tilt
    turned_back = Rz.T @ R_b
    angle = math.degrees(math.acos(min(1.0, (np.trace(R_a.T @ turned_back) - 1.0) / 2.0)))
    assert angle < 0.05
    assert b.setpoint.thrust_norm == pytest.approx(a.setpoint.thrust_norm, abs=1e-4)
    # the flow and the estimate turn with the frame; the pseudo-distance does not move
    v_a, v_b = np.array(a.telemetry.v_ned_m_s), np.array(b.telemetry.v_ned_m_s)
    np.testing.assert_allclose(Rz.T @ v_b, v_a, atol=1e-6)
    w_a = np.array(a.telemetry.apertures[0].w_ned_1_s)
    w_b = np.array(b.telemetry.apertures[0].w_ned_1_s)
    np.testing.assert_allclose(Rz.T @ w_b, w_a, atol=2e-3)  # 1 % of ω* = 0.2 1/s
    assert float(np.linalg.norm(w_a)) > 0.15  # the forward flow ω* = v/d = 0.2 1/s, seen
