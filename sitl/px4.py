"""The PX4 flavour of the emulated autopilot: what a companion sees of PX4 (v1.15 / main) on MAVLink.

Emulated as PX4 does it: HEARTBEAT with PX4 custom modes (main mode in bits 16–23, sub mode in
24–31, MAV_AUTOPILOT_PX4, the custom-mode and armed bits of base_mode); the default streams of a
PX4 "onboard" MAVLink instance (ATTITUDE 100 Hz, ATTITUDE_QUATERNION and HIGHRES_IMU 50 Hz,
SYS_STATUS and EXTENDED_SYS_STATE 5 Hz, VFR_HUD 10 Hz, TIMESYNC requests 10 Hz, SYSTEM_TIME
1 Hz, HOME_POSITION 0.5 Hz, and with a position estimate LOCAL_POSITION_NED 30 Hz and
GLOBAL_POSITION_INT 50 Hz), changed by MAV_CMD_SET_MESSAGE_INTERVAL, the IMU and attitude streams
sent only on SIH's fresh 4 ms samples as PX4's stream scheduler does (so 200 Hz asked gives 125 Hz,
as the real SIH sends; 250 Hz gives 250); SYS_STATUS sensor bits as
PX4 fills them (the attitude estimate and the pre-arm bit MAVSDK reads as ``is_armable`` healthy
but never present or enabled); a COMMAND_ACK for every COMMAND_LONG (refusals of arming and mode
changes are MAV_RESULT_TEMPORARILY_REJECTED, as PX4's Commander answers);
parameters with PX4's bytewise integer encoding. OFFBOARD is entered only once SET_ATTITUDE_TARGET
setpoints with thrust have streamed at > 2 Hz for 1 s (the PX4 documentation's rule; PX4's own
offboard check only requires the last setpoint to be newer than COM_OF_LOSS_T, so the emulation is
the stricter of the two); setpoints with THROTTLE_IGNORE keep nothing alive (PX4 PR #27627). After
COM_OF_LOSS_T (1 s) without a setpoint in OFFBOARD the offboard-loss failsafe runs COM_OBL_RC_ACT
with PX4's fallbacks: Position mode (default) needs a position estimate and manual control, else
Altitude mode (the GPS-denied default here: the pilot's RC is modelled as present with centred
sticks), else without RC the manual-control-loss action Return, which without a position falls
back to Descend (AUTO_LAND custom mode, descending at MPC_LAND_SPEED); it is not delayed by
COM_FAIL_ACT_T (PX4 marks the mode fallback as not deferrable).

Simplified against PX4: body-rate-only SET_ATTITUDE_TARGET (ATTITUDE_IGNORE) and position or
velocity setpoints are ignored (the inner loop takes attitude demands only) and keep no offboard
signal alive; Position, Hold and Return modes hold level at the heading of entry with climb rate
0 (no position loop, Return does not fly home); Stabilized/Manual/Acro hold level with centred
sticks at MPC_THR_HOVER; Takeoff and Mission are refused; force-arming over MAVLink runs the
checks like PX4 does for external commands, which are only "attitude estimate settled
(``ekf_settle_s`` after boot)" and "the current mode can run"; REQUEST_DATA_STREAM is ignored;
RC_CHANNELS goes out only at a requested interval (whether PX4's onboard instance streams it by
default is not emulated) and not at all without ``rc_available``; RC_CHANNELS_OVERRIDE is taken
as ArduPilot takes it (3 s timeout), where PX4 makes it an RC input of its own.
"""

from __future__ import annotations

import math
from typing import Unpack

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.geometry import quat_normalize
from companion.io.mavlink.px4 import Px4Mode  # the mode table, one definition
from sitl.interfaces import ControlDemand, DemandKind
from sitl.mavlink_autopilot import (
    AUTOPILOT_SYSTEM_ID,
    AutopilotOptions,
    ChangeSource,
    EventKind,
    HomePosition,
    MavlinkAutopilot,
    MavMessage,
    ParamSpec,
    ParamType,
    SensorWords,
    finite_int,
    level_quaternion,
)
from sitl.sensors import attitude_with_error

