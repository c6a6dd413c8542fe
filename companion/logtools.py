"""``companion log info`` and ``companion log recover``: what a log holds, and a clean copy of a cut one.

``describe`` extends the reader's ``log_info`` (channels, counts, rates, first and last times,
duration, events, gaps) with where a damaged log is damaged: the byte where reading stopped, how
many bytes after it could not be read, whether any data was lost at all (a cut in the summary
loses only the index), and the log-time span the damaged chunk declares in its header when that
header survived. Gaps are silences longer than ``gap_factor`` (5) times a channel's period, on the
periodic channels (events and the config are not periodic); the period is the larger of the median
and the mean interval, since samples logged on arrival (MAVLink over UDP) come in bursts.

``recover`` rewrites everything readable of a log into a new, complete MCAP (summary, indexes and
footer: Foxglove and the mcap tools open it), with the same schemas, channels and message bytes,
plus a ``companion.recovery`` metadata record saying what the source was and what was lost. The
output is written beside its final name and renamed into place, so a failed recovery leaves no
half-written file; the source is never written.
"""

from __future__ import annotations

import contextlib
import os
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.opcode import Opcode
from mcap.writer import CompressionType, Writer

from companion.record import ChannelInfo, LogInfo, ReadStatus, log_info
from companion.record import schemas as rs
from companion.record.reader import MAGIC, LogIterator, PeriodEstimate
from companion.record.schemas import LogError

DEFAULT_GAP_FACTOR = 5.0
APERIODIC_SCHEMAS = frozenset({rs.EVENTS.schema_name, rs.CONFIG.schema_name})
RECOVERY_METADATA = "companion.recovery"
_HEADER = struct.Struct("<BQ")
_CHUNK_TIMES = struct.Struct("<QQ")  # a chunk record's body starts with message_start_time, message_end_time
_MAX_CHUNK_SPAN_NS = 3600 * 10**9  # a chunk header claiming more than an hour is itself damaged


@dataclass(frozen=True)
class Damage:
    """Where a log stopped being readable, and what that cost."""

    offset: int | None  # the byte where reading stopped (None: the footer was reached, the summary was bad)
    bytes_unread: int  # from ``offset`` to the end of the file
    data_lost: bool  # False when everything of the data section was read (damage in the summary)
    reason: str
    last_read_ns: int | None  # the latest message read
    chunk_start_ns: int | None  # the damaged chunk's declared time span, if its header survived
    chunk_end_ns: int | None

    @property
    def lost_span_ns(self) -> tuple[int, int] | None:
        """The log times of the damaged chunk's messages, lost, when its header says (else None)."""
        if not self.data_lost or self.chunk_start_ns is None or self.chunk_end_ns is None:
            return None
        return self.chunk_start_ns, self.chunk_end_ns


@dataclass(frozen=True)
class LogReport:
    """``log_info`` plus where the log is damaged (None when it is complete)."""

    info: LogInfo
    damage: Damage | None
    gap_factor: float

    @property
    def complete(self) -> bool:
        """Whether the log was complete."""
        return self.info.complete


def _walk_to(f: Any, size: int, offset: int) -> bool:
    """Whether a DATA_END record lies before ``offset`` (record headers only, nothing decompressed)."""
    pos = len(MAGIC)
    while pos + _HEADER.size <= min(offset, size):
        f.seek(pos)
        opcode, length = _HEADER.unpack(f.read(_HEADER.size))
        if opcode == Opcode.DATA_END:
            return True
        pos += _HEADER.size + length
    return False


