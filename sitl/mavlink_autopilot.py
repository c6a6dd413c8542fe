"""The emulated autopilot's MAVLink side: machinery shared by the PX4 and ArduPilot flavours.

An emulated autopilot is a pure state machine with an injected clock (system 1, component 1,
MAVLink 2): ``receive(data, t_s)`` parses any bytes a client sent, ``outgoing(t_s, truth, imu,
baro)`` returns the frames it sends at that instant (heartbeat at 1 Hz, streams at their
intervals, acks, replies) and ``demand(t_s)`` what the inner loop must track. It never reads a
wall clock, so one object runs in lockstep and in real time; ``sitl.udp_transport`` carries its
bytes. ``sitl.px4`` and ``sitl.ardupilot`` hold what differs between the two.

Simplifications shared by both flavours: the estimator is the truth (attitude, rates, position;
the optional position noise is the only estimation error), sensor messages repeat the latest
sample handed in (or read the truth perfectly when none was), the magnetometer reads a fixed
Earth field, the battery never drains, there is no land detector (disarming is always accepted,
the vehicle never auto-disarms), and the whole parameter list goes out at once on
PARAM_REQUEST_LIST. The bundled pymavlink dialect has no TIMESYNC ``target_*`` extension fields,
so timesync replies carry none.

One link: every frame goes to every peer of the UDP endpoint (a companion, MAVSDK, a GCS). Frames
addressed to another system or to another component of this one (a GCS's COMMAND_LONG to the
companion, the companion's COMMAND_ACK back) and the STATUSTEXT of the other components of this
system are forwarded on that same link, as MAVLink routing forwards them (the real autopilots send
them only to the link where the target was heard; here the sender gets its own frame back, and
drops it). Broadcast messages of other components (their HEARTBEAT) are not forwarded.

MAVLink 2 signing (``enable_signing(key)``, as ArduPilot after SETUP_SIGNING): every frame sent is
signed, and every frame received unsigned, signed with another key or replayed is dropped and
counted (``stats.frames_bad_signature``), so it is neither handled nor forwarded. The signing state
survives the parser resets that follow malformed bytes (a reset must not reopen the replay window).

The pilot's RC: 16 channels, sticks centred (1500 µs on 1–4), switches low (1000 µs on 5–16),
17–18 unused; ``pilot_set_rc`` moves one; RC_CHANNELS carries them, at a requested interval or
(ArduPilot) in the RC_CHANNELS stream group. RC_CHANNELS_OVERRIDE from the GCS (system 255, as
ArduPilot's default MAV_GCS_SYSID) overrides channels for 3 s (ArduPilot's RC_OVERRIDE_TIME),
with the message's "ignore" and "release" values; the RC values move nothing else (no stick or
mode-switch input is emulated).
"""

from __future__ import annotations

import abc
import enum
import math
import struct
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Generic, NamedTuple, TypedDict, TypeVar

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.atmosphere import isa_altitude_m, isa_pressure_pa
from companion.errors import ConfigError
from companion.geometry import GRAVITY_M_S2, quat_normalize, quat_to_rotation, rotation_to_euler
from companion.measurements import BaroSample, ImuSample
from sitl.interfaces import ControlDemand, DemandKind, TruthState

AUTOPILOT_SYSTEM_ID = 1
AUTOPILOT_COMPONENT_ID = 1
HEARTBEAT_PERIOD_S = 1.0
FORCE_ARM_MAGIC = 21196
GCS_SYSTEM_ID = 255  # ArduPilot's MAV_GCS_SYSID default: the only sender of RC overrides
RC_CHANNELS_RECEIVED = 16
RC_OVERRIDE_TIME_S = 3.0  # ArduPilot's RC_OVERRIDE_TIME default
RC_UNUSED = 0xFFFF  # UINT16_MAX: channel not received / override field ignored

EARTH_RADIUS_M = 6378100.0  # ArduPilot's RADIUS_OF_EARTH (its LOCATION_SCALING_FACTOR)
EARTH_FIELD_NED_GAUSS = (0.21, 0.01, 0.43)  # a mid-latitude field; what the magnetometer reads
SEA_LEVEL_PRESSURE_PA = 101325.0
BARO_TEMPERATURE_C = 25.0

# SYS_STATUS sensors as the ArduPilot flavour reports them (RC and GPS added when modelled; PX4 fills
# its words its own way, sitl.px4)
SYS_STATUS_SENSORS = (
    mav2.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav2.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mav2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mav2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mav2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mav2.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mav2.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mav2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mav2.MAV_SYS_STATUS_AHRS
    | mav2.MAV_SYS_STATUS_SENSOR_BATTERY
    | mav2.MAV_SYS_STATUS_PREARM_CHECK
)


class SensorWords(NamedTuple):
    """SYS_STATUS's onboard_control_sensors_present, _enabled and _health bit words."""

    present: int
    enabled: int
    health: int


ModeT = TypeVar("ModeT", bound=enum.Enum)
MavMessage = Any  # a pymavlink message object (the dialect is untyped)


def _floats(*vectors: Sequence[float] | NDArray[np.float64]) -> list[float]:
    """The vectors' components in order, as Python floats (a message's x, y, z … fields)."""
    return [float(c) for v in vectors for c in v]


def _e7(deg: float) -> int:
    """Degrees in MAVLink's 1e-7 degree integers."""
    return round(deg * 1e7)


def _cm_s(v_m_s: Sequence[float] | NDArray[np.float64]) -> list[int]:
    """A velocity in MAVLink's integer cm/s."""
    return [round(float(c) * 100.0) for c in v_m_s]


# --------------------------------------------------------------------------- geography


