"""Reading flight logs back: typed records from complete logs, and everything before the damage from cut ones.

Two paths, one result. A complete log (footer and summary intact) is read through its index:
mcap's seeking reader gives the summary and each indexed chunk is read where the index says. A
log without a usable summary — cut by ``kill -9`` or power loss, or damaged — is read as a stream
from the start, one record at a time, and reading stops at the first record that is truncated,
fails its CRC or cannot be parsed; the status says where (byte offset) and why. If the indexed
path meets a bad chunk it falls back to the stream for the chunks it has not read yet.

Chunks are the unit of recovery: a chunk's messages are yielded only once the whole chunk has been
read, decompressed within its declared size and checked against its CRC, so no damaged data comes
out. Memory is bounded by one chunk (records over ``RECORD_SIZE_LIMIT`` count as damage); every
loop advances through a file of known size, so nothing hangs. Only "cannot open" and "not an MCAP
file at all" raise (``LogError``); messages come out in file order (the order they were written).
"""

from __future__ import annotations

import enum
import io
import os
import statistics
import struct
import zlib
from collections.abc import Collection, Iterator
from dataclasses import dataclass, field, fields
from types import TracebackType
from typing import IO

import lz4.frame  # type: ignore[import-untyped]
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Schema

from companion.record import schemas
from companion.record.schemas import EventRecord, LogError, LogRecord

MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
RECORD_SIZE_LIMIT = 64 * 1024 * 1024  # far above the recorder's chunks (4 MiB by default)
_SUMMARY_RECORD_LIMIT = 16 * 1024 * 1024
_RECORD_HEADER = struct.Struct("<BQ")
_FOOTER_RECORD_BYTES = 9 + 20
_KNOWN_OPCODES = frozenset(int(op) for op in Opcode)
_MAX_EVENTS = 10_000
_MAX_GAPS_PER_CHANNEL = 1_000
_PERIOD_SAMPLES = 2_000


class PeriodEstimate(enum.Enum):
    """How ``log_info`` estimates a channel's nominal period (from its first intervals) to find gaps."""

    MEDIAN = "median"  # the median interval: exact for a steady stream
    # the larger of the median and the mean interval: for samples logged on arrival in bursts
    # (MAVLink over UDP), whose median interval is the spacing inside a burst
    BURST_TOLERANT = "burst_tolerant"


class ReadMode(enum.Enum):
    """How the log was read."""

    INDEXED = "indexed"  # through the summary of a complete log
    STREAMED = "streamed"  # record by record from the start (recovery)


@dataclass(frozen=True)
class ReadStatus:
    """How far reading got: complete, or where and why it stopped."""

    path: str
    complete: bool
    mode: ReadMode
    messages: int
    chunks: int
    undecodable: int
    stopped_at: int | None
    reason: str
    file_size: int

    @property
    def recovered(self) -> bool:
        """Whether the log was incomplete and what was readable was recovered."""
        return not self.complete


@dataclass
class _Progress:
    """Mutable state of one read (private to one reader)."""

    path: str
    file_size: int
    mode: ReadMode = ReadMode.STREAMED
    complete: bool = False
    messages: int = 0
    chunks: int = 0
    undecodable: int = 0
    stopped_at: int | None = None
    reason: str = "not read yet"
    channels: dict[int, Channel] = field(default_factory=dict)
    schemas: dict[int, Schema] = field(default_factory=dict)

    def snapshot(self) -> ReadStatus:
        return ReadStatus(**{f.name: getattr(self, f.name) for f in fields(ReadStatus)})


class _DamageError(Exception):
    """Internal: the record at ``offset`` is truncated or corrupt."""

    def __init__(self, offset: int, reason: str) -> None:
        super().__init__(reason)
        self.offset = offset
        self.reason = reason


@dataclass(frozen=True)
class RawMessage:
    """A message as stored: topic, schema name, log time and its encoded bytes."""

    topic: str
    schema_name: str
    log_time_ns: int
    data: bytes


# ---------------------------------------------------------------- low level


