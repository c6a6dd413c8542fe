"""Thrust vector ``u`` → attitude quaternion and normalized thrust for the autopilot.

``u = T R e3`` (N, NED) points down at hover; the desired body z axis is ``u/‖u‖`` and the thrust
magnitude ``T = ‖u‖``. Limits saturate with vertical priority: the vertical component is kept
(within the thrust limits) and the horizontal one is shortened to fit the tilt and thrust limits,
so a saturated command still holds altitude first and never flips its direction.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from companion.geometry import (
    GRAVITY_M_S2,
    Float3,
    Float4,
    Quat,
    Vec3,
    cross3f,
    float3,
    norm3f,
    quat_from_axes,
    quat_to_rotation,
    unit3f,
)


class ThrustCurve(enum.Enum):
    """How normalized throttle maps to thrust."""

    LINEAR = "linear"  # T = m g · throttle / hover_throttle
    QUADRATIC = "quadratic"  # T = m g · (throttle / hover_throttle)²


@dataclass(frozen=True)
class ThrustModel:
    """The vehicle's thrust model and the limits the setpoint must respect.

    ``autopilot_tilt_compensation``: the autopilot divides throttle by cos(tilt) itself (ArduPilot
    with ATC_ANGLE_BOOST on, its default), so the setpoint sends ``T cos(tilt)``'s throttle.
    """

    mass_kg: float
    hover_throttle: float
    curve: ThrustCurve = ThrustCurve.LINEAR
    throttle_min: float = 0.05
    throttle_max: float = 0.9
    tilt_max_rad: float = math.radians(35.0)
    autopilot_tilt_compensation: bool = False

    def __post_init__(self) -> None:
        if not self.mass_kg > 0.0:
            raise ValueError(f"mass must be positive, got {self.mass_kg}")
        if not 0.0 < self.hover_throttle < 1.0:
            raise ValueError(f"hover throttle must be in (0, 1), got {self.hover_throttle}")
        if not 0.0 <= self.throttle_min < self.hover_throttle < self.throttle_max <= 1.0:
            raise ValueError("need 0 ≤ throttle_min < hover_throttle < throttle_max ≤ 1")
        if not 0.0 < self.tilt_max_rad < math.pi / 2:
            raise ValueError(f"tilt limit must be in (0°, 90°), got {math.degrees(self.tilt_max_rad)}°")

    @property
    def hover_thrust_n(self) -> float:
        """Thrust that holds the vehicle's weight."""
        return self.mass_kg * GRAVITY_M_S2

    def thrust_n(self, throttle: float) -> float:
        """Thrust produced by a normalized throttle."""
        ratio = throttle / self.hover_throttle
        return self.hover_thrust_n * (ratio if self.curve is ThrustCurve.LINEAR else ratio * ratio)

    def throttle(self, thrust_n: float) -> float:
        """Normalized throttle that produces ``thrust_n``."""
        ratio = max(thrust_n, 0.0) / self.hover_thrust_n
        return self.hover_throttle * (ratio if self.curve is ThrustCurve.LINEAR else math.sqrt(ratio))


@dataclass(frozen=True)
class AttitudeSetpoint:
    """What is sent to the autopilot: attitude (body → NED), normalized thrust, and how it was limited."""

    q_body_to_ned: Quat
    thrust_norm: float
    tilt_limited: bool
    thrust_limited: bool

    @property
    def saturated(self) -> bool:
        """Whether any limit changed the commanded thrust vector."""
        return self.tilt_limited or self.thrust_limited


def _limit_thrust(u: Float3, model: ThrustModel) -> tuple[Float3, bool, bool]:
    """``u`` saturated with vertical priority: ``(u_limited, tilt_limited, thrust_limited)``."""
    ux, uy, uz = u
    if not (math.isfinite(ux) and math.isfinite(uy) and math.isfinite(uz)):
        raise ValueError(f"thrust vector is not finite: {u}")
    t_min = model.thrust_n(model.throttle_min)
    t_max = model.thrust_n(model.throttle_max)
    thrust_limited = False
    # a quadrotor cannot pull down: below the minimum thrust the vertical part is raised to it
    if uz < max(t_min, 1e-6 * t_max):
        uz = max(t_min, 1e-6 * t_max)
        thrust_limited = True
    if uz > t_max:
        uz = t_max
        thrust_limited = True
    h_norm = math.sqrt(ux * ux + uy * uy)
    h_max_tilt = uz * math.tan(model.tilt_max_rad)
    h_max_thrust = math.sqrt(max(t_max * t_max - uz * uz, 0.0))
    tilt_limited = h_norm > h_max_tilt
    if h_norm > min(h_max_tilt, h_max_thrust):
        thrust_limited = thrust_limited or h_norm > h_max_thrust
        scale = min(h_max_tilt, h_max_thrust) / h_norm
        ux, uy = ux * scale, uy * scale
    return (ux, uy, uz), tilt_limited, thrust_limited


def _attitude(z_body_ned: Float3, yaw_rad: float) -> Float4:
    """The attitude whose body z axis is ``z_body_ned`` and whose heading is ``yaw_rad``."""
    z_b = unit3f(z_body_ned)
    cos_yaw, sin_yaw = math.cos(yaw_rad), math.sin(yaw_rad)
    y_b = cross3f(z_b, (cos_yaw, sin_yaw, 0.0))
    y_norm = norm3f(y_b)
    if y_norm < 1e-9:  # thrust axis horizontal along the heading: not reachable here
        y_b = (-sin_yaw, cos_yaw, 0.0)
        y_norm = norm3f(y_b)
    y_b = (y_b[0] / y_norm, y_b[1] / y_norm, y_b[2] / y_norm)
    return quat_from_axes(cross3f(y_b, z_b), y_b, z_b)


def thrust_vector_to_setpoint(u_ned_n: ArrayLike, yaw_rad: float, model: ThrustModel) -> AttitudeSetpoint:
    """``u`` (N, NED) and a commanded yaw → attitude quaternion and normalized thrust, limited."""
    u, tilt_limited, thrust_limited = _limit_thrust(float3(u_ned_n), model)
    thrust = norm3f(u)
    q = _attitude(u, yaw_rad)
    if model.autopilot_tilt_compensation:
        thrust *= u[2] / thrust  # the autopilot will divide by cos(tilt) again
    throttle = min(max(model.throttle(thrust), 0.0), 1.0)
    return AttitudeSetpoint(np.array(q), throttle, tilt_limited, thrust_limited)


def setpoint_to_thrust_vector(setpoint: AttitudeSetpoint, model: ThrustModel) -> Vec3:
    """The thrust vector the vehicle produces when the autopilot tracks ``setpoint`` exactly."""
    z_b = quat_to_rotation(setpoint.q_body_to_ned)[:, 2]
    thrust = model.thrust_n(setpoint.thrust_norm)
    if model.autopilot_tilt_compensation:
        thrust /= float(z_b[2])
    return np.asarray(thrust * z_b)
