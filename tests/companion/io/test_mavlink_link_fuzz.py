"""Fuzzing the MAVLink receive path: hostile bytes are dropped and counted, never raised, never fatal.

The fuzzers drive ``MavlinkLink.feed``, the function the link's reader calls with each datagram
read from the transport, on a link opened as the daemon opens it (``udpin://``, optionally with a
signing key). Inputs are random datagrams and frames of every message of the dialect encoded by
pymavlink with random field values (NaN, infinities, extreme integers), then mutated: bytes flipped,
inserted or deleted, truncated, the payload length or message id rewritten with the CRC recomputed
(so that wrong lengths and unknown ids reach the decoder), signed with the wrong key, replayed.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.io.mavlink_link import AttitudeSample, MavlinkLink, RejectionReport, Sample
from companion.io.signing import AllowedSender
from companion.measurements import BaroSample, ImuSample
from tests.companion.io.test_mavlink_link import Peer, run, settle
from tests.conftest import fuzz_settings

KEY = bytes(range(32))
WRONG_KEY = bytes(32)
CLOCK_S = 100.0
TARGET = (1, 1)

_INTS = {
    "uint8_t": (0, 2**8 - 1),
    "int8_t": (-(2**7), 2**7 - 1),
    "uint16_t": (0, 2**16 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
}
# the messages the link decodes or acts on, more often than the rest of the dialect
_HANDLED = (
    mav2.MAVLink_heartbeat_message,
    mav2.MAVLink_timesync_message,
    mav2.MAVLink_command_long_message,
    mav2.MAVLink_command_int_message,
    mav2.MAVLink_command_ack_message,
    mav2.MAVLink_raw_imu_message,
    mav2.MAVLink_scaled_imu_message,
    mav2.MAVLink_highres_imu_message,
    mav2.MAVLink_scaled_pressure_message,
    mav2.MAVLink_attitude_message,
    mav2.MAVLink_attitude_quaternion_message,
    mav2.MAVLink_rc_channels_message,
)
_ALL = tuple(mav2.mavlink_map[k] for k in sorted(mav2.mavlink_map))


def _value(field_type: str, length: int) -> st.SearchStrategy[Any]:
    """Any value of one field (an array of ``length`` if it is one)."""
    if field_type == "char":
        return st.binary(max_size=max(length, 1))
    if field_type in _INTS:
        lo, hi = _INTS[field_type]
        one: st.SearchStrategy[Any] = st.one_of(st.sampled_from((lo, hi, 0)), st.integers(lo, hi))
    else:
        one = st.floats(width=32 if field_type == "float" else 64)  # NaN, ±inf and extremes included
    return st.lists(one, min_size=length, max_size=length) if length else one


@st.composite
def messages(draw: st.DrawFn) -> Any:
    """A message of the dialect with random field values."""
    cls = draw(st.one_of(st.sampled_from(_HANDLED), st.sampled_from(_ALL)))
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))  # in wire order
    args = [draw(_value(t, lengths[name])) for name, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)]
    return cls(*args)


@st.composite
def frames(draw: st.DrawFn, key: bytes | None = None) -> bytes:
    """One MAVLink 2 frame as pymavlink encodes it, from the autopilot mostly, signed with ``key``."""
    system, component = draw(st.one_of(st.just(TARGET), st.tuples(st.integers(0, 255), st.integers(0, 255))))
    mav = mav2.MAVLink(None, srcSystem=system, srcComponent=component)
    mav.seq = draw(st.integers(0, 255))
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = draw(st.integers(0, 255))
        mav.signing.timestamp = _signing_now() + draw(st.integers(-(10**9), 10**9))
    return bytes(draw(messages()).pack(mav))


def _signing_now() -> int:
    """MAVLink 2 signing time now (10 µs since 2015-01-01)."""
    return int((time.time() - 1420070400) * 100_000)


def _reseal(frame: bytearray) -> None:
    """Recompute the CRC of a (possibly rewritten) frame, with the CRC extra of its message id if known."""
    if len(frame) < 10 or frame[0] != 0xFD:
        return
    n = frame[1]
    msg_id = int.from_bytes(frame[7:10], "little")
    end = 10 + n
    if len(frame) < end + 2:
        return
    crc = mav2.x25crc(bytes(frame[1:end]))
    cls = mav2.mavlink_map.get(msg_id)
    if cls is not None:
        crc.accumulate(bytes([cls.crc_extra]))
    frame[end : end + 2] = crc.crc.to_bytes(2, "little")


_MUTATIONS = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, 400), st.integers(1, 255)),
    st.tuples(st.just("truncate"), st.integers(0, 400)),
    st.tuples(st.just("insert"), st.integers(0, 400), st.binary(min_size=1, max_size=12)),
    st.tuples(st.just("delete"), st.integers(0, 400), st.integers(1, 12)),
    st.tuples(st.just("length"), st.integers(0, 255)),
    st.tuples(st.just("msgid"), st.integers(0, 2**24 - 1)),
    st.tuples(st.just("flags"), st.integers(0, 255), st.integers(0, 255)),
)


def _mutate(frame: bytes, mutations: list[tuple[Any, ...]]) -> bytes:
    """``frame`` with the ``mutations`` applied in turn (length and id rewrites keep the CRC right)."""
    out = bytearray(frame)
    for m in mutations:
        if not out:
            break
        kind = m[0]
        if kind == "flip":
            out[m[1] % len(out)] ^= m[2]
        elif kind == "truncate":
            del out[m[1] % len(out) :]
        elif kind == "insert":
            i = m[1] % (len(out) + 1)
            out[i:i] = m[2]
        elif kind == "delete":
            i = m[1] % len(out)
            del out[i : i + m[2]]
        elif kind == "length" and len(out) > 1:
            out[1] = m[1]
            _reseal(out)
        elif kind == "msgid" and len(out) >= 10:
            out[7:10] = m[1].to_bytes(3, "little")
            _reseal(out)
        elif kind == "flags" and len(out) >= 3:
            out[2], out[3 if len(out) > 3 else 2] = m[1], m[2]
            _reseal(out)
    return bytes(out)


@st.composite
def datagrams(draw: st.DrawFn, key: bytes | None = None) -> bytes:
    """A hostile datagram: random bytes, a mutated frame, several frames run together, or a whole one."""
    kind = draw(st.sampled_from(("random", "mutated", "mutated", "concatenated", "valid")))
    if kind == "random":
        return draw(st.binary(max_size=600))
    if kind == "valid":
        return draw(frames(key))
    if kind == "concatenated":
        parts = draw(st.lists(st.one_of(frames(key), st.binary(max_size=40)), min_size=2, max_size=5))
        return b"".join(parts)
    return _mutate(draw(frames(key)), draw(st.lists(_MUTATIONS, min_size=1, max_size=4)))


@contextlib.contextmanager
def opened_link(**kwargs: Any) -> Iterator[MavlinkLink]:
    """A link opened on ``udpin://127.0.0.1:0`` as the daemon opens it, the event loop idle meanwhile."""
    loop = asyncio.new_event_loop()
    link = MavlinkLink("udpin://127.0.0.1:0", clock=lambda: CLOCK_S, **kwargs)
    try:
        loop.run_until_complete(link.open())
        yield link
    finally:
        loop.run_until_complete(link.close())
        loop.run_until_complete(loop.shutdown_default_executor())
        loop.close()


