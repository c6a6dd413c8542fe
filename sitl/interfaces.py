"""The seams between the SITL's parts: truth, and what the emulated autopilot asks its inner loop.

The MAVLink side (``sitl.px4``, ``sitl.ardupilot``) turns messages into a ``ControlDemand``; the
flight controller (``sitl.flight_controller``) tracks it on the vehicle (``sitl.vehicle``). Neither
knows about the other.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class TruthState:
    """The vehicle's true state at ``t_s`` (NED position from the world origin)."""

    t_s: float
    p_ned_m: NDArray[np.float64]
    v_ned_m_s: NDArray[np.float64]
    q_body_to_ned: NDArray[np.float64]  # (w, x, y, z)
    omega_frd_rad_s: NDArray[np.float64]
    specific_force_frd_m_s2: NDArray[np.float64]  # what a perfect accelerometer reads


class DemandKind(enum.Enum):
    """What the inner loop is asked to do."""

    MOTORS_OFF = "motors_off"  # disarmed: no thrust
    ATTITUDE_THROTTLE = "attitude_throttle"  # track q, normalized throttle 0..1
    ATTITUDE_CLIMB_RATE = "attitude_climb_rate"  # track q, climb rate (m/s, up positive)
    LEVEL_HOLD = "level_hold"  # level, hold the heading in yaw_rad, climb rate 0
    LAND = "land"  # level, descend at climb_rate_m_s (negative) until on the ground


@dataclass(frozen=True)
class ControlDemand:
    """One demand to the inner loop; fields unused by ``kind`` keep their defaults."""

    kind: DemandKind
    q_body_to_ned: NDArray[np.float64] = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    throttle: float = 0.0
    climb_rate_m_s: float = 0.0
    yaw_rad: float = 0.0
