"""The recorder's writer thread: the log's file work off the caller's thread, behind a bounded queue.

What stalls an inline recorder is zstd compressing a closed chunk and the write that follows, many
setpoint periods at 640×480; python-zstandard, zlib's crc32 and the file's write release the GIL, so
in a thread of its own that work overlaps the caller's on another core. What holds the GIL — the
base64 of a frame's pixels and mcap's record building — runs in slices of about 0.1 ms with a short
sleep between them (``_Pacer``): a thread that only computes keeps the GIL for up to
``sys.getswitchinterval()`` once the caller's thread let go of it, and the sleep hands it back. The
caller encodes the small records itself (a record's content is fixed at the call) and hands a frame
over as a private copy of its pixels (one memcpy). The costs are in BENCHMARKS.md.

The thread owns the sink from the moment it starts: every record, flush and close goes through one
FIFO in call order, so the sink sees exactly the sequence of operations an inline recorder would,
and writes the same bytes. What the queue changes:

- Bounds: the oldest record in the queue was put at most ``max_queue_s`` ago (on ``clock``, the
  monotonic clock: how far the thread lags the caller, whatever the log times — after a gap in the
  inputs a record is not "late") and at most ``max_queue_bytes`` wait. A record that does not fit is
  dropped — never a wait, never unbounded memory — counted, and reported by one ``record_dropped``
  event once the queue takes records again (at most one a second of log time, one more at close).
  A record offered to an empty queue is always admitted, whatever its size. Memory: the queue, and
  the thread's open chunk (``chunk_size_bytes`` at most, and one record).
- Delay: a stop (size cap, full disk, write error) is known when the thread reaches it; the caller's
  ``recording`` and ``status`` tell it from then on, and records offered in between (accepted then)
  are not in the log.
"""

from __future__ import annotations

import base64
import enum
import functools
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Protocol, cast

import numpy as np

from companion.measurements import Frame
from companion.record import schemas
from companion.record.schemas import ChannelSpec, EventRecord, Severity

__all__ = ["DROP_EVENT_KIND", "FrameEncoder", "Sink", "WriterThread", "copyable", "snapshot_frame"]

DROP_EVENT_KIND = "record_dropped"
DROP_REPORT_PERIOD_NS = 1_000_000_000  # at most one record_dropped event a second of log time
_B64_SLICE_BYTES = 3 * 16_384  # a multiple of 3: the slices' base64 joins into the whole's
_WORK_BUDGET_S = 100e-6  # the thread computes this long at most between two pauses
_PAUSE_S = 20e-6  # a real sleep (the kernel makes it ~60 µs): the caller's thread takes the GIL
_GET_TIMEOUT_S = 1.0
_ITEM_OVERHEAD_BYTES = 128


class Sink(Protocol):
    """What the thread drives: the recorder's log (the file, the mcap writer, the failure policy)."""

    @property
    def recording(self) -> bool:
        """Whether writes are still recorded."""
        ...

    def write(self, spec: ChannelSpec, t_ns: int, encode: Callable[[], bytes]) -> bool:
        """Encode and add one message (an encoding error drops it, with an event)."""
        ...

    def write_data(self, spec: ChannelSpec, t_ns: int, data: bytes) -> bool:
        """Add one encoded message."""
        ...

    def drop(self, topic: str, t_ns: int, exc: Exception) -> None:
        """Count a message its encoder refused (and report the first per topic)."""
        ...

    def flush(self) -> None:
        """Close the open chunk and hand it to the OS."""
        ...

    def close(self) -> None:
        """Write the summary and footer and close the file."""
        ...

    def abort(self, exc: Exception) -> None:
        """Stop recording after an unexpected error (the file as a crash would leave it)."""
        ...


class _Op(enum.Enum):
    DATA = enum.auto()  # (spec, t_ns, encoded bytes)
    FRAME = enum.auto()  # (spec, t_ns, Frame with private pixels): encoded by the thread
    DROP = enum.auto()  # (topic, t_ns, the encoder's exception)
    FLUSH = enum.auto()
    CLOSE = enum.auto()


_Item = tuple[_Op, object, int, object]


def snapshot_frame(frame: Frame) -> Frame:
    """The frame with a private copy of its pixels (the caller may reuse its buffer once this returns).

    ``tobytes`` copies holding the GIL: a numpy copy would let it go mid-call, and the writer
    thread, once it has the GIL, keeps it until it pauses — the caller would wait for that.
    """
    image = frame.image
    pixels = np.frombuffer(image.tobytes(), dtype=image.dtype).reshape(image.shape)
    return Frame(frame.camera_id, frame.t_stamp_s, pixels, frame.seq)


def copyable(frame: Frame) -> bool:
    """Whether ``snapshot_frame`` keeps every value ``schemas.encode_frame`` reads (any plain ndarray)."""
    image = frame.image
    return isinstance(image, np.ndarray) and not image.dtype.hasobject


