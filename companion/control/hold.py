"""The guard's open-loop setpoints: a level hover, a level steady climb, and the brake that starts a hold."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from companion.control.setpoint import AttitudeSetpoint, ThrustModel, thrust_vector_to_setpoint
from companion.geometry import E3, GRAVITY_M_S2

DEFAULT_VERTICAL_DRAG_1_S = 0.5  # used when the vehicle model has no vertical drag


def level_setpoint(thrust_model: ThrustModel, yaw_rad: float, up_accel_m_s2: float = 0.0) -> AttitudeSetpoint:
    """Level at ``yaw_rad`` with the thrust of hover plus ``up_accel_m_s2``."""
    m = thrust_model.mass_kg
    return thrust_vector_to_setpoint(m * (GRAVITY_M_S2 + up_accel_m_s2) * E3, yaw_rad, thrust_model)


def climb_setpoint(
    thrust_model: ThrustModel, yaw_rad: float, climb_rate_m_s: float, vertical_drag_1_s: float
) -> AttitudeSetpoint:
    """Level with the thrust of a steady climb at ``climb_rate_m_s`` against the vertical drag.

    Open loop (the estimate may be what went wrong): the extra acceleration the vehicle model's
    vertical drag takes at that rate (``DEFAULT_VERTICAL_DRAG_1_S`` when the model has none).
    """
    drag_1_s = vertical_drag_1_s or DEFAULT_VERTICAL_DRAG_1_S
    return level_setpoint(thrust_model, yaw_rad, drag_1_s * climb_rate_m_s)


BRAKE_DECEL_M_S2 = 2.0  # 11.5° of tilt: a firm stop well inside any tilt limit
BRAKE_SETTLE_S = 0.1  # level this long after braking before a hand-back, so the last setpoint is level


def braking_time_s(v_ned_m_s: Sequence[float] | None, decel_m_s2: float = BRAKE_DECEL_M_S2) -> float:
    """How long braking the horizontal part of ``v_ned_m_s`` takes at ``decel_m_s2`` (0 without one)."""
    if v_ned_m_s is None:
        return 0.0
    return math.hypot(float(v_ned_m_s[0]), float(v_ned_m_s[1])) / decel_m_s2


def braking_setpoint(
    thrust_model: ThrustModel,
    yaw_rad: float,
    v_ned_at_start_m_s: Sequence[float] | None,
    held_for_s: float,
    up_accel_m_s2: float = 0.0,
    decel_m_s2: float = BRAKE_DECEL_M_S2,
) -> AttitudeSetpoint | None:
    """The hold's setpoint while it still brakes the velocity it began with; None once braked (level).

    Open loop on purpose: the velocity is the last trusted estimate, taken when the hold began,
    and the braking lasts the time it takes at ``decel_m_s2``, so no estimate is needed after
    (the estimate may be what went wrong); the autopilot's attitude loop flies the tilt. A hold
    that only levelled would coast on at the speed it had, 1 m and more toward what is ahead.
    """
    if not held_for_s < braking_time_s(v_ned_at_start_m_s, decel_m_s2):
        return None
    assert v_ned_at_start_m_s is not None
    vx, vy = float(v_ned_at_start_m_s[0]), float(v_ned_at_start_m_s[1])
    speed = math.hypot(vx, vy)
    m = thrust_model.mass_kg
    # u = m (g e3 − a): a horizontal deceleration against the velocity, and the hover (or climb)
    u = np.array(
        [m * decel_m_s2 * vx / speed, m * decel_m_s2 * vy / speed, m * (GRAVITY_M_S2 + up_accel_m_s2)]
    )
    return thrust_vector_to_setpoint(u, yaw_rad, thrust_model)