def _decompress(chunk: Chunk, offset: int) -> bytes:
    size = chunk.uncompressed_size
    if size > RECORD_SIZE_LIMIT:
        raise _DamageError(
            offset, f"chunk claims {size} uncompressed bytes, over the {RECORD_SIZE_LIMIT} limit"
        )
    if chunk.compression == "":
        data = chunk.data
    elif chunk.compression == "zstd":
        reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(chunk.data))
        parts: list[bytes] = []
        got = 0
        while got <= size:
            part = reader.read(size + 1 - got)
            if not part:
                break
            parts.append(part)
            got += len(part)
        data = b"".join(parts)
    elif chunk.compression == "lz4":
        data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=size + 1)
    else:
        raise _DamageError(offset, f"chunk has unknown compression {chunk.compression[:20]!r}")
    if len(data) != size:
        raise _DamageError(offset, f"chunk decompresses to {len(data)} bytes, not the {size} it declares")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise _DamageError(offset, "chunk fails its CRC check")
    return data


def _chunk_records(body: bytes, offset: int) -> list[Schema | Channel | Message]:
    """The records inside one chunk record body, all or nothing."""
    try:
        chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
    except Exception as exc:  # any parse failure of hostile bytes is damage, reported with its offset
        raise _DamageError(offset, f"chunk header cannot be parsed ({type(exc).__name__})") from exc
    try:
        data = _decompress(chunk, offset)
    except _DamageError:
        raise
    except Exception as exc:  # decompressors raise their own error types on corrupt input
        raise _DamageError(offset, f"chunk cannot be decompressed ({type(exc).__name__}: {exc})") from exc
    records: list[Schema | Channel | Message] = []
    pos = 0
    while pos < len(data):
        if len(data) - pos < _RECORD_HEADER.size:
            raise _DamageError(offset, "chunk content ends inside a record header")
        opcode, length = _RECORD_HEADER.unpack_from(data, pos)
        start = pos + _RECORD_HEADER.size
        if length > len(data) - start:
            raise _DamageError(offset, "a record inside the chunk runs past the chunk's end")
        try:
            record = _parse_record(opcode, data[start : start + length])
        except Exception as exc:  # a CRC-valid chunk with unparseable content: damage all the same
            raise _DamageError(
                offset, f"a record inside the chunk cannot be parsed ({type(exc).__name__})"
            ) from exc
        if record is not None:
            records.append(record)
        pos = start + length
    return records


def _parse_record(opcode: int, body: bytes) -> Schema | Channel | Message | None:
    """A schema, channel or message record from its body (None for another kind); raises if malformed."""
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.SCHEMA:
        return Schema.read(stream)
    if opcode == Opcode.CHANNEL:
        return Channel.read(stream)
    if opcode == Opcode.MESSAGE:
        return Message.read(stream, len(body))
    return None