class _Pacer:
    """Sleeps a moment once the thread has computed ``budget_s`` since its last pause or wait."""

    def __init__(self, budget_s: float | None = None, pause_s: float | None = None) -> None:
        self._budget_s = _WORK_BUDGET_S if budget_s is None else budget_s
        self._pause_s = _PAUSE_S if pause_s is None else pause_s
        self._since = time.perf_counter()

    def waited(self) -> None:
        """The thread just blocked (the GIL was free meanwhile): a new budget."""
        self._since = time.perf_counter()

    def __call__(self) -> None:
        if time.perf_counter() - self._since >= self._budget_s:
            time.sleep(self._pause_s)
            self._since = time.perf_counter()


class FrameEncoder:
    """``schemas.encode_frame``'s bytes, the base64 in slices with ``pause()`` between them.

    The JSON around the pixels is ``schemas.frame_json_parts``', as ``schemas.encode_frame``'s; the
    first frame is also encoded by ``schemas.encode_frame`` and compared, and on any difference this
    encoder hands every frame to ``schemas.encode_frame`` from then on. Anything but a
    2-D C-contiguous uint8 image goes to ``schemas.encode_frame`` too (its errors, its messages).
    """

    def __init__(self, pause: Callable[[], None], slice_bytes: int = _B64_SLICE_BYTES) -> None:
        if slice_bytes <= 0 or slice_bytes % 3:
            raise ValueError(f"slice_bytes must be a positive multiple of 3, got {slice_bytes}")
        self._pause = pause
        self._slice_bytes = slice_bytes
        self._checked = False
        self._sliced = True

    def __call__(self, frame: Frame) -> bytes:
        image = frame.image
        if not (
            self._sliced
            and isinstance(image, np.ndarray)
            and image.dtype == np.uint8
            and image.ndim == 2
            and image.flags.c_contiguous
        ):
            return schemas.encode_frame(frame)
        data = self._sliced_encode(frame, image)
        if not self._checked:
            self._checked = True
            reference = schemas.encode_frame(frame)
            if data != reference:
                self._sliced = False
                return reference
        return data

    def _sliced_encode(self, frame: Frame, image: np.ndarray) -> bytes:
        before, _, after = schemas.frame_json_parts(frame)
        raw = image.reshape(-1).data  # a 1-D view (C-contiguous), empty images too
        parts = [before]
        for start in range(0, len(raw), self._slice_bytes):
            parts.append(base64.b64encode(raw[start : start + self._slice_bytes]))
            self._pause()
        parts.append(after)
        return b"".join(parts)