def damage_of(status: ReadStatus, last_read_ns: int | None) -> Damage | None:
    """Where and how a read log is damaged (None when it was complete)."""
    if status.complete:
        return None
    if status.stopped_at is None:  # streamed to the footer: all data read, only the index was bad
        return Damage(None, 0, False, status.reason, last_read_ns, None, None)
    offset, size = status.stopped_at, status.file_size
    data_ended = False
    start_ns = end_ns = None
    try:
        with open(status.path, "rb") as f:
            data_ended = _walk_to(f, size, offset)
            if size - offset >= _HEADER.size + _CHUNK_TIMES.size:
                f.seek(offset)
                opcode, _ = _HEADER.unpack(f.read(_HEADER.size))
                if opcode == Opcode.CHUNK:
                    a, b = _CHUNK_TIMES.unpack(f.read(_CHUNK_TIMES.size))
                    if a <= b and b - a <= _MAX_CHUNK_SPAN_NS:
                        start_ns, end_ns = a, b
    except OSError:
        pass  # what the read found stands; only the details of the damage are unknown
    return Damage(
        offset=offset,
        bytes_unread=max(0, size - offset),
        data_lost=not data_ended,
        reason=status.reason,
        last_read_ns=last_read_ns,
        chunk_start_ns=start_ns,
        chunk_end_ns=end_ns,
    )


def describe(path: str | os.PathLike[str], gap_factor: float = DEFAULT_GAP_FACTOR) -> LogReport:
    """What the log at ``path`` holds, and where it is damaged if it is."""
    if not gap_factor > 1.0:
        raise ValueError(f"gap_factor must be above 1, got {gap_factor}")
    info = log_info(path, gap_factor=gap_factor, period_estimate=PeriodEstimate.BURST_TOLERANT)
    return LogReport(info, damage_of(info.status, info.end_ns), gap_factor)


def _rel(t_ns: int, t0_ns: int | None) -> float:
    return (t_ns - (t0_ns or 0)) / 1e9


def _periodic(c: ChannelInfo) -> bool:
    return c.schema_name not in APERIODIC_SCHEMAS and c.messages >= 3


def damage_text(d: Damage, t0_ns: int | None) -> str:
    """One paragraph on the damage, times from the log start."""
    if d.offset is None:
        return f"the summary is unusable, but the footer was reached: all data read ({d.reason})"
    text = f"reading stopped at byte {d.offset} ({d.reason}); {d.bytes_unread} bytes after it unread"
    if not d.data_lost:
        return text + "; the damage is in the summary: all data read"
    span = d.lost_span_ns
    if span is not None:
        text += f"; lost: the chunk of log time {_rel(span[0], t0_ns):.3f} s → {_rel(span[1], t0_ns):.3f} s"
        text += " (and anything after it)"
    elif d.last_read_ns is not None:
        text += f"; lost: whatever was written after {_rel(d.last_read_ns, t0_ns):.3f} s"
    return text


