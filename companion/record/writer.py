"""The MCAP recorder: every input and output of a flight, crash-safe, and never a reason to stop flying.

Crash safety: mcap's Python writer keeps the open chunk in memory, so the recorder closes a chunk
as soon as the data in it spans ``chunk_duration_s`` of log time (or ``chunk_size_bytes``) and
hands the file to the OS at once; after ``kill -9`` every closed chunk is on disk and the reader's
recovery path reads it. ``fsync=True`` also forces each chunk to the device (power loss), at a cost.

Failure policy: a size cap, a full disk (``ENOSPC``) or any other ``OSError`` stops recording —
with an event in the log where one still fits, a state and a reason — and every later write is a
no-op returning ``False``. Nothing raises into the caller after construction: the flight goes on.
The recorder reads no clock: every write takes its log time ``t_ns``.
"""

from __future__ import annotations

import contextlib
import enum
import errno
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import IO, Any

from mcap.writer import CompressionType, Writer

from companion.control.setpoint import AttitudeSetpoint
from companion.io.autopilot import AutopilotState
from companion.measurements import BaroSample, Frame, ImuSample
from companion.record import schemas
from companion.record.schemas import (
    AttitudeRecord,
    ChannelSpec,
    ConfigRecord,
    CoreBuildRecord,
    CoreStepRecord,
    Direction,
    EventRecord,
    LogError,
    MavlinkRecord,
    Severity,
    TelemetryRecord,
)

__all__ = ["CompressionType", "Recorder", "RecorderState", "RecorderStatus"]

STOP_EVENT_KIND = "recording_stopped"
DROP_EVENT_KIND = "record_dropped"
_MESSAGE_OVERHEAD_BYTES = 64  # message record header + its message-index entry, rounded up
_SUMMARY_RESERVE_BYTES = 32 * 1024  # schemas, channels, statistics, the stop event, footer
_PER_CHUNK_SUMMARY_BYTES = 256  # one chunk index in the summary


class RecorderState(enum.Enum):
    """Whether the recorder is still writing, and if not, why."""

    RECORDING = "recording"
    STOPPED_SIZE_CAP = "stopped_size_cap"
    STOPPED_DISK_FULL = "stopped_disk_full"
    STOPPED_IO_ERROR = "stopped_io_error"
    CLOSED = "closed"


@dataclass(frozen=True)
class RecorderStatus:
    """A snapshot of the recorder for health reports."""

    state: RecorderState
    messages: int
    dropped: int
    chunks: int
    bytes_written: int
    stop_reason: str
    stopped_at_ns: int | None


def mavlink_msg_id(raw: bytes) -> int | None:
    """The message id in a raw MAVLink 1 or 2 frame, or None if it is not one."""
    if len(raw) >= 10 and raw[0] == 0xFD:
        return raw[7] | (raw[8] << 8) | (raw[9] << 16)
    if len(raw) >= 6 and raw[0] == 0xFE:
        return raw[5]
    return None


def _open_for_writing(path: str) -> IO[bytes]:
    return open(path, "wb")


