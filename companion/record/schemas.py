"""What the daemon records: one channel per concept, each with its JSON Schema and a symmetric codec.

Encoding choice. Every channel uses the ``json`` message encoding with a ``jsonschema`` schema, the
one pairing Foxglove opens without generated code (no protobuf descriptors, no ROS message
definitions), that any language reads back, and that the mcap CLI and Python reader handle. Camera
frames go on channels whose schema is named exactly ``foxglove.RawImage`` (Foxglove shows images
only on ``foxglove.RawImage`` / ``foxglove.CompressedImage``), with the fields Foxglove's JSON
RawImage requires: ``timestamp`` ``{sec, nsec}``, ``frame_id``, ``width``, ``height``,
``encoding`` (``"mono8"``), ``step`` and ``data`` as base64 (the JSON form of ``bytes``); two
extra fields (``camera_id``, ``seq``) make the frame round-trip and are ignored by Foxglove.
Events go on a ``foxglove.Log`` channel so that Foxglove's Log panel lists them. Base64 costs a
third more bytes than raw pixels; the writer's chunk compression takes most of it back.

Times in the log are integer nanoseconds (``*_ns``); the core's ``t_s`` floats become
``round(t_s * 1e9)`` and come back as ``t_ns / 1e9``, which is exact whenever the shell derived
``t_s`` from integer nanoseconds. Non-finite floats, which JSON cannot hold, are written as the
strings ``"nan"``, ``"inf"``, ``"-inf"`` and read back as floats.

What the core consumed, exactly (for bit-identical replay). The daemon's times are not
nanosecond-derived (TIMESYNC offsets, the monotonic clock), so the core's own channels carry
float64 seconds as JSON numbers, which round-trip exactly (Python writes the shortest repr that
reads back to the same double):

- ``/autopilot/attitude``: each autopilot attitude sample fed to the EKF;
- ``/autopilot/velocity``: each autopilot velocity sample given to the core (its aiding too), when the
  config fuses it (``velocity.source`` autopilot or auto); a step's ``velocity`` refs name them;
- ``/core/build``: the core (re)built — at a heading, with a thrust model, keeping the estimator or not;
- ``/core/step``: one ``Pipeline.step``: its time, ``at_rest``, which inputs it consumed (the
  position of the first on its channel and the exact time of each; a frame by its camera and
  position on that camera's channel), and the core's output (setpoint, law thrust, telemetry).

The input channels themselves (``/imu``, ``/baro``, ``/camera/N/image``) are unchanged, so old
logs read as before; a step's inputs are those messages with the step's exact times.
"""

from __future__ import annotations

import base64
import enum
import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from companion.control.setpoint import AttitudeSetpoint, ThrustCurve, ThrustModel
from companion.errors import CompanionError
from companion.measurements import (
    AutopilotState,
    AutopilotVelocitySample,
    BaroSample,
    Frame,
    ImuSample,
    VelocityAiding,
)

if TYPE_CHECKING:
    from companion.pipeline import InFlightStart, Telemetry

MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"


class LogError(CompanionError):
    """A log file cannot be opened, written or read at all; names the file and the byte offset."""

    def __init__(self, path: str, offset: int, problem: str) -> None:
        self.path = path
        self.offset = offset
        self.problem = problem
        super().__init__(f"{path}: at byte {offset}: {problem}")


class Direction(enum.Enum):
    """Which way a MAVLink message went."""

    SENT = "sent"
    RECEIVED = "received"


class Severity(enum.IntEnum):
    """Event severity, numbered as foxglove.LogLevel so Foxglove's Log panel shows it."""

    DEBUG = 1
    INFO = 2
    WARNING = 3
    ERROR = 4
    FATAL = 5


@dataclass(frozen=True)
class MavlinkRecord:
    """One MAVLink message as it went over the link: raw bytes and its decoded type name."""

    direction: Direction
    raw: bytes
    msg_type: str
    msg_id: int | None


@dataclass(frozen=True)
class EventRecord:
    """Something that happened: a mode change, a guard reaction, the recorder stopping."""

    kind: str
    message: str
    severity: Severity


@dataclass(frozen=True)
class ConfigRecord:
    """The configuration the run used, as the text of its file."""

    text: str


@dataclass(frozen=True)
class TelemetryRecord:
    """The pipeline's telemetry for one step (a JSON-able mapping)."""

    values: Mapping[str, Any]


@dataclass(frozen=True)
class AttitudeRecord:
    """The autopilot's attitude estimate (body → NED, w x y z) as the daemon fed it to the EKF."""

    t_s: float  # exact, on the companion's time base
    q_body_to_ned: NDArray[np.float64]
    omega_frd_rad_s: NDArray[np.float64]  # nan where the sample had none


class CoreBuildReason(enum.Enum):
    """Why the daemon built the core."""

    START = "start"  # the inputs became healthy: the core runs from then
    ENGAGE = "engage"  # rebuilt at engagement at the heading then, keeping the estimator


