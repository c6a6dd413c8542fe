"""The camera frame stream: how rendered frames reach the companion over loopback TCP.

One TCP connection carries one-way messages from a sender (the SITL's renderer, a
``FrameStreamServer``) to a receiver (the companion's camera source, a ``FrameStreamClient``).
TCP rather than UDP because one 640×480 mono8 frame (300 KiB) is larger than a datagram.
The client connects to the server; the server sends every frame published after that to every
connected client. Clients never send anything.

Message (protocol version 1): a 48-byte header, all integers little-endian, then the payload.

====== ==== ====== ===================================================================
offset size type   field
====== ==== ====== ===================================================================
0      4    bytes  magic ``89 43 46 53`` (``b"\\x89CFS"``)
4      2    u16    protocol version, 1
6      2    u16    pixel encoding: 1 = mono8 (one byte per pixel, row-major, no padding)
8      2    u16    camera id
10     2    u16    reserved, 0 (receivers ignore it)
12     4    u32    width, pixels (1 .. 4096)
16     4    u32    height, pixels (1 .. 4096)
20     4    u32    payload length, bytes (= width · height · bytes per pixel)
24     8    u64    sequence number, per camera, +1 per frame rendered
32     8    i64    exposure timestamp, ns on the sender's clock (middle of exposure)
40     4    u32    CRC-32 of bytes 0..39 followed by the payload
44     4    u32    CRC-32 of bytes 0..43 (the header itself)
48     n    bytes  payload
====== ==== ====== ===================================================================

CRC-32 is the ISO-HDLC polynomial of zlib, Ethernet and PNG (``zlib.crc32``). The header CRC
lets a receiver reject a damaged header at once, instead of waiting for a payload length that
might be wrong; the frame CRC covers header and payload.

Clock: the exposure time is on the sender's clock. The SITL's real-time mode stamps with
``CLOCK_MONOTONIC`` (``time.monotonic_ns()``), which all processes on one Linux machine share, so
the default conversion (ns → s) puts it on the companion's base; otherwise the client takes a
conversion (``clock=``). Gaps in the sequence numbers are frames the sender dropped.

Versioning: the magic and the version at offset 4 are fixed for every version. Any change to the
header layout or to the meaning of a field increments the version; new pixel encodings may be added
without one. A receiver drops messages whose version or encoding it does not know.

What a receiver does with bad data: it never raises and never trusts a length before checking it.
It scans for the magic and discards (counts) the bytes before it; it reads a header only once all
48 bytes are there, and drops the candidate — skipping one byte and scanning again for the magic,
since a real message may start inside a damaged one — if the version is unknown, the header CRC is
wrong, the encoding is unknown, a dimension is 0 or over the cap, or the payload length disagrees
with the dimensions. Only then does it wait for the payload, so it never holds more than one
maximal message (48 B + 16 MiB with the default caps) plus one read. A payload whose frame CRC is
wrong is dropped the same way. Every drop is counted by reason (``DecoderStats``). After a
reconnect the receiver discards any partial message of the old connection.

Flow control: the server keeps, for each client, a queue of at most ``max_queued_frames`` encoded
frames; publishing never blocks, and when a client falls behind its oldest queued frame is dropped
(counted). A client whose socket accepts nothing for ``send_timeout_s`` is disconnected.
"""

from __future__ import annotations

import asyncio
import enum
import math
import socket
import struct
import zlib
from collections import deque
from collections.abc import Callable
from contextlib import suppress
from dataclasses import dataclass
from types import TracebackType
from typing import Self

import numpy as np
from numpy.typing import NDArray

from companion.errors import CompanionError
from companion.measurements import Frame

MAGIC = b"\x89CFS"
PROTOCOL_VERSION = 1
# magic, version, encoding, camera id, reserved, width, height, payload length, seq, t_ns
_PREFIX = struct.Struct("<4sHHHHIIIQq")
_U32 = struct.Struct("<I")
HEADER_SIZE = _PREFIX.size + 2 * _U32.size  # 48
MAX_DIMENSION_PX = 4096
_FEED_SLICE = 1 << 20  # bytes appended to the buffer at a time
_READ_CHUNK = 1 << 20
_READ_LIMIT = 4 << 20
_IDLE_POLL_S = 0.5
_CLOSE_TIMEOUT_S = 1.0


