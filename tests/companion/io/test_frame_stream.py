"""The camera frame stream: wire format, a decoder that survives garbage, and loopback TCP end to end."""

from __future__ import annotations

import asyncio
import itertools
import socket
import statistics
import struct
import sys
import time
import tracemalloc
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from companion.io.frame_stream import (
    HEADER_SIZE,
    MAGIC,
    MAX_DIMENSION_PX,
    FrameDecoder,
    FrameStreamClient,
    FrameStreamServer,
    FrameStreamTimeoutError,
    StreamFrame,
    encode_frame,
)
from companion.measurements import Frame
from tests.readiness import BACKSTOP_S, run

ROOT = Path(__file__).resolve().parents[3]
FAST = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])


async def take(client: FrameStreamClient, n: int, frames: list[Frame]) -> None:
    """Frames from ``client`` into ``frames`` until there are ``n``; the client is closed then."""
    async with client:
        async for frame in client:
            frames.append(frame)
            if len(frames) == n:
                return


def fed_peak_bytes(decoder: FrameDecoder, data: bytes) -> int:
    """Feed ``data``, which completes no frame: the peak of what was allocated meanwhile, in bytes."""
    tracemalloc.start()
    try:
        assert decoder.feed(data) == []
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def pattern(seq: int, width: int = 640, height: int = 480) -> NDArray[np.uint8]:
    """A mono8 image that depends on every pixel position and on ``seq``."""
    y, x = np.mgrid[0:height, 0:width]
    return ((x * 7 + y * 13 + seq * 31) % 256).astype(np.uint8)


def random_frame(seed: int, width: int, height: int, seq: int = 0, camera_id: int = 0) -> StreamFrame:
    """A frame of random pixels."""
    img = np.random.default_rng(seed).integers(0, 256, (height, width), dtype=np.uint8)
    return StreamFrame(camera_id, seq, 1_000_000_000 + 40_000_000 * seq, img)


def spec_message(
    *,
    width: int,
    height: int,
    payload: bytes,
    version: int = 1,
    encoding: int = 1,
    camera_id: int = 0,
    seq: int = 0,
    t_ns: int = 0,
    length: int | None = None,
    good_crc: bool = True,
) -> bytes:
    """A message packed field by field from the documented layout (independent of the module)."""
    head = bytearray(48)
    head[0:4] = b"\x89CFS"
    struct.pack_into("<H", head, 4, version)
    struct.pack_into("<H", head, 6, encoding)
    struct.pack_into("<H", head, 8, camera_id)
    struct.pack_into("<I", head, 12, width)
    struct.pack_into("<I", head, 16, height)
    struct.pack_into("<I", head, 20, len(payload) if length is None else length)
    struct.pack_into("<Q", head, 24, seq)
    struct.pack_into("<q", head, 32, t_ns)
    crc = zlib.crc32(bytes(head[:40]) + payload)
    struct.pack_into("<I", head, 40, crc if good_crc else crc ^ 1)
    struct.pack_into("<I", head, 44, zlib.crc32(bytes(head[:44])))
    return bytes(head) + payload


def assert_same(a: StreamFrame, b: StreamFrame) -> None:
    """Two frames carry the same fields and pixels."""
    assert (a.camera_id, a.seq, a.t_exposure_ns) == (b.camera_id, b.seq, b.t_exposure_ns)
    np.testing.assert_array_equal(a.image, b.image)


# --- wire format -----------------------------------------------------------------------------


def test_that_the_encoding_is_the_documented_byte_layout() -> None:
    img = np.arange(12, dtype=np.uint8).reshape(3, 4)
    frame = StreamFrame(camera_id=5, seq=2**40 + 1, t_exposure_ns=-123_456_789, image=img)
    expected = spec_message(
        width=4, height=3, payload=img.tobytes(), camera_id=5, seq=2**40 + 1, t_ns=-123_456_789
    )
    assert encode_frame(frame) == expected
    assert HEADER_SIZE == 48 and MAGIC == b"\x89CFS"