PX4_DEFAULT_HOME = HomePosition(lat_deg=47.397742, lon_deg=8.545594, alt_amsl_m=488.0)  # PX4 SITL
OFFBOARD_MIN_RATE_HZ = 2.0  # setpoints must stream faster than this ...
OFFBOARD_MIN_STREAM_S = 1.0  # ... for this long before OFFBOARD is accepted

PX4_PARAMS = (
    ParamSpec("COM_OF_LOSS_T", 1.0, ParamType.REAL32, "offboard loss timeout, s"),
    ParamSpec(
        "COM_OBL_RC_ACT",
        0,
        ParamType.INT32,
        "offboard loss action: 0 Position, 1 Altitude, 2 Stabilized, 3 Return, 4 Land, 5 Hold, "
        "6 Terminate, 7 Disarm",
    ),
    ParamSpec("MPC_THR_HOVER", 0.5, ParamType.REAL32, "hover throttle the autopilot believes, 0..1"),
    ParamSpec("MPC_LAND_SPEED", 0.7, ParamType.REAL32, "descent rate of Land and Descend, m/s"),
    ParamSpec("MAV_SYS_ID", AUTOPILOT_SYSTEM_ID, ParamType.INT32, "MAVLink system id (fixed here)"),
)

# the modes emulated here (DESCEND and TERMINATION only by failsafe): a request for another is refused
_SELECTABLE = frozenset(
    {
        Px4Mode.MANUAL,
        Px4Mode.ALTCTL,
        Px4Mode.POSCTL,
        Px4Mode.AUTO_TAKEOFF,
        Px4Mode.AUTO_LOITER,
        Px4Mode.AUTO_MISSION,
        Px4Mode.AUTO_RTL,
        Px4Mode.AUTO_LAND,
        Px4Mode.ACRO,
        Px4Mode.OFFBOARD,
        Px4Mode.STABILIZED,
    }
)


def _selectable(main_mode: int, sub_mode: int) -> Px4Mode | None:
    """The emulated mode a DO_SET_MODE or SET_MODE with these PX4 main/sub modes selects."""
    mode = Px4Mode.from_main_sub(main_mode, sub_mode)
    return mode if mode in _SELECTABLE else None


_NEEDS_MANUAL_CONTROL = frozenset(
    {Px4Mode.MANUAL, Px4Mode.STABILIZED, Px4Mode.ACRO, Px4Mode.ALTCTL, Px4Mode.POSCTL}
)
_NEEDS_POSITION = frozenset({Px4Mode.POSCTL, Px4Mode.AUTO_LOITER, Px4Mode.AUTO_RTL, Px4Mode.AUTO_MISSION})
_PREVENTS_ARMING = frozenset({Px4Mode.AUTO_LAND, Px4Mode.DESCEND, Px4Mode.AUTO_RTL, Px4Mode.TERMINATION})
_HOLDS_LEVEL = frozenset(
    {
        Px4Mode.ALTCTL,
        Px4Mode.POSCTL,
        Px4Mode.AUTO_LOITER,
        Px4Mode.AUTO_RTL,
        Px4Mode.AUTO_MISSION,
        Px4Mode.AUTO_TAKEOFF,
    }
)
_STICKS_CENTRED = frozenset({Px4Mode.MANUAL, Px4Mode.STABILIZED, Px4Mode.ACRO})
_DESCENDS = frozenset({Px4Mode.AUTO_LAND, Px4Mode.DESCEND})

# COM_OBL_RC_ACT's modes that need manual control (else the RC-loss action), or a position (else Descend)
_LOSS_ACTION_WITH_RC = {1: Px4Mode.ALTCTL, 2: Px4Mode.STABILIZED}
_LOSS_ACTION_WITH_POSITION = {3: Px4Mode.AUTO_RTL, 4: Px4Mode.AUTO_LAND, 5: Px4Mode.AUTO_LOITER}