class PixelEncoding(enum.IntEnum):
    """How payload bytes map to pixels."""

    MONO8 = 1


_BYTES_PER_PIXEL: dict[int, int] = {PixelEncoding.MONO8: 1}


class FrameStreamError(CompanionError):
    """The frame stream could not do what was asked."""


class FrameStreamTimeoutError(FrameStreamError, TimeoutError):
    """Nothing happened on the frame stream within the allowed time."""

    def __init__(self, what: str, host: str, port: int, waited_s: float) -> None:
        self.host = host
        self.port = port
        self.waited_s = waited_s
        super().__init__(f"frame stream {host}:{port}: {what} within {waited_s:.3g} s")


def ns_to_s(t_ns: int) -> float:
    """Nanoseconds to seconds, the default conversion of exposure times to the companion's base."""
    return t_ns / 1e9


@dataclass(frozen=True, eq=False)
class StreamFrame:
    """One frame as the stream carries it: exposure time in integer ns on the sender's clock."""

    camera_id: int
    seq: int
    t_exposure_ns: int
    image: NDArray[np.uint8]  # mono8, shape (height, width)

    @classmethod
    def from_frame(cls, frame: Frame) -> StreamFrame:
        """The wire form of ``frame`` (its exposure time rounded to the nearest ns)."""
        return cls(frame.camera_id, frame.seq, round(frame.t_stamp_s * 1e9), frame.image)

    def to_frame(self, clock: Callable[[int], float] = ns_to_s) -> Frame:
        """The ``Frame`` the core takes, with the exposure time converted by ``clock``."""
        return Frame(self.camera_id, clock(self.t_exposure_ns), self.image, self.seq)


def encode_frame(frame: StreamFrame) -> bytes:
    """The message carrying ``frame`` (header + payload); ``ValueError`` if it cannot be sent."""
    img = frame.image
    if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 2:
        raise ValueError("frame image must be a 2-D uint8 (mono8) array")
    height, width = img.shape
    if not (1 <= width <= MAX_DIMENSION_PX and 1 <= height <= MAX_DIMENSION_PX):
        raise ValueError(f"frame size {width}×{height} outside 1..{MAX_DIMENSION_PX} pixels")
    if not 0 <= frame.camera_id < 1 << 16:
        raise ValueError(f"camera id {frame.camera_id} outside 0..65535")
    if not 0 <= frame.seq < 1 << 64:
        raise ValueError(f"sequence number {frame.seq} outside 0..2^64-1")
    if not -(1 << 63) <= frame.t_exposure_ns < 1 << 63:
        raise ValueError(f"exposure time {frame.t_exposure_ns} ns does not fit an int64")
    payload = np.ascontiguousarray(img).data.cast("B")
    prefix = _PREFIX.pack(
        MAGIC,
        PROTOCOL_VERSION,
        PixelEncoding.MONO8,
        frame.camera_id,
        0,
        width,
        height,
        len(payload),
        frame.seq,
        frame.t_exposure_ns,
    )
    head = prefix + _U32.pack(zlib.crc32(payload, zlib.crc32(prefix)))
    return b"".join((head, _U32.pack(zlib.crc32(head)), payload))


@dataclass(frozen=True)
class DecoderStats:
    """What a decoder has seen: frames delivered, bytes discarded and messages dropped by reason."""

    frames: int = 0
    skipped_bytes: int = 0  # discarded while looking for a message (garbage, dropped messages)
    bad_version: int = 0
    bad_header_crc: int = 0
    bad_encoding: int = 0
    bad_size: int = 0  # a dimension 0 or over the cap, or a payload length that disagrees
    bad_crc: int = 0  # frame CRC wrong: payload (or header) damaged

    @property
    def dropped(self) -> int:
        """Candidate messages dropped, all reasons together."""
        return self.bad_version + self.bad_header_crc + self.bad_encoding + self.bad_size + self.bad_crc