class _Scanner:
    """Reads one log's messages, indexed when possible, streamed otherwise; updates ``progress``."""

    def __init__(self, f: IO[bytes], progress: _Progress) -> None:
        self._f = f
        self._p = progress
        self._done_chunks: set[int] = set()

    def messages(self) -> Iterator[RawMessage]:
        p = self._p
        if p.file_size < len(MAGIC):
            p.stopped_at = 0
            p.reason = f"file is {p.file_size} bytes long: cut inside the magic"
            return
        indexed = self._summary_chunks()
        if indexed is not None:
            p.mode = ReadMode.INDEXED
            try:
                for offset in indexed:
                    yield from self._chunk_at(offset)
                p.complete = True
                p.reason = ""
                return
            except _DamageError as damage:
                p.mode = ReadMode.STREAMED
                p.reason = (
                    f"indexed read failed at byte {damage.offset} ({damage.reason}); streaming the rest"
                )
        yield from self._stream()

    def _summary_chunks(self) -> list[int] | None:
        size = self._p.file_size
        if size < len(MAGIC) * 2 + _FOOTER_RECORD_BYTES:
            return None
        self._f.seek(size - len(MAGIC))
        if self._f.read(len(MAGIC)) != MAGIC:
            return None
        try:
            self._f.seek(0)
            reader = SeekingReader(self._f, record_size_limit=_SUMMARY_RECORD_LIMIT)
            summary = reader.get_summary()
        except Exception:  # a damaged summary only means the stream must be read instead
            return None
        if summary is None or not summary.chunk_indexes:
            return None
        offsets = sorted({ci.chunk_start_offset for ci in summary.chunk_indexes})
        if any(not len(MAGIC) <= o < size for o in offsets):
            return None
        self._p.schemas.update(summary.schemas)
        self._p.channels.update(summary.channels)
        return offsets

    def _read_record(self, offset: int) -> tuple[int, int]:
        size = self._p.file_size
        if size - offset < _RECORD_HEADER.size:
            raise _DamageError(offset, f"file ends inside a record header ({size - offset} of 9 bytes)")
        self._f.seek(offset)
        opcode, length = _RECORD_HEADER.unpack(self._f.read(_RECORD_HEADER.size))
        if opcode not in _KNOWN_OPCODES:
            raise _DamageError(offset, f"unknown record opcode 0x{opcode:02x}")
        left = size - offset - _RECORD_HEADER.size
        if length > left:
            raise _DamageError(
                offset, f"record {Opcode(opcode).name} needs {length} bytes, the file has {left} left"
            )
        if length > RECORD_SIZE_LIMIT:
            raise _DamageError(offset, f"record of {length} bytes is over the {RECORD_SIZE_LIMIT} limit")
        return opcode, length

    def _chunk_at(self, offset: int) -> Iterator[RawMessage]:
        opcode, length = self._read_record(offset)
        if opcode != Opcode.CHUNK:
            raise _DamageError(offset, f"the index points at a {Opcode(opcode).name} record, not a chunk")
        yield from self._chunk_body(offset, self._f.read(length))

    def _chunk_body(self, offset: int, body: bytes) -> Iterator[RawMessage]:
        taken = (self._take(record) for record in _chunk_records(body, offset))
        out = [raw for raw in taken if raw is not None]
        self._done_chunks.add(offset)
        self._p.chunks += 1
        self._p.messages += len(out)
        yield from out

    def _take(self, record: Schema | Channel | Message) -> RawMessage | None:
        """Keep a schema or channel for the messages that follow; a message as it is stored."""
        if isinstance(record, Schema):
            self._p.schemas[record.id] = record
            return None
        if isinstance(record, Channel):
            self._p.channels[record.id] = record
            return None
        message = record
        channel = self._p.channels.get(message.channel_id)
        if channel is None:
            self._p.undecodable += 1
            return None
        schema = self._p.schemas.get(channel.schema_id)
        return RawMessage(channel.topic, schema.name if schema else "", message.log_time, message.data)

    def _stream(self) -> Iterator[RawMessage]:
        p = self._p
        self._f.seek(0)
        if self._f.read(len(MAGIC)) != MAGIC:
            raise LogError(p.path, 0, "not an MCAP file (bad magic)")
        offset = len(MAGIC)
        data_ended = False
        while True:
            if offset == p.file_size:
                p.stopped_at = offset
                p.reason = (
                    "log has no footer: the summary was cut off (all data read)"
                    if data_ended
                    else "log ends after a complete record without a footer (cut or crashed writer)"
                )
                return
            try:
                opcode, length = self._read_record(offset)
                body_at = offset + _RECORD_HEADER.size
                if opcode == Opcode.CHUNK:
                    if offset not in self._done_chunks:
                        yield from self._chunk_body(offset, self._f.read(length))
                elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE) and not data_ended:
                    loose = self._loose_record(opcode, length, offset)
                    if loose is not None:
                        yield loose
                elif opcode == Opcode.DATA_END:
                    data_ended = True
                elif opcode == Opcode.FOOTER:
                    self._f.seek(body_at + length)
                    if self._f.read(len(MAGIC)) != MAGIC:
                        raise _DamageError(body_at + length, "footer not followed by the closing magic")
                    p.stopped_at = None
                    if not p.reason or p.reason == "not read yet":
                        p.reason = "summary unusable; all data read by streaming"
                    return
            except _DamageError as damage:
                p.stopped_at = damage.offset
                p.reason = damage.reason + (" (in the summary: all data read)" if data_ended else "")
                return
            offset += _RECORD_HEADER.size + length

    def _loose_record(self, opcode: int, length: int, offset: int) -> RawMessage | None:
        try:
            record = _parse_record(opcode, self._f.read(length))
        except Exception as exc:  # unparseable record outside a chunk
            raise _DamageError(
                offset, f"{Opcode(opcode).name} record cannot be parsed ({type(exc).__name__})"
            ) from exc
        raw = None if record is None else self._take(record)
        if raw is not None:
            self._p.messages += 1
        return raw


