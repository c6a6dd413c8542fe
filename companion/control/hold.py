"""The guard's open-loop setpoints: a level hover, and a level steady climb (no estimate used)."""

from __future__ import annotations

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