class FrameDecoder:
    """Incremental decoder of the byte stream: feed it any chunks, get whole, checked frames."""

    def __init__(
        self, *, max_width_px: int = MAX_DIMENSION_PX, max_height_px: int = MAX_DIMENSION_PX
    ) -> None:
        self._max_w = max_width_px
        self._max_h = max_height_px
        self._buf = bytearray()
        self._frames = 0
        self._skipped = 0
        self._bad = {"bad_version": 0, "bad_header_crc": 0, "bad_encoding": 0, "bad_size": 0, "bad_crc": 0}

    @property
    def stats(self) -> DecoderStats:
        """A snapshot of the counters."""
        return DecoderStats(frames=self._frames, skipped_bytes=self._skipped, **self._bad)

    @property
    def buffered_bytes(self) -> int:
        """Bytes held waiting for the rest of a message."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget any partial message (after a reconnect); the counters are kept."""
        self._skipped += len(self._buf)
        self._buf.clear()

    def feed(self, data: bytes | bytearray | memoryview) -> list[StreamFrame]:
        """The frames completed by ``data``; bad data is counted and dropped, never raised."""
        out: list[StreamFrame] = []
        view = memoryview(data).cast("B")
        for start in range(0, len(view), _FEED_SLICE):
            self._buf += view[start : start + _FEED_SLICE]
            self._parse(out)
        return out

    def _drop(self, reason: str) -> None:
        """Count a bad candidate and step past its magic so the scan resumes inside it."""
        self._bad[reason] += 1
        del self._buf[:1]
        self._skipped += 1

    def _parse(self, out: list[StreamFrame]) -> None:
        """Take every complete message off the front of the buffer."""
        buf = self._buf
        while True:
            i = buf.find(MAGIC)
            if i < 0:
                keep = len(MAGIC) - 1  # the tail may be the start of a magic
                if len(buf) > keep:
                    self._skipped += len(buf) - keep
                    del buf[: len(buf) - keep]
                return
            if i > 0:
                self._skipped += i
                del buf[:i]
            if len(buf) < HEADER_SIZE:
                return
            _, version, encoding, camera_id, _, width, height, length, seq, t_ns = _PREFIX.unpack_from(buf)
            if version != PROTOCOL_VERSION:
                self._drop("bad_version")
                continue
            (crc,) = _U32.unpack_from(buf, _PREFIX.size)
            (header_crc,) = _U32.unpack_from(buf, _PREFIX.size + _U32.size)
            if zlib.crc32(buf[: HEADER_SIZE - _U32.size]) != header_crc:
                self._drop("bad_header_crc")
                continue
            bpp = _BYTES_PER_PIXEL.get(encoding)
            if bpp is None:
                self._drop("bad_encoding")
                continue
            if not (
                1 <= width <= self._max_w and 1 <= height <= self._max_h and length == width * height * bpp
            ):
                self._drop("bad_size")
                continue
            end = HEADER_SIZE + length
            if len(buf) < end:
                return
            payload = buf[HEADER_SIZE:end]
            if zlib.crc32(payload, zlib.crc32(buf[: _PREFIX.size])) != crc:
                self._drop("bad_crc")
                continue
            del buf[:end]
            self._frames += 1
            image = np.frombuffer(payload, dtype=np.uint8).reshape(height, width)
            out.append(StreamFrame(camera_id, seq, t_ns, image))


@dataclass(frozen=True)
class ServerStats:
    """What a server has done so far."""

    clients: int  # connected now
    frames_published: int
    frames_dropped: int  # queued frames discarded because a client was behind
    clients_dropped: int  # disconnected because a send timed out or failed
    clients_refused: int  # turned away at ``max_clients``


class _Subscriber:
    """One connected client's queue of encoded frames."""

    def __init__(self, max_queued: int) -> None:
        self.queue: deque[bytes] = deque(maxlen=max_queued)
        self.wakeup = asyncio.Event()
        self.busy = False


