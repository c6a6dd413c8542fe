"""Fuzzing the camera stream decoder: bad bytes are counted and dropped, never raised, never allocated.

The fuzzers drive ``FrameDecoder.feed``, which the client calls with every read from its socket:
random bytes, genuine messages with bytes flipped or cut short between genuine ones, and headers
re-sealed with a correct header CRC but fields out of range (versions, encodings, dimensions up to
2^32 - 1, payload lengths that disagree), each fed in random chunk sizes.
"""

from __future__ import annotations

import asyncio
import itertools
import struct
import zlib

import numpy as np
import pytest
from hypothesis import assume, example, given
from hypothesis import strategies as st

from companion.io.frame_stream import (
    HEADER_SIZE,
    MAGIC,
    MAX_DIMENSION_PX,
    FrameDecoder,
    FrameStreamClient,
    StreamFrame,
    encode_frame,
)
from tests.companion.io.test_frame_stream import fed_peak_bytes
from tests.conftest import fuzz_settings

_PREFIX = struct.Struct("<4sHHHHIIIQq")
_U32_MAX = 2**32 - 1


@st.composite
def stream_frames(draw: st.DrawFn) -> StreamFrame:
    """A small genuine frame."""
    h, w = draw(st.integers(1, 12)), draw(st.integers(1, 12))
    pixels = draw(st.binary(min_size=h * w, max_size=h * w))
    image = np.frombuffer(pixels, dtype=np.uint8).reshape(h, w)
    return StreamFrame(
        draw(st.integers(0, 3)),
        draw(st.integers(0, 2**64 - 1)),
        draw(st.integers(-(2**63), 2**63 - 1)),
        image,
    )


def _same(a: StreamFrame, b: StreamFrame) -> bool:
    return (a.camera_id, a.seq, a.t_exposure_ns) == (b.camera_id, b.seq, b.t_exposure_ns) and bool(
        np.array_equal(a.image, b.image)
    )


def _sealed_header(
    version: int, encoding: int, width: int, height: int, length: int, frame_crc: int = 0
) -> bytes:
    """A header whose own CRC is right, whatever its fields say."""
    prefix = _PREFIX.pack(MAGIC, version, encoding, 0, 0, width, height, length, 7, 0)
    head = prefix + struct.pack("<I", frame_crc)
    return head + struct.pack("<I", zlib.crc32(head))


@st.composite
def damaged(draw: st.DrawFn) -> bytes:
    """Garbage between genuine messages: random bytes, a flipped or cut genuine message."""
    kind = draw(st.sampled_from(("random", "flipped", "cut", "magic_run")))
    if kind == "random":
        return draw(st.binary(max_size=200))
    if kind == "magic_run":
        return MAGIC * draw(st.integers(1, 20)) + draw(st.binary(max_size=HEADER_SIZE))
    message = bytearray(encode_frame(draw(stream_frames())))
    if kind == "cut":
        cut = draw(st.integers(0, len(message) - 1))
        # a message cut of no more than bytes the next one starts with (its magic) is whole again
        # once they follow: the sender's own frame, undamaged (found by make fuzz: a 1×1 image of
        # 0x89 cut of its last byte, completed by the next magic's first)
        assume(not MAGIC.startswith(bytes(message[cut:])))
        return bytes(message[:cut])
    flips = st.tuples(st.integers(0, len(message) - 1), st.integers(1, 255))
    for i, x in draw(st.lists(flips, min_size=1, unique_by=lambda f: f[0])):  # each byte changed once
        message[i] ^= x
    return bytes(message)


def _feed_in_chunks(decoder: FrameDecoder, data: bytes, cuts: list[int]) -> list[StreamFrame]:
    """``data`` fed in pieces split at ``cuts``; the decoder's buffer never exceeds one message + a read."""
    out: list[StreamFrame] = []
    bounds = sorted({0, len(data), *(c % (len(data) + 1) for c in cuts)})
    for a, b in itertools.pairwise(bounds):
        out += decoder.feed(data[a:b])
        assert decoder.buffered_bytes <= HEADER_SIZE + MAX_DIMENSION_PX**2 + (b - a)
    return out


@fuzz_settings(ci_examples=200)
@given(st.binary(max_size=3000), st.lists(st.integers(0, 3000), max_size=8))
def test_that_random_bytes_never_raise_and_never_give_a_frame(data: bytes, cuts: list[int]) -> None:
    decoder = FrameDecoder()
    assert _feed_in_chunks(decoder, data, cuts) == []
    assert decoder.buffered_bytes <= max(HEADER_SIZE, len(MAGIC)) + len(data)