def format_report(report: LogReport) -> str:
    """A terminal report: state, duration, channels, gaps, events, damage."""
    info, s = report.info, report.info.status
    t0 = info.start_ns
    state = (
        "complete (read through its index)"
        if s.complete
        else "RECOVERED: damaged or cut, read up to the damage"
    )
    lines = [f"{s.path}: {s.file_size} bytes, {state}"]
    if t0 is not None and info.end_ns is not None:
        lines.append(
            f"duration {info.duration_s:.3f} s (log time {t0 / 1e9:.3f} s → {info.end_ns / 1e9:.3f} s), "
            f"{s.messages} messages in {s.chunks} chunks"
            + (f", {s.undecodable} undecodable" if s.undecodable else "")
        )
    else:
        lines.append("no message could be read")
    lines.append("")
    lines.append(
        f"{'channel':<24} {'schema':<27} {'messages':>9} {'rate Hz':>9} {'period s':>9} "
        f"{'first s':>9} {'last s':>9} {'gaps':>5}"
    )
    for c in info.channels:
        period = f"{c.nominal_period_s:.4f}" if c.nominal_period_s and _periodic(c) else "-"
        gaps = str(c.gap_count) if _periodic(c) else "-"
        lines.append(
            f"{c.topic:<24} {c.schema_name:<27} {c.messages:>9} {c.rate_hz:>9.2f} {period:>9} "
            f"{_rel(c.first_ns, t0):>9.3f} {_rel(c.last_ns, t0):>9.3f} {gaps:>5}"
        )
    gapped = [c for c in info.channels if _periodic(c) and c.gap_count]
    lines.append("")
    if gapped:
        lines.append(f"gaps (silences over {report.gap_factor:g}× the channel's period):")
        for c in gapped:
            for g in c.gaps[:10]:
                lines.append(
                    f"  {c.topic:<24} at {_rel(g.start_ns, t0):9.3f} s for {g.duration_s:.3f} s"
                    f" ({g.duration_s / (c.nominal_period_s or 1.0):.0f} periods)"
                )
            if c.gap_count > 10:
                lines.append(f"  {c.topic:<24} … {c.gap_count - 10} more")
    else:
        lines.append(f"gaps: none (no channel silent over {report.gap_factor:g}× its period)")
    lines.append("")
    lines.append(f"events: {len(info.events)}")
    lines.extend(
        f"  {_rel(e.t_ns, t0):9.3f} s  {e.event.severity.name:<7}  {e.event.kind}: {e.event.message}"
        for e in info.events
    )
    lines.append("")
    if report.damage is None:
        lines.append("damage: none")
    else:
        lines.append("damage: " + damage_text(report.damage, t0))
        lines.append(f"  (companion log recover {s.path} OUT.mcap writes a clean copy of what was read)")
    return "\n".join(lines)


def report_json(report: LogReport) -> dict[str, Any]:
    """The report as JSON-able data (times in ns of log time, and s from the log start)."""
    info, s, d = report.info, report.info.status, report.damage
    t0 = info.start_ns
    return {
        "path": s.path,
        "file_size": s.file_size,
        "complete": s.complete,
        "read_mode": s.mode.value,
        "messages": s.messages,
        "chunks": s.chunks,
        "undecodable": s.undecodable,
        "start_ns": info.start_ns,
        "end_ns": info.end_ns,
        "duration_s": info.duration_s,
        "gap_factor": report.gap_factor,
        "channels": [
            {
                "topic": c.topic,
                "schema": c.schema_name,
                "messages": c.messages,
                "rate_hz": c.rate_hz,
                "period_s": c.nominal_period_s if _periodic(c) else None,
                "first_ns": c.first_ns,
                "last_ns": c.last_ns,
                "first_s": _rel(c.first_ns, t0),
                "last_s": _rel(c.last_ns, t0),
                "gap_count": c.gap_count if _periodic(c) else 0,
                "gaps": [
                    {
                        "start_ns": g.start_ns,
                        "end_ns": g.end_ns,
                        "start_s": _rel(g.start_ns, t0),
                        "duration_s": g.duration_s,
                    }
                    for g in (c.gaps if _periodic(c) else ())
                ],
            }
            for c in info.channels
        ],
        "events": [
            {
                "t_ns": e.t_ns,
                "t_s": _rel(e.t_ns, t0),
                "severity": e.event.severity.name,
                "kind": e.event.kind,
                "message": e.event.message,
            }
            for e in info.events
        ],
        "damage": None if d is None else _damage_json(d, t0),
    }


def _damage_json(d: Damage, t0: int | None) -> dict[str, Any]:
    span = d.lost_span_ns
    return {
        "offset": d.offset,
        "bytes_unread": d.bytes_unread,
        "data_lost": d.data_lost,
        "reason": d.reason,
        "last_read_ns": d.last_read_ns,
        "lost_from_ns": None if span is None else span[0],
        "lost_to_ns": None if span is None else span[1],
        "lost_s": None if span is None else (span[1] - span[0]) / 1e9,
        "text": damage_text(d, t0),
    }


# ---------------------------------------------------------------- recovery