@dataclass(frozen=True)
class CoreBuildRecord:
    """The core was (re)built: at this heading, with this thrust model, keeping the estimator or not."""

    reason: CoreBuildReason
    yaw_rad: float
    thrust_model: ThrustModel
    keep_estimator: bool
    in_flight: InFlightStart | None = None  # started in the air: what the estimator started from


@dataclass(frozen=True)
class SampleRefs:
    """The samples one step consumed from one channel: its messages ``first`` … ``first + count - 1``."""

    first: int
    t_s: tuple[float, ...]  # each one's exact time, in order

    @property
    def count(self) -> int:
        """How many samples the step consumed."""
        return len(self.t_s)


NO_SAMPLES = SampleRefs(0, ())  # a channel a step took nothing from


@dataclass(frozen=True)
class FrameRef:
    """A frame one step consumed: message ``index`` on its camera's channel, with its exact stamp."""

    camera_id: int
    index: int
    t_stamp_s: float


@dataclass(frozen=True)
class CoreStepRecord:
    """One ``Pipeline.step``: what it consumed, exactly, and what it gave."""

    t_s: float
    at_rest: bool
    imu: SampleRefs
    baro: SampleRefs
    attitude: SampleRefs  # fed to the EKF before the step
    frames: tuple[FrameRef, ...]  # in the order the step was given them
    setpoint: AttitudeSetpoint | None
    u_ned_n: tuple[float, float, float] | None  # the law's thrust vector, when the law flew
    telemetry: Telemetry
    velocity: SampleRefs = NO_SAMPLES  # the autopilot's velocity samples given to the step
    setpoint_flown: bool = False  # PipelineInputs.setpoint_flown: the core's last setpoint was flown


RecordValue = (
    ImuSample
    | BaroSample
    | Frame
    | AutopilotState
    | AttitudeSetpoint
    | MavlinkRecord
    | TelemetryRecord
    | EventRecord
    | ConfigRecord
    | AttitudeRecord
    | AutopilotVelocitySample
    | CoreBuildRecord
    | CoreStepRecord
)


@dataclass(frozen=True)
class LogRecord:
    """One decoded message of a log: its topic, its log time and its typed value."""

    topic: str
    log_time_ns: int
    value: RecordValue


# ---------------------------------------------------------------- JSON helpers


def t_ns_from_s(t_s: float) -> int:
    """Seconds on the companion clock → integer nanoseconds (nearest)."""
    return round(t_s * 1e9)


def t_s_from_ns(t_ns: int) -> float:
    """Integer nanoseconds → seconds (exact inverse of ``t_ns_from_s`` for ns-derived times)."""
    return t_ns / 1e9


def _num(x: float) -> float | str:
    """A float as JSON can hold it: finite as is, non-finite as a string."""
    f = float(x)
    if math.isfinite(f):
        return f
    return "nan" if math.isnan(f) else ("inf" if f > 0 else "-inf")


def _vec(a: Any) -> list[float | str]:
    """A float vector as a JSON list."""
    return [_num(v) for v in np.asarray(a, dtype=np.float64).ravel()]


def _fvec(items: Any) -> np.ndarray[Any, np.dtype[np.float64]]:
    """A JSON list back to a float64 vector."""
    return np.array([float(v) for v in items], dtype=np.float64)


