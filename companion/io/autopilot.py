"""The autopilot adapter interface: one contract for PX4 (MAVSDK) and ArduPilot (pymavlink).

The daemon talks to whichever autopilot the config names through this interface only: connect
and wait for health, engage (take control in the autopilot's offboard/guided mode after streaming
setpoints first where the autopilot needs that, or take over once the pilot or a GCS has selected
that mode), send attitude + thrust setpoints, release control into a hold mode, and report what
it knows of the autopilot's state. Every wait has a timeout and raises ``AutopilotError`` with a
message for the operator.
"""

from __future__ import annotations

import enum
from typing import Protocol

from companion.control.setpoint import AttitudeSetpoint
from companion.errors import CompanionError
from companion.measurements import AutopilotState


class AutopilotError(CompanionError):
    """The autopilot refused, did not answer in time, or cannot do what the companion needs."""


class AutopilotFlavour(enum.Enum):
    """Which autopilot is on the other end."""

    PX4 = "px4"
    ARDUPILOT = "ardupilot"


DEFAULT_MAX_SETPOINT_TIMEOUT_S = 0.5  # the fault matrix's corner: 1 s (PX4's default) lets a link loss touch


class HoldMode(enum.Enum):
    """What the companion asks for when it hands control back."""

    ALTITUDE_HOLD = "altitude_hold"  # PX4 ALTCTL, ArduCopter ALT_HOLD: no position needed
    LAND = "land"


class AutopilotAdapter(Protocol):
    """One autopilot, as the daemon sees it."""

    @property
    def mode_needs_setpoints_first(self) -> bool:
        """Whether the autopilot accepts its companion mode only while setpoints already stream.

        PX4 takes OFFBOARD only after > 2 Hz of setpoints for about 1 s, so a companion waiting for
        the pilot to select it must stream a hold first; ArduCopter enters GUIDED_NOGPS without.
        """
        ...

    async def connect(self, timeout_s: float) -> None:
        """Connect and wait until the autopilot is healthy enough to be engaged."""
        ...

    async def engage(self, first: AttitudeSetpoint, timeout_s: float, *, request_mode: bool = True) -> None:
        """Take control starting from ``first``; raise if refused.

        ``request_mode``: switch to the companion mode (offboard / guided) and wait for it; without,
        take over a companion mode the pilot or a GCS has already selected (raise if it is not).
        """
        ...

    async def send_setpoint(self, setpoint: AttitudeSetpoint) -> None:
        """Send one attitude + normalized thrust setpoint (thrust semantics handled here)."""
        ...

    async def release(self, hold: HoldMode, timeout_s: float) -> None:
        """Hand control back to the autopilot in ``hold``; raise if it does not take it."""
        ...

    def state(self) -> AutopilotState:
        """The latest known state."""
        ...

    async def close(self) -> None:
        """Release every resource (sockets, threads); safe to call twice."""
        ...