@FAST
@given(
    frames=st.lists(
        st.tuples(
            st.integers(1, 40),  # width
            st.integers(1, 40),  # height
            st.integers(0, 2**64 - 1),  # seq
            st.integers(0, 2**16 - 1),  # camera id
            st.integers(-(2**63), 2**63 - 1),  # exposure ns
        ),
        min_size=1,
        max_size=5,
    ),
    cuts=st.lists(st.integers(0, 100_000), max_size=12),
)
def test_that_frames_round_trip_through_any_split_of_the_stream(
    frames: list[tuple[int, int, int, int, int]], cuts: list[int]
) -> None:
    sent = [
        StreamFrame(cam, seq, t_ns, np.random.default_rng(i).integers(0, 256, (h, w), dtype=np.uint8))
        for i, (w, h, seq, cam, t_ns) in enumerate(frames)
    ]
    stream = b"".join(encode_frame(f) for f in sent)
    points = sorted({c % (len(stream) + 1) for c in cuts} | {0, len(stream)})
    decoder = FrameDecoder()
    got = [f for a, b in itertools.pairwise(points) for f in decoder.feed(stream[a:b])]
    assert len(got) == len(sent)
    for a, b in zip(got, sent, strict=True):
        assert_same(a, b)
    assert decoder.stats.dropped == 0 and decoder.stats.skipped_bytes == 0
    assert decoder.buffered_bytes == 0


def test_that_frames_convert_to_and_from_the_cores_frame() -> None:
    img = pattern(0, 8, 4)
    wire = StreamFrame.from_frame(Frame(camera_id=2, t_stamp_s=12.345678901, image=img, seq=9))
    assert wire.t_exposure_ns == 12_345_678_901
    core = wire.to_frame(clock=lambda t_ns: t_ns / 1e9 - 10.0)
    assert (core.camera_id, core.seq) == (2, 9)
    assert core.t_stamp_s == pytest.approx(2.345678901, abs=1e-12)
    assert core.image is img


@pytest.mark.parametrize(
    "image",
    [
        np.zeros((4, 4), dtype=np.float32),
        np.zeros((4, 4, 3), dtype=np.uint8),
        np.zeros((0, 4), dtype=np.uint8),
        np.zeros((1, MAX_DIMENSION_PX + 1), dtype=np.uint8),
    ],
)
def test_that_frames_the_receiver_would_refuse_are_not_encoded(image: NDArray[Any]) -> None:
    with pytest.raises(ValueError, match="frame"):
        encode_frame(StreamFrame(0, 0, 0, image))


def test_that_out_of_range_fields_are_not_encoded() -> None:
    img = np.zeros((2, 2), dtype=np.uint8)
    for frame in (StreamFrame(70_000, 0, 0, img), StreamFrame(0, -1, 0, img), StreamFrame(0, 0, 2**63, img)):
        with pytest.raises(ValueError):
            encode_frame(frame)


def test_that_non_contiguous_images_are_sent_as_their_pixels() -> None:
    img = pattern(3, 64, 32)[::2, ::3]
    (got,) = FrameDecoder().feed(encode_frame(StreamFrame(0, 0, 0, img)))
    np.testing.assert_array_equal(got.image, img)


# --- a decoder that survives bad data --------------------------------------------------------


@FAST
@given(gaps=st.lists(st.binary(max_size=300), min_size=4, max_size=4))
def test_that_garbage_between_messages_is_skipped_and_counted(gaps: list[bytes]) -> None:
    sent = [random_frame(i, 17, 9, seq=i) for i in range(3)]
    stream = gaps[0] + b"".join(encode_frame(f) + g for f, g in zip(sent, gaps[1:], strict=True))
    decoder = FrameDecoder()
    got = decoder.feed(stream)
    assert [f.seq for f in got] == [0, 1, 2]
    for a, b in zip(got, sent, strict=True):
        assert_same(a, b)
    if not any(MAGIC in g for g in gaps):
        # Everything but the last 3 bytes of trailing garbage (a possible magic prefix) is skipped.
        assert decoder.stats.skipped_bytes + decoder.buffered_bytes == sum(map(len, gaps))
        assert decoder.buffered_bytes <= len(MAGIC) - 1


def test_that_garbage_full_of_magics_only_costs_counted_drops() -> None:
    junk = (MAGIC + b"\x01\x00" + bytes(range(60))) * 50
    sent = random_frame(1, 33, 21)
    decoder = FrameDecoder()
    (got,) = decoder.feed(junk + encode_frame(sent))
    assert_same(got, sent)
    assert decoder.stats.bad_header_crc == 50


