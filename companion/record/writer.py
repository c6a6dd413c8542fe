"""The MCAP recorder: every input and output of a flight, crash-safe, and never a reason to stop flying.

Crash safety: mcap's Python writer keeps the open chunk in memory, so the recorder closes a chunk
as soon as the data in it spans ``chunk_duration_s`` of log time (or ``chunk_size_bytes``) and
hands the file to the OS at once; after ``kill -9`` every closed chunk is on disk and the reader's
recovery path reads it. ``fsync=True`` also forces each chunk to the device (power loss), at a cost.

Failure policy: a size cap, a full disk (``ENOSPC``) or any other ``OSError`` stops recording —
with an event in the log where one still fits, a state and a reason — and every later write is a
no-op returning ``False``. Nothing raises into the caller after construction: the flight goes on.
The recorder reads no clock for the log: every write takes its log time ``t_ns`` (only the
background queue's bound is timed, on its own clock).

Inline or in the background: by default (``background=False``) every write does its file work on
the caller's thread — closing a chunk compresses it there (tens of ms at 640×480), and replay and
the lockstep SITL keep their logs bit for bit. With ``background=True`` (the daemon) a writer
thread owns the file and the mcap writer, fed by a bounded queue (``companion.record.background``):
a write costs the caller an encode of a small record or one copy of a frame's pixels. The thread
performs the same operations in the same order, so the log's bytes are the same as inline for the
same writes, as long as the queue drops nothing. What the queue changes:

- a write returns True once the record is queued; ``recording``, ``state`` and ``status`` tell a
  stop once the thread reached it (records queued meanwhile are not in the log), and ``on_stop``
  runs on the caller's thread, at its first write, ``flush`` or ``close`` after that;
- ``flush`` is queued too (the chunk reaches the OS when the thread gets to it); ``close`` drains
  the queue, writes the summary and footer and waits for that (``close_timeout_s`` at most);
- the queue's oldest record was put at most ``max_queue_s`` ago (on ``queue_clock``, monotonic
  seconds) and it holds at most ``max_queue_bytes``: a record that does not fit is dropped
  (``status().dropped``, a ``record_dropped`` event once there is room again), the caller never
  waits. After ``kill -9`` the log lacks at most the queue and the open chunk: what was written in
  the last ``max_queue_s`` and ``chunk_duration_s`` of log time — 1 s at the defaults when, as in the
  daemon, log time is the monotonic clock — plus the chunk being written then.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import errno
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import IO, Any

from mcap.writer import CompressionType, Writer

from companion.control.setpoint import AttitudeSetpoint
from companion.measurements import AutopilotState, AutopilotVelocitySample, BaroSample, Frame, ImuSample
from companion.record import schemas
from companion.record.background import DROP_EVENT_KIND, WriterThread, copyable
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

__all__ = [
    "DROP_EVENT_KIND",
    "STOP_EVENT_KIND",
    "CompressionType",
    "Recorder",
    "RecorderState",
    "RecorderStatus",
]

STOP_EVENT_KIND = "recording_stopped"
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
    """A snapshot of the recorder for health reports.

    ``queued``/``queued_bytes``: what waits for the writer thread (background), records and bytes.
    """

    state: RecorderState
    messages: int
    dropped: int
    chunks: int
    bytes_written: int
    stop_reason: str
    stopped_at_ns: int | None
    queued: int = 0
    queued_bytes: int = 0


def mavlink_msg_id(raw: bytes) -> int | None:
    """The message id in a raw MAVLink 1 or 2 frame, or None if it is not one."""
    if len(raw) >= 10 and raw[0] == 0xFD:
        return raw[7] | (raw[8] << 8) | (raw[9] << 16)
    if len(raw) >= 6 and raw[0] == 0xFE:
        return raw[5]
    return None


def _open_for_writing(path: str) -> IO[bytes]:
    return open(path, "wb")


class _Log:
    """The file and the mcap writer with the recorder's chunking, size cap and failure policy.

    One thread at a time: the caller's (inline) or the writer thread's (background).
    """

    def __init__(
        self,
        file: IO[bytes],
        *,
        chunk_duration_ns: int,
        max_bytes: int | None,
        chunk_size_bytes: int,
        compression: CompressionType,
        fsync: bool,
        on_stop: Callable[[RecorderStatus], None] | None,
    ) -> None:
        self._file = file
        self._chunk_duration_ns = chunk_duration_ns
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
        self._drop_reported: set[str] = set()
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

    @property
    def state(self) -> RecorderState:
        """RECORDING, CLOSED, or why recording stopped."""
        return self._state

    @property
    def recording(self) -> bool:
        """Whether writes are still recorded."""
        return self._state is RecorderState.RECORDING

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

    def write(self, spec: ChannelSpec, t_ns: int, encode: Callable[[], bytes]) -> bool:
        """Encode and add one message; an encoder's ValueError/TypeError drops it (with an event)."""
        if not self.recording:
            return False
        try:
            data = encode()
        except (ValueError, TypeError) as exc:
            self._drop(spec.topic, t_ns, exc)
            return False
        return self.write_data(spec, t_ns, data)

    def write_data(self, spec: ChannelSpec, t_ns: int, data: bytes) -> bool:
        """Add one encoded message (unless the size cap or an I/O error stops recording first)."""
        if not self.recording:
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

    def drop(self, topic: str, t_ns: int, exc: Exception) -> None:
        """A message its encoder refused: counted, the first per topic reported by an event."""
        if self.recording:
            self._drop(topic, t_ns, exc)

    def flush(self) -> None:
        """Close the open chunk now and hand it to the OS."""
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

    def abort(self, exc: Exception) -> None:
        """Stop after an unexpected error (what reached the file stays readable through recovery)."""
        if self._state is RecorderState.RECORDING:
            with contextlib.suppress(OSError):
                self._file.close()
            self._stopped(RecorderState.STOPPED_IO_ERROR, f"writer failed: {exc!r}", self._t_max_ns)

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