# ---------------------------------------------------------------- public API


class LogIterator(Iterator[LogRecord]):
    """Typed records of one log in file order; ``status`` says how far reading got."""

    def __init__(self, path: str | os.PathLike[str], *, topics: Collection[str] | None = None) -> None:
        self._path = os.fspath(path)
        self._topics = None if topics is None else frozenset(topics)
        self._f = _open(self._path)
        size = os.fstat(self._f.fileno()).st_size
        head = self._f.read(len(MAGIC))
        if head != MAGIC[: len(head)] or (size >= len(MAGIC) and head != MAGIC):
            self._f.close()
            raise LogError(self._path, 0, "not an MCAP file (bad magic)")
        self._progress = _Progress(self._path, size)
        self._records = self._generate()

    @property
    def status(self) -> ReadStatus:
        """Where reading is (final once the iterator is exhausted)."""
        return self._progress.snapshot()

    @property
    def channels(self) -> dict[int, Channel]:
        """The MCAP channel records read so far, by id (all of them once the iterator is exhausted)."""
        return dict(self._progress.channels)

    @property
    def schemas(self) -> dict[int, Schema]:
        """The MCAP schema records read so far, by id."""
        return dict(self._progress.schemas)

    def raw(self) -> Iterator[RawMessage]:
        """The messages undecoded (for tools that only count or time them), on ``topics`` if given."""
        topics = self._topics
        try:
            for message in _Scanner(self._f, self._progress).messages():
                if topics is None or message.topic in topics:
                    yield message
        except OSError as exc:  # the medium failed mid-read: what was read stands, the status says why
            self._progress.stopped_at = self._f.tell() if not self._f.closed else None
            self._progress.reason = f"read error: {exc.strerror or exc}"
        finally:
            self.close()

    def _generate(self) -> Iterator[LogRecord]:
        for message in self.raw():
            value = schemas.decode_or_none(message.schema_name, message.data)
            if value is None:
                self._progress.undecodable += 1
                continue
            yield LogRecord(message.topic, message.log_time_ns, value)

    def __next__(self) -> LogRecord:
        return next(self._records)

    def __iter__(self) -> LogIterator:
        return self

    def close(self) -> None:
        """Close the file (reading stops)."""
        self._f.close()

    def __enter__(self) -> LogIterator:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def _open(path: str) -> IO[bytes]:
    try:
        return open(path, "rb")
    except OSError as exc:
        raise LogError(path, 0, f"cannot open the log: {exc.strerror or exc}") from exc


def read_log(path: str | os.PathLike[str], *, topics: Collection[str] | None = None) -> LogIterator:
    """Typed records of a log (everything before the damage if it is cut or corrupt).

    With ``topics``, only the messages on those topics are decoded and given (e.g. to skip frames).
    """
    return LogIterator(path, topics=topics)


@dataclass(frozen=True)
class Gap:
    """An interval on one channel longer than ``gap_factor`` (2 unless asked) times its nominal period."""

    start_ns: int
    end_ns: int

    @property
    def duration_s(self) -> float:
        """Length of the gap."""
        return (self.end_ns - self.start_ns) / 1e9


@dataclass(frozen=True)
class ChannelInfo:
    """One channel's summary."""

    topic: str
    schema_name: str
    messages: int
    first_ns: int
    last_ns: int
    rate_hz: float
    nominal_period_s: float | None
    gaps: tuple[Gap, ...]
    gap_count: int


@dataclass(frozen=True)
class TimedEvent:
    """An event with its log time."""

    t_ns: int
    event: EventRecord