@FAST
@given(position=st.integers(0, 48 + 13 * 7 - 1), flip=st.integers(1, 255))
def test_that_a_corrupted_byte_drops_only_its_message(position: int, flip: int) -> None:
    sent = [random_frame(i, 13, 7, seq=i) for i in range(3)]
    msgs = [bytearray(encode_frame(f)) for f in sent]
    msgs[1][position] ^= flip
    decoder = FrameDecoder()
    got = decoder.feed(b"".join(msgs))
    assert [f.seq for f in got] == [0, 2]
    assert_same(got[1], sent[2])
    s = decoder.stats
    if position >= 4:  # the magic survived: the candidate is dropped for a counted reason
        assert s.dropped == 1
        reason = "bad_version" if position in (4, 5) else "bad_crc" if position >= 48 else "bad_header_crc"
        assert getattr(s, reason) == 1
    assert decoder.buffered_bytes == 0


@FAST
@given(cut=st.integers(1, 48 + 20 * 10 - 1))
def test_that_a_truncated_message_is_dropped_and_the_next_one_decoded(cut: int) -> None:
    first, second = (encode_frame(random_frame(i, 20, 10, seq=i)) for i in range(2))
    decoder = FrameDecoder()
    assert decoder.feed(first[:cut]) == []  # a stream that ends mid-message: nothing, no error
    assert decoder.buffered_bytes <= cut
    got = decoder.feed(second)
    assert [f.seq for f in got] == [1]
    assert decoder.stats.dropped == (1 if cut >= 4 else 0)


@pytest.mark.parametrize(
    ("width", "height", "length"),
    [
        (2**32 - 1, 2**32 - 1, 2**32 - 1),  # absurd
        (100_000, 1, 100_000),  # consistent but over the cap
        (640, 480, 2**31),  # length disagrees with the size
        (0, 480, 0),
    ],
)
def test_that_oversize_headers_are_rejected_without_allocating(width: int, height: int, length: int) -> None:
    header = spec_message(width=width, height=height, payload=b"", length=length)
    decoder = FrameDecoder()
    assert fed_peak_bytes(decoder, header) < 16_384
    assert decoder.stats.bad_size == 1
    assert decoder.buffered_bytes <= len(MAGIC) - 1
    sent = random_frame(0, 5, 5)
    assert_same(decoder.feed(encode_frame(sent))[0], sent)


def test_that_unknown_versions_and_encodings_are_dropped_and_counted() -> None:
    payload = bytes(12)
    future = spec_message(width=4, height=3, payload=payload, version=2)
    rgb = spec_message(width=4, height=1, payload=payload, encoding=7)
    bad_crc = spec_message(width=4, height=3, payload=payload, good_crc=False)
    good = spec_message(width=4, height=3, payload=payload, seq=5)
    decoder = FrameDecoder()
    got = decoder.feed(future + rgb + bad_crc + good)
    assert [f.seq for f in got] == [5]
    s = decoder.stats
    assert (s.bad_version, s.bad_encoding, s.bad_crc, s.frames) == (1, 1, 1, 1)


def test_that_the_decoder_never_holds_more_than_one_maximal_message() -> None:
    decoder = FrameDecoder(max_width_px=1024, max_height_px=1024)
    rng = np.random.default_rng(0)
    bound = HEADER_SIZE + 1024 * 1024 + (1 << 20)
    # Random bytes, then a valid maximal header whose payload never comes, then more random bytes.
    header = spec_message(width=1024, height=1024, payload=b"", length=1024 * 1024)
    pieces = [rng.bytes(1 << 20) for _ in range(8)] + [header] + [rng.bytes(1 << 19) for _ in range(8)]
    for piece in pieces:
        assert decoder.feed(piece) == []
        assert decoder.buffered_bytes <= bound
    assert decoder.buffered_bytes < 1 << 20  # the candidate was judged and dropped once complete
    assert decoder.stats.bad_crc == 1


@FAST
@given(
    data=st.binary(max_size=4000),
    chunk=st.integers(1, 500),
)
def test_that_arbitrary_bytes_never_raise(data: bytes, chunk: int) -> None:
    decoder = FrameDecoder()
    for i in range(0, len(data), chunk):
        decoder.feed(data[i : i + chunk])
    assert decoder.buffered_bytes <= max(len(data), len(MAGIC) - 1)