@contextlib.contextmanager
def synchronised_link() -> Iterator[tuple[MavlinkLink, Peer, list[Sample]]]:
    """An opened link, its autopilot after one TIMESYNC round trip (samples are stamped and
    delivered from then), and the samples it delivers."""
    with opened_link() as link:
        autopilot = Peer(0)
        try:
            samples: list[Sample] = []
            link.on_sample(samples.append)
            ts1 = round(CLOCK_S * 1e9)
            link.timesync.on_request_sent(ts1)
            link.feed(autopilot.frame(autopilot.mav.timesync_encode(5_000_000_000, ts1)))
            assert link.timesync.has_estimate
            yield link, autopilot, samples
        finally:
            autopilot.close()


def _finite_sample(sample: Sample) -> bool:
    """Whether a delivered sample holds only finite values (and a unit quaternion)."""
    if isinstance(sample, ImuSample):
        return bool(np.all(np.isfinite(sample.gyro_frd_rad_s)) and np.all(np.isfinite(sample.accel_frd_m_s2)))
    if isinstance(sample, BaroSample):
        return math.isfinite(sample.pressure_pa) and sample.pressure_pa > 0.0
    assert isinstance(sample, AttitudeSample)
    q = sample.q_body_to_ned
    return bool(np.all(np.isfinite(q)) and abs(np.linalg.norm(q) - 1.0) < 1e-6 and math.isfinite(sample.t_s))