@dataclass(frozen=True)
class HomePosition:
    """The geodetic position of the NED origin (the world origin, also the home position)."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float


def ned_to_global(home: HomePosition, p_ned_m: NDArray[np.float64]) -> tuple[float, float, float]:
    """``(lat_deg, lon_deg, alt_amsl_m)`` of a NED offset from ``home`` (flat Earth, as ArduPilot)."""
    lat = home.lat_deg + math.degrees(float(p_ned_m[0]) / EARTH_RADIUS_M)
    lon = home.lon_deg + math.degrees(
        float(p_ned_m[1]) / (EARTH_RADIUS_M * math.cos(math.radians(home.lat_deg)))
    )
    return lat, lon, home.alt_amsl_m - float(p_ned_m[2])


def global_to_ned(
    home: HomePosition, lat_deg: float, lon_deg: float, alt_amsl_m: float
) -> NDArray[np.float64]:
    """The NED offset from ``home`` of a geodetic position; the inverse of ``ned_to_global``."""
    north = math.radians(lat_deg - home.lat_deg) * EARTH_RADIUS_M
    east = math.radians(lon_deg - home.lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(home.lat_deg))
    return np.array([north, east, home.alt_amsl_m - alt_amsl_m])


def level_quaternion(yaw_rad: float) -> NDArray[np.float64]:
    """The level attitude with heading ``yaw_rad`` (w, x, y, z)."""
    return np.array([math.cos(0.5 * yaw_rad), 0.0, 0.0, math.sin(0.5 * yaw_rad)])


# --------------------------------------------------------------------------- parameters


class ParamType(enum.IntEnum):
    """MAV_PARAM_TYPE of a parameter."""

    UINT8 = 1
    INT8 = 2
    UINT16 = 3
    INT16 = 4
    UINT32 = 5
    INT32 = 6
    REAL32 = 9


_INT_RANGES = {
    ParamType.UINT8: ("<B", 0, 2**8 - 1),
    ParamType.INT8: ("<b", -(2**7), 2**7 - 1),
    ParamType.UINT16: ("<H", 0, 2**16 - 1),
    ParamType.INT16: ("<h", -(2**15), 2**15 - 1),
    ParamType.UINT32: ("<I", 0, 2**32 - 1),
    ParamType.INT32: ("<i", -(2**31), 2**31 - 1),
}


@dataclass(frozen=True)
class ParamSpec:
    """One autopilot parameter: name as the autopilot spells it, default, type, meaning with units."""

    name: str
    default: float
    param_type: ParamType
    meaning: str = ""


def encode_param_value(value: float, param_type: ParamType, bytewise: bool) -> float:
    """The ``param_value`` float on the wire: PX4 copies integer bytes (bytewise), ArduPilot casts."""
    if param_type is ParamType.REAL32 or not bytewise:
        return float(value)
    fmt = _INT_RANGES[param_type][0]
    raw = struct.pack(fmt, int(value)).ljust(4, b"\x00")
    return float(struct.unpack("<f", raw)[0])


def decode_param_value(wire: float, param_type: ParamType, bytewise: bool) -> float:
    """The parameter value carried by a wire ``param_value``; inverse of ``encode_param_value``."""
    if param_type is ParamType.REAL32 or not bytewise:
        return float(wire)
    fmt = _INT_RANGES[param_type][0]
    raw = struct.pack("<f", wire)[: struct.calcsize(fmt)]
    return float(struct.unpack(fmt, raw)[0])


class ParamTable:
    """The autopilot's parameters, in a fixed order (the PARAM_VALUE index)."""

    def __init__(self, specs: Sequence[ParamSpec], overrides: Mapping[str, float] | None = None) -> None:
        self._specs = {s.name: s for s in specs}
        self._order = [s.name for s in specs]
        self._values = {s.name: float(s.default) for s in specs}
        for name, value in (overrides or {}).items():
            if name not in self._specs:
                raise ConfigError(
                    "autopilot params", name, f"unknown parameter (known: {', '.join(self._order)})"
                )
            if not self.set(name, value):
                raise ConfigError("autopilot params", name, f"not a valid value: {value!r}")

    def __len__(self) -> int:
        return len(self._order)

    def __contains__(self, name: object) -> bool:
        return name in self._specs

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    @property
    def names(self) -> tuple[str, ...]:
        """Parameter names in index order."""
        return tuple(self._order)

    def spec(self, name: str) -> ParamSpec:
        """The specification of ``name``."""
        return self._specs[name]

    def index(self, name: str) -> int:
        """The PARAM_VALUE index of ``name``."""
        return self._order.index(name)

    def set(self, name: str, value: float) -> bool:
        """Set ``name`` (integers rounded and clipped to their type); False if unknown or not finite."""
        spec = self._specs.get(name)
        if spec is None or not math.isfinite(value):
            return False
        if spec.param_type is not ParamType.REAL32:
            _, lo, hi = _INT_RANGES[spec.param_type]
            value = float(min(max(round(value), lo), hi))
        self._values[name] = float(value)
        return True


# --------------------------------------------------------------------------- events and stats


class EventKind(enum.Enum):
    """What happened to the autopilot's state."""

    MODE_CHANGE = "mode_change"
    ARMED = "armed"
    DISARMED = "disarmed"
    FAILSAFE = "failsafe"
    REJECTED = "rejected"  # a mode change or arming request was refused


class ChangeSource(enum.Enum):
    """Who asked for a change."""

    GCS = "gcs"  # a MAVLink command or message (the companion, a ground station)
    PILOT = "pilot"  # the RC transmitter
    FAILSAFE = "failsafe"  # the autopilot itself


@dataclass(frozen=True)
class AutopilotEvent:
    """One timestamped state change, for the flight report."""

    t_s: float
    kind: EventKind
    mode: str
    armed: bool
    source: ChangeSource
    detail: str = ""

    def as_dict(self) -> dict[str, object]:
        """Plain JSON-ready fields (the enums as their values)."""
        return {**asdict(self), "kind": self.kind.value, "source": self.source.value}


@dataclass(frozen=True)
class LinkStats:
    """Counters of what arrived: good frames, dropped bytes, ignored setpoints."""

    frames_received: int
    frames_malformed: int
    frames_unknown: int
    setpoints_accepted: int
    setpoints_rejected: int
    frames_forwarded: int = 0  # addressed to another component or system, sent on
    frames_bad_signature: int = 0  # unsigned, wrongly signed or replayed while signing is on