class Recorder:
    """Writes one flight's MCAP log: time-bounded chunks, a size cap, no exception after opening."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        chunk_duration_s: float = 0.5,
        max_bytes: int | None = None,
        chunk_size_bytes: int = 4 * 1024 * 1024,
        compression: CompressionType = CompressionType.ZSTD,
        fsync: bool = False,
        opener: Callable[[str], IO[bytes]] = _open_for_writing,
        on_stop: Callable[[RecorderStatus], None] | None = None,
    ) -> None:
        if chunk_duration_s <= 0:
            raise ValueError(f"chunk_duration_s must be positive, got {chunk_duration_s}")
        if max_bytes is not None and max_bytes < 2 * _SUMMARY_RESERVE_BYTES:
            raise ValueError(f"max_bytes must be at least {2 * _SUMMARY_RESERVE_BYTES}, got {max_bytes}")
        self._path = os.fspath(path)
        self._chunk_duration_ns = round(chunk_duration_s * 1e9)
        self._chunk_size_bytes = chunk_size_bytes
        self._max_bytes = max_bytes
        self._fsync = fsync
        self._on_stop = on_stop
        self._state = RecorderState.RECORDING
        self._stop_reason = ""
        self._stopped_at_ns: int | None = None
        self._messages = 0
        self._dropped = 0
        self._chunks = 0
        self._bytes_written = 0
        self._pending_bytes = 0
        self._pending_messages = 0
        self._chunk_start_ns: int | None = None
        self._t_max_ns: int | None = None
        self._channel_ids: dict[str, int] = {}
        self._schema_ids: dict[str, int] = {}
        self._config_written = False
        self._drop_reported: set[str] = set()
        self._mavlink_names: dict[int, str] = {}
        try:
            self._file = opener(self._path)
        except OSError as exc:
            raise LogError(self._path, 0, f"cannot open the log for writing: {exc.strerror or exc}") from exc
        self._writer = Writer(self._file, chunk_size=chunk_size_bytes, compression=compression)
        try:
            self._writer.start(profile="", library="flight-companion recorder")
            for spec in (
                schemas.CONFIG,
                schemas.EVENTS,
                schemas.IMU,
                schemas.BARO,
                schemas.AUTOPILOT_STATE,
                schemas.SETPOINT,
                schemas.MAVLINK_SENT,
                schemas.MAVLINK_RECEIVED,
                schemas.TELEMETRY,
            ):
                self._channel(spec)
            self._file.flush()
        except OSError as exc:
            self._fail(exc, None)

    # ------------------------------------------------------------ state

    @property
    def state(self) -> RecorderState:
        """RECORDING, CLOSED, or why recording stopped."""
        return self._state

    @property
    def recording(self) -> bool:
        """Whether writes are still recorded."""
        return self._state is RecorderState.RECORDING

    @property
    def path(self) -> str:
        """The log file."""
        return self._path

    def status(self) -> RecorderStatus:
        """A snapshot of counters and state."""
        return RecorderStatus(
            state=self._state,
            messages=self._messages,
            dropped=self._dropped,
            chunks=self._chunks,
            bytes_written=self._bytes_written,
            stop_reason=self._stop_reason,
            stopped_at_ns=self._stopped_at_ns,
        )

    # ------------------------------------------------------------ writes

    def write_imu(self, sample: ImuSample, t_ns: int) -> bool:
        """Record one IMU sample at log time ``t_ns``."""
        return self._write(schemas.IMU, t_ns, lambda: schemas.encode_imu(sample))

    def write_baro(self, sample: BaroSample, t_ns: int) -> bool:
        """Record one barometer sample."""
        return self._write(schemas.BARO, t_ns, lambda: schemas.encode_baro(sample))

    def write_frame(self, frame: Frame, t_ns: int) -> bool:
        """Record one camera frame as foxglove.RawImage on its camera's channel."""
        return self._write(schemas.camera_channel(frame.camera_id), t_ns, lambda: schemas.encode_frame(frame))

    def write_autopilot_state(self, state: AutopilotState, t_ns: int) -> bool:
        """Record what the adapter knows of the autopilot."""
        return self._write(schemas.AUTOPILOT_STATE, t_ns, lambda: schemas.encode_autopilot_state(state))

    def write_setpoint(self, setpoint: AttitudeSetpoint, t_ns: int, *, replayed: bool = False) -> bool:
        """Record one setpoint sent to the autopilot (``replayed``: one a replay computed, on /replay/…)."""
        spec = schemas.replayed(schemas.SETPOINT) if replayed else schemas.SETPOINT
        return self._write(spec, t_ns, lambda: schemas.encode_setpoint(setpoint))

    def write_attitude(self, record: AttitudeRecord, t_ns: int) -> bool:
        """Record one autopilot attitude sample fed to the EKF."""
        return self._write(schemas.AUTOPILOT_ATTITUDE, t_ns, lambda: schemas.encode_attitude(record))

    def write_core_build(self, record: CoreBuildRecord, t_ns: int) -> bool:
        """Record that the core was (re)built."""
        return self._write(schemas.CORE_BUILD, t_ns, lambda: schemas.encode_core_build(record))

    def write_core_step(self, record: CoreStepRecord, t_ns: int, *, replayed: bool = False) -> bool:
        """Record one step of the core: its exact inputs by reference and its output."""
        spec = schemas.replayed(schemas.CORE_STEP) if replayed else schemas.CORE_STEP
        return self._write(spec, t_ns, lambda: schemas.encode_core_step(record))

    def write_raw(self, topic: str, schema_name: str, data: bytes, t_ns: int) -> bool:
        """Copy one message of a known schema as it is (a replay copying a log); False if unknown."""
        schema = schemas.SCHEMAS_BY_NAME.get(schema_name)
        if schema is None:
            return False
        return self._write(ChannelSpec(topic, schema_name, schema), t_ns, lambda: bytes(data))

    def write_mavlink(
        self, direction: Direction, raw_bytes: bytes, t_ns: int, msg_type: str | None = None
    ) -> bool:
        """Record one MAVLink message sent or received (type name looked up from its id if not given)."""
        spec = schemas.MAVLINK_SENT if direction is Direction.SENT else schemas.MAVLINK_RECEIVED

        def encode() -> bytes:
            msg_id = mavlink_msg_id(raw_bytes)
            name = msg_type if msg_type is not None else self._mavlink_name(msg_id)
            return schemas.encode_mavlink(MavlinkRecord(direction, bytes(raw_bytes), name, msg_id))

        return self._write(spec, t_ns, encode)

    def write_telemetry(self, telemetry: Mapping[str, Any], t_ns: int, *, replayed: bool = False) -> bool:
        """Record the pipeline's telemetry for one step (``replayed``: a replay's, on /replay/…)."""
        spec = schemas.replayed(schemas.TELEMETRY) if replayed else schemas.TELEMETRY
        return self._write(spec, t_ns, lambda: schemas.encode_telemetry(TelemetryRecord(telemetry)))

    def write_event(self, kind: str, message: str, t_ns: int, severity: Severity = Severity.INFO) -> bool:
        """Record an event (shown in Foxglove's Log panel)."""
        event = EventRecord(kind, message, severity)
        return self._write(schemas.EVENTS, t_ns, lambda: schemas.encode_event(event, t_ns))

    def write_config(self, text: str, t_ns: int, *, replayed: bool = False) -> bool:
        """Record the run's config text; only the first call is recorded.

        ``replayed``: the config a replay ran with, on /replay/config (beside a copied /config).
        """
        if replayed:
            spec = schemas.replayed(schemas.CONFIG)
            return self._write(spec, t_ns, lambda: schemas.encode_config(ConfigRecord(text)))
        if self._config_written:
            return False
        self._config_written = self._write(
            schemas.CONFIG, t_ns, lambda: schemas.encode_config(ConfigRecord(text))
        )
        return self._config_written

    def flush(self) -> None:
        """Close the open chunk now and hand it to the OS (e.g. when inputs fall silent)."""
        if self.recording:
            try:
                self._close_chunk()
            except OSError as exc:
                self._fail(exc, self._t_max_ns)

    def close(self) -> None:
        """Finish the log (summary and footer) and close the file; idempotent."""
        if self._state is RecorderState.RECORDING:
            try:
                self._finish()
                self._state = RecorderState.CLOSED
            except OSError as exc:
                self._fail(exc, self._t_max_ns)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # ------------------------------------------------------------ internals

    def _channel(self, spec: ChannelSpec) -> int:
        channel_id = self._channel_ids.get(spec.topic)
        if channel_id is None:
            schema_id = self._schema_ids.get(spec.schema_name)
            if schema_id is None:
                schema_id = self._writer.register_schema(
                    spec.schema_name, schemas.SCHEMA_ENCODING, spec.schema
                )
                self._schema_ids[spec.schema_name] = schema_id
                self._pending_bytes += len(spec.schema) + _MESSAGE_OVERHEAD_BYTES
            channel_id = self._writer.register_channel(spec.topic, schemas.MESSAGE_ENCODING, schema_id)
            self._channel_ids[spec.topic] = channel_id
            self._pending_bytes += len(spec.topic) + _MESSAGE_OVERHEAD_BYTES
        return channel_id

    def _write(self, spec: ChannelSpec, t_ns: int, encode: Callable[[], bytes]) -> bool:
        if not self.recording:
            return False
        try:
            data = encode()
        except (ValueError, TypeError) as exc:
            self._drop(spec.topic, t_ns, exc)
            return False
        try:
            if self._over_cap(len(data)):
                self._stop_for_size(t_ns)
                return False
            self._add(spec, t_ns, data)
        except OSError as exc:
            self._fail(exc, t_ns)
            return False
        return True

    def _add(self, spec: ChannelSpec, t_ns: int, data: bytes) -> None:
        channel_id = self._channel(spec)
        self._writer.add_message(channel_id, log_time=t_ns, data=data, publish_time=t_ns)
        self._messages += 1
        self._pending_messages += 1
        self._pending_bytes += len(data) + _MESSAGE_OVERHEAD_BYTES
        if self._chunk_start_ns is None:
            self._chunk_start_ns = t_ns
        self._t_max_ns = t_ns if self._t_max_ns is None else max(self._t_max_ns, t_ns)
        if self._pending_bytes > self._chunk_size_bytes:
            self._chunks += 1  # mcap closed the chunk by size; it reaches the OS at the next flush
            self._pending_bytes = 0
            self._pending_messages = 0
        if self._t_max_ns - self._chunk_start_ns >= self._chunk_duration_ns:
            self._close_chunk()

    def _close_chunk(self) -> None:
        self._writer.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        if self._pending_messages:
            self._chunks += 1
        self._pending_bytes = 0
        self._pending_messages = 0
        self._chunk_start_ns = None
        self._bytes_written = self._file.tell()

    def _finish(self) -> None:
        self._writer.finish()
        self._file.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._bytes_written = self._file.tell()
        self._file.close()

    def _over_cap(self, n_bytes: int) -> bool:
        if self._max_bytes is None:
            return False
        estimate = (
            self._file.tell()
            + self._pending_bytes
            + n_bytes
            + _MESSAGE_OVERHEAD_BYTES
            + _SUMMARY_RESERVE_BYTES
            + _PER_CHUNK_SUMMARY_BYTES * (self._chunks + 2)
        )
        return estimate > self._max_bytes

    def _stop_for_size(self, t_ns: int) -> None:
        reason = f"size cap of {self._max_bytes} bytes reached"
        event = EventRecord(STOP_EVENT_KIND, reason, Severity.ERROR)
        self._add(schemas.EVENTS, t_ns, schemas.encode_event(event, t_ns))
        self._finish()
        self._stopped(RecorderState.STOPPED_SIZE_CAP, reason, t_ns)

    def _drop(self, topic: str, t_ns: int, exc: Exception) -> None:
        self._dropped += 1
        if topic in self._drop_reported:
            return
        self._drop_reported.add(topic)
        event = EventRecord(
            DROP_EVENT_KIND, f"{topic}: {exc} (further drops on this topic not reported)", Severity.WARNING
        )
        try:
            if not self._over_cap(512):
                self._add(schemas.EVENTS, t_ns, schemas.encode_event(event, t_ns))
        except OSError as err:
            self._fail(err, t_ns)

    def _fail(self, exc: OSError, t_ns: int | None) -> None:
        full = exc.errno in (errno.ENOSPC, errno.EDQUOT)
        state = RecorderState.STOPPED_DISK_FULL if full else RecorderState.STOPPED_IO_ERROR
        what = "disk full" if full else "write failed"
        with contextlib.suppress(OSError):  # what reached the file stays readable through recovery
            self._file.close()
        self._stopped(state, f"{what}: {exc.strerror or exc}", t_ns)

    def _stopped(self, state: RecorderState, reason: str, t_ns: int | None) -> None:
        self._state = state
        self._stop_reason = reason
        self._stopped_at_ns = t_ns
        if self._on_stop is not None:
            self._on_stop(self.status())

    def _mavlink_name(self, msg_id: int | None) -> str:
        if msg_id is None:
            return ""
        name = self._mavlink_names.get(msg_id)
        if name is None:
            try:
                from pymavlink.dialects.v20 import ardupilotmega

                cls = ardupilotmega.mavlink_map.get(msg_id)
                name = str(cls.msgname) if cls is not None else f"UNKNOWN_{msg_id}"
            except ImportError:
                name = f"MSG_{msg_id}"
            self._mavlink_names[msg_id] = name
        return name
