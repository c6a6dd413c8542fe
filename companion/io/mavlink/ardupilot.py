"""ArduCopter's side of the codec: its mode numbers (HEARTBEAT ``custom_mode``) and what the companion sends.

ArduCopter's ``custom_mode`` is the flight mode number (``mode.h``). The companion flies in
GUIDED_NOGPS (needs no position; a GUIDED selected by the pilot or a GCS is obeyed too), hands
back in ALT_HOLD or lands in LAND, and asks for each by MAV_CMD_DO_SET_MODE with the custom-mode
flag and the number as parameter 2. ArduCopter drops an attitude target whose quaternion is not
unit length, so one more than 1 % off is refused here rather than sent to be dropped.
"""

from __future__ import annotations

import enum
import math

import numpy as np

from companion.control.setpoint import AttitudeSetpoint
from companion.io.autopilot import HoldMode
from companion.io.mavlink.messages import (
    CommandLong,
    SetAttitudeTarget,
    SetpointError,
    attitude_target,
    do_set_mode,
)


class ArduCopterMode(enum.IntEnum):
    """ArduCopter flight mode numbers (HEARTBEAT custom_mode)."""

    STABILIZE = 0
    ACRO = 1
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    CIRCLE = 7
    LAND = 9
    DRIFT = 11
    SPORT = 13
    FLIP = 14
    AUTOTUNE = 15
    POSHOLD = 16
    BRAKE = 17
    THROW = 18
    AVOID_ADSB = 19
    GUIDED_NOGPS = 20
    SMART_RTL = 21
    FLOWHOLD = 22
    FOLLOW = 23
    ZIGZAG = 24
    SYSTEMID = 25
    AUTOROTATE = 26
    AUTO_RTL = 27
    TURTLE = 28


HOLD_MODES = {HoldMode.ALTITUDE_HOLD: ArduCopterMode.ALT_HOLD, HoldMode.LAND: ArduCopterMode.LAND}
CONTROL_MODES = frozenset({ArduCopterMode.GUIDED_NOGPS, ArduCopterMode.GUIDED})  # obey attitude targets
CONTROL_MODE = ArduCopterMode.GUIDED_NOGPS  # the one the companion asks for: it needs no position
UNIT_QUATERNION_TOL = 1e-2
# GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET thrust is normalized throttle (without: a climb-rate demand)
GUID_OPTIONS_THRUST_IS_THROTTLE = 8


class ArduPilotCodec:
    """What the companion sends ArduCopter (system ``target_system``, component ``target_component``)."""

    control_mode = CONTROL_MODE

    def __init__(self, target_system: int, target_component: int) -> None:
        self.target_system = target_system
        self.target_component = target_component

    def setpoint(self, setpoint: AttitudeSetpoint, t_s: float) -> SetAttitudeTarget:
        """SET_ATTITUDE_TARGET at ``t_s`` (the companion clock): unit quaternion, thrust 0..1.

        Thrust is normalized throttle (the adapter engages only with GUID_OPTIONS bit 3 set); one
        outside 0..1 is refused, as for PX4 (``checked_thrust``).
        """
        q = np.asarray(setpoint.q_body_to_ned, dtype=np.float64)
        norm = float(np.linalg.norm(q)) if q.shape == (4,) else math.nan
        if not (math.isfinite(norm) and abs(norm - 1.0) < UNIT_QUATERNION_TOL):
            raise SetpointError(f"setpoint quaternion is not a unit quaternion: {q}")
        w, x, y, z = (float(c) for c in q / norm)
        return attitude_target(
            self.target_system, self.target_component, (w, x, y, z), setpoint.thrust_norm, t_s
        )

    def set_mode(self, mode: ArduCopterMode, confirmation: int = 0) -> CommandLong:
        """MAV_CMD_DO_SET_MODE to ``mode`` (``confirmation`` counts the retransmissions)."""
        return do_set_mode(self.target_system, self.target_component, float(mode), 0.0, confirmation)

    def set_custom_mode(self, custom_mode: int) -> CommandLong:
        """MAV_CMD_DO_SET_MODE to the mode a HEARTBEAT shows as ``custom_mode``."""
        return do_set_mode(self.target_system, self.target_component, float(custom_mode), 0.0)

    @staticmethod
    def hold_mode(hold: HoldMode) -> ArduCopterMode:
        """The mode ``hold`` asks ArduCopter for."""
        return HOLD_MODES[hold]

    @staticmethod
    def hold_custom_mode(hold: HoldMode) -> int:
        """HEARTBEAT ``custom_mode`` of ``hold_mode(hold)``."""
        return int(HOLD_MODES[hold])

    @staticmethod
    def mode_name(custom_mode: int) -> str:
        """ArduCopter's name for a mode number (``MODE_<n>`` for one it does not have)."""
        try:
            return ArduCopterMode(custom_mode).name
        except ValueError:
            return f"MODE_{custom_mode}"

    @staticmethod
    def in_control_mode(custom_mode: int) -> bool:
        """Whether a HEARTBEAT's ``custom_mode`` is one that obeys attitude targets."""
        return custom_mode in CONTROL_MODES