@dataclass(frozen=True)
class LogInfo:
    """What a log holds: channels, rates, duration, events, gaps, and whether it was complete."""

    status: ReadStatus
    start_ns: int | None
    end_ns: int | None
    channels: tuple[ChannelInfo, ...]
    events: tuple[TimedEvent, ...]

    @property
    def complete(self) -> bool:
        """Whether the log was complete (else it was recovered)."""
        return self.status.complete

    @property
    def duration_s(self) -> float:
        """Time from the first to the last message."""
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9


@dataclass
class _ChannelStats:
    topic: str
    schema_name: str
    count: int = 0
    first_ns: int = 0
    last_ns: int = 0
    head: list[int] = field(default_factory=list)
    period_ns: float | None = None
    gaps: list[Gap] = field(default_factory=list)
    gap_count: int = 0
    gap_factor: float = 2.0
    period_estimate: PeriodEstimate = PeriodEstimate.MEDIAN

    def add(self, t_ns: int) -> None:
        if self.count == 0:
            self.first_ns = t_ns
            self.last_ns = t_ns
        self.count += 1
        if self.period_ns is None:
            self.head.append(t_ns)
            if len(self.head) > _PERIOD_SAMPLES:
                self._settle()
            return
        self._step(t_ns)

    def _settle(self) -> None:
        intervals = [b - a for a, b in zip(self.head, self.head[1:], strict=False) if b > a]
        self.period_ns = statistics.median(intervals) if intervals else 0.0
        if self.period_estimate is PeriodEstimate.BURST_TOLERANT and len(self.head) > 1:
            mean_ns = (max(self.head) - min(self.head)) / (len(self.head) - 1)
            self.period_ns = max(self.period_ns, mean_ns)
        times, self.head = self.head, []
        self.last_ns = times[0]
        for t in times[1:]:
            self._step(t)

    def _step(self, t_ns: int) -> None:
        if t_ns <= self.last_ns:
            return
        if self.period_ns and t_ns - self.last_ns > self.gap_factor * self.period_ns:
            self.gap_count += 1
            if len(self.gaps) < _MAX_GAPS_PER_CHANNEL:
                self.gaps.append(Gap(self.last_ns, t_ns))
        self.last_ns = t_ns

    def info(self) -> ChannelInfo:
        if self.period_ns is None:
            self._settle()
        span_s = (self.last_ns - self.first_ns) / 1e9
        return ChannelInfo(
            topic=self.topic,
            schema_name=self.schema_name,
            messages=self.count,
            first_ns=self.first_ns,
            last_ns=self.last_ns,
            rate_hz=(self.count - 1) / span_s if span_s > 0 else 0.0,
            nominal_period_s=self.period_ns / 1e9 if self.period_ns else None,
            gaps=tuple(self.gaps),
            gap_count=self.gap_count,
        )


def log_info(
    path: str | os.PathLike[str],
    *,
    gap_factor: float = 2.0,
    period_estimate: PeriodEstimate = PeriodEstimate.MEDIAN,
) -> LogInfo:
    """Channels with counts, rates and gaps, the duration, the events and whether the log was complete.

    A gap is a silence longer than ``gap_factor`` times the channel's nominal period (its median
    interval unless ``period_estimate`` says otherwise).
    """
    it = LogIterator(path)
    stats: dict[str, _ChannelStats] = {}
    events: list[TimedEvent] = []
    start: int | None = None
    end: int | None = None
    for m in it.raw():
        cs = stats.get(m.topic)
        if cs is None:
            cs = stats[m.topic] = _ChannelStats(
                m.topic, m.schema_name, gap_factor=gap_factor, period_estimate=period_estimate
            )
        cs.add(m.log_time_ns)
        start = m.log_time_ns if start is None else min(start, m.log_time_ns)
        end = m.log_time_ns if end is None else max(end, m.log_time_ns)
        if m.schema_name == schemas.EVENTS.schema_name and len(events) < _MAX_EVENTS:
            event = schemas.decode_or_none(m.schema_name, m.data)
            if isinstance(event, EventRecord):
                events.append(TimedEvent(m.log_time_ns, event))
    return LogInfo(
        status=it.status,
        start_ns=start,
        end_ns=end,
        channels=tuple(cs.info() for cs in sorted(stats.values(), key=lambda c: c.topic)),
        events=tuple(events),
    )