class Recorder:
    """Writes one flight's MCAP log: time-bounded chunks, a size cap, no exception after opening.

    ``background=True``: a writer thread does the file work (see the module's docstring for what
    that changes); ``max_queue_s``/``max_queue_bytes`` bound its queue (``queue_clock`` times the
    former), ``close_timeout_s`` bounds the wait in ``close`` for it to drain.
    """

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
        background: bool = False,
        max_queue_s: float = 0.5,
        max_queue_bytes: int = 64 * 1024 * 1024,
        close_timeout_s: float = 10.0,
        queue_clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if chunk_duration_s <= 0:
            raise ValueError(f"chunk_duration_s must be positive, got {chunk_duration_s}")
        if max_bytes is not None and max_bytes < 2 * _SUMMARY_RESERVE_BYTES:
            raise ValueError(f"max_bytes must be at least {2 * _SUMMARY_RESERVE_BYTES}, got {max_bytes}")
        if max_queue_s <= 0 or max_queue_bytes <= 0:
            raise ValueError(
                f"the queue's bounds must be positive, got {max_queue_s} s, {max_queue_bytes} bytes"
            )
        self._path = os.fspath(path)
        self._on_stop = on_stop
        self._stop_told = False
        self._closing = False
        self._close_timeout_s = close_timeout_s
        self._config_written = False
        self._mavlink_names: dict[int, str] = {}
        try:
            file = opener(self._path)
        except OSError as exc:
            raise LogError(self._path, 0, f"cannot open the log for writing: {exc.strerror or exc}") from exc
        self._log = _Log(
            file,
            chunk_duration_ns=round(chunk_duration_s * 1e9),
            max_bytes=max_bytes,
            chunk_size_bytes=chunk_size_bytes,
            compression=compression,
            fsync=fsync,
            on_stop=None if background else on_stop,
        )
        self._thread: WriterThread | None = None
        if background:
            self._thread = WriterThread(
                self._log, max_queue_s=max_queue_s, max_queue_bytes=max_queue_bytes, clock=queue_clock
            )
            self._tell_stop()

    # ------------------------------------------------------------ state

    @property
    def state(self) -> RecorderState:
        """RECORDING, CLOSED, or why recording stopped (background: once the writer thread got there)."""
        return self._log.state

    @property
    def recording(self) -> bool:
        """Whether writes are still recorded (background: still queued for the log)."""
        return self._log.recording and not self._closing

    @property
    def background(self) -> bool:
        """Whether a writer thread does the file work."""
        return self._thread is not None

    @property
    def path(self) -> str:
        """The log file."""
        return self._path

    def status(self) -> RecorderStatus:
        """A snapshot of counters and state (background: ``dropped`` counts the queue's drops too)."""
        status = self._log.status()
        if self._thread is None:
            return status
        thread = self._thread
        return dataclasses.replace(
            status,
            dropped=status.dropped + thread.dropped,
            queued=thread.queued,
            queued_bytes=thread.queued_bytes,
        )

    # ------------------------------------------------------------ writes

    def write_imu(self, sample: ImuSample, t_ns: int) -> bool:
        """Record one IMU sample at log time ``t_ns``."""
        return self._write(schemas.IMU, t_ns, lambda: schemas.encode_imu(sample))

    def write_baro(self, sample: BaroSample, t_ns: int) -> bool:
        """Record one barometer sample."""
        return self._write(schemas.BARO, t_ns, lambda: schemas.encode_baro(sample))

    def write_frame(self, frame: Frame, t_ns: int) -> bool:
        """Record one camera frame as foxglove.RawImage on its camera's channel.

        Background: the pixels are copied now and encoded by the writer thread.
        """
        spec = schemas.camera_channel(frame.camera_id)
        if self._thread is not None and copyable(frame):
            self._tell_stop()
            return self.recording and self._thread.put_frame(spec, t_ns, frame)
        return self._write(spec, t_ns, lambda: schemas.encode_frame(frame))

    def write_autopilot_state(self, state: AutopilotState, t_ns: int) -> bool:
        """Record what the adapter knows of the autopilot."""
        return self._write(schemas.AUTOPILOT_STATE, t_ns, lambda: schemas.encode_autopilot_state(state))

    def write_setpoint(self, setpoint: AttitudeSetpoint, t_ns: int, *, replayed: bool = False) -> bool:
        """Record one setpoint sent to the autopilot (``replayed``: one a replay computed, on /replay/…)."""
        spec = schemas.replayed(schemas.SETPOINT) if replayed else schemas.SETPOINT
        return self._write(spec, t_ns, lambda: schemas.encode_setpoint(setpoint))

    def write_velocity(self, sample: AutopilotVelocitySample, t_ns: int) -> bool:
        """Record one autopilot velocity sample given to the core."""
        return self._write(schemas.AUTOPILOT_VELOCITY, t_ns, lambda: schemas.encode_velocity(sample))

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
        """Close the open chunk now and hand it to the OS (e.g. when inputs fall silent).

        Background: queued; the chunk reaches the OS when the writer thread gets to it.
        """
        if self._thread is None:
            self._log.flush()
            return
        self._tell_stop()
        if self.recording:
            self._thread.flush()

    def close(self) -> None:
        """Finish the log (summary and footer) and close the file; idempotent.

        Background: drains the queue first, and waits ``close_timeout_s`` at most for the writer
        thread (past that it finishes on its own; ``state`` stays RECORDING until it has).
        """
        if self._thread is None:
            self._log.close()
            return
        self._closing = True
        self._thread.close(self._close_timeout_s)
        self._tell_stop()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # ------------------------------------------------------------ internals

    def _write(self, spec: ChannelSpec, t_ns: int, encode: Callable[[], bytes]) -> bool:
        if self._thread is None:
            return self._log.write(spec, t_ns, encode)
        self._tell_stop()
        if not self.recording:
            return False
        try:
            data = encode()
        except (ValueError, TypeError) as exc:
            self._thread.put_drop(spec.topic, t_ns, exc)
            return False
        return self._thread.put_data(spec, t_ns, data)

    def _tell_stop(self) -> None:
        """Background: run ``on_stop`` on the caller's thread once the writer thread has stopped."""
        if self._stop_told or self._log.state in (RecorderState.RECORDING, RecorderState.CLOSED):
            return
        self._stop_told = True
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