@pytest.mark.slow
@fuzz_settings(ci_examples=200)
@given(
    st.lists(st.tuples(damaged(), stream_frames()), min_size=1, max_size=6),
    st.lists(st.integers(0, 5000), max_size=10),
)
@example([(MAGIC, StreamFrame(0, 0, 0, np.zeros((1, 1), np.uint8)))], [])  # a bare magic first
def test_that_every_genuine_frame_after_damage_is_decoded_in_order_and_nothing_damaged_comes_out(
    parts: list[tuple[bytes, StreamFrame]], cuts: list[int]
) -> None:
    # the stream goes on after the last frame (a cut message before it waits for its claimed length)
    stream = b"".join(junk + encode_frame(frame) for junk, frame in parts) + bytes(HEADER_SIZE + 12 * 12)
    decoder = FrameDecoder()
    got = _feed_in_chunks(decoder, stream, cuts)
    genuine = [frame for _, frame in parts]
    # a flipped copy can never pass both CRCs, so what comes out is the genuine frames, in order
    assert len(got) == len(genuine)
    assert all(_same(a, b) for a, b in zip(got, genuine, strict=True))
    assert decoder.stats.frames == len(genuine)
    assert decoder.buffered_bytes < HEADER_SIZE


def test_that_a_message_cut_of_what_the_next_one_starts_with_decodes_as_the_senders_own() -> None:
    """The case make fuzz found: a 1×1 image of 0x89 cut of its last byte, then a genuine message
    whose magic begins with 0x89. The cut one is whole again (both CRCs pass: it is the sender's
    frame, undamaged); the next one lost its magic and is skipped. Nothing else comes out."""
    cut_frame = StreamFrame(0, 0, 0, np.full((1, 1), MAGIC[0], np.uint8))
    genuine = StreamFrame(0, 1, 40, np.zeros((1, 1), np.uint8))
    stream = encode_frame(cut_frame)[:-1] + encode_frame(genuine) + encode_frame(genuine)
    got = FrameDecoder().feed(stream + bytes(HEADER_SIZE))
    assert len(got) == 2 and _same(got[0], cut_frame) and _same(got[1], genuine)


@fuzz_settings(ci_examples=200)
@given(
    version=st.one_of(st.just(1), st.integers(0, 2**16 - 1)),
    encoding=st.one_of(st.just(1), st.integers(0, 2**16 - 1)),
    width=st.one_of(st.sampled_from((0, 1, 4096, 4097, _U32_MAX)), st.integers(0, _U32_MAX)),
    height=st.one_of(st.sampled_from((0, 1, 4096, 4097, _U32_MAX)), st.integers(0, _U32_MAX)),
    length=st.one_of(st.sampled_from((0, 1, 4096 * 4096, _U32_MAX)), st.integers(0, _U32_MAX)),
)
@example(version=1, encoding=1, width=_U32_MAX, height=_U32_MAX, length=_U32_MAX)
@example(version=1, encoding=1, width=65536, height=65536, length=0)  # 2^32 pixels: overflows a u32
@example(version=1, encoding=1, width=4097, height=1, length=4097)
def test_that_a_sealed_header_with_fields_out_of_range_is_refused_before_its_payload_is_awaited(
    version: int, encoding: int, width: int, height: int, length: int
) -> None:
    decoder = FrameDecoder()
    header = _sealed_header(version, encoding, width, height, length)
    valid = (
        (version, encoding) == (1, 1)
        and 1 <= width <= 4096
        and 1 <= height <= 4096
        and length == width * height
    )
    assert fed_peak_bytes(decoder, header) < 1 << 20  # nothing sized by the header is allocated
    if valid:
        assert decoder.buffered_bytes == HEADER_SIZE  # a plausible header: wait for its payload
        assert decoder.stats.dropped == 0
    else:
        assert decoder.buffered_bytes < HEADER_SIZE
        assert decoder.stats.dropped == 1
    follow = StreamFrame(1, 2, 3, np.full((2, 3), 9, np.uint8))
    got = decoder.feed(encode_frame(follow) * 2)  # the stream recovers (the header's claim is dropped)
    if not valid or length < 2 * len(encode_frame(follow)):
        assert got and _same(got[-1], follow)


def test_that_a_client_fed_garbage_by_a_hostile_server_yields_only_the_genuine_frames() -> None:
    """The real socket path: the client keeps reading through garbage and sealed lies."""
    rng = np.random.default_rng(3)
    genuine = [StreamFrame(0, k, k * 1000, np.full((4, 5), k, np.uint8)) for k in range(10)]
    lies = [_sealed_header(1, 1, 5000, 5000, 25_000_000), _sealed_header(9, 1, 4, 5, 20), MAGIC * 3]

    async def body() -> None:
        async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            for k, frame in enumerate(genuine):
                writer.write(bytes(rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8)))
                writer.write(lies[k % len(lies)])
                writer.write(encode_frame(frame))
                await writer.drain()
            await asyncio.sleep(1.0)
            writer.close()

        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        try:
            async with FrameStreamClient("127.0.0.1", port, max_silence_s=3.0) as client:
                got = [await anext(client) for _ in genuine]
                assert [f.seq for f in got] == list(range(10))
                assert client.stats.decoder.dropped >= 10
        finally:
            server.close()
            await server.wait_closed()

    asyncio.run(asyncio.wait_for(body(), 20.0))