@FAST
@given(
    edits=st.lists(
        st.tuples(st.sampled_from(["flip", "insert", "delete"]), st.integers(0, 10_000), st.integers(1, 255)),
        max_size=6,
    ),
    chunk=st.integers(1, 2000),
)
def test_that_a_damaged_stream_never_yields_a_frame_that_was_not_sent(
    edits: list[tuple[str, int, int]], chunk: int
) -> None:
    sent = [random_frame(i, 11 + i, 7, seq=i) for i in range(8)]
    stream = bytearray(b"".join(encode_frame(f) for f in sent))
    for kind, pos, value in edits:
        p = pos % len(stream)
        if kind == "flip":
            stream[p] ^= value
        elif kind == "insert":
            stream[p:p] = bytes([value]) * (value % 7 + 1)
        else:
            del stream[p : p + value % 60 + 1]
    decoder = FrameDecoder()
    got = [f for i in range(0, len(stream), chunk) for f in decoder.feed(stream[i : i + chunk])]
    seqs = [f.seq for f in got]
    assert seqs == sorted(set(seqs))  # in order, no duplicates
    for f in got:
        assert_same(f, sent[f.seq])
    assert len(got) >= len(sent) - 2 * len(edits)  # each edit costs at most the two messages it touches


# --- over loopback TCP -----------------------------------------------------------------------

SENDER = """
import asyncio, sys, time
from companion.io.frame_stream import FrameStreamServer, StreamFrame
from tests.companion.io.test_frame_stream import pattern

async def main(n, rate_hz):
    images = [pattern(k) for k in range(n)]
    async with FrameStreamServer("127.0.0.1", 0) as server:
        print(server.port, flush=True)
        await server.wait_for_clients(1, timeout_s=20.0)
        t0 = time.monotonic()
        for k in range(n):
            await asyncio.sleep(max(0.0, t0 + k / rate_hz - time.monotonic()))
            server.publish(StreamFrame(3, k, time.monotonic_ns(), images[k]))
        flushed = await server.flush(timeout_s=5.0)
        print("flushed" if flushed else "NOT flushed", server.stats, flush=True)

asyncio.run(main(int(sys.argv[1]), float(sys.argv[2])))
"""


@pytest.mark.integration
def test_that_frames_reach_a_separate_process_in_order_with_their_timestamps() -> None:
    n, rate_hz = 50, 25.0

    async def scenario() -> tuple[list[Frame], list[float], str]:
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-c",
            SENDER,
            str(n),
            str(rate_hz),
            cwd=ROOT,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
        )
        try:
            assert proc.stdout is not None
            async with asyncio.timeout(BACKSTOP_S):  # the sender's start-up
                port = int(await proc.stdout.readline())
            frames: list[Frame] = []
            latencies_s: list[float] = []
            async with FrameStreamClient("127.0.0.1", port, max_silence_s=10.0) as client:
                async for frame in client:
                    # CLOCK_MONOTONIC is shared by the two processes, so this is the true latency.
                    latencies_s.append(time.monotonic() - frame.t_stamp_s)
                    frames.append(frame)
                    if len(frames) == n:
                        break
            async with asyncio.timeout(10.0):
                out, err = await proc.communicate()
            assert proc.returncode == 0, err.decode()
            return frames, latencies_s, out.decode()
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()

    frames, latencies_s, sender_report = run(scenario(), BACKSTOP_S + 60.0)
    assert [f.seq for f in frames] == list(range(n))
    for f in frames:
        assert f.camera_id == 3
        np.testing.assert_array_equal(f.image, pattern(f.seq))
    stamps = np.array([f.t_stamp_s for f in frames])
    period_s = float(np.diff(stamps).mean())
    lat_ms = sorted(1e3 * x for x in latencies_s)
    print(
        f"\n640×480 mono8 at {rate_hz:g} Hz over loopback TCP, {n} frames: "
        f"mean period {1e3 * period_s:.2f} ms; "
        f"latency exposure→client median {statistics.median(lat_ms):.2f} ms, "
        f"p90 {lat_ms[int(0.9 * n)]:.2f} ms, max {lat_ms[-1]:.2f} ms; sender: {sender_report.strip()}"
    )
    assert np.all(np.diff(stamps) > 0)
    assert period_s == pytest.approx(1.0 / rate_hz, rel=0.1)
    assert "flushed" in sender_report and "NOT" not in sender_report
    assert lat_ms[-1] < 500.0  # loose: other test sessions share the two cores