class WriterThread:
    """One thread that owns a ``Sink``, fed in call order by a bounded queue; no call blocks but ``close``.

    Only the caller's thread calls the ``put_*``/``flush``/``close`` methods. Every counter has one
    writer: the caller counts what it put and dropped, the thread what it took, so nothing is locked.
    """

    def __init__(
        self,
        sink: Sink,
        *,
        max_queue_s: float,
        max_queue_bytes: int,
        clock: Callable[[], float] = time.monotonic,
        name: str = "companion-recorder",
        pacer: _Pacer | None = None,
    ) -> None:
        if max_queue_s <= 0:
            raise ValueError(f"max_queue_s must be positive, got {max_queue_s}")
        if max_queue_bytes <= 0:
            raise ValueError(f"max_queue_bytes must be positive, got {max_queue_bytes}")
        self._sink = sink
        self._max_queue_s = max_queue_s
        self._clock = clock
        self._max_queue_bytes = max_queue_bytes
        self._pacer = pacer if pacer is not None else _Pacer()
        self._encode_frame = FrameEncoder(self._pacer)
        self._queue: queue.SimpleQueue[_Item] = queue.SimpleQueue()
        self._taken = 0  # written by the thread only: items it took off the queue
        self._put = 0  # the caller's: items it put
        self._waiting: deque[tuple[int, float, int]] = deque()  # the caller's: (nth put, put at, bytes)
        self._waiting_bytes = 0
        self._last_t_ns: int | None = None
        self.dropped = 0  # records the queue had no room for
        self._unreported: dict[str, int] = {}
        self._unreported_since_ns: int | None = None
        self._reported_at_ns: int | None = None
        self._closed = False
        self._flush_last = False  # the last item put is a flush
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ the caller's side

    @property
    def queued(self) -> int:
        """Items put and not yet taken by the thread."""
        return self._put - self._taken

    @property
    def queued_bytes(self) -> int:
        """What the items put and not yet taken weigh (pixels, encoded bytes, a fixed overhead each)."""
        self._has_room(0)  # forgets what the thread took
        return self._waiting_bytes

    def put_data(self, spec: ChannelSpec, t_ns: int, data: bytes) -> bool:
        """Queue one encoded message; False if the queue had no room (dropped, counted, reported)."""
        if not self._admit(spec.topic, t_ns, len(data)):
            return False
        self._put_item((_Op.DATA, spec, t_ns, data), t_ns, len(data))
        return True

    def put_frame(self, spec: ChannelSpec, t_ns: int, frame: Frame) -> bool:
        """Queue one frame, to be encoded by the thread (``copyable(frame)`` must hold)."""
        nbytes = int(frame.image.nbytes)
        if not self._admit(spec.topic, t_ns, nbytes):
            return False
        self._put_item((_Op.FRAME, spec, t_ns, snapshot_frame(frame)), t_ns, nbytes)
        return True

    def put_drop(self, topic: str, t_ns: int, exc: Exception) -> None:
        """Queue a message its encoder refused (the sink counts and reports it, in order)."""
        if self._admit(topic, t_ns, 0):
            self._put_item((_Op.DROP, topic, t_ns, exc), t_ns, 0)

    def flush(self) -> None:
        """Queue a flush (the open chunk reaches the OS when the thread gets to it).

        A flush right after a flush is left out: the second would find no message to write.
        """
        if self._has_room(0):
            self._report_drops(self._last_t_ns, force=False)
        if not self._flush_last:
            self._put_item((_Op.FLUSH, None, 0, None), None, 0)
            self._flush_last = True

    def close(self, timeout_s: float) -> bool:
        """Drain the queue, finish the log, stop the thread; False if that took over ``timeout_s``."""
        if not self._closed:
            self._closed = True
            self._report_drops(self._last_t_ns, force=True)
            self._put_item((_Op.CLOSE, None, 0, None), None, 0)
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def _has_room(self, nbytes: int) -> bool:
        taken = self._taken
        waiting = self._waiting
        while waiting and waiting[0][0] <= taken:
            self._waiting_bytes -= waiting.popleft()[2]
        return not waiting or (
            self._waiting_bytes + nbytes + _ITEM_OVERHEAD_BYTES <= self._max_queue_bytes
            and self._clock() - waiting[0][1] <= self._max_queue_s
        )

    def _admit(self, topic: str, t_ns: int, nbytes: int) -> bool:
        if not self._has_room(nbytes):
            self.dropped += 1
            self._unreported[topic] = self._unreported.get(topic, 0) + 1
            if self._unreported_since_ns is None:
                self._unreported_since_ns = t_ns
            return False
        self._report_drops(t_ns, force=False)
        return True

    def _put_item(self, item: _Item, t_ns: int | None, nbytes: int) -> None:
        self._put += 1
        self._flush_last = False
        if t_ns is not None:
            self._last_t_ns = t_ns
        self._waiting.append((self._put, self._clock(), nbytes + _ITEM_OVERHEAD_BYTES))
        self._waiting_bytes += nbytes + _ITEM_OVERHEAD_BYTES
        self._queue.put(item)

    def _report_drops(self, t_ns: int | None, *, force: bool) -> None:
        if not self._unreported or t_ns is None:
            return
        recent = self._reported_at_ns is not None and t_ns - self._reported_at_ns < DROP_REPORT_PERIOD_NS
        if recent and not force:
            return
        n = sum(self._unreported.values())
        topics = ", ".join(f"{topic} {count}" for topic, count in sorted(self._unreported.items()))
        since_ns = self._unreported_since_ns
        since_s = schemas.t_s_from_ns(t_ns if since_ns is None else since_ns)
        message = (
            f"{n} messages dropped since t={since_s:.3f} s ({topics}): the log's writer fell behind "
            "(the disk is slower than the data)"
        )
        event = EventRecord(DROP_EVENT_KIND, message, Severity.WARNING)
        self._unreported = {}
        self._unreported_since_ns = None
        self._reported_at_ns = t_ns
        self._put_item((_Op.DATA, schemas.EVENTS, t_ns, schemas.encode_event(event, t_ns)), t_ns, 0)

    # ------------------------------------------------------------ the thread

    def _run(self) -> None:
        sink, pacer = self._sink, self._pacer
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                try:
                    item = self._queue.get(timeout=_GET_TIMEOUT_S)
                except queue.Empty:
                    continue
                finally:
                    pacer.waited()
            self._taken += 1
            op, what, t_ns, payload = item
            try:
                if op is _Op.DATA:
                    sink.write_data(cast(ChannelSpec, what), t_ns, cast(bytes, payload))
                elif op is _Op.FRAME:
                    encode = functools.partial(self._encode_frame, cast(Frame, payload))
                    sink.write(cast(ChannelSpec, what), t_ns, encode)
                elif op is _Op.DROP:
                    sink.drop(cast(str, what), t_ns, cast(Exception, payload))
                elif op is _Op.FLUSH:
                    sink.flush()
                else:
                    sink.close()
                    return
            except Exception as exc:  # a bug or MemoryError: recording stops, never the flight
                sink.abort(exc)
                if op is _Op.CLOSE:
                    return
            pacer()