def jsonable(value: Any) -> Any:
    """A value made JSON-safe: numpy to lists/scalars, enums to values, non-finite to strings."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        return _num(value)
    if isinstance(value, enum.Enum):
        return jsonable(value.value)
    if isinstance(value, np.ndarray):
        return [jsonable(v) for v in value.tolist()]
    if isinstance(value, np.generic):
        return jsonable(value.item())
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, bytes):
        return base64.b64encode(value).decode("ascii")
    return repr(value)


def _dumps(obj: Mapping[str, Any]) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")


def _foxglove_time(t_ns: int) -> dict[str, int]:
    sec, nsec = divmod(t_ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _from_foxglove_time(obj: Mapping[str, Any]) -> int:
    return int(obj["sec"]) * 1_000_000_000 + int(obj["nsec"])


# ---------------------------------------------------------------- JSON Schemas

_NUM: dict[str, Any] = {"type": ["number", "string"]}
_VEC3: dict[str, Any] = {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3}
_TIME: dict[str, Any] = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
}


def _object(title: str, description: str, properties: dict[str, Any]) -> bytes:
    schema = {
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": list(properties),
    }
    return json.dumps(schema, indent=1).encode("utf-8")


RAW_IMAGE_SCHEMA = _object(
    "foxglove.RawImage",
    "A raw image (Foxglove's JSON RawImage, plus camera_id and seq)",
    {
        "timestamp": {**_TIME, "description": "Middle of exposure"},
        "frame_id": {"type": "string"},
        "width": {"type": "integer", "minimum": 0},
        "height": {"type": "integer", "minimum": 0},
        "encoding": {"type": "string"},
        "step": {"type": "integer", "minimum": 0},
        "data": {"type": "string", "contentEncoding": "base64"},
        "camera_id": {"type": "integer"},
        "seq": {"type": "integer"},
    },
)
LOG_SCHEMA = _object(
    "foxglove.Log",
    "A companion event (name = the event's kind)",
    {
        "timestamp": _TIME,
        "level": {"type": "integer", "minimum": 0, "maximum": 5},
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0},
    },
)
IMU_SCHEMA = _object(
    "companion.ImuSample",
    "IMU sample, FRD body frame",
    {"t_ns": {"type": "integer"}, "gyro_frd_rad_s": _VEC3, "accel_frd_m_s2": _VEC3},
)
BARO_SCHEMA = _object(
    "companion.BaroSample",
    "Barometer sample",
    {"t_ns": {"type": "integer"}, "pressure_pa": _NUM, "temperature_c": _NUM},
)
AUTOPILOT_STATE_SCHEMA = _object(
    "companion.AutopilotState",
    "What the autopilot adapter knows of the autopilot",
    {
        "t_ns": {"type": "integer"},
        "connected": {"type": "boolean"},
        "armed": {"type": "boolean"},
        "mode": {"type": "string"},
        "engaged": {"type": "boolean"},
        "last_heartbeat_ns": {"type": ["integer", "null"]},
    },
)
_QUAT: dict[str, Any] = {"type": "array", "items": _NUM, "minItems": 4, "maxItems": 4}
_SETPOINT_PROPERTIES: dict[str, Any] = {
    "q_body_to_ned": _QUAT,
    "thrust_norm": _NUM,
    "tilt_limited": {"type": "boolean"},
    "thrust_limited": {"type": "boolean"},
}
SETPOINT_SCHEMA = _object(
    "companion.AttitudeSetpoint",
    "Attitude (body to NED, w x y z) and normalized thrust sent to the autopilot",
    _SETPOINT_PROPERTIES,
)
MAVLINK_SCHEMA = _object(
    "companion.MavlinkMessage",
    "A MAVLink message as sent or received",
    {
        "direction": {"type": "string", "enum": [d.value for d in Direction]},
        "msg_type": {"type": "string"},
        "msg_id": {"type": ["integer", "null"]},
        "raw": {"type": "string", "contentEncoding": "base64"},
    },
)
CONFIG_SCHEMA = _object("companion.Config", "The run's configuration file", {"text": {"type": "string"}})
TELEMETRY_SCHEMA = json.dumps(
    {"title": "companion.Telemetry", "description": "The pipeline's telemetry", "type": "object"},
    indent=1,
).encode("utf-8")
ATTITUDE_SCHEMA = _object(
    "companion.AttitudeSample",
    "The autopilot's attitude estimate fed to the EKF (t_s: exact float64 seconds)",
    {"t_s": _NUM, "q_body_to_ned": _QUAT, "omega_frd_rad_s": _VEC3},
)
VELOCITY_SCHEMA = _object(
    "companion.AutopilotVelocitySample",
    "The autopilot's velocity estimate given to the core (t_s: exact float64 seconds; std_m_s: null when "
    "the autopilot reports none; aiding: aided, not_aided, glitch or no_status)",
    {
        "t_s": _NUM,
        "v_ned_m_s": _VEC3,
        "std_m_s": {"type": ["number", "string", "null"]},
        "aiding": {"type": "string", "enum": [a.value for a in VelocityAiding]},
    },
)
CORE_BUILD_SCHEMA = _object(
    "companion.CoreBuild",
    "The core (re)built: heading, thrust model, whether the estimator was kept",
    {
        "reason": {"type": "string", "enum": [r.value for r in CoreBuildReason]},
        "yaw_rad": _NUM,
        "keep_estimator": {"type": "boolean"},
        "in_flight": {
            "type": ["object", "null"],
            "properties": {"q_body_to_ned": _QUAT, "v_ned_m_s": {"type": ["array", "null"]}},
        },
        "thrust_model": {
            "type": "object",
            "properties": {
                "mass_kg": _NUM,
                "hover_throttle": _NUM,
                "curve": {"type": "string", "enum": [c.value for c in ThrustCurve]},
                "throttle_min": _NUM,
                "throttle_max": _NUM,
                "tilt_max_rad": _NUM,
                "autopilot_tilt_compensation": {"type": "boolean"},
            },
        },
    },
)
_SAMPLE_REFS: dict[str, Any] = {
    "type": "object",
    "description": "messages first … first + len(t_s) - 1 of the channel, with their exact times",
    "properties": {"first": {"type": "integer", "minimum": 0}, "t_s": {"type": "array", "items": _NUM}},
}
CORE_STEP_SCHEMA = _object(
    "companion.CoreStep",
    "One step of the core: its exact inputs (by reference) and its output",
    {
        "t_s": _NUM,
        "at_rest": {"type": "boolean"},
        "setpoint_flown": {"type": "boolean"},
        "imu": _SAMPLE_REFS,
        "baro": _SAMPLE_REFS,
        "attitude": _SAMPLE_REFS,
        "velocity": _SAMPLE_REFS,
        "frames": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "camera_id": {"type": "integer"},
                    "index": {"type": "integer", "minimum": 0},
                    "t_stamp_s": _NUM,
                },
            },
        },
        "setpoint": {"type": ["object", "null"], "properties": _SETPOINT_PROPERTIES},
        "u_ned_n": {"type": ["array", "null"], "items": _NUM},
        "telemetry": {
            "type": "object",
            "properties": {
                "t_s": _NUM,
                "guard": {"type": "string"},
                "reason": {"type": "string"},
                "apertures": {"type": "array", "items": {"type": "object"}},
                "beta_ned": {"type": ["array", "null"], "items": _NUM},
                "pseudo_distance_m": _NUM,
                "q_body_to_ned": _QUAT,
                "v_ned_m_s": _VEC3,
                "down_m": _NUM,
                "law_refused": {"type": "boolean"},
                "estimate_implausible": {"type": "boolean"},
                "accel_noise_std_frd_m_s2": _VEC3,
                "gyro_noise_std_frd_rad_s": _VEC3,
                "accel_bias_frd_m_s2": _VEC3,
                "accel_bias_std_frd_m_s2": _VEC3,
                "velocity_source": {"type": "string"},
                "velocity_std_m_s": _NUM,
                "hover_throttle": _NUM,
                "hover_throttle_std": _NUM,
                "hover_learning": {"type": "boolean"},
                "wind_ned_m_s": {"type": "array", "items": _NUM, "minItems": 2, "maxItems": 2},
                "wind_std_ned_m_s": {"type": "array", "items": _NUM, "minItems": 2, "maxItems": 2},
            },
        },
    },
)


@dataclass(frozen=True)
class ChannelSpec:
    """One recorded channel: topic, schema name and JSON Schema."""

    topic: str
    schema_name: str
    schema: bytes


IMU = ChannelSpec("/imu", "companion.ImuSample", IMU_SCHEMA)
BARO = ChannelSpec("/baro", "companion.BaroSample", BARO_SCHEMA)
AUTOPILOT_STATE = ChannelSpec("/autopilot/state", "companion.AutopilotState", AUTOPILOT_STATE_SCHEMA)
SETPOINT = ChannelSpec("/setpoint", "companion.AttitudeSetpoint", SETPOINT_SCHEMA)
MAVLINK_SENT = ChannelSpec("/mavlink/sent", "companion.MavlinkMessage", MAVLINK_SCHEMA)
MAVLINK_RECEIVED = ChannelSpec("/mavlink/received", "companion.MavlinkMessage", MAVLINK_SCHEMA)
CONFIG = ChannelSpec("/config", "companion.Config", CONFIG_SCHEMA)
TELEMETRY = ChannelSpec("/telemetry", "companion.Telemetry", TELEMETRY_SCHEMA)
EVENTS = ChannelSpec("/events", "foxglove.Log", LOG_SCHEMA)
AUTOPILOT_ATTITUDE = ChannelSpec("/autopilot/attitude", "companion.AttitudeSample", ATTITUDE_SCHEMA)
AUTOPILOT_VELOCITY = ChannelSpec("/autopilot/velocity", "companion.AutopilotVelocitySample", VELOCITY_SCHEMA)
CORE_BUILD = ChannelSpec("/core/build", "companion.CoreBuild", CORE_BUILD_SCHEMA)
CORE_STEP = ChannelSpec("/core/step", "companion.CoreStep", CORE_STEP_SCHEMA)
REPLAY_PREFIX = "/replay"  # a replay's own outputs: /replay/setpoint, /replay/telemetry, /replay/core/step


def replayed(spec: ChannelSpec) -> ChannelSpec:
    """The channel on which a replay writes its own ``spec`` outputs, beside the recorded ones."""
    return ChannelSpec(REPLAY_PREFIX + spec.topic, spec.schema_name, spec.schema)


SCHEMAS_BY_NAME: dict[str, bytes] = {
    spec.schema_name: spec.schema
    for spec in (
        IMU,
        BARO,
        AUTOPILOT_STATE,
        SETPOINT,
        MAVLINK_SENT,
        CONFIG,
        TELEMETRY,
        EVENTS,
        AUTOPILOT_ATTITUDE,
        AUTOPILOT_VELOCITY,
        CORE_BUILD,
        CORE_STEP,
    )
}
SCHEMAS_BY_NAME["foxglove.RawImage"] = RAW_IMAGE_SCHEMA


def camera_channel(camera_id: int) -> ChannelSpec:
    """The image channel of one camera."""
    return ChannelSpec(f"/camera/{camera_id}/image", "foxglove.RawImage", RAW_IMAGE_SCHEMA)


# ---------------------------------------------------------------- encoders


def encode_imu(sample: ImuSample) -> bytes:
    """ImuSample → JSON."""
    return _dumps(
        {
            "t_ns": t_ns_from_s(sample.t_s),
            "gyro_frd_rad_s": _vec(sample.gyro_frd_rad_s),
            "accel_frd_m_s2": _vec(sample.accel_frd_m_s2),
        }
    )


def encode_baro(sample: BaroSample) -> bytes:
    """BaroSample → JSON."""
    return _dumps(
        {
            "t_ns": t_ns_from_s(sample.t_s),
            "pressure_pa": _num(sample.pressure_pa),
            "temperature_c": _num(sample.temperature_c),
        }
    )


def frame_json_parts(frame: Frame) -> tuple[bytes, NDArray[np.uint8], bytes]:
    """``encode_frame``'s JSON as the bytes before the image's base64, the image, and the bytes after.

    The same bytes as json.dumps of the whole, with the base64 spliced in: json would scan and copy
    an image's base64 twice more, on the daemon's hot loop.
    """
    image = np.ascontiguousarray(frame.image, dtype=np.uint8)
    if image.ndim != 2:
        raise ValueError(f"a mono8 frame must be 2-D, got shape {image.shape}")
    height, width = image.shape
    head = _dumps(
        {
            "timestamp": _foxglove_time(t_ns_from_s(frame.t_stamp_s)),
            "frame_id": f"camera{frame.camera_id}",
            "width": width,
            "height": height,
            "encoding": "mono8",
            "step": width,
            "data": "",
        }
    )
    tail = _dumps({"camera_id": frame.camera_id, "seq": frame.seq})
    return head[:-2], image, b'",' + tail[1:]


def encode_frame(frame: Frame) -> bytes:
    """Frame (mono8) → JSON foxglove.RawImage."""
    before, image, after = frame_json_parts(frame)
    return b"".join((before, base64.b64encode(image.data), after))


def encode_autopilot_state(state: AutopilotState) -> bytes:
    """AutopilotState → JSON."""
    hb = state.last_heartbeat_s
    return _dumps(
        {
            "t_ns": t_ns_from_s(state.t_s),
            "connected": state.connected,
            "armed": state.armed,
            "mode": state.mode,
            "engaged": state.engaged,
            "last_heartbeat_ns": None if hb is None else t_ns_from_s(hb),
        }
    )


def encode_setpoint(setpoint: AttitudeSetpoint) -> bytes:
    """AttitudeSetpoint → JSON."""
    return _dumps(_setpoint_obj(setpoint))


def encode_mavlink(record: MavlinkRecord) -> bytes:
    """MavlinkRecord → JSON."""
    return _dumps(
        {
            "direction": record.direction.value,
            "msg_type": record.msg_type,
            "msg_id": record.msg_id,
            "raw": base64.b64encode(record.raw).decode("ascii"),
        }
    )


def encode_event(event: EventRecord, t_ns: int) -> bytes:
    """EventRecord → JSON foxglove.Log."""
    return _dumps(
        {
            "timestamp": _foxglove_time(t_ns),
            "level": int(event.severity),
            "message": event.message,
            "name": event.kind,
            "file": "",
            "line": 0,
        }
    )


def encode_config(record: ConfigRecord) -> bytes:
    """ConfigRecord → JSON."""
    return _dumps({"text": record.text})


def encode_telemetry(record: TelemetryRecord) -> bytes:
    """TelemetryRecord → JSON."""
    return _dumps(jsonable(record.values))


def encode_attitude(record: AttitudeRecord) -> bytes:
    """AttitudeRecord → JSON (exact seconds)."""
    return _dumps(
        {
            "t_s": _num(record.t_s),
            "q_body_to_ned": _vec(record.q_body_to_ned),
            "omega_frd_rad_s": _vec(record.omega_frd_rad_s),
        }
    )


def encode_velocity(sample: AutopilotVelocitySample) -> bytes:
    """AutopilotVelocitySample → JSON (exact seconds)."""
    return _dumps(
        {
            "t_s": _num(sample.t_s),
            "v_ned_m_s": _vec(sample.v_ned_m_s),
            "std_m_s": None if sample.std_m_s is None else _num(sample.std_m_s),
            "aiding": sample.aiding.value,
        }
    )


def _thrust_model_obj(model: ThrustModel) -> dict[str, Any]:
    return {
        "mass_kg": _num(model.mass_kg),
        "hover_throttle": _num(model.hover_throttle),
        "curve": model.curve.value,
        "throttle_min": _num(model.throttle_min),
        "throttle_max": _num(model.throttle_max),
        "tilt_max_rad": _num(model.tilt_max_rad),
        "autopilot_tilt_compensation": model.autopilot_tilt_compensation,
    }


def encode_core_build(record: CoreBuildRecord) -> bytes:
    """CoreBuildRecord → JSON."""
    return _dumps(
        {
            "reason": record.reason.value,
            "yaw_rad": _num(record.yaw_rad),
            "keep_estimator": record.keep_estimator,
            "in_flight": _in_flight_obj(record.in_flight),
            "thrust_model": _thrust_model_obj(record.thrust_model),
        }
    )


def _in_flight_obj(start: InFlightStart | None) -> dict[str, Any] | None:
    if start is None:
        return None
    v = start.v_ned_m_s
    return {"q_body_to_ned": _vec(start.q_body_to_ned), "v_ned_m_s": None if v is None else _vec(v)}


def _decode_in_flight(obj: Any) -> InFlightStart | None:
    """A core's in-flight start (absent in logs from before it was recorded: a ground start)."""
    from companion.pipeline import InFlightStart  # the core's type; the schemas load without it

    if obj is None:
        return None
    q = _floats(obj["q_body_to_ned"], 4)
    v = obj["v_ned_m_s"]
    return InFlightStart(
        (q[0], q[1], q[2], q[3]), None if v is None else (float(v[0]), float(v[1]), float(v[2]))
    )


