"""The guard's open-loop setpoints: a level hover, and the hold or climb that first brakes into it."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from companion.control.setpoint import AttitudeSetpoint, ThrustModel, thrust_vector_to_setpoint
from companion.geometry import E3, GRAVITY_M_S2

DEFAULT_VERTICAL_DRAG_1_S = 0.5  # used when the vehicle model has no vertical drag
BRAKE_DECEL_M_S2 = 2.0  # 11.5° of tilt: a firm stop well inside any tilt limit
BRAKE_SETTLE_S = 0.1  # level this long after braking before a hand-back, so the last setpoint is level


def level_setpoint(thrust_model: ThrustModel, yaw_rad: float, up_accel_m_s2: float = 0.0) -> AttitudeSetpoint:
    """Level at ``yaw_rad`` with the thrust of hover plus ``up_accel_m_s2``."""
    m = thrust_model.mass_kg
    return thrust_vector_to_setpoint(m * (GRAVITY_M_S2 + up_accel_m_s2) * E3, yaw_rad, thrust_model)


def braking_time_s(v_ned_m_s: Sequence[float] | None, decel_m_s2: float = BRAKE_DECEL_M_S2) -> float:
    """How long braking ``v_ned_m_s`` (all three axes) takes at ``decel_m_s2`` (0 without one)."""
    if v_ned_m_s is None:
        return 0.0
    return math.hypot(float(v_ned_m_s[0]), float(v_ned_m_s[1]), float(v_ned_m_s[2])) / decel_m_s2


def episode_setpoint(
    thrust_model: ThrustModel,
    yaw_rad: float,
    v_ned_at_start_m_s: Sequence[float] | None,
    held_for_s: float,
    climb_rate_m_s: float = 0.0,
    vertical_drag_1_s: float = 0.0,
    decel_m_s2: float = BRAKE_DECEL_M_S2,
) -> AttitudeSetpoint:
    """A hold (``climb_rate_m_s`` 0) or a climb, ``held_for_s`` into it: the velocity it began with is
    first brought to its target (nought, or the climb rate up) at ``decel_m_s2``, then it flies level.

    Open loop on purpose: the velocity is the last trusted estimate, taken when the episode began,
    and the change lasts the time it takes at ``decel_m_s2``, so no estimate is needed after (the
    estimate may be what went wrong); the autopilot's attitude loop flies the tilt. A hold that only
    levelled would coast on at the speed it had, 1 m and more toward what is ahead, and sink on at
    the rate it had: at hover thrust only the vertical drag (~0.4 1/s) slows a descent, so 1.3 m/s
    down was still 1 m/s down 0.6 s later (the fault matrix's corner, into the floor). A climb that
    only added the thrust of its steady rate (2.5 % at 0.5 m/s) reached half of it in 2 s. The climb's
    thrust against the vertical drag at its rate (``DEFAULT_VERTICAL_DRAG_1_S`` when the vehicle
    model has none) is added throughout.
    """
    up_drag = (vertical_drag_1_s or DEFAULT_VERTICAL_DRAG_1_S) * climb_rate_m_s
    v0 = (0.0, 0.0, 0.0) if v_ned_at_start_m_s is None else tuple(float(x) for x in v_ned_at_start_m_s[:3])
    dv = (-v0[0], -v0[1], -climb_rate_m_s - v0[2])  # to the target, NED (a climb's is up: −z)
    change = math.hypot(*dv)
    if change > 0.0 and held_for_s < change / decel_m_s2:
        ax, ay, az = (decel_m_s2 * x / change for x in dv)
    else:
        ax = ay = az = 0.0
    m = thrust_model.mass_kg
    # u = m (g e3 − a), with the climb's drag taken on top
    u = np.array([-m * ax, -m * ay, m * (GRAVITY_M_S2 + up_drag - az)])
    return thrust_vector_to_setpoint(u, yaw_rad, thrust_model)
