"""The MAVLink messages the companion sends, as values: built by a flavour's codec, sent by a shell.

A message here is a frozen dataclass of its fields, nothing more. A shell sends it the way its
transport wants: ``encode(mav)`` gives the pymavlink message that a ``MavlinkLink`` (ArduPilot) or
the lockstep's uplink packs into bytes, ``fields()`` the field dictionary that MAVSDK's
``MavlinkDirect`` takes as JSON (PX4). Both are the same fields, so every shell sends the same
bytes for the same decision.

``time_boot_ms`` has one convention for every sender: the companion's own clock (the one its
TIMESYNC requests carry, so the autopilot sees one time base from the companion), in
milliseconds rounded to the nearest, negative instants (the lockstep's pre-stream before
``t = 0``) sent as 0, wrapping at 2³² as the field does. Neither autopilot acts on the field; it
must still not contradict the companion's other stamps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.io.autopilot import AutopilotError

UINT32_WRAP = 0xFFFFFFFF
# SET_ATTITUDE_TARGET type_mask: body roll, pitch and yaw rates ignored; attitude and thrust used
TYPE_MASK_ATTITUDE_THRUST = (
    mav2.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
    | mav2.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    | mav2.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
)


class SetpointError(AutopilotError):
    """A setpoint no autopilot could use: the codec sends nothing rather than a guess."""


def time_boot_ms(t_s: float) -> int:
    """The companion's clock ``t_s`` as a ``time_boot_ms`` (rounded, 0 before 0, wrapping at 2³²)."""
    return max(round(t_s * 1000.0), 0) & UINT32_WRAP


def checked_thrust(thrust_norm: float) -> float:
    """The thrust rule: a normalized thrust outside 0..1 (or not finite) is refused, never clipped.

    The thrust model already limits what the law asks to the vehicle's throttle range, so a value
    outside 0..1 here is a fault upstream, not a demand: clipping it would turn an error into full
    throttle (above 1) or idle motors (below 0) and fly it. Refusing sends nothing; the daemon logs
    the refusal and the autopilot keeps the last good setpoint until its own setpoint timeout
    (PX4 COM_OF_LOSS_T, ArduCopter GUID_TIMEOUT) hands the vehicle to its hold, which is the
    failure the rest of the system is built to survive.
    """
    thrust = float(thrust_norm)
    if not (math.isfinite(thrust) and 0.0 <= thrust <= 1.0):
        raise SetpointError(f"refusing to send setpoint: thrust {thrust} outside 0..1")
    return thrust


@dataclass(frozen=True)
class SetAttitudeTarget:
    """SET_ATTITUDE_TARGET: attitude quaternion (body → NED, w x y z) and normalized thrust."""

    time_boot_ms: int
    target_system: int
    target_component: int
    type_mask: int
    q: tuple[float, float, float, float]
    thrust: float
    body_rates_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def fields(self) -> dict[str, Any]:
        """The message's fields by their MAVLink names (MAVSDK's ``MavlinkDirect`` JSON)."""
        roll, pitch, yaw = self.body_rates_rad_s
        return {
            "time_boot_ms": self.time_boot_ms,
            "target_system": self.target_system,
            "target_component": self.target_component,
            "type_mask": self.type_mask,
            "q": list(self.q),
            "body_roll_rate": roll,
            "body_pitch_rate": pitch,
            "body_yaw_rate": yaw,
            "thrust": self.thrust,
            "thrust_body": [0.0, 0.0, 0.0],
        }

    def encode(self, mav: mav2.MAVLink) -> Any:
        """The pymavlink message (pack it with ``mav``)."""
        return mav.set_attitude_target_encode(
            self.time_boot_ms,
            self.target_system,
            self.target_component,
            self.type_mask,
            list(self.q),
            *self.body_rates_rad_s,
            self.thrust,
        )


def attitude_target(
    target_system: int,
    target_component: int,
    q: tuple[float, float, float, float],
    thrust_norm: float,
    t_s: float,
) -> SetAttitudeTarget:
    """SET_ATTITUDE_TARGET of a checked unit quaternion; the thrust rule and the time convention applied."""
    return SetAttitudeTarget(
        time_boot_ms(t_s),
        target_system,
        target_component,
        TYPE_MASK_ATTITUDE_THRUST,
        q,
        checked_thrust(thrust_norm),
    )


@dataclass(frozen=True)
class CommandLong:
    """COMMAND_LONG: a command and its seven parameters."""

    target_system: int
    target_component: int
    command: int
    confirmation: int
    params: tuple[float, float, float, float, float, float, float]

    def fields(self) -> dict[str, Any]:
        """The message's fields by their MAVLink names (MAVSDK's ``MavlinkDirect`` JSON)."""
        named = {f"param{k}": p for k, p in enumerate(self.params, start=1)}
        return {
            "target_system": self.target_system,
            "target_component": self.target_component,
            "command": self.command,
            "confirmation": self.confirmation,
            **named,
        }

    def encode(self, mav: mav2.MAVLink) -> Any:
        """The pymavlink message (pack it with ``mav``)."""
        return mav.command_long_encode(
            self.target_system, self.target_component, self.command, self.confirmation, *self.params
        )


def do_set_mode(
    target_system: int, target_component: int, custom_main: float, custom_sub: float, confirmation: int = 0
) -> CommandLong:
    """MAV_CMD_DO_SET_MODE with the custom-mode flag (base mode 1) and the flavour's custom mode."""
    return CommandLong(
        target_system,
        target_component,
        mav2.MAV_CMD_DO_SET_MODE,
        confirmation,
        (float(mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), custom_main, custom_sub, 0.0, 0.0, 0.0, 0.0),
    )


@dataclass(frozen=True)
class Heartbeat:
    """HEARTBEAT: what the sender is and its state."""

    type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int

    def encode(self, mav: mav2.MAVLink) -> Any:
        """The pymavlink message (pack it with ``mav``)."""
        return mav.heartbeat_encode(
            self.type, self.autopilot, self.base_mode, self.custom_mode, self.system_status
        )


# the companion's own HEARTBEAT, whatever the flavour: an onboard controller, no autopilot, active
COMPANION_HEARTBEAT = Heartbeat(
    mav2.MAV_TYPE_ONBOARD_CONTROLLER, mav2.MAV_AUTOPILOT_INVALID, 0, 0, mav2.MAV_STATE_ACTIVE
)