def _setpoint_obj(setpoint: AttitudeSetpoint) -> dict[str, Any]:
    return {
        "q_body_to_ned": _vec(setpoint.q_body_to_ned),
        "thrust_norm": _num(setpoint.thrust_norm),
        "tilt_limited": bool(setpoint.tilt_limited),
        "thrust_limited": bool(setpoint.thrust_limited),
    }


def _refs_obj(refs: SampleRefs) -> dict[str, Any]:
    return {"first": refs.first, "t_s": [_num(t) for t in refs.t_s]}


def _telemetry_obj(tel: Telemetry) -> dict[str, Any]:
    return {
        "t_s": _num(tel.t_s),
        "guard": tel.guard.value,
        "reason": tel.reason,
        "apertures": [
            {
                "status": a.status.value,
                "t_s": _num(a.t_s),
                "w_ned_1_s": _vec(a.w_ned_1_s),
                "points": int(a.points),
                "inliers": int(a.inliers),
            }
            for a in tel.apertures
        ],
        "beta_ned": None if tel.beta_ned is None else _vec(tel.beta_ned),
        "pseudo_distance_m": _num(tel.pseudo_distance_m),
        "q_body_to_ned": _vec(tel.q_body_to_ned),
        "v_ned_m_s": _vec(tel.v_ned_m_s),
        "down_m": _num(tel.down_m),
        "law_refused": tel.law_refused,
        "estimate_implausible": tel.estimate_implausible,
        **{name: _vec(getattr(tel, name)) for name in _IMU_TELEMETRY},
        "velocity_source": tel.velocity_source.value,
        "velocity_std_m_s": _num(tel.velocity_std_m_s),
        "hover_throttle": _num(tel.hover_throttle),
        "hover_throttle_std": _num(tel.hover_throttle_std),
        "hover_learning": tel.hover_learning,
        **{name: _vec(getattr(tel, name)) for name in _WIND_TELEMETRY},
    }