class FrameStreamServer:
    """The sender: publishes frames to every connected client, never blocking on a slow one."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        max_queued_frames: int = 2,
        send_timeout_s: float = 5.0,
        max_clients: int = 8,
    ) -> None:
        if max_queued_frames < 1:
            raise ValueError("max_queued_frames must be >= 1")
        self._host = host
        self._port = port
        self._max_queued = max_queued_frames
        self._send_timeout_s = send_timeout_s
        self._max_clients = max_clients
        self._server: asyncio.Server | None = None
        self._subs: set[_Subscriber] = set()
        self._tasks: set[asyncio.Task[None]] = set()
        self._connected = asyncio.Event()
        self._closing = False
        self._published = 0
        self._dropped = 0
        self._clients_dropped = 0
        self._refused = 0

    async def __aenter__(self) -> Self:
        await self.start()
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.close()

    async def start(self) -> None:
        """Listen; the port is then known (``port``) even if 0 was asked."""
        self._server = await asyncio.start_server(self._serve_client, self._host, self._port)
        self._port = self._server.sockets[0].getsockname()[1]

    @property
    def port(self) -> int:
        """The TCP port listened on."""
        return self._port

    @property
    def stats(self) -> ServerStats:
        """A snapshot of the counters."""
        return ServerStats(
            len(self._subs), self._published, self._dropped, self._clients_dropped, self._refused
        )

    def publish(self, frame: StreamFrame) -> int:
        """Queue ``frame`` for every client (from the event loop's thread; never blocks); how many
        clients there are."""
        message = encode_frame(frame)
        self._published += 1
        for sub in self._subs:
            if len(sub.queue) == sub.queue.maxlen:
                self._dropped += 1
            sub.queue.append(message)
            sub.wakeup.set()
        return len(self._subs)

    async def wait_for_clients(self, n: int, timeout_s: float) -> None:
        """Return once ``n`` clients are connected; ``FrameStreamTimeoutError`` after ``timeout_s``."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while len(self._subs) < n:
            self._connected.clear()
            remaining = deadline - loop.time()
            if remaining <= 0.0:
                raise FrameStreamTimeoutError(
                    f"fewer than {n} clients connected", self._host, self._port, timeout_s
                )
            with suppress(TimeoutError):
                async with asyncio.timeout(remaining):
                    await self._connected.wait()

    async def flush(self, timeout_s: float) -> bool:
        """Wait until every queued frame has been handed to the sockets; False on timeout."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while any(sub.queue or sub.busy for sub in self._subs):
            if loop.time() >= deadline:
                return False
            await asyncio.sleep(0.005)
        return True

    async def close(self) -> None:
        """Stop listening and disconnect every client (each step bounded in time)."""
        self._closing = True
        if self._server is not None:
            self._server.close()
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        if tasks:
            await asyncio.wait(tasks, timeout=_CLOSE_TIMEOUT_S)
        if self._server is not None:
            with suppress(TimeoutError):
                async with asyncio.timeout(_CLOSE_TIMEOUT_S):
                    await self._server.wait_closed()
            self._server = None

    async def _serve_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """Send one client its queue until it disconnects, stalls or the server closes."""
        if self._closing or len(self._subs) >= self._max_clients:
            self._refused += 1
            writer.close()
            return
        task = asyncio.current_task()
        assert task is not None
        sub = _Subscriber(self._max_queued)
        self._subs.add(sub)
        self._tasks.add(task)
        self._connected.set()
        sock = writer.get_extra_info("socket")
        if sock is not None:
            with suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            while not self._closing:
                if not sub.queue:
                    sub.wakeup.clear()
                    with suppress(TimeoutError):
                        async with asyncio.timeout(_IDLE_POLL_S):
                            await sub.wakeup.wait()
                    continue
                sub.busy = True
                writer.write(sub.queue.popleft())
                async with asyncio.timeout(self._send_timeout_s):
                    await writer.drain()
                sub.busy = False
        except (TimeoutError, OSError):  # stalled, reset or gone
            self._clients_dropped += 1
        finally:
            self._subs.discard(sub)
            self._tasks.discard(task)
            writer.close()
            with suppress(OSError, TimeoutError):
                async with asyncio.timeout(_CLOSE_TIMEOUT_S):
                    await writer.wait_closed()


@dataclass(frozen=True)
class ClientStats:
    """What a client has seen so far."""

    connects: int
    connect_failures: int
    disconnects: int
    frames: int
    decoder: DecoderStats


class FrameStreamClient:
    """The receiver: an async iterator of ``Frame``, reconnecting by itself; every wait bounded."""

    def __init__(
        self,
        host: str,
        port: int,
        *,
        connect_timeout_s: float = 1.0,
        read_timeout_s: float = 2.0,
        reconnect_delay_s: float = 0.2,
        max_silence_s: float | None = None,
        clock: Callable[[int], float] = ns_to_s,
        max_width_px: int = MAX_DIMENSION_PX,
        max_height_px: int = MAX_DIMENSION_PX,
    ) -> None:
        self._host = host
        self._port = port
        self._connect_timeout_s = connect_timeout_s
        self._read_timeout_s = read_timeout_s
        self._reconnect_delay_s = reconnect_delay_s
        self._max_silence_s = max_silence_s
        self._clock = clock
        self._decoder = FrameDecoder(max_width_px=max_width_px, max_height_px=max_height_px)
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._pending: deque[StreamFrame] = deque()
        self._closed = False
        self._connects = 0
        self._connect_failures = 0
        self._disconnects = 0
        self._frames = 0

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.aclose()

    def __aiter__(self) -> Self:
        return self

    @property
    def stats(self) -> ClientStats:
        """A snapshot of the counters."""
        return ClientStats(
            self._connects, self._connect_failures, self._disconnects, self._frames, self._decoder.stats
        )

    @property
    def connected(self) -> bool:
        """Whether a connection is open now."""
        return self._reader is not None

    async def __anext__(self) -> Frame:
        """The next frame; ``FrameStreamTimeoutError`` if none comes within ``max_silence_s``."""
        if self._closed:
            raise StopAsyncIteration
        loop = asyncio.get_running_loop()
        silence_s = math.inf if self._max_silence_s is None else self._max_silence_s
        deadline = loop.time() + silence_s
        while not self._pending:
            remaining = deadline - loop.time()
            if remaining <= 0.0:
                raise FrameStreamTimeoutError("no frame", self._host, self._port, silence_s)
            if self._reader is None:
                await self._connect(remaining)
                continue
            wait_s = min(self._read_timeout_s, remaining)
            try:
                async with asyncio.timeout(wait_s):
                    data = await self._reader.read(_READ_CHUNK)
            except TimeoutError:
                if wait_s == self._read_timeout_s:  # the server went silent: try a new connection
                    await self._disconnect()
                continue
            except OSError:
                await self._disconnect()
                continue
            if not data:
                await self._disconnect()
                continue
            self._pending.extend(self._decoder.feed(data))
        self._frames += 1
        return self._pending.popleft().to_frame(self._clock)

    async def aclose(self) -> None:
        """Close the connection; iteration then stops."""
        self._closed = True
        await self._disconnect()

    async def _connect(self, remaining_s: float) -> None:
        """One connection attempt, bounded; after a failure, a bounded pause."""
        try:
            async with asyncio.timeout(min(self._connect_timeout_s, remaining_s)):
                self._reader, self._writer = await asyncio.open_connection(
                    self._host, self._port, limit=_READ_LIMIT
                )
        except (OSError, TimeoutError):
            self._connect_failures += 1
            await asyncio.sleep(max(0.0, min(self._reconnect_delay_s, remaining_s)))
            return
        self._decoder.reset()
        self._connects += 1

    async def _disconnect(self) -> None:
        """Close the current connection, if any, waiting a bounded time."""
        writer = self._writer
        if writer is None:
            return
        self._reader = None
        self._writer = None
        self._disconnects += 1
        writer.close()
        with suppress(OSError, TimeoutError):
            async with asyncio.timeout(_CLOSE_TIMEOUT_S):
                await writer.wait_closed()
