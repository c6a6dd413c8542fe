"""The MAVLink codec: everything the companion encodes and decides about MAVLink, per autopilot flavour.

Sans-I/O: a codec turns the companion's decisions (a setpoint, a mode to ask for) into message
values (``messages``) and reads the autopilot's HEARTBEAT modes; it opens nothing and sends
nothing. The PX4 adapter (MAVSDK), the ArduPilot adapter (``MavlinkLink``) and the SITL's uplink
all send what it builds, so the autopilot sees the same fields from each. One flavour per module:
``px4`` (``Px4Mode``, OFFBOARD, ALTCTL / AUTO.LAND) and ``ardupilot`` (``ArduCopterMode``,
GUIDED_NOGPS, ALT_HOLD / LAND). Their common rules live in ``messages``: the thrust rule
(``checked_thrust``: a thrust outside 0..1 is refused) and the one ``time_boot_ms`` convention.
"""

from __future__ import annotations

from typing import Protocol

from companion.control.setpoint import AttitudeSetpoint
from companion.io.autopilot import HoldMode
from companion.io.mavlink.ardupilot import ArduCopterMode, ArduPilotCodec
from companion.io.mavlink.messages import (
    COMPANION_HEARTBEAT,
    CommandLong,
    Heartbeat,
    SetAttitudeTarget,
    SetpointError,
    checked_thrust,
    time_boot_ms,
)
from companion.io.mavlink.px4 import Px4Codec, Px4Mode

__all__ = [
    "COMPANION_HEARTBEAT",
    "ArduCopterMode",
    "ArduPilotCodec",
    "AutopilotCodec",
    "CommandLong",
    "Heartbeat",
    "Px4Codec",
    "Px4Mode",
    "SetAttitudeTarget",
    "SetpointError",
    "checked_thrust",
    "time_boot_ms",
]


class AutopilotCodec(Protocol):
    """One flavour's codec, as a shell that only needs the common part sees it."""

    target_system: int
    target_component: int

    def setpoint(self, setpoint: AttitudeSetpoint, t_s: float) -> SetAttitudeTarget:
        """SET_ATTITUDE_TARGET at ``t_s`` on the companion's clock; ``SetpointError`` if unusable."""
        ...

    def set_custom_mode(self, custom_mode: int) -> CommandLong:
        """MAV_CMD_DO_SET_MODE to the mode a HEARTBEAT shows as ``custom_mode``."""
        ...

    @staticmethod
    def hold_custom_mode(hold: HoldMode) -> int:
        """HEARTBEAT ``custom_mode`` of the mode ``hold`` asks for."""
        ...

    @staticmethod
    def mode_name(custom_mode: int) -> str:
        """The flavour's name for a HEARTBEAT's ``custom_mode``."""
        ...

    @staticmethod
    def in_control_mode(custom_mode: int) -> bool:
        """Whether a HEARTBEAT's ``custom_mode`` is one where the companion's setpoints are obeyed."""
        ...