def encode_core_step(record: CoreStepRecord) -> bytes:
    """CoreStepRecord → JSON (every float exact)."""
    return _dumps(
        {
            "t_s": _num(record.t_s),
            "at_rest": record.at_rest,
            "setpoint_flown": record.setpoint_flown,
            "imu": _refs_obj(record.imu),
            "baro": _refs_obj(record.baro),
            "attitude": _refs_obj(record.attitude),
            "frames": [
                {"camera_id": f.camera_id, "index": f.index, "t_stamp_s": _num(f.t_stamp_s)}
                for f in record.frames
            ],
            "setpoint": None if record.setpoint is None else _setpoint_obj(record.setpoint),
            "u_ned_n": None if record.u_ned_n is None else _vec(record.u_ned_n),
            "telemetry": _telemetry_obj(record.telemetry),
            # only where the step was given any: a drag flight's steps read as before
            **({"velocity": _refs_obj(record.velocity)} if record.velocity.count else {}),
        }
    )


# ---------------------------------------------------------------- decoders


def _decode_imu(obj: Any) -> ImuSample:
    return ImuSample(
        t_s=t_s_from_ns(int(obj["t_ns"])),
        gyro_frd_rad_s=_fvec(obj["gyro_frd_rad_s"]),
        accel_frd_m_s2=_fvec(obj["accel_frd_m_s2"]),
    )