@pytest.mark.integration
def test_that_a_slow_client_does_not_stall_the_server() -> None:
    n, rate_hz = 100, 50.0

    async def scenario() -> tuple[list[Frame], list[float], list[float], Any]:
        loop = asyncio.get_running_loop()
        async with FrameStreamServer(max_queued_frames=2, send_timeout_s=1.0) as server:
            slow = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            slow.setblocking(False)
            try:
                await loop.sock_connect(slow, ("127.0.0.1", server.port))  # and never reads
                frames: list[Frame] = []
                latencies_s: list[float] = []
                publish_s: list[float] = []
                client = FrameStreamClient("127.0.0.1", server.port, max_silence_s=5.0)

                async def consume() -> None:
                    async with client:
                        async for frame in client:
                            latencies_s.append(time.monotonic() - frame.t_stamp_s)
                            frames.append(frame)
                            if len(frames) == n:
                                return

                images = [pattern(k) for k in range(n)]
                async with asyncio.TaskGroup() as tg:
                    tg.create_task(consume())
                    await server.wait_for_clients(2, timeout_s=5.0)
                    t0 = time.monotonic()
                    for k in range(n):
                        await asyncio.sleep(max(0.0, t0 + k / rate_hz - time.monotonic()))
                        t = time.perf_counter()
                        server.publish(StreamFrame(0, k, time.monotonic_ns(), images[k]))
                        publish_s.append(time.perf_counter() - t)
                stats = server.stats
            finally:
                slow.close()
        return frames, latencies_s, publish_s, stats

    frames, latencies_s, publish_s, stats = run(scenario(), 30.0)
    print(
        f"\nslow client: publish max {1e3 * max(publish_s):.2f} ms, fast client's latency max "
        f"{1e3 * max(latencies_s):.1f} ms, server {stats}"
    )
    assert [f.seq for f in frames] == list(range(n))  # the fast client lost nothing
    assert max(latencies_s) < 0.5
    assert stats.frames_dropped > 0  # the slow client's queue overflowed ...
    assert stats.clients_dropped == 1  # ... and it was let go after send_timeout_s


def test_that_the_client_reconnects_after_the_server_restarts() -> None:
    async def scenario() -> tuple[list[int], Any]:
        first = FrameStreamServer(max_queued_frames=8)
        await first.start()
        port = first.port
        client = FrameStreamClient("127.0.0.1", port, reconnect_delay_s=0.05, max_silence_s=10.0)
        frames: list[Frame] = []
        async with asyncio.TaskGroup() as tg:
            tg.create_task(take(client, 10, frames))
            await first.wait_for_clients(1, timeout_s=5.0)
            for k in range(5):
                first.publish(random_frame(k, 32, 24, seq=k))
            assert await first.flush(timeout_s=5.0)
            await first.close()
            async with FrameStreamServer(port=port, max_queued_frames=8) as second:
                await second.wait_for_clients(1, timeout_s=5.0)
                for k in range(5, 10):
                    second.publish(random_frame(k, 32, 24, seq=k))
                assert await second.flush(timeout_s=5.0)
        return [f.seq for f in frames], client.stats

    seqs, stats = run(scenario(), 30.0)
    assert seqs == list(range(10))
    assert stats.connects == 2 and stats.disconnects >= 1


def free_port() -> int:
    """A loopback TCP port that nothing listens on (just released by the OS)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_that_the_client_gives_up_after_max_silence_when_nobody_listens() -> None:
    async def scenario() -> tuple[float, Any]:
        client = FrameStreamClient(
            "127.0.0.1", free_port(), connect_timeout_s=0.2, reconnect_delay_s=0.05, max_silence_s=0.5
        )
        t0 = time.monotonic()
        with pytest.raises(FrameStreamTimeoutError, match="no frame"):
            await anext(client)
        return time.monotonic() - t0, client.stats

    elapsed_s, stats = run(scenario(), 10.0)
    assert 0.5 <= elapsed_s < 1.0
    assert stats.connect_failures >= 2 and stats.connects == 0


def test_that_a_silent_server_is_reconnected_then_given_up_on() -> None:
    async def scenario() -> Any:
        async with FrameStreamServer() as server:
            client = FrameStreamClient("127.0.0.1", server.port, read_timeout_s=0.2, max_silence_s=0.7)
            async with client:
                with pytest.raises(FrameStreamTimeoutError):
                    await anext(client)
            return client.stats

    stats = run(scenario(), 10.0)
    assert stats.connects >= 2  # each read timeout drops the connection and makes a new one