_F = mav2
_BASE_FLAGS: dict[Px4Mode, int] = {
    Px4Mode.MANUAL: _F.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | _F.MAV_MODE_FLAG_STABILIZE_ENABLED,
    Px4Mode.STABILIZED: _F.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | _F.MAV_MODE_FLAG_STABILIZE_ENABLED,
    Px4Mode.ALTCTL: _F.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | _F.MAV_MODE_FLAG_STABILIZE_ENABLED,
    Px4Mode.POSCTL: _F.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    | _F.MAV_MODE_FLAG_STABILIZE_ENABLED
    | _F.MAV_MODE_FLAG_GUIDED_ENABLED,
    Px4Mode.ACRO: _F.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
    Px4Mode.TERMINATION: _F.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
}
_AUTO_FLAGS = (
    _F.MAV_MODE_FLAG_AUTO_ENABLED | _F.MAV_MODE_FLAG_STABILIZE_ENABLED | _F.MAV_MODE_FLAG_GUIDED_ENABLED
)

_DEFAULT_RATES_HZ: dict[int, float] = {
    _F.MAVLINK_MSG_ID_ATTITUDE: 100.0,
    _F.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    _F.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0,
    _F.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    _F.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    _F.MAVLINK_MSG_ID_VFR_HUD: 10.0,
    _F.MAVLINK_MSG_ID_TIMESYNC: 10.0,
    _F.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    _F.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    _F.MAVLINK_MSG_ID_ESTIMATOR_STATUS: 1.0,
}
_POSITION_RATES_HZ: dict[int, float] = {
    _F.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    _F.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    _F.MAVLINK_MSG_ID_ODOMETRY: 30.0,
}
_STREAMABLE = frozenset(
    set(_DEFAULT_RATES_HZ)
    | set(_POSITION_RATES_HZ)
    | {
        _F.MAVLINK_MSG_ID_SCALED_IMU,
        _F.MAVLINK_MSG_ID_SCALED_PRESSURE,
        _F.MAVLINK_MSG_ID_HIL_STATE_QUATERNION,
        _F.MAVLINK_MSG_ID_RC_CHANNELS,
        _F.MAVLINK_MSG_ID_GPS_RAW_INT,  # sent only with a position estimate (a GPS)
    }
)
# SIH's IMU samples every 4 ms (its 250 Hz loop); VehicleIMU integrates a whole number of samples
# nearest IMU_INTEG_RATE's 5 ms (UpdateIntegratorConfiguration: roundf(5 / 4) = 1), so vehicle_imu and
# the attitude estimate publish at 250 Hz. The streams below are sent only on a fresh sample.
SAMPLE_RATE_HZ = 250.0
# MavlinkStream::update sends once ``dt > interval − 3/10 of the main loop delay``; the delay is at
# least MAVLINK_MIN_INTERVAL (1.5 ms), what a fast onboard link runs at
_SCHEDULER_SLACK_S = 0.3 * 1.5e-3
_FAST_MESSAGES = frozenset(
    {
        _F.MAVLINK_MSG_ID_HIGHRES_IMU,
        _F.MAVLINK_MSG_ID_SCALED_IMU,
        _F.MAVLINK_MSG_ID_ATTITUDE,
        _F.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    }
)