def _decode_baro(obj: Any) -> BaroSample:
    return BaroSample(
        t_s=t_s_from_ns(int(obj["t_ns"])),
        pressure_pa=float(obj["pressure_pa"]),
        temperature_c=float(obj["temperature_c"]),
    )


def _decode_frame(obj: Any) -> Frame:
    width, height, step = int(obj["width"]), int(obj["height"]), int(obj["step"])
    if obj["encoding"] != "mono8":
        raise ValueError(f"unsupported image encoding {obj['encoding']!r}")
    data = base64.b64decode(obj["data"], validate=True)
    if step < width or len(data) != step * height:
        raise ValueError(f"image data of {len(data)} bytes does not fit {width}x{height} step {step}")
    rows = np.frombuffer(data, dtype=np.uint8).reshape(height, step)
    return Frame(
        camera_id=int(obj["camera_id"]),
        t_stamp_s=t_s_from_ns(_from_foxglove_time(obj["timestamp"])),
        image=rows[:, :width].copy(),
        seq=int(obj["seq"]),
    )


def _decode_autopilot_state(obj: Any) -> AutopilotState:
    hb = obj["last_heartbeat_ns"]
    return AutopilotState(
        t_s=t_s_from_ns(int(obj["t_ns"])),
        connected=bool(obj["connected"]),
        armed=bool(obj["armed"]),
        mode=str(obj["mode"]),
        engaged=bool(obj["engaged"]),
        last_heartbeat_s=None if hb is None else t_s_from_ns(int(hb)),
    )


