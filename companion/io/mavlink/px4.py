"""PX4's side of the codec: its modes as HEARTBEAT ``custom_mode`` shows them, and what the companion sends.

PX4 packs its navigation state into ``custom_mode``: the main mode in bits 16–23, the sub mode
(AUTO only) in bits 24–31 (``px4_custom_mode.h``). The companion flies in OFFBOARD, hands back in
ALTCTL (needs no position) or lands in AUTO.LAND, and asks for each by MAV_CMD_DO_SET_MODE with
the custom-mode flag and the main and sub mode as parameters 2 and 3. Setpoints carry the exact
quaternion, normalized here (PX4 normalizes it too, but a zero or non-finite one is refused).
"""

from __future__ import annotations

import enum
import math

from companion.control.setpoint import AttitudeSetpoint
from companion.io.autopilot import HoldMode
from companion.io.mavlink.messages import (
    CommandLong,
    SetAttitudeTarget,
    SetpointError,
    attitude_target,
    do_set_mode,
)

AUTOPILOT_COMPONENT_ID = 1  # MAV_COMP_ID_AUTOPILOT1
MAIN_AUTO = 4


class Px4Mode(enum.Enum):
    """PX4 navigation states (value: the name), with the HEARTBEAT ``custom_mode`` each shows.

    DESCEND and TERMINATION are states PX4 enters only by failsafe and reports as AUTO_LAND and
    MANUAL: a HEARTBEAT never decodes to them (``from_custom_mode``), the emulated PX4 flies them.
    UNKNOWN is what a ``custom_mode`` outside the table decodes to; it has no ``custom_mode``.
    """

    MANUAL = "MANUAL"
    ALTCTL = "ALTCTL"
    POSCTL = "POSCTL"
    AUTO_READY = "AUTO_READY"
    AUTO_TAKEOFF = "AUTO_TAKEOFF"
    AUTO_LOITER = "AUTO_LOITER"
    AUTO_MISSION = "AUTO_MISSION"
    AUTO_RTL = "AUTO_RTL"
    AUTO_LAND = "AUTO_LAND"  # also how PX4 reports Descend
    AUTO_RTGS = "AUTO_RTGS"
    AUTO_FOLLOW_TARGET = "AUTO_FOLLOW_TARGET"
    AUTO_PRECLAND = "AUTO_PRECLAND"
    ACRO = "ACRO"
    OFFBOARD = "OFFBOARD"
    STABILIZED = "STABILIZED"
    DESCEND = "DESCEND"
    TERMINATION = "TERMINATION"
    UNKNOWN = "UNKNOWN"

    @property
    def main_mode(self) -> int:
        """PX4_CUSTOM_MAIN_MODE as reported in the heartbeat."""
        return _main_sub(self)[0]

    @property
    def sub_mode(self) -> int:
        """PX4_CUSTOM_SUB_MODE (0 outside AUTO)."""
        return _main_sub(self)[1]

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT ``custom_mode``: main mode in bits 16–23, sub mode in bits 24–31."""
        main, sub = _main_sub(self)
        return (main << 16) | (sub << 24)

    @classmethod
    def from_main_sub(cls, main_mode: int, sub_mode: int) -> Px4Mode | None:
        """The mode these PX4 main/sub modes name (sub mode read in AUTO only); None if none."""
        if main_mode == MAIN_AUTO:
            return _AUTO_BY_SUB.get(sub_mode)
        return _MAIN_BY_NUMBER.get(main_mode)

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> Px4Mode:
        """A HEARTBEAT's ``custom_mode`` decoded (UNKNOWN outside the table)."""
        mode = cls.from_main_sub((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)
        return cls.UNKNOWN if mode is None else mode


_CUSTOM_MODES: dict[Px4Mode, tuple[int, int]] = {
    Px4Mode.MANUAL: (1, 0),
    Px4Mode.ALTCTL: (2, 0),
    Px4Mode.POSCTL: (3, 0),
    Px4Mode.AUTO_READY: (MAIN_AUTO, 1),
    Px4Mode.AUTO_TAKEOFF: (MAIN_AUTO, 2),
    Px4Mode.AUTO_LOITER: (MAIN_AUTO, 3),
    Px4Mode.AUTO_MISSION: (MAIN_AUTO, 4),
    Px4Mode.AUTO_RTL: (MAIN_AUTO, 5),
    Px4Mode.AUTO_LAND: (MAIN_AUTO, 6),
    Px4Mode.AUTO_RTGS: (MAIN_AUTO, 7),
    Px4Mode.AUTO_FOLLOW_TARGET: (MAIN_AUTO, 8),
    Px4Mode.AUTO_PRECLAND: (MAIN_AUTO, 9),
    Px4Mode.ACRO: (5, 0),
    Px4Mode.OFFBOARD: (6, 0),
    Px4Mode.STABILIZED: (7, 0),
    Px4Mode.DESCEND: (MAIN_AUTO, 6),  # PX4 reports Descend as AUTO.LAND
    Px4Mode.TERMINATION: (1, 0),  # ... and Termination as MANUAL
}
_SHOWN_AS = {Px4Mode.DESCEND, Px4Mode.TERMINATION}  # share another mode's custom_mode
_MAIN_BY_NUMBER = {
    main: mode for mode, (main, _) in _CUSTOM_MODES.items() if main != MAIN_AUTO and mode not in _SHOWN_AS
}
_AUTO_BY_SUB = {
    sub: mode for mode, (main, sub) in _CUSTOM_MODES.items() if main == MAIN_AUTO and mode not in _SHOWN_AS
}
# what the companion asks for when it hands back: neither needs a position estimate
HOLD_MODES: dict[HoldMode, Px4Mode] = {
    HoldMode.ALTITUDE_HOLD: Px4Mode.ALTCTL,
    HoldMode.LAND: Px4Mode.AUTO_LAND,
}
CONTROL_MODE = Px4Mode.OFFBOARD  # where PX4 obeys SET_ATTITUDE_TARGET


def _main_sub(mode: Px4Mode) -> tuple[int, int]:
    try:
        return _CUSTOM_MODES[mode]
    except KeyError:
        raise ValueError(f"PX4 mode {mode.name} has no custom_mode") from None


class Px4Codec:
    """What the companion sends PX4 (system ``target_system``, its autopilot component)."""

    control_mode = CONTROL_MODE

    def __init__(self, target_system: int, target_component: int = AUTOPILOT_COMPONENT_ID) -> None:
        self.target_system = target_system
        self.target_component = target_component

    def setpoint(self, setpoint: AttitudeSetpoint, t_s: float) -> SetAttitudeTarget:
        """SET_ATTITUDE_TARGET at ``t_s`` (the companion clock): the quaternion normalized, thrust 0..1.

        Refuses (``SetpointError``) a non-finite or zero quaternion and a thrust outside 0..1.
        """
        q = [float(c) for c in setpoint.q_body_to_ned]
        if len(q) != 4 or not all(math.isfinite(c) for c in q) or math.hypot(*q) < 1e-6:
            raise SetpointError(f"refusing to send setpoint: bad quaternion {q}")
        w, x, y, z = q
        n = math.sqrt(w * w + x * x + y * y + z * z)
        q_unit = (w / n, x / n, y / n, z / n)
        return attitude_target(self.target_system, self.target_component, q_unit, setpoint.thrust_norm, t_s)

    def set_mode(self, mode: Px4Mode) -> CommandLong:
        """MAV_CMD_DO_SET_MODE to ``mode``: custom-mode flag, main mode, sub mode."""
        return do_set_mode(
            self.target_system, self.target_component, float(mode.main_mode), float(mode.sub_mode)
        )

    def set_custom_mode(self, custom_mode: int) -> CommandLong:
        """MAV_CMD_DO_SET_MODE to the mode a HEARTBEAT shows as ``custom_mode``."""
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        return do_set_mode(self.target_system, self.target_component, float(main), float(sub))

    @staticmethod
    def hold_mode(hold: HoldMode) -> Px4Mode:
        """The mode ``hold`` asks PX4 for."""
        return HOLD_MODES[hold]

    @staticmethod
    def hold_custom_mode(hold: HoldMode) -> int:
        """HEARTBEAT ``custom_mode`` of ``hold_mode(hold)``."""
        return HOLD_MODES[hold].custom_mode

    @staticmethod
    def mode_name(custom_mode: int) -> str:
        """PX4's name for a HEARTBEAT's ``custom_mode``."""
        return Px4Mode.from_custom_mode(custom_mode).value

    @staticmethod
    def in_control_mode(custom_mode: int) -> bool:
        """Whether a HEARTBEAT's ``custom_mode`` is OFFBOARD."""
        return Px4Mode.from_custom_mode(custom_mode) is CONTROL_MODE