# SYS_STATUS as PX4's mavlink stream fills it from Commander's health report: these components are
# mapped (health set unless a check fails them); present only where a check found one; enabled where
# present or failing; the pre-arm bit health only (the current mode could arm). The recovery system
# goes in the extended words, which are not emulated.
_SYS_STATUS_MAPPED = (
    _F.MAV_SYS_STATUS_SENSOR_BATTERY
    | _F.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | _F.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | _F.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | _F.MAV_SYS_STATUS_SENSOR_3D_MAG
    | _F.MAV_SYS_STATUS_SENSOR_GPS
    | _F.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
    | _F.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | _F.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | _F.MAV_SYS_STATUS_AHRS
    | _F.MAV_SYS_STATUS_LOGGING
    | _F.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | _F.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
)
# what PX4's checks find on a multicopter without airspeed, parachute or ESC telemetry (SIH's set)
_SYS_STATUS_FOUND = (
    _F.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | _F.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | _F.MAV_SYS_STATUS_SENSOR_3D_MAG
    | _F.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | _F.MAV_SYS_STATUS_LOGGING
    | _F.MAV_SYS_STATUS_SENSOR_BATTERY
)
_SYS_STATUS_POSITION = _F.MAV_SYS_STATUS_SENSOR_GPS | _F.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
_SYS_STATUS_ATTITUDE = _F.MAV_SYS_STATUS_AHRS | _F.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION

_CAPABILITIES = (
    _F.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | _F.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | _F.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | _F.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | _F.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | _F.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | _F.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | _F.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | _F.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
    | _F.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)