@dataclass(frozen=True)
class Recovery:
    """What ``recover`` wrote, and what the source had lost."""

    source: str
    out: Path
    was_complete: bool
    messages: int
    channels: int
    first_ns: int | None
    last_ns: int | None
    damage: Damage | None

    def format(self) -> str:
        """A short terminal report."""
        span = ""
        if self.first_ns is not None and self.last_ns is not None:
            span = f", {(self.last_ns - self.first_ns) / 1e9:.3f} s of log time"
        head = f"wrote {self.out}: {self.messages} messages on {self.channels} channels{span}, complete"
        if self.damage is None:
            return head + f"\n{self.source} was complete: nothing lost (a plain copy)"
        return head + f"\n{self.source}: " + damage_text(self.damage, self.first_ns)


def _same_file(a: Path, b: Path) -> bool:
    try:
        return b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def recover(path: str | os.PathLike[str], out: str | os.PathLike[str]) -> Recovery:
    """Rewrite everything readable of the log at ``path`` into a complete MCAP at ``out``."""
    src, dst = Path(path), Path(out)
    if _same_file(src, dst) or src.resolve() == dst.resolve():
        raise LogError(str(dst), 0, "the recovered log must go to another file than the damaged one")
    it = LogIterator(src)
    directory = dst.parent if str(dst.parent) else Path(".")
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{dst.name}.", suffix=".part", dir=directory)
    except OSError as exc:
        it.close()
        raise LogError(str(dst), 0, f"cannot write the recovered log: {exc.strerror or exc}") from None
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as f:
            recovery = _rewrite(it, f, src, dst)
        os.replace(tmp, dst)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise LogError(str(dst), 0, f"cannot write the recovered log: {exc.strerror or exc}") from None
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    return recovery


def _rewrite(it: LogIterator, f: Any, src: Path, dst: Path) -> Recovery:
    writer = Writer(f, chunk_size=4 * 1024 * 1024, compression=CompressionType.ZSTD)
    writer.start(profile="", library="flight-companion log recover")
    schema_ids: dict[int, int] = {}  # source schema id → output id
    channel_ids: dict[int, int] = {}  # source channel id → output id
    by_key: dict[tuple[str, str], int] = {}  # (topic, schema name) → output channel id

    def register_known() -> None:
        known_schemas = it.schemas
        for cid, channel in sorted(it.channels.items()):
            if cid in channel_ids:
                continue
            schema = known_schemas.get(channel.schema_id)
            out_schema = 0
            if schema is not None:
                if schema.id not in schema_ids:
                    schema_ids[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
                out_schema = schema_ids[schema.id]
            channel_ids[cid] = writer.register_channel(
                channel.topic, channel.message_encoding, out_schema, dict(channel.metadata)
            )
            by_key.setdefault((channel.topic, schema.name if schema else ""), channel_ids[cid])

    messages = 0
    first: int | None = None
    last: int | None = None
    for m in it.raw():
        out_id = by_key.get((m.topic, m.schema_name))
        if out_id is None:
            register_known()
            out_id = by_key[(m.topic, m.schema_name)]
        writer.add_message(out_id, log_time=m.log_time_ns, data=m.data, publish_time=m.log_time_ns)
        messages += 1
        first = m.log_time_ns if first is None else min(first, m.log_time_ns)
        last = m.log_time_ns if last is None else max(last, m.log_time_ns)
    register_known()  # channels that carried no message before the damage stay in the copy
    status = it.status
    damage = damage_of(status, last)
    writer.add_metadata(
        RECOVERY_METADATA,
        {
            "source": str(src),
            "source_complete": str(status.complete).lower(),
            "source_bytes": str(status.file_size),
            "stopped_at": "" if status.stopped_at is None else str(status.stopped_at),
            "reason": status.reason,
            "messages": str(messages),
            "damage": "" if damage is None else damage_text(damage, first),
        },
    )
    writer.finish()
    return Recovery(str(src), dst, status.complete, messages, len(channel_ids), first, last, damage)