def _decode_setpoint(obj: Any) -> AttitudeSetpoint:
    return AttitudeSetpoint(
        q_body_to_ned=_fvec(obj["q_body_to_ned"]),
        thrust_norm=float(obj["thrust_norm"]),
        tilt_limited=bool(obj["tilt_limited"]),
        thrust_limited=bool(obj["thrust_limited"]),
    )


def _decode_mavlink(obj: Any) -> MavlinkRecord:
    msg_id = obj["msg_id"]
    return MavlinkRecord(
        direction=Direction(obj["direction"]),
        raw=base64.b64decode(obj["raw"], validate=True),
        msg_type=str(obj["msg_type"]),
        msg_id=None if msg_id is None else int(msg_id),
    )


def _decode_event(obj: Any) -> EventRecord:
    return EventRecord(
        kind=str(obj["name"]), message=str(obj["message"]), severity=Severity(int(obj["level"]))
    )


def _decode_config(obj: Any) -> ConfigRecord:
    return ConfigRecord(text=str(obj["text"]))


def _decode_telemetry(obj: Any) -> TelemetryRecord:
    if not isinstance(obj, dict):
        raise ValueError("telemetry is not a JSON object")
    return TelemetryRecord(values=obj)


def _decode_attitude(obj: Any) -> AttitudeRecord:
    return AttitudeRecord(
        t_s=float(obj["t_s"]),
        q_body_to_ned=_fvec(obj["q_body_to_ned"]),
        omega_frd_rad_s=_fvec(obj["omega_frd_rad_s"]),
    )


def _decode_velocity(obj: Any) -> AutopilotVelocitySample:
    v = _floats(obj["v_ned_m_s"], 3)
    std = obj["std_m_s"]
    return AutopilotVelocitySample(
        float(obj["t_s"]),
        (v[0], v[1], v[2]),
        None if std is None else float(std),
        VelocityAiding(obj["aiding"]),
    )


def _decode_core_build(obj: Any) -> CoreBuildRecord:
    m = obj["thrust_model"]
    model = ThrustModel(
        mass_kg=float(m["mass_kg"]),
        hover_throttle=float(m["hover_throttle"]),
        curve=ThrustCurve(m["curve"]),
        throttle_min=float(m["throttle_min"]),
        throttle_max=float(m["throttle_max"]),
        tilt_max_rad=float(m["tilt_max_rad"]),
        autopilot_tilt_compensation=bool(m["autopilot_tilt_compensation"]),
    )
    return CoreBuildRecord(
        reason=CoreBuildReason(obj["reason"]),
        yaw_rad=float(obj["yaw_rad"]),
        thrust_model=model,
        keep_estimator=bool(obj["keep_estimator"]),
        in_flight=_decode_in_flight(obj.get("in_flight")),
    )


_NAN_VEC3 = ("nan", "nan", "nan")
# the telemetry's IMU noise and accelerometer bias, 3-vectors each
_IMU_TELEMETRY = (
    "accel_noise_std_frd_m_s2",
    "gyro_noise_std_frd_rad_s",
    "accel_bias_frd_m_s2",
    "accel_bias_std_frd_m_s2",
)


_NAN_VEC2 = ("nan", "nan")
# the telemetry's wind (NED x, y) and its sigma, 2-vectors each
_WIND_TELEMETRY = ("wind_ned_m_s", "wind_std_ned_m_s")


def _floats(items: Any, n: int | None = None) -> tuple[float, ...]:
    out = tuple(float(v) for v in items)
    if n is not None and len(out) != n:
        raise ValueError(f"expected {n} numbers, got {len(out)}")
    return out


def _decode_refs(obj: Any) -> SampleRefs:
    first = int(obj["first"])
    if first < 0:
        raise ValueError(f"a negative message position {first}")
    return SampleRefs(first, _floats(obj["t_s"]))