def _counted(link: MavlinkLink) -> int:
    """Every frame the link has accounted for (accepted or dropped, by any reason)."""
    s = link.stats
    return s.frames_received + s.frames_malformed + s.frames_bad_signature


@pytest.mark.slow
@fuzz_settings(ci_examples=150)
@given(st.lists(datagrams(), min_size=1, max_size=8))
@example([b"\xfd" + b"\xff" * 300])  # a marker claiming the longest payload, then nothing valid
@example([b"\xfd\x00\x00\x00\x00\x00\x00\x00\x00\x00\x00\x00"])  # an empty HEARTBEAT with a bad CRC
def test_that_hostile_datagrams_are_dropped_and_counted_and_the_link_still_takes_valid_frames(
    hostile: list[bytes],
) -> None:
    with synchronised_link() as (link, autopilot, samples):
        for data in hostile:
            before = _counted(link)
            link.feed(data)  # never raises
            assert _counted(link) >= before
        assert all(_finite_sample(s) for s in samples), samples
        assert link.stats.callback_errors == 0
        accepted = link.stats.frames_accepted
        link.feed(autopilot.heartbeat())
        assert link.stats.frames_accepted == accepted + 1
        assert link.last_heartbeat is not None and link.last_heartbeat.get_srcSystem() == TARGET[0]


@pytest.mark.slow
@fuzz_settings(ci_examples=60)
@given(messages())
def test_that_any_field_values_from_the_autopilot_give_finite_samples_or_counted_drops(msg: Any) -> None:
    with synchronised_link() as (link, autopilot, samples):
        before = link.stats
        link.feed(autopilot.frame(msg))
        assert link.stats.frames_received == before.frames_received + 1
        assert all(_finite_sample(s) for s in samples)


@st.composite
def forgeries(draw: st.DrawFn, genuine: bytes) -> bytes:
    """A frame a signing link must refuse: genuine but mutated, wrongly signed, unsigned, replayed."""
    kind = draw(st.sampled_from(("mutated", "wrong_key", "unsigned", "replayed", "random")))
    if kind == "mutated":
        out = _mutate(genuine, draw(st.lists(_MUTATIONS, min_size=1, max_size=3)))
        return out if out != genuine else b""
    if kind == "wrong_key":
        return draw(frames(WRONG_KEY))
    if kind == "unsigned":
        return draw(frames())
    if kind == "replayed":
        return genuine
    return draw(st.binary(max_size=300))


