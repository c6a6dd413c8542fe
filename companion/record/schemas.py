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
``t_s`` from integer nanoseconds (as the shells do). Non-finite floats, which JSON cannot hold, are
written as the strings ``"nan"``, ``"inf"``, ``"-inf"`` and read back as floats.
"""

from __future__ import annotations

import base64
import enum
import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.control.setpoint import AttitudeSetpoint
from companion.errors import CompanionError
from companion.io.autopilot import AutopilotState
from companion.measurements import BaroSample, Frame, ImuSample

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
SETPOINT_SCHEMA = _object(
    "companion.AttitudeSetpoint",
    "Attitude (body to NED, w x y z) and normalized thrust sent to the autopilot",
    {
        "q_body_to_ned": {"type": "array", "items": _NUM, "minItems": 4, "maxItems": 4},
        "thrust_norm": _NUM,
        "tilt_limited": {"type": "boolean"},
        "thrust_limited": {"type": "boolean"},
    },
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


def encode_frame(frame: Frame) -> bytes:
    """Frame (mono8) → JSON foxglove.RawImage."""
    image = np.ascontiguousarray(frame.image, dtype=np.uint8)
    if image.ndim != 2:
        raise ValueError(f"a mono8 frame must be 2-D, got shape {image.shape}")
    height, width = image.shape
    return _dumps(
        {
            "timestamp": _foxglove_time(t_ns_from_s(frame.t_exposure_s)),
            "frame_id": f"camera{frame.camera_id}",
            "width": width,
            "height": height,
            "encoding": "mono8",
            "step": width,
            "data": base64.b64encode(image.data).decode("ascii"),
            "camera_id": frame.camera_id,
            "seq": frame.seq,
        }
    )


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
    return _dumps(
        {
            "q_body_to_ned": _vec(setpoint.q_body_to_ned),
            "thrust_norm": _num(setpoint.thrust_norm),
            "tilt_limited": setpoint.tilt_limited,
            "thrust_limited": setpoint.thrust_limited,
        }
    )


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
        t_exposure_s=t_s_from_ns(_from_foxglove_time(obj["timestamp"])),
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
}


def decode(schema_name: str, data: bytes) -> RecordValue:
    """JSON message of a known schema → its typed value (ValueError/KeyError/TypeError if malformed)."""
    decoder = DECODERS.get(schema_name)
    if decoder is None:
        raise ValueError(f"unknown schema {schema_name!r}")
    return decoder(json.loads(data))