@dataclass(frozen=True)
class PositionNoise:
    """GPS-like error on LOCAL_POSITION_NED: a Gauss-Markov position error and white velocity noise."""

    pos_std_m: float = 0.5
    vel_std_m_s: float = 0.1
    correlation_time_s: float = 10.0

    def __post_init__(self) -> None:
        """Reject negative spreads and a non-positive correlation time."""
        for name in ("pos_std_m", "vel_std_m_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError("PositionNoise", name, f"must be finite and ≥ 0, got {v!r}")
        if not (math.isfinite(self.correlation_time_s) and self.correlation_time_s > 0.0):
            raise ConfigError(
                "PositionNoise", "correlation_time_s", f"must be > 0, got {self.correlation_time_s!r}"
            )


def finite_int(x: float, default: int | None = None) -> int | None:
    """``round(x)`` or ``default`` for NaN/inf (MAVSDK sends NaN for unused command parameters)."""
    return round(x) if math.isfinite(x) else default


def _next_due(due_s: float, interval_s: float, t_s: float) -> float:
    """The next send time of a periodic message: keep the phase, never burst to catch up."""
    due_s += interval_s
    return due_s if due_s > t_s else t_s + interval_s


# --------------------------------------------------------------------------- the base


class AutopilotOptions(TypedDict, total=False):
    """How an emulated autopilot of either flavour is built (keyword arguments, each optional).

    ``boot_t_s``: the boot instant on the caller's clock; ``ekf_settle_s``: how long after boot
    the attitude estimate settles and the pre-arm checks pass (the flavour's default without);
    ``home``: the NED origin (the flavour's SITL home without); ``params``: overrides of the
    flavour's parameters; ``position_noise``: a GPS-like position estimate (none without);
    ``rng``: its noise; ``armed``: armed at boot.
    """

    boot_t_s: float
    ekf_settle_s: float
    home: HomePosition
    params: Mapping[str, float] | None
    position_noise: PositionNoise | None
    rng: np.random.Generator | None
    armed: bool


class MavlinkAutopilot(abc.ABC, Generic[ModeT]):
    """Heartbeat, message intervals, TIMESYNC, COMMAND_ACK, parameters, AUTOPILOT_VERSION, SYS_STATUS.

    Subclasses (one per flavour) decide modes, arming, setpoint handling, timeouts and the
    demand. Message rates are capped per flavour (``_max_rate_hz``); a message requested faster
    is sent at the cap and the request is still acknowledged.
    """

    _refused_result: int = mav2.MAV_RESULT_TEMPORARILY_REJECTED
    _unavailable_result: int = mav2.MAV_RESULT_DENIED
    _param_bytewise: bool = False
    _set_mode_ack_command: int = mav2.MAV_CMD_DO_SET_MODE
    _land_mode: ModeT | None = None
    _rtl_mode: ModeT | None = None
    _param_specs: Sequence[ParamSpec] = ()
    _default_home: HomePosition
    _default_ekf_settle_s: float
    _capabilities: int  # AUTOPILOT_VERSION's MAV_PROTOCOL_CAPABILITY bits
    _firmware: tuple[int, int, int, int]  # major, minor, patch, FIRMWARE_VERSION_TYPE

    def __init__(
        self,
        *,
        mode: ModeT,
        armed: bool = False,
        boot_t_s: float = 0.0,
        ekf_settle_s: float | None = None,
        home: HomePosition | None = None,
        params: Mapping[str, float] | None = None,
        position_noise: PositionNoise | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        """The options of ``AutopilotOptions``; ``None`` takes the flavour's default."""
        ekf_settle_s = self._default_ekf_settle_s if ekf_settle_s is None else ekf_settle_s
        if not math.isfinite(boot_t_s):
            raise ConfigError(type(self).__name__, "boot_t_s", f"must be finite, got {boot_t_s!r}")
        if not (math.isfinite(ekf_settle_s) and ekf_settle_s >= 0.0):
            raise ConfigError(type(self).__name__, "ekf_settle_s", f"must be ≥ 0, got {ekf_settle_s!r}")
        self._params = ParamTable(self._param_specs, params)
        self._mode = mode
        self._armed = armed
        self._boot_t_s = float(boot_t_s)
        self._ekf_settle_s = float(ekf_settle_s)
        self._home = self._default_home if home is None else home
        self._noise = position_noise
        self._aiding_lost = False  # the GPS-like aiding dropped (``set_velocity_aided``)
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self._events: list[AutopilotEvent] = []
        self._enc = mav2.MAVLink(None, srcSystem=AUTOPILOT_SYSTEM_ID, srcComponent=AUTOPILOT_COMPONENT_ID)
        self._dec = self._new_decoder()
        self._pending: list[bytes] = []
        self._after_ack: list[MavMessage] = []
        self._truth: TruthState | None = None
        self._imu: ImuSample | None = None
        self._baro: BaroSample | None = None
        self._pinned: dict[int, float | None] = {}
        self._intervals: dict[int, float] = {}
        self._next_due_s: dict[int, float] = {}
        self._next_heartbeat_s = -math.inf
        self._pos_err_ned = np.zeros(3)
        self._pos_err_t_s: float | None = None
        self._frames_received = 0
        self._frames_malformed = 0
        self._frames_unknown = 0
        self._setpoints_accepted = 0
        self._setpoints_rejected = 0
        self._hold_yaw_rad = 0.0
        self._frames_forwarded = 0
        self._frames_bad_signature = 0
        self._signing: Any = None  # the decoder's MAVLinkSigning once enable_signing was called
        self._rc_us = [1500] * 4 + [1000] * (RC_CHANNELS_RECEIVED - 4) + [RC_UNUSED] * 2
        self._rc_override: dict[int, tuple[int, float]] = {}  # channel index -> (µs, time set)
        self._builders: dict[int, Callable[[float], MavMessage | None]] = {
            mav2.MAVLINK_MSG_ID_SYS_STATUS: self._msg_sys_status,
            mav2.MAVLINK_MSG_ID_ATTITUDE: self._msg_attitude,
            mav2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._msg_attitude_quaternion,
            mav2.MAVLINK_MSG_ID_HIGHRES_IMU: self._msg_highres_imu,
            mav2.MAVLINK_MSG_ID_SCALED_IMU: self._msg_scaled_imu,
            mav2.MAVLINK_MSG_ID_RAW_IMU: self._msg_raw_imu,
            mav2.MAVLINK_MSG_ID_SCALED_PRESSURE: self._msg_scaled_pressure,
            mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._msg_local_position_ned,
            mav2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._msg_global_position_int,
            mav2.MAVLINK_MSG_ID_HOME_POSITION: self._msg_home_position,
            mav2.MAVLINK_MSG_ID_VFR_HUD: self._msg_vfr_hud,
            mav2.MAVLINK_MSG_ID_SYSTEM_TIME: self._msg_system_time,
            mav2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._msg_extended_sys_state,
            mav2.MAVLINK_MSG_ID_TIMESYNC: self._msg_timesync_request,
            mav2.MAVLINK_MSG_ID_SIMSTATE: self._msg_simstate,
            mav2.MAVLINK_MSG_ID_SIM_STATE: self._msg_sim_state,
            mav2.MAVLINK_MSG_ID_AHRS2: self._msg_ahrs2,
            mav2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION: self._msg_hil_state_quaternion,
            mav2.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._msg_autopilot_version,
            mav2.MAVLINK_MSG_ID_RC_CHANNELS: self._msg_rc_channels,
            mav2.MAVLINK_MSG_ID_ODOMETRY: self._msg_odometry,
            mav2.MAVLINK_MSG_ID_EKF_STATUS_REPORT: self._msg_ekf_status_report,
            mav2.MAVLINK_MSG_ID_ESTIMATOR_STATUS: self._msg_estimator_status,
            mav2.MAVLINK_MSG_ID_GPS_RAW_INT: self._msg_gps_raw_int,
        }
        self._handlers: dict[str, Callable[[MavMessage, float], None]] = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "TIMESYNC": self._on_timesync,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_SET": self._on_param_set,
            "SET_ATTITUDE_TARGET": self._on_attitude_target,
            "REQUEST_DATA_STREAM": self._on_request_data_stream,
            "RC_CHANNELS_OVERRIDE": self._on_rc_channels_override,
        }
        self._refresh_schedule(None)

    # ------------------------------------------------------------------ public contract

    def receive(self, data: bytes, t_s: float) -> None:
        """Parse whole MAVLink frames (a datagram's worth); malformed bytes are dropped and counted."""
        self._advance(t_s)
        try:
            msgs = self._dec.parse_buffer(data) or []
        except (mav2.MAVError, struct.error, ValueError, IndexError, TypeError):
            self._frames_malformed += 1
            self._dec = self._new_decoder()
            return
        if self._dec.buf_len() > 0:  # a truncated frame at the end of the datagram
            self._frames_malformed += 1
            self._dec = self._new_decoder()
        for msg in msgs:
            mtype = msg.get_type()
            if mtype == "BAD_DATA":
                if "signature" in str(getattr(msg, "reason", "")).lower():
                    self._frames_bad_signature += 1
                else:
                    self._frames_malformed += 1
                continue
            if mtype.startswith("UNKNOWN_"):
                self._frames_unknown += 1
                continue
            self._frames_received += 1
            if (msg.get_srcSystem(), msg.get_srcComponent()) == (AUTOPILOT_SYSTEM_ID, AUTOPILOT_COMPONENT_ID):
                continue  # our own frames reflected back
            if self._forward(msg):
                continue  # what is left is addressed to us (or to everyone): handlers need not check
            handler = self._handlers.get(mtype)
            if handler is None:
                continue
            try:
                handler(msg, t_s)
            except (ValueError, OverflowError, TypeError, struct.error):
                self._frames_malformed += 1  # a well-formed frame with values no field accepts

    def outgoing(
        self, t_s: float, truth: TruthState, imu: ImuSample | None = None, baro: BaroSample | None = None
    ) -> list[bytes]:
        """The MAVLink frames sent at ``t_s``: replies first, then the heartbeat, then due streams."""
        self._truth = truth
        if imu is not None:
            self._imu = imu
        if baro is not None:
            self._baro = baro
        self._advance(t_s)
        frames = self._pending
        self._pending = []
        if t_s >= self._next_heartbeat_s:
            frames.append(self._pack(self._heartbeat_message()))
            self._next_heartbeat_s = _next_due(self._next_heartbeat_s, HEARTBEAT_PERIOD_S, t_s)
        for msg_id, interval_s in self._intervals.items():
            due_s = self._next_due_s[msg_id]
            if t_s < due_s:
                continue
            msg = self._builders[msg_id](t_s)
            if msg is not None:
                frames.append(self._pack(msg))
            self._next_due_s[msg_id] = self._next_send_s(msg_id, due_s, interval_s, t_s)
        return frames

    def _on_interval_changed(self, msg_id: int) -> None:
        """A stream's interval was set anew (it restarts at once): a flavour's scheduler forgets it."""

    def _next_send_s(self, msg_id: int, due_s: float, interval_s: float, t_s: float) -> float:
        """When the stream ``msg_id``, due at ``due_s`` and sent at ``t_s``, is due next."""
        return _next_due(due_s, interval_s, t_s)

    def enable_signing(self, key: bytes, link_id: int = 0, unix_time_s: float | None = None) -> None:
        """Sign every frame sent with ``key`` and drop every received frame not signed with it."""
        if len(key) != 32:
            raise ConfigError(type(self).__name__, "signing key", f"must be 32 bytes, got {len(key)}")
        now_s = time.time() if unix_time_s is None else unix_time_s
        # MAVLink 2 signing timestamps: 10 µs units since 2015-01-01 (unix 1420070400)
        timestamp = int(max(now_s - 1420070400, 0.0) * 100_000)
        out = self._enc.signing
        out.secret_key, out.sign_outgoing, out.link_id, out.timestamp = key, True, link_id, timestamp
        self._signing = self._dec.signing
        self._signing.secret_key, self._signing.timestamp = key, timestamp
        self._signing.allow_unsigned_callback = None

    @property
    def signing(self) -> bool:
        """Whether frames are signed and checked."""
        return self._signing is not None

    def demand(self, t_s: float) -> ControlDemand:
        """What the inner loop must track at ``t_s`` (motors off whenever disarmed)."""
        self._advance(t_s)
        if not self._armed:
            return ControlDemand(kind=DemandKind.MOTORS_OFF)
        return self._mode_demand(t_s)

    @property
    def events(self) -> tuple[AutopilotEvent, ...]:
        """Mode changes, arming and failsafes so far, oldest first."""
        return tuple(self._events)

    @property
    def mode(self) -> ModeT:
        """The current flight mode."""
        return self._mode

    @property
    def armed(self) -> bool:
        """Whether the motors are armed."""
        return self._armed

    @property
    def stats(self) -> LinkStats:
        """Counters of received frames and setpoints."""
        return LinkStats(
            frames_received=self._frames_received,
            frames_malformed=self._frames_malformed,
            frames_unknown=self._frames_unknown,
            setpoints_accepted=self._setpoints_accepted,
            setpoints_rejected=self._setpoints_rejected,
            frames_forwarded=self._frames_forwarded,
            frames_bad_signature=self._frames_bad_signature,
        )

    @property
    def has_position_estimate(self) -> bool:
        """Whether the autopilot has a horizontal position (GPS-like LOCAL_POSITION_NED enabled)."""
        return self._noise is not None

    @property
    def velocity_aided(self) -> bool:
        """Whether its estimator's horizontal velocity is GPS-aided now (a position estimate, not lost)."""
        return self._noise is not None and not self._aiding_lost

    def set_velocity_aided(self, aided: bool) -> None:
        """Lose (False) or regain the GPS-like aiding: while lost the estimator's status says not aided
        at once, and the estimate goes on (as PX4's EKF2 sends ODOMETRY, and ArduCopter's EKF3
        LOCAL_POSITION_NED for 15 s, dead-reckoned; here the truth with its noise, not to be fused)."""
        self._aiding_lost = not aided

    def param(self, name: str) -> float:
        """The current value of parameter ``name`` (KeyError if the flavour has none of that name)."""
        return self._params[name]

    def message_interval_s(self, msg_id: int) -> float | None:
        """The interval at which ``msg_id`` is streamed now, None when it is not."""
        return self._intervals.get(msg_id)

    def pilot_set_mode(self, mode: ModeT, t_s: float) -> bool:
        """A mode change from the RC transmitter (same checks as from MAVLink); True if accepted."""
        self._advance(t_s)
        return self._request_mode(mode, t_s, ChangeSource.PILOT) == mav2.MAV_RESULT_ACCEPTED

    def pilot_arm(self, arm: bool, t_s: float) -> bool:
        """Arming or disarming from the RC transmitter; True if accepted."""
        self._advance(t_s)
        return self._request_arm(arm, False, t_s, ChangeSource.PILOT) == mav2.MAV_RESULT_ACCEPTED

    def pilot_set_rc(self, channel: int, pwm_us: int, t_s: float) -> None:
        """Move RC ``channel`` (1–18) of the pilot's transmitter to ``pwm_us`` (800–2200 µs)."""
        self._advance(t_s)
        if not 1 <= channel <= len(self._rc_us):
            raise ConfigError("pilot_set_rc", "channel", f"must be in 1..{len(self._rc_us)}, got {channel}")
        if not 800 <= pwm_us <= 2200:
            raise ConfigError("pilot_set_rc", "pwm_us", f"must be in 800..2200 µs, got {pwm_us}")
        self._rc_us[channel - 1] = int(pwm_us)

    def rc_us(self, channel: int, t_s: float) -> int:
        """What RC_CHANNELS reports for ``channel`` (1–18) at ``t_s``: an unexpired override, else the RC."""
        override = self._rc_override.get(channel - 1)
        if override is not None and t_s - override[1] <= RC_OVERRIDE_TIME_S:
            return override[0]
        return self._rc_us[channel - 1]

    # ------------------------------------------------------------------ flavour hooks

    @abc.abstractmethod
    def _heartbeat_message(self) -> MavMessage:
        """This flavour's HEARTBEAT."""

    @abc.abstractmethod
    def _mode_from_command(self, p2: float, p3: float) -> ModeT | None:
        """The mode DO_SET_MODE (custom bit set) asks for, None if it names no mode of this flavour."""

    @abc.abstractmethod
    def _mode_from_custom(self, custom_mode: int) -> ModeT | None:
        """The mode SET_MODE (custom bit set) asks for, None if it names no mode of this flavour."""

    @abc.abstractmethod
    def _admit_mode(self, mode: ModeT, t_s: float) -> tuple[ModeT | None, str]:
        """The mode actually entered for a request of ``mode`` (None: refused) and the reason."""

    @abc.abstractmethod
    def _arm_refusal(self, force: bool, t_s: float) -> str:
        """Why arming is refused now ('' when it is allowed)."""

    @abc.abstractmethod
    def _mode_demand(self, t_s: float) -> ControlDemand:
        """The demand of the current mode while armed."""

    @abc.abstractmethod
    def _on_attitude_target(self, msg: MavMessage, t_s: float) -> None:
        """Handle SET_ATTITUDE_TARGET."""

    @abc.abstractmethod
    def _default_interval_s(self, msg_id: int) -> float | None:
        """The interval of ``msg_id`` when no SET_MESSAGE_INTERVAL pinned one (None: not sent)."""

    @abc.abstractmethod
    def _max_rate_hz(self, msg_id: int) -> float:
        """The fastest this flavour sends ``msg_id``."""

    @abc.abstractmethod
    def _streamable(self) -> frozenset[int]:
        """Message ids this flavour can send on request or at an interval."""

    def _update(self, t_s: float) -> None:
        """Fire timeouts due at ``t_s`` (failsafes)."""

    def _on_mode_entered(self, old: ModeT, new: ModeT, t_s: float, source: ChangeSource) -> None:
        """Reset per-mode state when ``new`` is entered."""

    def _on_param_changed(self, name: str, t_s: float) -> None:
        """React to a parameter set over MAVLink."""

    def _on_request_data_stream(self, msg: MavMessage, t_s: float) -> None:
        """Handle REQUEST_DATA_STREAM (ignored unless the flavour supports it)."""

    def _system_status(self) -> int:
        """HEARTBEAT ``system_status``."""
        return mav2.MAV_STATE_ACTIVE if self._armed else mav2.MAV_STATE_STANDBY

    def _rc_present(self) -> bool:
        """Whether the pilot's RC receiver is modelled (RC_CHANNELS and its SYS_STATUS bit only then)."""
        return True

    # ------------------------------------------------------------------ state changes

    def _advance(self, t_s: float) -> None:
        """Let timeouts fire before anything else happens at ``t_s``."""
        self._update(t_s)

    def _record(self, t_s: float, kind: EventKind, source: ChangeSource, detail: str = "") -> None:
        """Append one event with the state after it."""
        self._events.append(AutopilotEvent(t_s, kind, self._mode.name, self._armed, source, detail))

    def _set_mode(self, mode: ModeT, t_s: float, source: ChangeSource, detail: str = "") -> None:
        """Enter ``mode`` (no event if already in it)."""
        if mode == self._mode:
            return
        old = self._mode
        self._mode = mode
        self._hold_yaw_rad = self._yaw_now()
        self._on_mode_entered(old, mode, t_s, source)
        self._record(t_s, EventKind.MODE_CHANGE, source, detail or f"{old.name} -> {mode.name}")

    def _set_armed(self, armed: bool, t_s: float, source: ChangeSource, detail: str = "") -> None:
        """Arm or disarm (no event if unchanged)."""
        if armed == self._armed:
            return
        self._armed = armed
        self._hold_yaw_rad = self._yaw_now()
        self._record(t_s, EventKind.ARMED if armed else EventKind.DISARMED, source, detail)

    def _request_mode(self, mode: ModeT | None, t_s: float, source: ChangeSource) -> int:
        """Try a mode change; the MAV_RESULT to acknowledge."""
        if mode is None:
            self._record(t_s, EventKind.REJECTED, source, "mode change to an unknown mode")
            return self._refused_result
        entered, reason = self._admit_mode(mode, t_s)
        if entered is None:
            self._statustext(mav2.MAV_SEVERITY_WARNING, reason)
            self._record(t_s, EventKind.REJECTED, source, reason)
            return self._refused_result
        self._set_mode(entered, t_s, source)
        return mav2.MAV_RESULT_ACCEPTED

    def _request_arm(self, arm: bool, force: bool, t_s: float, source: ChangeSource) -> int:
        """Try arming or disarming; the MAV_RESULT to acknowledge."""
        if not arm:
            self._set_armed(False, t_s, source)
            return mav2.MAV_RESULT_ACCEPTED
        if self._armed:
            return mav2.MAV_RESULT_ACCEPTED
        reason = self._arm_refusal(force, t_s)
        if reason:
            self._statustext(mav2.MAV_SEVERITY_CRITICAL, reason)
            self._record(t_s, EventKind.REJECTED, source, reason)
            return self._refused_result
        self._set_armed(True, t_s, source, "forced" if force else "")
        return mav2.MAV_RESULT_ACCEPTED

    # ------------------------------------------------------------------ time and truth

    def _since_boot_s(self, t_s: float) -> float:
        """Seconds since the autopilot booted (never negative)."""
        return max(t_s - self._boot_t_s, 0.0)

    def _boot_ms(self, t_s: float) -> int:
        """``time_boot_ms`` (wraps at 2³²)."""
        return int(self._since_boot_s(t_s) * 1e3) & 0xFFFFFFFF

    def _boot_us(self, t_s: float) -> int:
        """``time_usec`` since boot."""
        return int(self._since_boot_s(t_s) * 1e6)

    def _boot_ns(self, t_s: float) -> int:
        """Nanoseconds since boot (the TIMESYNC clock of both autopilots)."""
        return round(self._since_boot_s(t_s) * 1e9)

    def _ekf_settled(self, t_s: float) -> bool:
        """Whether the attitude estimate has converged since boot."""
        return self._since_boot_s(t_s) >= self._ekf_settle_s

    @property
    def _state(self) -> TruthState:
        """The latest truth: every message builder runs after one arrived (``outgoing`` hands one in,
        ``MAV_CMD_REQUEST_MESSAGE`` is refused before)."""
        assert self._truth is not None
        return self._truth

    def _yaw_now(self) -> float:
        """The estimated heading (the truth's), 0 before any truth arrived."""
        if self._truth is None:
            return 0.0
        return rotation_to_euler(quat_to_rotation(self._truth.q_body_to_ned))[2]

    def _imu_now(self, t_s: float) -> tuple[float, NDArray[np.float64], NDArray[np.float64]]:
        """``(t_s, gyro_frd, accel_frd)`` of the latest IMU sample (the truth's when none came)."""
        if self._imu is not None:
            return self._imu.t_s, self._imu.gyro_frd_rad_s, self._imu.accel_frd_m_s2
        return t_s, self._state.omega_frd_rad_s, self._state.specific_force_frd_m_s2

    def _baro_now(self) -> tuple[float, float]:
        """``(pressure_pa, temperature_c)`` of the latest baro sample (the ISA's when none came)."""
        if self._baro is not None:
            return self._baro.pressure_pa, self._baro.temperature_c
        return isa_pressure_pa(self._home.alt_amsl_m - float(self._state.p_ned_m[2])), BARO_TEMPERATURE_C

    def _mag_body_gauss(self) -> NDArray[np.float64]:
        """The fixed Earth field seen in the body frame."""
        return quat_to_rotation(self._state.q_body_to_ned).T @ np.array(EARTH_FIELD_NED_GAUSS)

    def _position_estimate(self, t_s: float) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """GPS-like ``(p_ned, v_ned)`` or None without a position estimate (advances the noise)."""
        if self._noise is None or self._truth is None:
            return None
        noise = self._noise
        dt = 0.0 if self._pos_err_t_s is None else max(t_s - self._pos_err_t_s, 0.0)
        if self._pos_err_t_s is None:
            self._pos_err_ned = noise.pos_std_m * self._rng.standard_normal(3)
        elif dt > 0.0:
            phi = math.exp(-dt / noise.correlation_time_s)
            self._pos_err_ned = phi * self._pos_err_ned + math.sqrt(
                1.0 - phi * phi
            ) * noise.pos_std_m * self._rng.standard_normal(3)
        self._pos_err_t_s = t_s
        p = self._truth.p_ned_m + self._pos_err_ned
        v = self._truth.v_ned_m_s + noise.vel_std_m_s * self._rng.standard_normal(3)
        return p, v

    # ------------------------------------------------------------------ encoding

    def _new_decoder(self) -> Any:
        """A fresh robust MAVLink 2 parser (keeping the signing state: key and replay window)."""
        dec = mav2.MAVLink(None, srcSystem=AUTOPILOT_SYSTEM_ID, srcComponent=AUTOPILOT_COMPONENT_ID)
        dec.robust_parsing = True
        signing = getattr(self, "_signing", None)  # None while __init__ builds the first decoder
        if signing is not None:
            dec.signing = signing
        return dec

    def _pack(self, msg: MavMessage) -> bytes:
        """One MAVLink 2 frame of ``msg`` from system 1, component 1."""
        frame = bytes(msg.pack(self._enc))
        self._enc.seq = (self._enc.seq + 1) % 256
        self._enc.total_packets_sent += 1
        self._enc.total_bytes_sent += len(frame)
        return frame

    def _emit(self, msg: MavMessage) -> None:
        """Queue ``msg`` for the next ``outgoing``."""
        self._pending.append(self._pack(msg))

    def _statustext(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT (truncated to the 50 characters the message holds)."""
        self._emit(self._enc.statustext_encode(severity, text.encode("ascii", "replace")[:50]))

    def _refresh_schedule(self, t_s: float | None) -> None:
        """Recompute the streamed intervals after a request; changed ones restart at ``t_s``."""
        start = -math.inf if t_s is None else t_s
        wanted: dict[int, float] = {}
        for msg_id in self._streamable():
            interval = self._pinned[msg_id] if msg_id in self._pinned else self._default_interval_s(msg_id)
            if interval is None or not interval > 0.0:
                continue
            wanted[msg_id] = max(interval, 1.0 / self._max_rate_hz(msg_id))
        for msg_id, interval in wanted.items():
            if self._intervals.get(msg_id) != interval:
                self._next_due_s[msg_id] = start
                self._on_interval_changed(msg_id)
        self._intervals = wanted
        self._next_due_s = {k: v for k, v in self._next_due_s.items() if k in wanted}

    # ------------------------------------------------------------------ message handlers

    @staticmethod
    def _addressed_to_me(target_system: int, target_component: int) -> bool:
        """Whether a targeted message is for this autopilot (or broadcast)."""
        return target_system in (0, AUTOPILOT_SYSTEM_ID) and target_component in (0, AUTOPILOT_COMPONENT_ID)

    def _forward(self, msg: MavMessage) -> bool:
        """Send on a frame addressed to someone else (True: it is not ours to handle)."""
        fields = msg.get_fieldnames()
        if "target_system" in fields:
            target_system = msg.target_system
            target_component = msg.target_component if "target_component" in fields else 0
            if self._addressed_to_me(target_system, target_component):
                return False
        elif msg.get_type() != "STATUSTEXT" or msg.get_srcSystem() != AUTOPILOT_SYSTEM_ID:
            return False
        self._pending.append(bytes(msg.get_msgbuf()))
        self._frames_forwarded += 1
        return True

    def _on_rc_channels_override(self, msg: MavMessage, t_s: float) -> None:
        """RC_CHANNELS_OVERRIDE from the GCS: 1–8 UINT16_MAX ignore, 0 release; 9–18 0/UINT16_MAX ignore."""
        if msg.get_srcSystem() != GCS_SYSTEM_ID:
            return
        for i in range(len(self._rc_us)):
            value = int(getattr(msg, f"chan{i + 1}_raw"))
            release = value == 0 if i < 8 else value == RC_UNUSED - 1
            if release:
                self._rc_override.pop(i, None)
            elif value not in (0, RC_UNUSED):
                self._rc_override[i] = (value, t_s)

    def _ack(self, command: int, result: int, msg: MavMessage) -> None:
        """Queue the COMMAND_ACK of ``command`` to the sender of ``msg``, then any follow-ups."""
        self._emit(
            self._enc.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        )
        for follow_up in self._after_ack:
            self._emit(follow_up)
        self._after_ack = []

    def _on_command_long(self, msg: MavMessage, t_s: float) -> None:
        """Handle COMMAND_LONG: every command addressed to us gets exactly one COMMAND_ACK."""
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._ack(msg.command, self._handle_command(msg.command, params, t_s), msg)

    def _on_command_int(self, msg: MavMessage, t_s: float) -> None:
        """Handle COMMAND_INT like COMMAND_LONG (x, y as integers)."""
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self._ack(msg.command, self._handle_command(msg.command, params, t_s), msg)

    def _handle_command(self, command: int, p: tuple[float, ...], t_s: float) -> int:
        """Execute one command; the MAV_RESULT."""
        if command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._cmd_set_message_interval(p[0], p[1], t_s)
        if command == mav2.MAV_CMD_GET_MESSAGE_INTERVAL:
            msg_id = finite_int(p[0])
            if msg_id is None:
                return mav2.MAV_RESULT_FAILED
            interval = self._intervals.get(msg_id)
            interval_us = -1 if interval is None else round(interval * 1e6)
            self._after_ack.append(self._enc.message_interval_encode(msg_id, interval_us))
            return mav2.MAV_RESULT_ACCEPTED
        if command == mav2.MAV_CMD_REQUEST_MESSAGE:
            return self._cmd_request_message(finite_int(p[0]), t_s)
        if command == mav2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._after_ack.append(self._msg_autopilot_version(t_s))
            return mav2.MAV_RESULT_ACCEPTED
        if command == mav2.MAV_CMD_COMPONENT_ARM_DISARM:
            arm = finite_int(p[0], 0)
            if arm not in (0, 1):
                return mav2.MAV_RESULT_DENIED
            force = finite_int(p[1], 0) == FORCE_ARM_MAGIC
            return self._request_arm(arm == 1, force, t_s, ChangeSource.GCS)
        if command == mav2.MAV_CMD_DO_SET_MODE:
            custom = (finite_int(p[0], 0) or 0) & mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            mode = self._mode_from_command(p[1], p[2]) if custom else None
            return self._request_mode(mode, t_s, ChangeSource.GCS)
        if command == mav2.MAV_CMD_NAV_LAND and self._land_mode is not None:
            return self._request_mode(self._land_mode, t_s, ChangeSource.GCS)
        if command == mav2.MAV_CMD_NAV_RETURN_TO_LAUNCH and self._rtl_mode is not None:
            return self._request_mode(self._rtl_mode, t_s, ChangeSource.GCS)
        return mav2.MAV_RESULT_UNSUPPORTED

    def _cmd_set_message_interval(self, msg_id_f: float, interval_us: float, t_s: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL: −1 stops, 0 restores the default, > 0 sets (µs)."""
        msg_id = finite_int(msg_id_f)
        if msg_id is None or not math.isfinite(interval_us):
            return mav2.MAV_RESULT_FAILED
        if msg_id not in self._streamable():
            return self._refuse_interval(msg_id)
        if interval_us < 0.0:
            self._pinned[msg_id] = None
        elif interval_us == 0.0:
            self._pinned.pop(msg_id, None)
        else:
            self._pinned[msg_id] = interval_us * 1e-6
        self._refresh_schedule(t_s)
        return mav2.MAV_RESULT_ACCEPTED

    def _refuse_interval(self, msg_id: int) -> int:
        """The MAV_RESULT for a SET_MESSAGE_INTERVAL of a message this flavour does not stream."""
        return mav2.MAV_RESULT_FAILED

    def _cmd_request_message(self, msg_id: int | None, t_s: float) -> int:
        """MAV_CMD_REQUEST_MESSAGE: send one instance of ``msg_id`` after the ack."""
        if msg_id == mav2.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._after_ack.append(self._msg_autopilot_version(t_s))
            return mav2.MAV_RESULT_ACCEPTED
        if msg_id is None or msg_id not in self._streamable() or self._truth is None:
            return self._unavailable_result
        msg = self._builders[msg_id](t_s)
        if msg is None:
            return self._unavailable_result
        self._after_ack.append(msg)
        return mav2.MAV_RESULT_ACCEPTED

    def _on_set_mode(self, msg: MavMessage, t_s: float) -> None:
        """Handle the SET_MODE message (acknowledged like the flavour does)."""
        custom = msg.base_mode & mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        mode = self._mode_from_custom(msg.custom_mode) if custom else None
        self._ack(self._set_mode_ack_command, self._request_mode(mode, t_s, ChangeSource.GCS), msg)

    def _on_timesync(self, msg: MavMessage, t_s: float) -> None:
        """Answer a TIMESYNC request (tc1 = 0) with tc1 = own boot time in ns and ts1 echoed."""
        if msg.tc1 == 0:
            self._emit(self._enc.timesync_encode(self._boot_ns(t_s), msg.ts1))

    def _param_value(self, name: str) -> MavMessage:
        """PARAM_VALUE of ``name``."""
        spec = self._params.spec(name)
        wire = encode_param_value(self._params[name], spec.param_type, self._param_bytewise)
        return self._enc.param_value_encode(
            name.encode("ascii"), wire, int(spec.param_type), len(self._params), self._params.index(name)
        )

    def _on_param_request_read(self, msg: MavMessage, t_s: float) -> None:
        """Answer PARAM_REQUEST_READ by index (≥ 0) or by name; unknown names get no answer."""
        if msg.param_index >= 0:
            if msg.param_index >= len(self._params):
                return
            name = self._params.names[msg.param_index]
        else:
            name = msg.param_id
            if name not in self._params:
                return
        self._emit(self._param_value(name))

    def _on_param_request_list(self, msg: MavMessage, t_s: float) -> None:
        """Send every parameter (at once, where the real autopilots pace them)."""
        for name in self._params.names:
            self._emit(self._param_value(name))

    def _on_param_set(self, msg: MavMessage, t_s: float) -> None:
        """Set a parameter and echo its new value; unknown names get no answer."""
        name = msg.param_id
        if name not in self._params:
            return
        spec = self._params.spec(name)
        value = decode_param_value(msg.param_value, spec.param_type, self._param_bytewise)
        if self._params.set(name, value):
            self._on_param_changed(name, t_s)
        self._emit(self._param_value(name))

    # ------------------------------------------------------------------ message builders

    def _heartbeat(self, autopilot: int, mode_flags: int, custom_mode: int) -> MavMessage:
        """A quadrotor's HEARTBEAT: ``mode_flags`` with the custom-mode bit, and the armed bit when armed."""
        base = mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mode_flags
        if self._armed:
            base |= mav2.MAV_MODE_FLAG_SAFETY_ARMED
        return self._enc.heartbeat_encode(
            mav2.MAV_TYPE_QUADROTOR, autopilot, base, custom_mode, self._system_status(), 3
        )

    def _msg_sys_status(self, t_s: float) -> MavMessage:
        """SYS_STATUS with a full battery and the flavour's sensor words."""
        words = self._sensor_words(t_s)
        return self._enc.sys_status_encode(*words, 200, 16200, -1, 100, 0, 0, 0, 0, 0, 0)

    def _sensor_words(self, t_s: float) -> SensorWords:
        """SYS_STATUS present/enabled/health: IMU, mag, baro, controllers, battery, AHRS and the
        pre-arm check present and enabled; RC and GPS when modelled; the AHRS unhealthy until the
        estimate settled, the pre-arm bit while arming would be refused."""
        present = SYS_STATUS_SENSORS
        if self._rc_present():
            present |= mav2.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
        if self.has_position_estimate:
            present |= mav2.MAV_SYS_STATUS_SENSOR_GPS | mav2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
        health = present
        if not self._ekf_settled(t_s):
            health &= ~mav2.MAV_SYS_STATUS_AHRS
        if self._prearm_failing(t_s):
            health &= ~mav2.MAV_SYS_STATUS_PREARM_CHECK
        return SensorWords(present, present, health)

    def _prearm_failing(self, t_s: float) -> bool:
        """Whether SYS_STATUS shows the pre-arm check failing: disarmed and arming would be refused."""
        return not self._armed and bool(self._arm_refusal(False, t_s))

    def _estimated_attitude(self) -> NDArray[np.float64]:
        """The attitude estimate the autopilot reports (body → NED, w x y z): the truth here."""
        return quat_normalize(self._state.q_body_to_ned)

    def _msg_attitude(self, t_s: float) -> MavMessage:
        """ATTITUDE (Euler angles and body rates of the estimate)."""
        s = self._state
        roll, pitch, yaw = rotation_to_euler(quat_to_rotation(self._estimated_attitude()))
        return self._enc.attitude_encode(self._boot_ms(s.t_s), roll, pitch, yaw, *_floats(s.omega_frd_rad_s))

    def _msg_attitude_quaternion(self, t_s: float) -> MavMessage:
        """ATTITUDE_QUATERNION (body → NED, w x y z) of the estimate."""
        s = self._state
        q = self._estimated_attitude()
        return self._enc.attitude_quaternion_encode(self._boot_ms(s.t_s), *_floats(q, s.omega_frd_rad_s))

    def _msg_highres_imu(self, t_s: float) -> MavMessage:
        """HIGHRES_IMU of the latest IMU and baro samples (time_usec of the IMU sample)."""
        t_imu, gyro, accel = self._imu_now(t_s)
        mag = self._mag_body_gauss()
        pressure_pa, temp_c = self._baro_now()
        return self._enc.highres_imu_encode(
            self._boot_us(t_imu),
            *_floats(accel, gyro, mag),
            pressure_pa / 100.0,
            0.0,
            isa_altitude_m(pressure_pa),
            temp_c,
            0x1FFF,
        )

    def _imu_ints(self, t_s: float) -> tuple[float, list[int]]:
        """The IMU in RAW_IMU/SCALED_IMU units: mG, mrad/s, mGauss (int16, as ArduPilot scales)."""
        t_imu, gyro, accel = self._imu_now(t_s)
        mag = self._mag_body_gauss()
        values = (
            [a * 1000.0 / GRAVITY_M_S2 for a in accel]
            + [g * 1000.0 for g in gyro]
            + [m * 1000.0 for m in mag]
        )
        return t_imu, [int(min(max(round(float(v)), -32768), 32767)) for v in values]

    def _msg_raw_imu(self, t_s: float) -> MavMessage:
        """RAW_IMU (time_usec of the IMU sample)."""
        t_imu, v = self._imu_ints(t_s)
        return self._enc.raw_imu_encode(self._boot_us(t_imu), *v)

    def _msg_scaled_imu(self, t_s: float) -> MavMessage:
        """SCALED_IMU (time_boot_ms of the IMU sample)."""
        t_imu, v = self._imu_ints(t_s)
        return self._enc.scaled_imu_encode(self._boot_ms(t_imu), *v)

    def _msg_scaled_pressure(self, t_s: float) -> MavMessage:
        """SCALED_PRESSURE of the latest baro sample (hPa, cdegC)."""
        pressure_pa, temp_c = self._baro_now()
        t_baro = self._baro.t_s if self._baro is not None else t_s
        return self._enc.scaled_pressure_encode(
            self._boot_ms(t_baro), pressure_pa / 100.0, 0.0, round(temp_c * 100.0)
        )

    def _msg_local_position_ned(self, t_s: float) -> MavMessage | None:
        """LOCAL_POSITION_NED with GPS-like noise (only with a position estimate)."""
        est = self._position_estimate(t_s)
        if est is None:
            return None
        p, v = est
        return self._enc.local_position_ned_encode(self._boot_ms(t_s), *_floats(p, v))

    def _msg_global_position_int(self, t_s: float) -> MavMessage | None:
        """GLOBAL_POSITION_INT of the noisy position (only with a position estimate)."""
        est = self._position_estimate(t_s)
        if est is None:
            return None
        p, v = est
        lat, lon, alt = ned_to_global(self._home, p)
        heading_cdeg = round(math.degrees(self._yaw_now()) % 360.0 * 100.0) % 36000
        return self._enc.global_position_int_encode(
            self._boot_ms(t_s),
            _e7(lat),
            _e7(lon),
            round(alt * 1e3),
            round(-float(p[2]) * 1e3),
            *_cm_s(v),
            heading_cdeg,
        )

    def _msg_odometry(self, t_s: float) -> MavMessage | None:
        """ODOMETRY as PX4's EKF2 sends it: NED pose and velocity, their variances, quality 0 (unset)."""
        est = self._position_estimate(t_s)
        if est is None or self._noise is None:
            return None
        p, v = est
        pos_var, vel_var = self._noise.pos_std_m**2, max(self._noise.vel_std_m_s, 1e-3) ** 2
        pose_cov = [0.0] * 21
        vel_cov = [0.0] * 21
        for i in (0, 6, 11):
            pose_cov[i], vel_cov[i] = pos_var, vel_var
        q = self._state.q_body_to_ned
        return self._enc.odometry_encode(
            self._boot_us(t_s),
            mav2.MAV_FRAME_LOCAL_NED,
            mav2.MAV_FRAME_LOCAL_NED,
            *_floats(p),
            _floats(q),
            *_floats(v),
            *_floats(self._state.omega_frd_rad_s),
            pose_cov,
            vel_cov,
            0,
            mav2.MAV_ESTIMATOR_TYPE_AUTOPILOT,
            0,
        )

    def _msg_gps_raw_int(self, t_s: float) -> MavMessage | None:
        """GPS_RAW_INT of the GPS-like receiver (only with one): a 3D fix while aided, none while lost."""
        if self._noise is None:
            return None
        lat, lon, alt = ned_to_global(self._home, self._state.p_ned_m)
        fix, sats = (mav2.GPS_FIX_TYPE_3D_FIX, 10) if self.velocity_aided else (mav2.GPS_FIX_TYPE_NO_FIX, 0)
        return self._enc.gps_raw_int_encode(
            self._boot_us(t_s), fix, _e7(lat), _e7(lon), round(alt * 1e3), 121, 200, 0, 0, sats
        )

    def _estimator_flags(self) -> int:
        """ESTIMATOR_STATUS_FLAGS of the estimate: attitude and height always, horizontal while aided."""
        flags = mav2.ESTIMATOR_ATTITUDE | mav2.ESTIMATOR_VELOCITY_VERT | mav2.ESTIMATOR_POS_VERT_ABS
        if self.velocity_aided:
            flags |= (
                mav2.ESTIMATOR_VELOCITY_HORIZ
                | mav2.ESTIMATOR_POS_HORIZ_REL
                | mav2.ESTIMATOR_POS_HORIZ_ABS
                | mav2.ESTIMATOR_PRED_POS_HORIZ_REL
                | mav2.ESTIMATOR_PRED_POS_HORIZ_ABS
            )
        return flags

    def _msg_ekf_status_report(self, t_s: float) -> MavMessage:
        """EKF_STATUS_REPORT (ArduPilot): the estimator's flags (EKF_STATUS_FLAGS share the bits of
        ESTIMATOR_STATUS_FLAGS 1-512); without aiding EKF3 is in constant-position mode."""
        flags = self._estimator_flags()
        if not self.velocity_aided:
            flags |= mav2.EKF_CONST_POS_MODE
        return self._enc.ekf_status_report_encode(flags, 0.1, 0.1, 0.1, 0.0, 0.0, 0.0)

    def _msg_estimator_status(self, t_s: float) -> MavMessage:
        """ESTIMATOR_STATUS (PX4): the flags and test ratios well inside their gates."""
        return self._enc.estimator_status_encode(
            self._boot_us(t_s), self._estimator_flags(), 0.1, 0.1, 0.1, 0.1, 0.1, 0.0, 0.5, 0.5
        )

    def _msg_home_position(self, t_s: float) -> MavMessage:
        """HOME_POSITION: the NED origin."""
        h = self._home
        return self._enc.home_position_encode(
            _e7(h.lat_deg),
            _e7(h.lon_deg),
            round(h.alt_amsl_m * 1e3),
            0.0,
            0.0,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            self._boot_us(t_s),
        )

    def _msg_vfr_hud(self, t_s: float) -> MavMessage:
        """VFR_HUD: ground speed as airspeed (no wind estimate), heading, throttle, altitude, climb."""
        v = self._state.v_ned_m_s
        speed = float(math.hypot(v[0], v[1]))
        heading = round(math.degrees(self._yaw_now()) % 360.0) % 360
        d = self._mode_demand(t_s) if self._armed else None
        throttle = (
            round(100.0 * d.throttle) if d is not None and d.kind is DemandKind.ATTITUDE_THROTTLE else 0
        )
        alt = self._home.alt_amsl_m - float(self._state.p_ned_m[2])
        return self._enc.vfr_hud_encode(speed, speed, heading, throttle, alt, -float(v[2]))

    def _msg_system_time(self, t_s: float) -> MavMessage:
        """SYSTEM_TIME with no UNIX time (no GPS clock)."""
        return self._enc.system_time_encode(0, self._boot_ms(t_s))

    def _msg_extended_sys_state(self, t_s: float) -> MavMessage:
        """EXTENDED_SYS_STATE: in the air when armed (no land detector)."""
        landed = mav2.MAV_LANDED_STATE_IN_AIR if self._armed else mav2.MAV_LANDED_STATE_ON_GROUND
        return self._enc.extended_sys_state_encode(mav2.MAV_VTOL_STATE_UNDEFINED, landed)

    def _msg_timesync_request(self, t_s: float) -> MavMessage:
        """The autopilot's own TIMESYNC request (tc1 = 0, ts1 = boot time in ns)."""
        return self._enc.timesync_encode(0, self._boot_ns(t_s))

    def _true_attitude(self) -> tuple[NDArray[np.float64], tuple[float, float, float]]:
        """The true quaternion and Euler angles."""
        q = quat_normalize(self._state.q_body_to_ned)
        return q, rotation_to_euler(quat_to_rotation(q))

    def _msg_simstate(self, t_s: float) -> MavMessage:
        """SIMSTATE: the simulator's true attitude, accelerometer, gyro and lat/lng (no altitude)."""
        s = self._state
        _, (roll, pitch, yaw) = self._true_attitude()
        lat, lon, _ = ned_to_global(self._home, s.p_ned_m)
        fw = _floats(s.specific_force_frd_m_s2, s.omega_frd_rad_s)
        return self._enc.simstate_encode(roll, pitch, yaw, *fw, _e7(lat), _e7(lon))

    def _msg_sim_state(self, t_s: float) -> MavMessage:
        """SIM_STATE: the true quaternion, position with altitude and NED velocity."""
        s = self._state
        q, (roll, pitch, yaw) = self._true_attitude()
        lat, lon, alt = ned_to_global(self._home, s.p_ned_m)
        return self._enc.sim_state_encode(
            *_floats(q),
            roll,
            pitch,
            yaw,
            *_floats(s.specific_force_frd_m_s2, s.omega_frd_rad_s),
            lat,
            lon,
            alt,
            0.0,
            0.0,
            *_floats(s.v_ned_m_s),
            _e7(lat),
            _e7(lon),
        )

    def _msg_hil_state_quaternion(self, t_s: float) -> MavMessage:
        """HIL_STATE_QUATERNION: the simulator's ground truth (PX4 SITL streams it on request)."""
        s = self._state
        q, _ = self._true_attitude()
        v = s.v_ned_m_s
        lat, lon, alt = ned_to_global(self._home, s.p_ned_m)
        speed_cm_s = round(100.0 * float(np.linalg.norm(v)))
        return self._enc.hil_state_quaternion_encode(
            self._boot_us(t_s),
            _floats(q),
            *_floats(s.omega_frd_rad_s),
            _e7(lat),
            _e7(lon),
            round(alt * 1e3),
            *_cm_s(v),
            speed_cm_s,
            speed_cm_s,
            *(round(float(c) / GRAVITY_M_S2 * 1e3) for c in s.specific_force_frd_m_s2),  # mG
        )

    def _msg_ahrs2(self, t_s: float) -> MavMessage:
        """AHRS2: the estimate's attitude and altitude; lat/lng 0 without a position estimate."""
        _, (roll, pitch, yaw) = self._true_attitude()
        lat, lon, alt = ned_to_global(self._home, self._state.p_ned_m)
        if self._noise is None:
            lat = lon = 0.0
        return self._enc.ahrs2_encode(roll, pitch, yaw, alt, _e7(lat), _e7(lon))

    def _msg_rc_channels(self, t_s: float) -> MavMessage | None:
        """RC_CHANNELS: the pilot's channels with any override (not sent without an RC receiver)."""
        if not self._rc_present():
            return None
        values = [self.rc_us(c, t_s) for c in range(1, len(self._rc_us) + 1)]
        return self._enc.rc_channels_encode(self._boot_ms(t_s), RC_CHANNELS_RECEIVED, *values, 255)

    def _msg_autopilot_version(self, t_s: float) -> MavMessage:
        """AUTOPILOT_VERSION with the flavour's capabilities and version (a byte each, then the type)."""
        major, minor, patch, kind = self._firmware
        version = (major << 24) | (minor << 16) | (patch << 8) | kind
        zeros8 = [0] * 8
        return self._enc.autopilot_version_encode(
            self._capabilities, version, 0, 0, 0, zeros8, zeros8, zeros8, 0, 0, 0x5349_544C
        )