class Px4Autopilot(MavlinkAutopilot[Px4Mode]):
    """PX4 on MAVLink, with offboard attitude control and the offboard-loss failsafe.

    ``rc_available`` models the pilot's transmitter (centred sticks): manual modes need it;
    ``position_noise`` enables a GPS-like position estimate (modes needing a position, and the
    LOCAL_POSITION_NED/GLOBAL_POSITION_INT streams); ``boot_t_s`` is the boot instant on the
    caller's clock and ``ekf_settle_s`` how long after boot the pre-arm checks pass;
    ``attitude_error_rpy_rad`` how far the attitude it reports is off the truth (none by default).
    """

    _refused_result = mav2.MAV_RESULT_TEMPORARILY_REJECTED
    _unavailable_result = mav2.MAV_RESULT_DENIED
    _param_bytewise = True
    _set_mode_ack_command = mav2.MAV_CMD_DO_SET_MODE
    _land_mode = Px4Mode.AUTO_LAND
    _rtl_mode = Px4Mode.AUTO_RTL

    _param_specs = PX4_PARAMS
    _default_home = PX4_DEFAULT_HOME
    _default_ekf_settle_s = 2.0
    _capabilities = _CAPABILITIES
    _firmware = (1, 15, 0, mav2.FIRMWARE_VERSION_TYPE_OFFICIAL)  # PX4 v1.15.0, official release

    def __init__(
        self,
        *,
        rc_available: bool = True,
        mode: Px4Mode | None = None,
        attitude_error_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0),
        **options: Unpack[AutopilotOptions],
    ) -> None:
        self._rc_available = rc_available
        self._attitude_error_rpy_rad = attitude_error_rpy_rad
        self._last_sent_s: dict[int, float] = {}  # PX4's MavlinkStream::_last_sent of the sampled streams
        self._sp_q = level_quaternion(0.0)
        self._sp_thrust = 0.0
        self._sp_last_t_s: float | None = None
        self._sp_run_start_t_s = 0.0
        self._failsafe_active = False
        if mode is None:
            with_position = options.get("position_noise") is not None
            mode = Px4Mode.POSCTL if with_position and rc_available else Px4Mode.ALTCTL
        super().__init__(mode=mode, **options)

    def _estimated_attitude(self) -> NDArray[np.float64]:
        """EKF2's attitude, off the truth by ``attitude_error_rpy_rad`` (real SIH's is off by degrees in
        yaw: its heading comes from a simulated magnetometer)."""
        return quat_normalize(attitude_with_error(self._state.q_body_to_ned, self._attitude_error_rpy_rad))

    # ------------------------------------------------------------------ offboard signal

    def offboard_available(self, t_s: float) -> bool:
        """Whether setpoints have streamed at > 2 Hz for ≥ 1 s up to ``t_s`` (OFFBOARD may start)."""
        last = self._sp_last_t_s
        return (
            last is not None
            and t_s - last < 1.0 / OFFBOARD_MIN_RATE_HZ
            and t_s - self._sp_run_start_t_s >= OFFBOARD_MIN_STREAM_S
        )

    def _on_attitude_target(self, msg: MavMessage, t_s: float) -> None:
        """Accept attitude + thrust setpoints addressed to us (the offboard proof of life)."""
        if msg.target_system != AUTOPILOT_SYSTEM_ID:
            return  # broadcast (system 0) is not for us: PX4 takes setpoints addressed to it only
        ignore = msg.type_mask & (
            mav2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE | mav2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
        )
        q = np.array(msg.q, dtype=np.float64)
        if ignore or not (np.all(np.isfinite(q)) and math.isfinite(msg.thrust)) or np.linalg.norm(q) < 1e-6:
            self._setpoints_rejected += 1
            return
        self._sp_q = quat_normalize(q)
        self._sp_thrust = min(max(float(msg.thrust), 0.0), 1.0)
        if self._sp_last_t_s is None or t_s - self._sp_last_t_s >= 1.0 / OFFBOARD_MIN_RATE_HZ:
            self._sp_run_start_t_s = t_s
        self._sp_last_t_s = t_s
        self._setpoints_accepted += 1

    def _update(self, t_s: float) -> None:
        """The offboard-loss failsafe: COM_OF_LOSS_T without a setpoint while armed in OFFBOARD."""
        if self._mode is not Px4Mode.OFFBOARD or not self._armed:
            return
        timeout_s = self._params["COM_OF_LOSS_T"]
        if self._sp_last_t_s is not None and t_s - self._sp_last_t_s <= timeout_s:
            return
        action = int(self._params["COM_OBL_RC_ACT"])
        target = self._offboard_loss_target(action)
        self._failsafe_active = True
        self._statustext(mav2.MAV_SEVERITY_CRITICAL, "Failsafe activated: no offboard signal")
        outcome = "disarm" if target is None else target.name
        self._record(
            t_s,
            EventKind.FAILSAFE,
            ChangeSource.FAILSAFE,
            f"offboard signal lost > COM_OF_LOSS_T={timeout_s:g} s, COM_OBL_RC_ACT={action} -> {outcome}",
        )
        if target is None:
            self._set_armed(False, t_s, ChangeSource.FAILSAFE, "offboard loss")
        else:
            self._set_mode(target, t_s, ChangeSource.FAILSAFE, f"offboard loss -> {target.name}")

    def _offboard_loss_target(self, action: int) -> Px4Mode | None:
        """The mode COM_OBL_RC_ACT leads to after PX4's fallbacks (None: disarm)."""
        pos, rc = self.has_position_estimate, self._rc_available
        no_rc = Px4Mode.AUTO_RTL if pos else Px4Mode.DESCEND  # NAV_RCL_ACT default: Return
        if action in _LOSS_ACTION_WITH_RC:
            return _LOSS_ACTION_WITH_RC[action] if rc else no_rc
        if action in _LOSS_ACTION_WITH_POSITION:
            return _LOSS_ACTION_WITH_POSITION[action] if pos else Px4Mode.DESCEND
        if action == 6:
            return Px4Mode.TERMINATION
        if action == 7:
            return None
        if rc:  # 0 (and anything unknown): Position mode, falling back to Altitude mode
            return Px4Mode.POSCTL if pos else Px4Mode.ALTCTL
        return no_rc

    # ------------------------------------------------------------------ modes and arming

    def _mode_from_command(self, p2: float, p3: float) -> Px4Mode | None:
        """DO_SET_MODE: p2 main mode, p3 sub mode (NaN = 0)."""
        return _selectable(finite_int(p2, 0) or 0, finite_int(p3, 0) or 0)

    def _mode_from_custom(self, custom_mode: int) -> Px4Mode | None:
        """SET_MODE: PX4 custom mode bits."""
        return _selectable((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)

    def _unavailable_reason(self, mode: Px4Mode, t_s: float) -> str:
        """Why ``mode`` cannot run now ('' if it can)."""
        if mode is Px4Mode.AUTO_MISSION:
            return "Mission rejected: no valid mission"
        if mode is Px4Mode.AUTO_TAKEOFF:
            return "Takeoff mode is not emulated"
        if mode in _NEEDS_MANUAL_CONTROL and not self._rc_available:
            return f"{mode.name} rejected: no manual control"
        if mode in _NEEDS_POSITION and not self.has_position_estimate:
            return f"{mode.name} rejected: no valid position estimate"
        if mode is Px4Mode.OFFBOARD and not self.offboard_available(t_s):
            return "Offboard rejected: no offboard signal"
        return ""

    def _admit_mode(self, mode: Px4Mode, t_s: float) -> tuple[Px4Mode | None, str]:
        """Land always goes (as Descend without a position); the rest only if it can run."""
        if mode in _DESCENDS:
            return (Px4Mode.AUTO_LAND if self.has_position_estimate else Px4Mode.DESCEND), ""
        if mode is Px4Mode.TERMINATION:
            return None, "Termination is not selectable"
        reason = self._unavailable_reason(mode, t_s)
        return (None, reason) if reason else (mode, "")

    def _arm_refusal(self, force: bool, t_s: float) -> str:
        """PX4 runs its checks even for a forced arm from MAVLink (external command)."""
        if not self._ekf_settled(t_s):
            return "Arming denied: attitude estimate not ready"
        if self._mode in _PREVENTS_ARMING:
            return f"Arming denied: {self._mode.name} prevents arming"
        reason = self._unavailable_reason(self._mode, t_s)
        return f"Arming denied: {reason}" if reason else ""

    def _on_mode_entered(self, old: Px4Mode, new: Px4Mode, t_s: float, source: ChangeSource) -> None:
        """A mode chosen by the pilot or a GCS clears the failsafe state."""
        if source is not ChangeSource.FAILSAFE:
            self._failsafe_active = False

    # ------------------------------------------------------------------ outputs

    def _mode_demand(self, t_s: float) -> ControlDemand:
        """OFFBOARD tracks the setpoint; hold modes level at the entry heading; Land descends."""
        mode, yaw = self._mode, self._hold_yaw_rad
        if mode is Px4Mode.OFFBOARD:
            return ControlDemand(
                DemandKind.ATTITUDE_THROTTLE, q_body_to_ned=self._sp_q.copy(), throttle=self._sp_thrust
            )
        if mode in _HOLDS_LEVEL:
            return ControlDemand(DemandKind.LEVEL_HOLD, yaw_rad=yaw)
        if mode in _STICKS_CENTRED:
            return ControlDemand(
                DemandKind.ATTITUDE_THROTTLE,
                q_body_to_ned=level_quaternion(yaw),
                throttle=self._params["MPC_THR_HOVER"],
                yaw_rad=yaw,
            )
        if mode in _DESCENDS:
            return ControlDemand(
                DemandKind.LAND, climb_rate_m_s=-abs(self._params["MPC_LAND_SPEED"]), yaw_rad=yaw
            )
        return ControlDemand(DemandKind.MOTORS_OFF)  # TERMINATION

    def _heartbeat_message(self) -> MavMessage:
        """MAV_AUTOPILOT_PX4, PX4 custom mode; CRITICAL while in failsafe."""
        flags = _BASE_FLAGS.get(self._mode, _AUTO_FLAGS)
        return self._heartbeat(mav2.MAV_AUTOPILOT_PX4, flags, self._mode.custom_mode)

    def _rc_present(self) -> bool:
        """The pilot's transmitter, when ``rc_available`` models one."""
        return self._rc_available

    def _sensor_words(self, t_s: float) -> SensorWords:
        """PX4's words: the sensors found present; the attitude estimate failing (enabled, not healthy)
        until it settled, then healthy but neither present nor enabled; the pre-arm bit health only.
        Without a pilot's transmitter PX4's manual-control check warns (arming still passes): the RC
        receiver is then unhealthy, so enabled ("required, but missing"), as the real SIH reports."""
        present = _SYS_STATUS_FOUND
        rc_missing = 0
        if self._rc_present():
            present |= _F.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
        else:
            rc_missing = _F.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
        if self.has_position_estimate:
            present |= _SYS_STATUS_POSITION
        failing = (0 if self._ekf_settled(t_s) else _SYS_STATUS_ATTITUDE) | rc_missing
        health = _SYS_STATUS_MAPPED & ~failing
        if not self._prearm_failing(t_s):
            health |= _F.MAV_SYS_STATUS_PREARM_CHECK
        return SensorWords(present, present | failing, health)

    def _system_status(self) -> int:
        """STANDBY disarmed, ACTIVE armed, CRITICAL armed in a failsafe."""
        if not self._armed:
            return mav2.MAV_STATE_STANDBY
        return mav2.MAV_STATE_CRITICAL if self._failsafe_active else mav2.MAV_STATE_ACTIVE

    def _default_interval_s(self, msg_id: int) -> float | None:
        """PX4's onboard-mode default rates (position streams only with a position estimate)."""
        rate = _DEFAULT_RATES_HZ.get(msg_id)
        if rate is None and self.has_position_estimate:
            rate = _POSITION_RATES_HZ.get(msg_id)
        return None if rate is None else 1.0 / rate

    def _max_rate_hz(self, msg_id: int) -> float:
        """IMU and attitude at most at the sample rate (250 Hz); others 250 Hz too."""
        return SAMPLE_RATE_HZ

    def _on_interval_changed(self, msg_id: int) -> None:
        """A new interval restarts the stream as PX4 does (its first message goes out at once)."""
        self._last_sent_s.pop(msg_id, None)

    def _next_send_s(self, msg_id: int, due_s: float, interval_s: float, t_s: float) -> float:
        """IMU and attitude streams as PX4's MavlinkStream::update schedules them on fresh samples.

        A message goes out on the first sample after more than ``interval − slack`` since the last
        send; the last send then advances by one interval while it kept up within 1.5 intervals,
        else it is re-anchored to the sample sent. On SIH's 4 ms samples a 5 ms interval (200 Hz)
        thus becomes every second sample, 125 Hz, as the real SIH sends; 10 ms stays 100 Hz.
        """
        if msg_id not in _FAST_MESSAGES:
            return super()._next_send_s(msg_id, due_s, interval_s, t_s)
        sent_s = self._sample_at_or_before(t_s)
        last_s = self._last_sent_s.get(msg_id)
        on_time = last_s is not None and sent_s - last_s < 1.5 * interval_s
        last_s = last_s + interval_s if on_time and last_s is not None else sent_s
        self._last_sent_s[msg_id] = last_s
        return self._sample_after(max(last_s + interval_s - _SCHEDULER_SLACK_S, sent_s))

    def _sample_at_or_before(self, t_s: float) -> float:
        """The instant of the latest IMU sample at or before ``t_s`` (samples tick from boot)."""
        k = math.floor((t_s - self._boot_t_s) * SAMPLE_RATE_HZ + 1e-6)
        return self._boot_t_s + k / SAMPLE_RATE_HZ

    def _sample_after(self, t_s: float) -> float:
        """The instant of the first IMU sample strictly after ``t_s``."""
        k = math.floor((t_s - self._boot_t_s) * SAMPLE_RATE_HZ + 1e-6) + 1
        return self._boot_t_s + k / SAMPLE_RATE_HZ

    def _streamable(self) -> frozenset[int]:
        """What SET_MESSAGE_INTERVAL and REQUEST_MESSAGE accept."""
        return _STREAMABLE