@pytest.mark.slow
@fuzz_settings(ci_examples=80)
@given(st.data())
def test_that_with_a_key_no_forged_or_replayed_frame_is_accepted_and_genuine_ones_still_are(
    data: st.DataObject,
) -> None:
    with opened_link(signing_key=KEY) as link:
        autopilot = Peer(0, key=KEY)
        try:
            genuine = autopilot.heartbeat()
            link.feed(genuine)
            assert link.stats.frames_accepted == 1
            for _ in range(data.draw(st.integers(1, 6))):
                link.feed(data.draw(forgeries(genuine)))
                assert link.stats.frames_accepted == 1
            autopilot.mav.signing.timestamp += 1
            link.feed(autopilot.heartbeat())  # later timestamp, genuine signature: taken
            assert link.stats.frames_accepted == 2
        finally:
            autopilot.close()


@pytest.mark.slow
@fuzz_settings(ci_examples=80)
@given(st.lists(st.one_of(frames(), datagrams()), min_size=1, max_size=10))
def test_that_no_handler_ever_sees_a_sender_not_on_the_allow_list(datagrams_in: list[bytes]) -> None:
    allowed = (AllowedSender(1), AllowedSender(255, 190))
    with opened_link(allowed_senders=allowed, source_component=191) as link:
        seen: list[tuple[int, int]] = []
        reports: list[RejectionReport] = []
        link.subscribe(lambda m: seen.append((m.get_srcSystem(), m.get_srcComponent())))
        link.on_command(lambda m: seen.append((m.get_srcSystem(), m.get_srcComponent())))
        link.on_rejection(reports.append)
        for data in datagrams_in:
            link.feed(data)
        assert all(any(a.matches(*sender) for a in allowed) for sender in seen), seen
        assert not any(any(a.matches(*sender) for a in allowed) for r in reports for sender in r.senders)
        assert (link.stats.frames_not_allowed > 0) == bool(reports)
        assert link.stats.callback_errors == 0


def test_that_stats_survive_a_burst_of_stream_frames_read_at_one_instant() -> None:
    """Found by the datagram fuzzer: three RAW_IMU at one clock reading made ``stats`` divide by zero."""
    with opened_link() as link:
        autopilot = Peer(0)
        try:
            burst = b"".join(
                autopilot.frame(autopilot.mav.raw_imu_encode(k, 0, 0, -1000, 0, 0, 0, 0, 0, 0))
                for k in range(3)
            )
            link.feed(burst)  # one datagram, one clock reading
            (raw_imu,) = [s for s in link.stats.streams if s.message == "RAW_IMU"]
            assert raw_imu.received == 3 and raw_imu.rate_hz == 0.0
        finally:
            autopilot.close()


def test_that_garbage_udp_to_a_running_link_leaves_it_up_counting_drops_and_delivering_what_follows() -> None:
    """The real transport: hostile datagrams between genuine ones, each genuine one arrives."""
    rng = np.random.default_rng(11)

    async def body() -> None:
        async with MavlinkLink("udpin://127.0.0.1:0") as link:
            assert link.local_address is not None
            autopilot = Peer(link.local_address[1])
            spoofer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                genuine = 0
                for k in range(60):
                    n = int(rng.integers(1, 500))
                    junk = bytes(rng.integers(0, 256, n, dtype=np.uint8))
                    frame = bytearray(autopilot.heartbeat())
                    frame[int(rng.integers(0, len(frame)))] ^= int(rng.integers(1, 256))
                    for data in (junk, b"\xfd" + junk, bytes(frame), bytes(frame[: len(frame) // 2])):
                        spoofer.sendto(data, autopilot.dest)
                    if k % 3 == 0:
                        autopilot.send(autopilot.heartbeat())
                        genuine += 1
                    # let the link drain: a flood overflowing the socket's buffer is not the test
                    await asyncio.sleep(0.002)
                await settle(link, lambda s: s.frames_accepted >= genuine, timeout_s=5.0)
                stats = link.stats
                assert stats.frames_accepted == genuine
                assert stats.frames_malformed >= 60  # at least the cut frames: every one counted
                assert link._runner is not None and not link._runner.done()  # the senders still run
            finally:
                autopilot.close()
                spoofer.close()

    run(body())