def _decode_telemetry_exact(obj: Any) -> Telemetry:
    # imported here: the core's imports (OpenCV, filterpy) are heavy, and only this record needs them
    from companion.estimation.velocity_source import VelocityInUse
    from companion.pipeline import ApertureStatus, ApertureTelemetry, GuardState, Telemetry

    beta = obj["beta_ned"]
    return Telemetry(
        t_s=float(obj["t_s"]),
        guard=GuardState(obj["guard"]),
        reason=str(obj["reason"]),
        apertures=tuple(
            ApertureTelemetry(
                status=ApertureStatus(a["status"]),
                t_s=float(a["t_s"]),
                w_ned_1_s=_floats(a["w_ned_1_s"], 3),  # type: ignore[arg-type]
                points=int(a["points"]),
                inliers=int(a["inliers"]),
            )
            for a in obj["apertures"]
        ),
        beta_ned=None if beta is None else _floats(beta, 3),  # type: ignore[arg-type]
        pseudo_distance_m=float(obj["pseudo_distance_m"]),
        q_body_to_ned=_floats(obj["q_body_to_ned"], 4),  # type: ignore[arg-type]
        v_ned_m_s=_floats(obj["v_ned_m_s"], 3),  # type: ignore[arg-type]
        down_m=float(obj["down_m"]),
        law_refused=bool(obj.get("law_refused", False)),  # absent from logs written before it
        estimate_implausible=bool(obj.get("estimate_implausible", False)),  # likewise
        # the IMU's noise and bias: absent from logs written before they were recorded
        **{name: _floats(obj.get(name, _NAN_VEC3), 3) for name in _IMU_TELEMETRY},  # type: ignore[arg-type]
        # the velocity's source and sigma: absent from logs written before they were recorded
        velocity_source=VelocityInUse(obj.get("velocity_source", VelocityInUse.DRAG.value)),
        velocity_std_m_s=float(obj.get("velocity_std_m_s", "nan")),
        # the hover throttle estimate: absent from logs written before it was learnt
        hover_throttle=float(obj.get("hover_throttle", math.nan)),
        hover_throttle_std=float(obj.get("hover_throttle_std", math.nan)),
        hover_learning=bool(obj.get("hover_learning", False)),
        # the wind and its sigma: absent from logs written before they were recorded
        **{name: _floats(obj.get(name, _NAN_VEC2), 2) for name in _WIND_TELEMETRY},  # type: ignore[arg-type]
    )


def _decode_core_step(obj: Any) -> CoreStepRecord:
    sp, u = obj["setpoint"], obj["u_ned_n"]
    return CoreStepRecord(
        t_s=float(obj["t_s"]),
        at_rest=bool(obj["at_rest"]),
        setpoint_flown=bool(obj.get("setpoint_flown", False)),  # absent from logs written before it
        imu=_decode_refs(obj["imu"]),
        baro=_decode_refs(obj["baro"]),
        attitude=_decode_refs(obj["attitude"]),
        frames=tuple(
            # logs written before the field was named for what it holds call it t_exposure_s
            FrameRef(int(f["camera_id"]), int(f["index"]), float(f.get("t_stamp_s", f.get("t_exposure_s"))))
            for f in obj["frames"]
        ),
        setpoint=None if sp is None else _decode_setpoint(sp),
        u_ned_n=None if u is None else _floats(u, 3),  # type: ignore[arg-type]
        telemetry=_decode_telemetry_exact(obj["telemetry"]),
        velocity=_decode_refs(obj["velocity"]) if "velocity" in obj else NO_SAMPLES,
    )


DECODERS: dict[str, Callable[[Any], RecordValue]] = {
    "companion.ImuSample": _decode_imu,
    "companion.BaroSample": _decode_baro,
    "foxglove.RawImage": _decode_frame,
    "companion.AutopilotState": _decode_autopilot_state,
    "companion.AttitudeSetpoint": _decode_setpoint,
    "companion.MavlinkMessage": _decode_mavlink,
    "foxglove.Log": _decode_event,
    "companion.Config": _decode_config,
    "companion.Telemetry": _decode_telemetry,
    "companion.AttitudeSample": _decode_attitude,
    "companion.AutopilotVelocitySample": _decode_velocity,
    "companion.CoreBuild": _decode_core_build,
    "companion.CoreStep": _decode_core_step,
}


def decode(schema_name: str, data: bytes) -> RecordValue:
    """JSON message of a known schema → its typed value (ValueError/KeyError/TypeError if malformed)."""
    decoder = DECODERS.get(schema_name)
    if decoder is None:
        raise ValueError(f"unknown schema {schema_name!r}")
    return decoder(json.loads(data))


def decode_or_none(schema_name: str, data: bytes) -> RecordValue | None:
    """``decode``, or None for a message of an unknown schema or that does not decode."""
    try:
        return decode(schema_name, data)
    except (ValueError, KeyError, TypeError, AttributeError):  # json's errors are ValueErrors
        return None
