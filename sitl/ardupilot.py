"""The ArduPilot flavour of the emulated autopilot: ArduCopter (master, July 2025) on MAVLink.

Emulated as measured on ArduCopter SITL and read in its source: HEARTBEAT with
MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_TYPE_QUADROTOR and the copter mode number as custom_mode; with no
request only HEARTBEAT goes out (plus PARAM_VALUE, STATUSTEXT and its own TIMESYNC request every 10
s); REQUEST_DATA_STREAM groups set the rates of RAW_SENSORS (RAW_IMU, SCALED_PRESSURE),
EXTENDED_STATUS (SYS_STATUS), POSITION (GLOBAL_POSITION_INT, LOCAL_POSITION_NED, only with a
position estimate), RC_CHANNELS (RC_CHANNELS), EXTRA1 (ATTITUDE, SIMSTATE, AHRS2), EXTRA2 (VFR_HUD)
and EXTRA3 (SYSTEM_TIME); ATTITUDE_QUATERNION, HIGHRES_IMU, SCALED_IMU and SIM_STATE come only
through MAV_CMD_SET_MESSAGE_INTERVAL, acknowledged with result 0, with HIGHRES_IMU capped at 50 Hz
whatever is asked and everything else at the 400 Hz main loop; intervals set that way survive later
stream requests; one for a message ArduPilot has no ap_message for (e.g. HIL_STATE_QUATERNION)
is told in the STATUSTEXT "No ap_message for mavlink id (N)" that SITL builds send, then denied
(MAV_RESULT_DENIED). TIMESYNC requests are answered with tc1 = boot time in ns and ts1 echoed.
HOME_POSITION is where it armed; SIM_STATE's ``lat``/``lon`` floats carry degE7 as SITL fills them.
ALT_HOLD levels on an attitude estimate that may be tilted (``HoverDrift``: the drift real ALT_HOLD
has; none by default). SET_ATTITUDE_TARGET is obeyed in GUIDED and GUIDED_NOGPS only: thrust is a
climb-rate demand ((t − 0.5)·2·WPNAV_SPEED_UP above 0.5, (0.5 − t)·2·WPNAV_SPEED_DN down below)
unless GUID_OPTIONS bit 3 makes it throttle; it is dropped when THROTTLE_IGNORE is set, when the
quaternion is not unit length (|‖q‖² − 1| ≥ 1e-3) or when only some body rates are given. After
GUID_TIMEOUT without a target the guided angle controller levels at the attitude target's heading
with climb rate 0 (falling back from throttle to climb-rate control), staying in its mode and
armed. Refused arming and mode changes answer MAV_RESULT_FAILED with a STATUSTEXT; the force-arm
magic 21196 skips the pre-arm checks.

Simplified against ArduCopter: the only pre-arm check is "attitude estimate settled
(``ekf_settle_s`` after boot)" unless ARMING_CHECK is 0; only STABILIZE, ALT_HOLD, GUIDED,
LOITER, RTL, LAND, POSHOLD, BRAKE and GUIDED_NOGPS are emulated (others are refused); LOITER,
POSHOLD, BRAKE, RTL and GUIDED without a target hold level at the heading of entry with climb
rate 0 (no position loop; RTL does not fly home); STABILIZE holds level at MOT_THST_HOVER (centred
sticks); LAND descends at LAND_SPEED at any height; body-rate-only attitude targets and body-rate
feed-forward are ignored (the inner loop takes attitude demands only); rejected targets are just
dropped; a message ArduPilot maps but this emulator does not send is refused without a text (real
ArduCopter accepts it); no takeoff gating by the land detector; RC_CHANNELS_RAW, SERVO_OUTPUT_RAW (the rest of
the RC_CHANNELS group), RAW_CONTROLLER and most EXTENDED_STATUS/EXTRA3 members are not sent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Unpack

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.errors import ConfigError
from companion.geometry import (
    quat_normalize,
    quat_to_rotation,
    rotation_to_euler,
    rotation_to_quat,
    rotvec_to_rotation,
)
from companion.io.mavlink.ardupilot import GUID_OPTIONS_THRUST_IS_THROTTLE
from companion.io.mavlink.ardupilot import ArduCopterMode as CopterMode  # the mode numbers, one table
from sitl.interfaces import ControlDemand, DemandKind
from sitl.mavlink_autopilot import (
    AutopilotOptions,
    ChangeSource,
    EventKind,
    HomePosition,
    MavlinkAutopilot,
    MavMessage,
    ParamSpec,
    ParamType,
    finite_int,
    level_quaternion,
    ned_to_global,
)

ARDUPILOT_DEFAULT_HOME = HomePosition(lat_deg=-35.363262, lon_deg=149.165237, alt_amsl_m=584.0)  # CMAC
TIMESYNC_REQUEST_PERIOD_S = 10.0
_UNIT_QUATERNION_TOL = 1e-3  # ArduPilot's Quaternion::is_unit_length on ‖q‖²

ARDUPILOT_PARAMS = (
    ParamSpec("GUID_OPTIONS", 0, ParamType.INT32, "guided options bitmask; bit 3 (8): thrust is throttle"),
    ParamSpec("GUID_TIMEOUT", 3.0, ParamType.REAL32, "guided attitude target timeout, s"),
    ParamSpec("ATC_ANGLE_BOOST", 1, ParamType.INT8, "throttle divided by cos(tilt) once more when 1"),
    ParamSpec("MOT_THST_HOVER", 0.39, ParamType.REAL32, "hover throttle the autopilot believes, 0..1"),
    ParamSpec("WPNAV_SPEED_UP", 250.0, ParamType.REAL32, "maximum climb rate, cm/s"),
    ParamSpec("WPNAV_SPEED_DN", 150.0, ParamType.REAL32, "maximum descent rate, cm/s"),
    ParamSpec("LAND_SPEED", 50, ParamType.INT16, "final landing descent rate, cm/s"),
    ParamSpec("ARMING_CHECK", 1, ParamType.INT32, "pre-arm checks bitmask; 0 disables them"),
    ParamSpec("SYSID_THISMAV", 1, ParamType.INT16, "MAVLink system id (fixed here)"),
)


_EMULATED = frozenset(
    {
        CopterMode.STABILIZE,
        CopterMode.ALT_HOLD,
        CopterMode.GUIDED,
        CopterMode.LOITER,
        CopterMode.RTL,
        CopterMode.LAND,
        CopterMode.POSHOLD,
        CopterMode.BRAKE,
        CopterMode.GUIDED_NOGPS,
    }
)
_NEEDS_POSITION = frozenset(
    {
        CopterMode.AUTO,
        CopterMode.GUIDED,
        CopterMode.LOITER,
        CopterMode.RTL,
        CopterMode.CIRCLE,
        CopterMode.DRIFT,
        CopterMode.POSHOLD,
        CopterMode.BRAKE,
        CopterMode.SMART_RTL,
        CopterMode.FOLLOW,
        CopterMode.ZIGZAG,
        CopterMode.AUTO_RTL,
        CopterMode.AVOID_ADSB,
    }
)
_NOT_ARMABLE = frozenset(
    {
        CopterMode.AUTO,
        CopterMode.RTL,
        CopterMode.LAND,
        CopterMode.CIRCLE,
        CopterMode.BRAKE,
        CopterMode.SMART_RTL,
        CopterMode.AUTO_RTL,
        CopterMode.AVOID_ADSB,
        CopterMode.FOLLOW,
    }
)
_GUIDED_MODES = frozenset({CopterMode.GUIDED, CopterMode.GUIDED_NOGPS})
_HOLDS_LEVEL = frozenset(
    {CopterMode.ALT_HOLD, CopterMode.LOITER, CopterMode.POSHOLD, CopterMode.BRAKE, CopterMode.RTL}
)
_GUIDED_FLAG_MODES = frozenset(
    {
        CopterMode.AUTO,
        CopterMode.RTL,
        CopterMode.LOITER,
        CopterMode.AVOID_ADSB,
        CopterMode.FOLLOW,
        CopterMode.GUIDED,
        CopterMode.CIRCLE,
        CopterMode.POSHOLD,
        CopterMode.BRAKE,
        CopterMode.SMART_RTL,
    }
)

_F = mav2
STREAM_GROUPS: dict[int, tuple[int, ...]] = {
    _F.MAV_DATA_STREAM_RAW_SENSORS: (_F.MAVLINK_MSG_ID_RAW_IMU, _F.MAVLINK_MSG_ID_SCALED_PRESSURE),
    _F.MAV_DATA_STREAM_EXTENDED_STATUS: (_F.MAVLINK_MSG_ID_SYS_STATUS, _F.MAVLINK_MSG_ID_GPS_RAW_INT),
    _F.MAV_DATA_STREAM_RC_CHANNELS: (_F.MAVLINK_MSG_ID_RC_CHANNELS,),
    _F.MAV_DATA_STREAM_POSITION: (
        _F.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        _F.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    ),
    _F.MAV_DATA_STREAM_EXTRA1: (
        _F.MAVLINK_MSG_ID_ATTITUDE,
        _F.MAVLINK_MSG_ID_SIMSTATE,
        _F.MAVLINK_MSG_ID_AHRS2,
    ),
    _F.MAV_DATA_STREAM_EXTRA2: (_F.MAVLINK_MSG_ID_VFR_HUD,),
    _F.MAV_DATA_STREAM_EXTRA3: (_F.MAVLINK_MSG_ID_SYSTEM_TIME, _F.MAVLINK_MSG_ID_EKF_STATUS_REPORT),
}
_GROUP_OF = {msg_id: group for group, members in STREAM_GROUPS.items() for msg_id in members}
_INTERVAL_ONLY = frozenset(
    {
        _F.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
        _F.MAVLINK_MSG_ID_HIGHRES_IMU,
        _F.MAVLINK_MSG_ID_SCALED_IMU,
        _F.MAVLINK_MSG_ID_SIM_STATE,
        _F.MAVLINK_MSG_ID_HOME_POSITION,
    }
)
_STREAMABLE = frozenset(set(_GROUP_OF) | _INTERVAL_ONLY | {_F.MAVLINK_MSG_ID_TIMESYNC})
# The MAVLink ids GCS_MAVLINK::mavlink_id_to_ap_message_id maps for a copter (master, July 2025):
# for any other id SET_MESSAGE_INTERVAL fails and a SITL build says so in a STATUSTEXT.
_AP_MESSAGE_IDS = frozenset(
    {
        _F.MAVLINK_MSG_ID_HEARTBEAT,
        _F.MAVLINK_MSG_ID_HOME_POSITION,
        _F.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
        _F.MAVLINK_MSG_ID_SYS_STATUS,
        _F.MAVLINK_MSG_ID_POWER_STATUS,
        _F.MAVLINK_MSG_ID_MCU_STATUS,
        _F.MAVLINK_MSG_ID_MEMINFO,
        _F.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT,
        _F.MAVLINK_MSG_ID_MISSION_CURRENT,
        _F.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
        _F.MAVLINK_MSG_ID_RC_CHANNELS,
        _F.MAVLINK_MSG_ID_RC_CHANNELS_RAW,
        _F.MAVLINK_MSG_ID_RAW_IMU,
        _F.MAVLINK_MSG_ID_SCALED_IMU,
        _F.MAVLINK_MSG_ID_SCALED_IMU2,
        _F.MAVLINK_MSG_ID_SCALED_IMU3,
        _F.MAVLINK_MSG_ID_HIGHRES_IMU,
        _F.MAVLINK_MSG_ID_SCALED_PRESSURE,
        _F.MAVLINK_MSG_ID_SCALED_PRESSURE2,
        _F.MAVLINK_MSG_ID_SCALED_PRESSURE3,
        _F.MAVLINK_MSG_ID_GPS_RAW_INT,
        _F.MAVLINK_MSG_ID_GPS_RTK,
        _F.MAVLINK_MSG_ID_GPS2_RAW,
        _F.MAVLINK_MSG_ID_GPS2_RTK,
        _F.MAVLINK_MSG_ID_SYSTEM_TIME,
        _F.MAVLINK_MSG_ID_PARAM_VALUE,
        _F.MAVLINK_MSG_ID_FENCE_STATUS,
        _F.MAVLINK_MSG_ID_SIMSTATE,
        _F.MAVLINK_MSG_ID_SIM_STATE,
        _F.MAVLINK_MSG_ID_AHRS2,
        _F.MAVLINK_MSG_ID_AHRS,
        _F.MAVLINK_MSG_ID_ATTITUDE,
        _F.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
        _F.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        _F.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        _F.MAVLINK_MSG_ID_VFR_HUD,
        _F.MAVLINK_MSG_ID_HWSTATUS,
        _F.MAVLINK_MSG_ID_WIND,
        _F.MAVLINK_MSG_ID_RANGEFINDER,
        _F.MAVLINK_MSG_ID_DISTANCE_SENSOR,
        _F.MAVLINK_MSG_ID_TERRAIN_REQUEST,
        _F.MAVLINK_MSG_ID_TERRAIN_REPORT,
        _F.MAVLINK_MSG_ID_CAMERA_FEEDBACK,
        _F.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS,
        _F.MAVLINK_MSG_ID_OPTICAL_FLOW,
        _F.MAVLINK_MSG_ID_MAG_CAL_PROGRESS,
        _F.MAVLINK_MSG_ID_MAG_CAL_REPORT,
        _F.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
        _F.MAVLINK_MSG_ID_PID_TUNING,
        _F.MAVLINK_MSG_ID_VIBRATION,
        _F.MAVLINK_MSG_ID_RPM,
        _F.MAVLINK_MSG_ID_MISSION_ITEM_REACHED,
        _F.MAVLINK_MSG_ID_ATTITUDE_TARGET,
        _F.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT,
        _F.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
        _F.MAVLINK_MSG_ID_ADSB_VEHICLE,
        _F.MAVLINK_MSG_ID_BATTERY_STATUS,
        _F.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
        _F.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
        _F.MAVLINK_MSG_ID_ESC_TELEMETRY_1_TO_4,
        435,  # AVAILABLE_MODES (common.xml; not in this pymavlink's dialect)
        437,  # AVAILABLE_MODES_MONITOR
    }
)
_HIGHRES_IMU_MAX_HZ = 50.0
_LOOP_RATE_HZ = 400.0  # SCHED_LOOP_RATE

_CAPABILITIES = (
    _F.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | _F.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | _F.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | _F.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | _F.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | _F.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | _F.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
    | _F.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | _F.MAV_PROTOCOL_CAPABILITY_COMPASS_CALIBRATION
    | _F.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | _F.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | _F.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
    | _F.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
)


@dataclass(frozen=True)
class HoverDrift:
    """ALT_HOLD's centred-stick hover as ArduCopter flies it: level on its AHRS, not on the truth.

    ArduCopter has no position loop in ALT_HOLD; it levels the attitude its EKF estimates, whose
    tilt is off the true one by a small angle, so the hover drifts at a steady speed (the thrust's
    tilt against the drag). SITL's altitude stays held, and the drift's direction hardly turns
    over a minute: the emulation tilts the hold by ``tilt_deg`` towards an azimuth drawn from
    ``seed`` that walks by ``direction_walk_deg_per_sqrt_s``. ``tilt_deg = 0``: a still hover.
    """

    tilt_deg: float = 0.0
    direction_walk_deg_per_sqrt_s: float = 0.3
    seed: int = 0

    def __post_init__(self) -> None:
        """The tilt and the walk must be finite and ≥ 0, the tilt under 5° (an estimate's error)."""
        if not (math.isfinite(self.tilt_deg) and 0.0 <= self.tilt_deg < 5.0):
            raise ConfigError("HoverDrift", "tilt_deg", f"must be in [0, 5) °, got {self.tilt_deg!r}")
        walk = self.direction_walk_deg_per_sqrt_s
        if not (math.isfinite(walk) and walk >= 0.0):
            raise ConfigError("HoverDrift", "direction_walk_deg_per_sqrt_s", f"must be ≥ 0, got {walk!r}")


HOVER_DRIFT_SEED_OFFSET = 13  # a scenario's drift azimuth: its own stream of the scenario's seed


def hover_drift(tilt_deg: float, scenario_seed: int) -> HoverDrift:
    """A scenario's ALT_HOLD drift (``autopilot.hover_drift_tilt_deg``), seeded from its seed."""
    return HoverDrift(tilt_deg=tilt_deg, seed=scenario_seed + HOVER_DRIFT_SEED_OFFSET)


def tilted_level_quaternion(yaw_rad: float, tilt_rad: float, azimuth_rad: float) -> np.ndarray:
    """The level attitude at ``yaw_rad`` tilted by ``tilt_rad`` so that the thrust (body −z) leans
    towards the NED azimuth ``azimuth_rad`` (0 north, π/2 east)."""
    # a rotation about the horizontal axis at azimuth + 90° by −tilt moves −z towards the azimuth
    axis = np.array([-math.sin(azimuth_rad), math.cos(azimuth_rad), 0.0])
    r = rotvec_to_rotation(-tilt_rad * axis) @ quat_to_rotation(level_quaternion(yaw_rad))
    return rotation_to_quat(r)


@dataclass(frozen=True)
class _AngleTarget:
    """The guided angle controller's state: a target attitude and a climb rate or a throttle."""

    q_body_to_ned: np.ndarray
    use_thrust: bool
    throttle: float
    climb_rate_m_s: float
    from_message: bool  # False for the level-hold state a guided mode starts in


class ArduPilotCopter(MavlinkAutopilot[CopterMode]):
    """ArduCopter on MAVLink: stream groups, message intervals, guided attitude targets, GUID_TIMEOUT.

    ``position_noise`` enables a GPS-like position estimate (GUIDED, LOITER and the other
    position modes, and the POSITION stream group); ``boot_t_s`` is the boot instant on the
    caller's clock and ``ekf_settle_s`` how long after boot arming passes the pre-arm checks.
    """

    _refused_result = mav2.MAV_RESULT_FAILED
    _unavailable_result = mav2.MAV_RESULT_FAILED
    _param_bytewise = False
    _set_mode_ack_command = mav2.MAVLINK_MSG_ID_SET_MODE
    _land_mode = CopterMode.LAND
    _rtl_mode = CopterMode.RTL

    _param_specs = ARDUPILOT_PARAMS
    _default_home = ARDUPILOT_DEFAULT_HOME
    _default_ekf_settle_s = 4.0
    _capabilities = _CAPABILITIES
    _firmware = (4, 7, 0, mav2.FIRMWARE_VERSION_TYPE_DEV)  # ArduCopter 4.7.0-dev

    def __init__(
        self,
        *,
        mode: CopterMode = CopterMode.STABILIZE,
        hover_drift: HoverDrift | None = None,
        **options: Unpack[AutopilotOptions],
    ) -> None:
        self._drift = HoverDrift() if hover_drift is None else hover_drift
        self._drift_rng = np.random.default_rng(self._drift.seed)  # its own: the other noise stays
        self._drift_azimuth_rad = float(self._drift_rng.uniform(-math.pi, math.pi))
        self._drift_t_s: float | None = None
        self._stream_rate_hz: dict[int, float] = {}
        self._target = _AngleTarget(level_quaternion(0.0), False, 0.0, 0.0, False)
        self._target_t_s = 0.0
        self._timed_out = False
        self._guided_angle = mode is CopterMode.GUIDED_NOGPS
        self._arming_home: HomePosition | None = None
        self._arming_ned_m = np.zeros(3)
        self._was_armed = False
        super().__init__(mode=mode, **options)
        self._target_t_s = self._boot_t_s
        self._home_in_flight = self._armed

    @property
    def angle_boost_enabled(self) -> bool:
        """ATC_ANGLE_BOOST: whether the inner loop divides the throttle by cos(tilt) once more."""
        return self._params["ATC_ANGLE_BOOST"] != 0

    @property
    def thrust_is_throttle(self) -> bool:
        """GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET thrust is normalized throttle, not a climb rate."""
        return bool(int(self._params["GUID_OPTIONS"]) & GUID_OPTIONS_THRUST_IS_THROTTLE)

    # ------------------------------------------------------------------ guided attitude targets

    def _on_attitude_target(self, msg: MavMessage, t_s: float) -> None:
        """ArduCopter's handle_message_set_attitude_target, for the attitude forms it supports."""
        if self._mode not in _GUIDED_MODES:
            self._setpoints_rejected += 1
            return
        mask = msg.type_mask
        rates_ignored = [
            bool(mask & bit)
            for bit in (
                mav2.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE,
                mav2.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE,
                mav2.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE,
            )
        ]
        q = np.array(msg.q, dtype=np.float64)
        valid = (
            not mask & mav2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
            and not mask & mav2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE  # body-rate only: not emulated
            and bool(np.all(np.isfinite(q)))
            and abs(float(q @ q) - 1.0) < _UNIT_QUATERNION_TOL
            and (all(rates_ignored) or not any(rates_ignored))
            and math.isfinite(msg.thrust)
        )
        if not valid:
            self._setpoints_rejected += 1
            if self._mode is CopterMode.GUIDED:
                self._guided_angle = False  # mode_guided.init(): back to holding position
            return
        if self.thrust_is_throttle:
            thrust = min(max(float(msg.thrust), -1.0), 1.0)
            target = _AngleTarget(quat_normalize(q), True, max(thrust, 0.0), 0.0, True)
        else:
            target = _AngleTarget(quat_normalize(q), False, 0.0, self._climb_rate_m_s(msg.thrust), True)
        self._target, self._target_t_s, self._timed_out = target, t_s, False
        self._guided_angle = True
        self._setpoints_accepted += 1

    def _climb_rate_m_s(self, thrust: float) -> float:
        """Thrust 0..1 as a climb rate: 0.5 holds, above climbs to WPNAV_SPEED_UP, below descends."""
        t = min(max(float(thrust), 0.0), 1.0)
        if t >= 0.5:
            return (t - 0.5) * 2.0 * self._params["WPNAV_SPEED_UP"] / 100.0
        return -(0.5 - t) * 2.0 * abs(self._params["WPNAV_SPEED_DN"]) / 100.0

    def _timeout_s(self) -> float:
        """GUID_TIMEOUT, at least 0.1 s (as ArduCopter's get_timeout_ms)."""
        return max(self._params["GUID_TIMEOUT"], 0.1)

    def _update(self, t_s: float) -> None:
        """Home at arming; the hover drift; GUID_TIMEOUT: a stale target decays to a level hold."""
        self._update_home()
        self._walk_drift(t_s)
        if (
            self._mode in _GUIDED_MODES
            and self._guided_angle
            and self._target.from_message
            and not self._timed_out
            and t_s - self._target_t_s > self._timeout_s()
        ):
            self._timed_out = True
            yaw = rotation_to_euler(quat_to_rotation(self._target.q_body_to_ned))[2]
            self._target = _AngleTarget(level_quaternion(yaw), False, 0.0, 0.0, True)
            self._record(
                t_s,
                EventKind.FAILSAFE,
                ChangeSource.FAILSAFE,
                f"no attitude target > GUID_TIMEOUT={self._timeout_s():g} s: level, hold heading, climb 0",
            )

    def _update_home(self) -> None:
        """ArduCopter sets home where it arms (``AP_Arming_Copter::arm``: set_home_to_current_location).

        Its location is the vehicle's body origin as the EKF has it; SITL's EKF is on the truth to
        within a centimetre, so the true position stands for it. Armed at boot (the lockstep starts
        in the air) home is set in flight (``set_home_to_current_location_inflight``): the first
        position horizontally, the EKF origin's altitude vertically.
        """
        if self._armed and not self._was_armed and self._truth is not None:
            p = np.array(self._truth.p_ned_m, dtype=np.float64)
            if self._home_in_flight:
                p[2] = 0.0
            self._arming_ned_m = p
            self._arming_home = HomePosition(*ned_to_global(self._home, p))
            self._home_in_flight = False
        self._was_armed = self._armed and self._truth is not None

    def _walk_drift(self, t_s: float) -> None:
        """The drift's azimuth: a random walk in time (nothing drawn without a tilt)."""
        last, self._drift_t_s = self._drift_t_s, t_s
        if self._drift.tilt_deg == 0.0 or last is None or t_s <= last:
            return
        step = math.radians(self._drift.direction_walk_deg_per_sqrt_s) * math.sqrt(t_s - last)
        self._drift_azimuth_rad += step * float(self._drift_rng.standard_normal())

    # ------------------------------------------------------------------ modes and arming

    def _mode_from_command(self, p2: float, p3: float) -> CopterMode | None:
        """DO_SET_MODE: p2 the copter mode number."""
        number = finite_int(p2)
        return None if number is None else self._mode_from_custom(number)

    def _mode_from_custom(self, custom_mode: int) -> CopterMode | None:
        """SET_MODE: the copter mode number."""
        try:
            return CopterMode(custom_mode)
        except ValueError:
            return None

    def _admit_mode(self, mode: CopterMode, t_s: float) -> tuple[CopterMode | None, str]:
        """Position modes need a position estimate; unemulated modes are refused."""
        if mode not in _EMULATED:
            return None, f"Mode change to {mode.name} failed: not emulated"
        if mode in _NEEDS_POSITION and not self.has_position_estimate:
            return None, f"Mode change to {mode.name} failed: requires position"
        return mode, ""

    def _arm_refusal(self, force: bool, t_s: float) -> str:
        """The mode must allow arming; the attitude estimate must have settled unless forced."""
        if self._mode in _NOT_ARMABLE:
            return "Arm: Mode not armable"
        if not force and self._params["ARMING_CHECK"] != 0 and not self._ekf_settled(t_s):
            return "PreArm: EKF attitude is bad"
        return ""

    def _on_mode_entered(self, old: CopterMode, new: CopterMode, t_s: float, source: ChangeSource) -> None:
        """Guided modes start level at the current heading with climb rate 0 (angle_control_start)."""
        self._target = _AngleTarget(level_quaternion(self._hold_yaw_rad), False, 0.0, 0.0, False)
        self._target_t_s = t_s
        self._timed_out = False
        self._guided_angle = new is CopterMode.GUIDED_NOGPS

    # ------------------------------------------------------------------ outputs

    def _mode_demand(self, t_s: float) -> ControlDemand:
        """Guided angle targets; level holds; STABILIZE at hover throttle; LAND descends."""
        mode, yaw = self._mode, self._hold_yaw_rad
        if mode in _GUIDED_MODES and self._guided_angle:
            return self._guided_demand()
        if mode is CopterMode.ALT_HOLD and self._drift.tilt_deg > 0.0:
            q = tilted_level_quaternion(yaw, math.radians(self._drift.tilt_deg), self._drift_azimuth_rad)
            return ControlDemand(
                DemandKind.ATTITUDE_CLIMB_RATE, q_body_to_ned=q, climb_rate_m_s=0.0, yaw_rad=yaw
            )
        if mode in _HOLDS_LEVEL or mode in _GUIDED_MODES:
            return ControlDemand(DemandKind.LEVEL_HOLD, yaw_rad=yaw)
        if mode is CopterMode.LAND:
            return ControlDemand(
                DemandKind.LAND, climb_rate_m_s=-abs(self._params["LAND_SPEED"]) / 100.0, yaw_rad=yaw
            )
        return ControlDemand(  # STABILIZE with centred sticks
            DemandKind.ATTITUDE_THROTTLE,
            q_body_to_ned=level_quaternion(yaw),
            throttle=self._params["MOT_THST_HOVER"],
            yaw_rad=yaw,
        )

    def _guided_demand(self) -> ControlDemand:
        """The guided angle controller's demand (the level-hold state after entry or a timeout)."""
        target = self._target
        yaw = rotation_to_euler(quat_to_rotation(target.q_body_to_ned))[2]
        if self._timed_out or not target.from_message:
            return ControlDemand(DemandKind.LEVEL_HOLD, yaw_rad=yaw)
        if target.use_thrust:
            return ControlDemand(
                DemandKind.ATTITUDE_THROTTLE,
                q_body_to_ned=target.q_body_to_ned.copy(),
                throttle=target.throttle,
                yaw_rad=yaw,
            )
        return ControlDemand(
            DemandKind.ATTITUDE_CLIMB_RATE,
            q_body_to_ned=target.q_body_to_ned.copy(),
            climb_rate_m_s=target.climb_rate_m_s,
            yaw_rad=yaw,
        )

    def _msg_home_position(self, t_s: float) -> MavMessage:
        """HOME_POSITION as ``GCS_MAVLINK::send_home_position``: where it armed, its NED offset from
        the EKF origin (the NED origin here), no quaternion (NaN). Before arming: the origin."""
        home = self._home if self._arming_home is None else self._arming_home
        x, y, z = (float(c) for c in self._arming_ned_m)
        return self._enc.home_position_encode(
            round(home.lat_deg * 1e7),
            round(home.lon_deg * 1e7),
            round(home.alt_amsl_m * 1e3),
            x,
            y,
            z,
            [math.nan] * 4,
            0.0,
            0.0,
            0.0,
            self._boot_us(t_s),
        )

    def _msg_sim_state(self, t_s: float) -> MavMessage:
        """SIM_STATE as ``SIM::sim_state_send`` fills it: the ``lat``/``lon`` floats carry degE7
        (the Location's integers, not degrees as the MAVLink spec says), as do ``lat_int``/``lon_int``."""
        s = self._state
        q = quat_normalize(s.q_body_to_ned)
        roll, pitch, yaw = rotation_to_euler(quat_to_rotation(q))
        lat, lon, alt = ned_to_global(self._home, s.p_ned_m)
        lat_e7, lon_e7 = round(lat * 1e7), round(lon * 1e7)
        return self._enc.sim_state_encode(
            *(float(c) for c in q),
            roll,
            pitch,
            yaw,
            *(float(c) for c in s.specific_force_frd_m_s2),
            *(float(c) for c in s.omega_frd_rad_s),
            float(lat_e7),
            float(lon_e7),
            alt,
            0.0,
            0.0,
            *(float(c) for c in s.v_ned_m_s),
            lat_e7,
            lon_e7,
        )

    def _heartbeat_message(self) -> MavMessage:
        """MAV_AUTOPILOT_ARDUPILOTMEGA, the copter mode number; GUIDED_ENABLED in the guided-flag modes."""
        flags = mav2.MAV_MODE_FLAG_STABILIZE_ENABLED | mav2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self._mode in _GUIDED_FLAG_MODES:
            flags |= mav2.MAV_MODE_FLAG_GUIDED_ENABLED
        return self._heartbeat(mav2.MAV_AUTOPILOT_ARDUPILOTMEGA, flags, int(self._mode))

    # ------------------------------------------------------------------ streams

    def _on_request_data_stream(self, msg: MavMessage, t_s: float) -> None:
        """REQUEST_DATA_STREAM: set a group's rate (MAV_DATA_STREAM_ALL: every group; stop = 0 Hz)."""
        if msg.start_stop == 0:
            rate_hz = 0.0
        elif msg.start_stop == 1 and msg.req_message_rate > 0:
            rate_hz = float(msg.req_message_rate)
        else:
            return
        if msg.req_stream_id == mav2.MAV_DATA_STREAM_ALL:
            groups: tuple[int, ...] = tuple(STREAM_GROUPS)
        elif msg.req_stream_id in STREAM_GROUPS:
            groups = (msg.req_stream_id,)
        else:
            return
        for group in groups:
            self._stream_rate_hz[group] = rate_hz
        self._refresh_schedule(t_s)

    def _default_interval_s(self, msg_id: int) -> float | None:
        """The rate of the message's stream group; TIMESYNC requests every 10 s; else not sent."""
        if msg_id == mav2.MAVLINK_MSG_ID_TIMESYNC:
            return TIMESYNC_REQUEST_PERIOD_S
        group = _GROUP_OF.get(msg_id)
        rate = self._stream_rate_hz.get(group, 0.0) if group is not None else 0.0
        return 1.0 / rate if rate > 0.0 else None

    def _refresh_schedule(self, t_s: float | None) -> None:
        """As the base, but the first TIMESYNC request goes out 10 s after boot, not at once."""
        new_timesync = mav2.MAVLINK_MSG_ID_TIMESYNC not in self._intervals
        super()._refresh_schedule(t_s)
        if new_timesync and mav2.MAVLINK_MSG_ID_TIMESYNC in self._intervals:
            self._next_due_s[mav2.MAVLINK_MSG_ID_TIMESYNC] = self._boot_t_s + TIMESYNC_REQUEST_PERIOD_S

    def _refuse_interval(self, msg_id: int) -> int:
        """For an id without an ap_message, a STATUSTEXT naming it and MAV_RESULT_DENIED; else FAILED.

        As GCS_MAVLINK::set_message_interval in a SITL build: the text is sent while the command is
        handled, so it goes out before the COMMAND_ACK (which names only the command), as the real
        ArduCopter SITL was recorded doing. A message ArduPilot maps but this emulator does not
        stream is an emulator limit, refused with FAILED.
        """
        if msg_id in _AP_MESSAGE_IDS:
            return mav2.MAV_RESULT_FAILED
        mavlink_id = msg_id & 0xFFFFFFFF  # ArduPilot takes param1 as uint32_t
        self._statustext(mav2.MAV_SEVERITY_INFO, f"No ap_message for mavlink id ({mavlink_id})")
        return mav2.MAV_RESULT_DENIED

    def _max_rate_hz(self, msg_id: int) -> float:
        """HIGHRES_IMU stays near 50 Hz whatever is asked; the rest at most at the main loop rate."""
        return _HIGHRES_IMU_MAX_HZ if msg_id == mav2.MAVLINK_MSG_ID_HIGHRES_IMU else _LOOP_RATE_HZ

    def _streamable(self) -> frozenset[int]:
        """Stream group members, interval-only messages (HOME_POSITION needs a position), TIMESYNC."""
        if self.has_position_estimate:
            return _STREAMABLE
        return _STREAMABLE - {mav2.MAVLINK_MSG_ID_HOME_POSITION}
