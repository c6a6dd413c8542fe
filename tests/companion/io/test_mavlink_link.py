"""The MAVLink link: URLs, filtering, signing, hostile bytes in process; streams, TIMESYNC on the SITL."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import statistics
import subprocess
import sys
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.errors import ConfigError
from companion.io.mavlink_link import (
    PX4_STREAMS,
    SLOW_STREAM_REQUESTS_MAX,
    AttitudeSample,
    MavlinkLink,
    Rejection,
    RejectionReport,
    StreamMessage,
    StreamRequest,
    StreamStats,
    TransportKind,
    parse_link_url,
)
from companion.io.signing import AllowedSender
from companion.measurements import BaroSample, ImuSample
from sitl.ardupilot import ArduPilotCopter, CopterMode
from sitl.udp_transport import UdpEndpoint
from tests.readiness import BACKSTOP_S, run
from tests.sitl.mavlink_clients import RealTimeDriver

ROOT = Path(__file__).resolve().parents[3]
SCENARIO = ROOT / "configs" / "scenarios" / "exp-flat-floor.yaml"
KEY = bytes(range(32))


def start_sitl(
    tmp_path: Path, port: int, duration_s: float, params: str = ""
) -> tuple[subprocess.Popen[str], Path]:
    """``companion-sitl serve`` (ArduPilot flavour) sending to ``127.0.0.1:port``; its report path."""
    scenario = tmp_path / "scenario.yaml"
    extra = f", params: {{{params}}}" if params else ""
    scenario.write_text(SCENARIO.read_text() + f"autopilot: {{flavour: ardupilot{extra}}}\n")
    report = tmp_path / "report.json"
    cmd = [sys.executable, "-m", "sitl.cli", "serve", str(scenario), "--companion", f"127.0.0.1:{port}"]
    cmd += ["--duration", str(duration_s), "--report", str(report), "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    return proc, report


def finish_sitl(proc: subprocess.Popen[str]) -> None:
    """Wait for the SITL to end by itself (kill it after 30 s) and check it exited 0."""
    try:
        out, err = proc.communicate(timeout=30.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate(timeout=5.0)
        raise
    assert proc.returncode == 0, err + out


class Peer:
    """A raw UDP MAVLink sender towards the link (a genuine autopilot, a spoofer or a fuzzer)."""

    def __init__(self, link_port: int, system: int = 1, component: int = 1, key: bytes | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.dest = ("127.0.0.1", link_port)
        self.mav = mav2.MAVLink(None, srcSystem=system, srcComponent=component)
        self.dec = mav2.MAVLink(None, srcSystem=system, srcComponent=component)
        self.dec.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
            self.dec.signing.secret_key = key

    def frame(self, msg: Any) -> bytes:
        """One encoded frame."""
        out = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return out

    def heartbeat(self) -> bytes:
        """An ArduCopter HEARTBEAT frame."""
        return self.frame(
            self.mav.heartbeat_encode(mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_ARDUPILOTMEGA, 209, 2, 4)
        )

    def send(self, data: bytes) -> None:
        """One datagram."""
        self.sock.sendto(data, self.dest)

    def received(self) -> list[Any]:
        """Every message waiting (decoded with this peer's key, if any)."""
        out: list[Any] = []
        while True:
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                return out
            out += self.dec.parse_buffer(data) or []

    def close(self) -> None:
        """Release the socket."""
        self.sock.close()


async def settle(link: MavlinkLink, predicate: Any, timeout_s: float = 2.0) -> None:
    """Wait until ``predicate(link.stats)`` holds."""
    deadline = time.monotonic() + timeout_s
    while not predicate(link.stats):
        assert time.monotonic() < deadline, link.stats
        await asyncio.sleep(0.01)


# --------------------------------------------------------------------------- URLs


@pytest.mark.parametrize(
    ("url", "kind", "where"),
    [
        ("udpin://0.0.0.0:14540", TransportKind.UDP_IN, ("0.0.0.0", 14540, "", 0)),
        ("udpin://127.0.0.1:0", TransportKind.UDP_IN, ("127.0.0.1", 0, "", 0)),
        ("udpout://192.168.1.5:14550", TransportKind.UDP_OUT, ("192.168.1.5", 14550, "", 0)),
        ("tcp://127.0.0.1:5760", TransportKind.TCP, ("127.0.0.1", 5760, "", 0)),
        ("serial:///dev/ttyAMA0:921600", TransportKind.SERIAL, ("", 0, "/dev/ttyAMA0", 921600)),
    ],
)
def test_that_a_url_selects_the_transport(
    url: str, kind: TransportKind, where: tuple[str, int, str, int]
) -> None:
    u = parse_link_url(url)
    assert (u.kind, (u.host, u.port, u.device, u.baud)) == (kind, where)


@pytest.mark.parametrize(
    "url",
    [
        "udp://1.2.3.4:5",
        "udpin:127.0.0.1:14540",
        "tcp://host",
        "tcp://h:99999",
        "udpout://h:0",
        "serial://ttyS0:57600",
        "serial:///dev/ttyS0",
        "serial:///dev/ttyS0:fast",
        "",
    ],
)
def test_that_a_bad_url_gives_a_config_error_naming_it(url: str) -> None:
    with pytest.raises(ConfigError, match="link url"):
        parse_link_url(url)


def test_that_a_bad_signing_key_is_refused() -> None:
    with pytest.raises(ConfigError, match="signing_key"):
        MavlinkLink("udpin://127.0.0.1:0", signing_key=b"short")


# --------------------------------------------------------------------------- in process


@pytest.mark.integration
def test_that_the_link_heartbeats_as_an_onboard_controller_and_filters_other_systems() -> None:
    async def body() -> None:
        async with MavlinkLink("udpin://127.0.0.1:0", source_component=191) as link:
            assert link.local_address is not None
            port = link.local_address[1]
            autopilot, spoofer, gimbal = Peer(port), Peer(port, system=42), Peer(port, component=154)
            try:
                autopilot.send(autopilot.heartbeat())
                spoofer.send(spoofer.heartbeat())
                spoofer.send(spoofer.frame(spoofer.mav.timesync_encode(5, 6)))
                gimbal.send(gimbal.heartbeat())  # the autopilot's system, allowed, not the autopilot
                hb = await link.wait_for(lambda m: m.get_type() == "HEARTBEAT", 2.0)
                assert hb.get_srcSystem() == 1
                await settle(link, lambda s: s.frames_not_allowed == 2 and s.frames_foreign == 1)
                await asyncio.sleep(1.2)  # a second heartbeat of ours
                ours = [m for m in autopilot.received() if m.get_type() == "HEARTBEAT"]
                assert ours, "the link sent no heartbeat"
                assert all(m.type == mav2.MAV_TYPE_ONBOARD_CONTROLLER for m in ours)
                assert {(m.get_srcSystem(), m.get_srcComponent()) for m in ours} == {(1, 191)}
                assert all(m._header.mlen > 0 and m.get_msgbuf()[0] == 0xFD for m in ours)  # MAVLink 2
                assert link.stats.frames_accepted == 1
                assert link.last_heartbeat is hb
            finally:
                for p in (autopilot, spoofer, gimbal):
                    p.close()

    run(body())


def test_that_malformed_bytes_never_raise_and_are_counted() -> None:
    async def body() -> None:
        async with MavlinkLink("udpin://127.0.0.1:0") as link:
            assert link.local_address is not None
            peer = Peer(link.local_address[1])
            rng = np.random.default_rng(7)
            good = peer.heartbeat()
            bad_crc = bytearray(peer.heartbeat())
            bad_crc[-1] ^= 0xFF
            try:
                hostile = [
                    bytes(rng.integers(0, 256, size=int(n), dtype=np.uint8))
                    for n in rng.integers(1, 600, 200)
                ]
                hostile += [
                    good[:7],  # a truncated frame
                    bytes(bad_crc),
                    b"\xfd" * 300,  # markers with nonsense lengths
                    b"\xfd\xff\xfe" + b"\x00" * 400,  # bad incompat flags
                    b"\xfe\x09" + b"\xff" * 20,  # MAVLink 1 garbage
                    good[:10] + b"\x00" * 5,
                ]
                for data in hostile:
                    peer.send(data)
                await settle(link, lambda s: s.frames_malformed > 50)
                peer.send(good)  # the link still parses good frames after all that
                await link.wait_for(lambda m: m.get_type() == "HEARTBEAT", 2.0)
            finally:
                peer.close()

    run(body())


def test_that_with_a_key_unsigned_and_badly_signed_frames_are_rejected() -> None:
    async def body() -> None:
        async with MavlinkLink("udpin://127.0.0.1:0", signing_key=KEY, signing_link_id=3) as link:
            assert link.local_address is not None
            port = link.local_address[1]
            genuine, unsigned, forger = Peer(port, key=KEY), Peer(port), Peer(port, key=bytes(32))
            try:
                unsigned.send(unsigned.heartbeat())
                forger.send(forger.heartbeat())
                await settle(link, lambda s: s.frames_bad_signature == 2)
                assert link.stats.frames_accepted == 0
                genuine.send(genuine.heartbeat())
                await link.wait_for(lambda m: m.get_type() == "HEARTBEAT", 2.0)
                assert link.stats.frames_accepted == 1
                await asyncio.sleep(0.3)
                ours = genuine.received()
                assert ours and all(m.get_signed() for m in ours)  # verified with the key
                assert genuine.dec.signing.goodsig_count >= len(ours) > 0
            finally:
                for p in (genuine, unsigned, forger):
                    p.close()

    run(body())


@pytest.mark.integration
def test_that_timesync_converges_within_2_ms_and_samples_land_on_the_companion_clock() -> None:
    """An emulated ArduCopter in this process whose boot instant on our clock is known exactly."""

    async def body() -> None:
        async with MavlinkLink("udpin://127.0.0.1:0") as link:
            assert link.local_address is not None
            ap = ArduPilotCopter(boot_t_s=0.0, mode=CopterMode.ALT_HOLD, armed=True)
            driver = RealTimeDriver(ap, UdpEndpoint(remote=link.local_address))
            try:
                got: list[tuple[float, Any]] = []
                link.on_sample(lambda s: got.append((time.monotonic(), s)))
                await asyncio.sleep(3.0)
                offset = link.stats.timesync_offset_s
                assert offset is not None
                error_ms = (offset - driver.t0) * 1e3
                print(f"TIMESYNC offset error {error_ms:+.3f} ms after {link.timesync.samples} samples")
                assert abs(error_ms) < 2.0
                assert link.stats.timesync.rejected_rtt <= 2
                imu = [(t, s) for t, s in got if isinstance(s, ImuSample)]
                assert imu and any(isinstance(s, BaroSample) for _, s in got)
                assert any(isinstance(s, AttitudeSample) for _, s in got)
                ages_ms = [(t - s.t_s) * 1e3 for t, s in imu[len(imu) // 2 :]]
                print(f"IMU sample age median {statistics.median(ages_ms):.2f} ms")
                assert -2.0 < statistics.median(ages_ms) < 5.0
                np.testing.assert_allclose(imu[-1][1].accel_frd_m_s2, [0.0, 0.0, -9.81], atol=0.02)
            finally:
                driver.stop()

    run(body())


# --------------------------------------------------------------------------- against the SITL process


@pytest.mark.integration
def test_that_on_the_sitl_streams_arrive_at_their_rates_timesync_settles_and_spoofers_are_dropped(
    tmp_path: Path,
) -> None:
    async def body() -> None:
        async with MavlinkLink("udpin://127.0.0.1:0") as link:
            assert link.local_address is not None
            port = link.local_address[1]
            proc, _ = start_sitl(tmp_path, port, duration_s=7.0)
            spoofer, fuzzer = Peer(port, system=7), Peer(port)
            try:
                heartbeats: list[float] = []
                link.subscribe(
                    lambda m: heartbeats.append(time.monotonic()) if m.get_type() == "HEARTBEAT" else None
                )
                await link.wait_for(lambda m: m.get_type() == "HEARTBEAT", BACKSTOP_S, "SITL heartbeat")
                t_heard = time.monotonic()
                # the first TIMESYNC round trip is what the offsets wait on, on a busy machine too
                await link.wait_for(lambda _: link.stats.timesync_offset_s is not None, BACKSTOP_S, "offset")
                await asyncio.sleep(max(t_heard + 1.5 - time.monotonic(), 0.0))  # streams running
                offsets = []
                rng = np.random.default_rng(3)
                for _ in range(30):  # 3 s of measurement, with a spoofer and a fuzzer talking too
                    spoofer.send(spoofer.heartbeat())
                    fuzzer.send(bytes(rng.integers(0, 256, size=200, dtype=np.uint8)))
                    offsets.append(link.stats.timesync_offset_s)
                    await asyncio.sleep(0.1)
                stats = link.stats
            finally:
                spoofer.close()
                fuzzer.close()
            await asyncio.to_thread(finish_sitl, proc)
        for s in stats.streams:
            print(
                f"{s.message}: asked {s.requested_hz:g} Hz, got {s.rate_hz:.1f} Hz, {s.requests} request(s)"
            )
            assert abs(s.rate_hz - s.requested_hz) <= 0.1 * s.requested_hz, s
        assert len(heartbeats) >= 4
        gaps = np.diff(heartbeats)
        assert 0.9 < float(np.median(gaps)) < 1.1
        assert stats.frames_not_allowed >= 30 and stats.frames_malformed > 0  # system 7 is not allowed
        assert all(o is not None for o in offsets)
        spread_ms = (max(offsets) - min(offsets)) * 1e3  # type: ignore[type-var, operator]
        print(
            f"TIMESYNC on the SITL: offset spread {spread_ms:.3f} ms over 3 s, last rtt "
            f"{(stats.timesync.last_rtt_ns or 0) / 1e6:.2f} ms"
        )
        assert spread_ms < 2.0
        assert stats.timesync.accepted >= 40

    run(body(), timeout_s=60.0)


# --------------------------------------------------------------------------- allowed senders, rejections


class Clock:
    """A clock the test moves."""

    def __init__(self, t_s: float = 100.0) -> None:
        self.t_s = t_s

    def __call__(self) -> float:
        return self.t_s


def opened(clock: Clock, **kwargs: Any) -> tuple[MavlinkLink, asyncio.AbstractEventLoop]:
    """A link on ``udpin://127.0.0.1:0`` opened on an idle event loop (frames go in with ``feed``)."""
    loop = asyncio.new_event_loop()
    link = MavlinkLink("udpin://127.0.0.1:0", clock=clock, **kwargs)
    loop.run_until_complete(link.open())
    return link, loop


def close(link: MavlinkLink, loop: asyncio.AbstractEventLoop) -> None:
    """Close a link from ``opened``."""
    loop.run_until_complete(link.close())
    loop.run_until_complete(loop.shutdown_default_executor())
    loop.close()


def test_that_senders_not_allowed_are_dropped_before_any_handler_commands_included() -> None:
    link, loop = opened(Clock(), source_component=191)
    seen: list[Any] = []
    reports: list[RejectionReport] = []
    link.subscribe(seen.append)
    link.on_command(seen.append)
    link.on_rejection(reports.append)
    gcs, stranger, rogue = Peer(0, system=255, component=190), Peer(0, system=42), Peer(0, system=200)
    try:

        def engage_command(peer: Peer) -> bytes:
            return peer.frame(
                peer.mav.command_long_encode(1, 191, mav2.MAV_CMD_NAV_GUIDED_ENABLE, 0, 0, 0, 0, 0, 0, 0, 0)
            )

        link.feed(engage_command(stranger))
        link.feed(stranger.heartbeat())
        link.feed(engage_command(gcs))  # the GCS's system 255 is allowed by default
        assert [m.get_srcSystem() for m in seen] == [255]
        assert link.stats.frames_not_allowed == 2 and link.stats.commands_received == 1
        assert [(r.reason, r.frames, r.senders) for r in reports] == [(Rejection.NOT_ALLOWED, 1, ((42, 1),))]
        assert "42/1" in reports[0].describe() and "COMMAND_LONG" in reports[0].describe()

        # a list without the GCS: its command is dropped too
        only = MavlinkLink("udpin://127.0.0.1:0", allowed_senders=[AllowedSender(1, 1)])
        assert only.allowed_senders == (AllowedSender(1, 1),)
        link.allowed_senders = (AllowedSender(1), AllowedSender(200, 7))
        link.feed(engage_command(gcs))
        link.feed(engage_command(rogue))  # 200/1: system 200 is allowed only for component 7
        assert len(seen) == 1 and link.stats.frames_not_allowed == 4
    finally:
        for p in (gcs, stranger, rogue):
            p.close()
        close(link, loop)


def test_that_an_allow_list_without_the_autopilot_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"allowed_senders.*1/1"):
        MavlinkLink("udpin://127.0.0.1:0", allowed_senders=[AllowedSender(255), AllowedSender(1, 2)])


def test_that_rejections_are_reported_at_once_then_once_per_period_naming_senders_not_the_key() -> None:
    clock = Clock()
    link, loop = opened(clock, signing_key=KEY)
    reports: list[RejectionReport] = []
    link.on_rejection(reports.append)
    spoofer, gcs, forger = Peer(0), Peer(0, system=255, component=190), Peer(0, key=bytes(range(1, 33)))
    genuine = Peer(0, key=KEY)
    try:
        link.feed(spoofer.heartbeat())  # unsigned, posing as the autopilot: reported at once
        assert [(r.reason, r.frames, r.senders, r.window_s) for r in reports] == [
            (Rejection.UNSIGNED, 1, ((1, 1),), 0.0)
        ]
        for _ in range(49):
            clock.t_s += 0.05
            link.feed(spoofer.heartbeat())
            link.feed(gcs.frame(gcs.mav.command_long_encode(1, 191, 92, 0, 0, 0, 0, 0, 0, 0, 0)))
        link.feed(forger.heartbeat())  # signed with another key: its own reason, at once
        link.flush_rejections()  # 2.45 s after the first report: too early
        assert [r.reason for r in reports] == [Rejection.UNSIGNED, Rejection.BAD_SIGNATURE]
        assert reports[1].senders == ((1, 1),)
        clock.t_s += 2.6
        link.flush_rejections()
        summary = reports[-1]
        assert (summary.reason, summary.frames) == (Rejection.UNSIGNED, 98)
        assert summary.senders == ((1, 1), (255, 190))
        assert abs(summary.window_s - 5.05) < 1e-6 and summary.last_message == "COMMAND_LONG"
        print(summary.describe())
        assert "98 frame(s) in 5.0 s from 1/1, 255/190: unsigned" in summary.describe()
        link.flush_rejections()  # nothing new: no report
        assert len(reports) == 3
        link.feed(genuine.heartbeat())
        assert link.stats.frames_accepted == 1 and link.stats.frames_bad_signature == 100
        texts = " ".join(r.describe() for r in reports)
        assert KEY.hex() not in texts.lower() and KEY.hex().upper() not in texts
    finally:
        for p in (spoofer, gcs, forger, genuine):
            p.close()
        close(link, loop)


def test_that_without_a_callback_rejections_are_logged_as_warnings(caplog: pytest.LogCaptureFixture) -> None:
    link, loop = opened(Clock(), signing_key=KEY)
    spoofer = Peer(0, system=9, component=3)
    try:
        with caplog.at_level(logging.WARNING, logger="companion.io.mavlink_link"):
            link.feed(spoofer.heartbeat())
        assert "from 9/3: unsigned (signing is on); last HEARTBEAT" in caplog.text
    finally:
        spoofer.close()
        close(link, loop)


def test_that_a_spoofer_flooding_with_random_ids_yields_bounded_reports() -> None:
    clock = Clock()
    link, loop = opened(clock)
    reports: list[RejectionReport] = []
    link.on_rejection(reports.append)
    try:
        for k in range(2000):
            mav = mav2.MAVLink(None, srcSystem=2 + k % 250, srcComponent=k % 256)
            link.feed(bytes(mav.heartbeat_encode(mav2.MAV_TYPE_GCS, 0, 0, 0, 0).pack(mav)))
            clock.t_s += 0.001
            if k % 100 == 0:
                link.flush_rejections()
        clock.t_s += 5.0
        link.flush_rejections()
        assert len(reports) == 2 and reports[0].frames + reports[1].frames == 2000
        assert len(reports[1].senders) == 4 and reports[1].other_senders == 252  # counted up to 256
        assert "and 252 other(s)" in reports[1].describe()
    finally:
        close(link, loop)


# --------------------------------------------------------------------------- stream requests and rates


def interval_requests(msgs: list[Any]) -> list[tuple[int, float]]:
    """(message id, interval µs) of each SET_MESSAGE_INTERVAL among ``msgs``."""
    return [
        (round(m.param1), m.param2)
        for m in msgs
        if m.get_type() == "COMMAND_LONG" and m.command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL
    ]


async def heard_by(peer: Peer, predicate: Any, timeout_s: float = BACKSTOP_S) -> list[Any]:
    """What ``peer`` receives until ``predicate(everything so far)`` holds."""
    got: list[Any] = []
    deadline = time.monotonic() + timeout_s
    while not predicate(got):
        assert time.monotonic() < deadline, [m.get_type() for m in got]
        await asyncio.sleep(0.01)
        got += peer.received()
    return got


@contextlib.asynccontextmanager
async def asked_for_streams(
    streams: tuple[StreamRequest, ...], clock: Clock
) -> AsyncIterator[tuple[MavlinkLink, Peer]]:
    """A udpin link and the autopilot it heard from, once the link has asked for the first two streams."""
    async with MavlinkLink("udpin://127.0.0.1:0", streams=streams, clock=clock) as link:
        assert link.local_address is not None
        autopilot = Peer(link.local_address[1])
        try:
            autopilot.send(autopilot.heartbeat())
            await heard_by(autopilot, lambda m: len(interval_requests(m)) >= 2)
            yield link, autopilot
        finally:
            autopilot.close()


def stream_of(link: MavlinkLink, name: str) -> StreamStats:
    """The link's figures of one stream."""
    (s,) = [s for s in link.stats.streams if s.message == name]
    return s


async def arrive(link: MavlinkLink, peer: Peer, clock: Clock, frames: list[tuple[float, str, bytes]]) -> None:
    """Each ``(t_s, stream, frame)`` sent over UDP with the link's clock at ``t_s``, once it is read."""
    for t_s, name, data in frames:
        clock.t_s = t_s
        before = stream_of(link, name).received
        peer.send(data)
        deadline = time.monotonic() + BACKSTOP_S
        while stream_of(link, name).received == before:
            assert time.monotonic() < deadline, f"{name} frame at {t_s} never read"
            await asyncio.sleep(0)  # one turn of the loop: its selector sees the datagram


def imu_and_attitude(
    peer: Peer, t0_s: float, t1_s: float, imu_hz: float, att_hz: float, speed: float = 1.0
) -> list[Any]:
    """HIGHRES_IMU at ``imu_hz`` and ATTITUDE_QUATERNION at ``att_hz`` over [t0, t1), in time order.

    Rates and times on the companion's clock; the autopilot's stamps run at ``speed`` times it.
    """
    frames: list[tuple[float, str, bytes]] = []
    for k in range(round((t1_s - t0_s) * imu_hz)):
        t = t0_s + (k + 0.5) / imu_hz
        msg = peer.mav.highres_imu_encode(
            round(t * speed * 1e6), 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 1e5, 0, 0, 20, 0
        )
        frames.append((t, "HIGHRES_IMU", peer.frame(msg)))
    for k in range(round((t1_s - t0_s) * att_hz)):
        t = t0_s + (k + 0.25) / att_hz
        msg = peer.mav.attitude_quaternion_encode(round(t * speed * 1e3), 1, 0, 0, 0, 0, 0, 0)
        frames.append((t, "ATTITUDE_QUATERNION", peer.frame(msg)))
    return sorted(frames, key=lambda f: f[0])


PX4_FAST = (
    StreamRequest(StreamMessage.HIGHRES_IMU, 200.0),
    StreamRequest(StreamMessage.ATTITUDE_QUATERNION, 200.0),
)


def test_that_on_udpin_the_streams_are_asked_for_at_the_autopilots_first_frame_not_before() -> None:
    """The first request once went out before any peer (nowhere) and was repeated only for silence."""
    clock = Clock()  # it stands still: a request lost at the start would never be repeated

    async def body() -> None:
        async with MavlinkLink("udpin://127.0.0.1:0", streams=PX4_STREAMS, clock=clock) as link:
            assert link.local_address is not None
            autopilot = Peer(link.local_address[1])
            try:
                await asyncio.sleep(0)  # the link's periodic check has run once, at open
                link.check_streams()
                assert not link.has_peer
                assert [s.requests for s in link.stats.streams] == [0, 0, 0]
                autopilot.send(autopilot.heartbeat())
                got = await heard_by(autopilot, lambda m: len(interval_requests(m)) >= 3)
                assert sorted(interval_requests(got)) == sorted(
                    (int(r.message), 1e6 / r.rate_hz) for r in PX4_STREAMS
                )
                assert link.has_peer and [s.requests for s in link.stats.streams] == [1, 1, 1]
            finally:
                autopilot.close()

    run(body())


def test_that_on_udpout_the_streams_are_asked_for_at_once() -> None:
    async def body() -> None:
        autopilot = Peer(0)
        try:
            port = autopilot.sock.getsockname()[1]
            async with MavlinkLink(f"udpout://127.0.0.1:{port}", streams=PX4_STREAMS, clock=Clock()) as link:
                assert link.has_peer
                got = await heard_by(autopilot, lambda m: len(interval_requests(m)) >= 3)
                assert {msg_id for msg_id, _ in interval_requests(got)} == {
                    int(r.message) for r in PX4_STREAMS
                }
        finally:
            autopilot.close()

    run(body())


def test_that_a_stream_at_50_hz_of_200_is_asked_for_again_a_bounded_number_of_times_and_one_at_190_is_not(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """PX4 keeps its default 50 Hz until asked; a lost or ignored request left it there for good."""
    clock = Clock(100.0)

    async def body() -> None:
        async with asked_for_streams(PX4_FAST, clock) as (link, autopilot):
            await arrive(link, autopilot, clock, imu_and_attitude(autopilot, 100.0, 102.6, 50.0, 190.0))
            link.check_streams()
            got = await heard_by(autopilot, lambda m: len(interval_requests(m)) >= 1)
            assert interval_requests(got) == [(mav2.MAVLINK_MSG_ID_HIGHRES_IMU, 5000.0)]
            imu, att = stream_of(link, "HIGHRES_IMU"), stream_of(link, "ATTITUDE_QUATERNION")
            assert (imu.requests, imu.slow_requests) == (2, 1)
            assert (att.requests, att.slow_requests) == (1, 0)
            assert 185.0 < att.rate_hz < 195.0 and 48.0 < imu.rate_hz < 52.0
            assert "HIGHRES_IMU at 50.0 Hz of the 200 Hz asked: asking again (1/5)" in caplog.text
            # it stays at 50 Hz: asked again once per window, SLOW_STREAM_REQUESTS_MAX times, then left
            t = 102.6
            for _ in range(2 * SLOW_STREAM_REQUESTS_MAX):
                await arrive(link, autopilot, clock, imu_and_attitude(autopilot, t, t + 2.1, 50.0, 190.0))
                t += 2.1
                link.check_streams()
            # loopback UDP: what check_streams sent is in the peer's socket when it returns
            later = interval_requests(autopilot.received())
            assert later == [(mav2.MAVLINK_MSG_ID_HIGHRES_IMU, 5000.0)] * (SLOW_STREAM_REQUESTS_MAX - 1)
            assert stream_of(link, "HIGHRES_IMU").slow_requests == SLOW_STREAM_REQUESTS_MAX
            assert stream_of(link, "ATTITUDE_QUATERNION").requests == 1
            assert caplog.text.count("HIGHRES_IMU stays at 50.0 Hz of the 200 Hz asked") == 1

    with caplog.at_level(logging.INFO, logger="companion.io.mavlink_link"):
        run(body())


def test_that_streams_at_their_rate_on_a_sitl_at_half_real_time_are_not_asked_for_again() -> None:
    """The rate is the autopilot's: asking a SITL that runs slow for its rate again changes nothing."""
    clock = Clock(100.0)

    async def body() -> None:
        async with asked_for_streams(PX4_FAST, clock) as (link, autopilot):
            half = imu_and_attitude(autopilot, 100.0, 102.6, 100.0, 25.0, speed=0.5)  # 200 and 50 Hz
            await arrive(link, autopilot, clock, half)
            link.check_streams()
            # loopback UDP: what check_streams sent is in the peer's socket when it returns
            assert interval_requests(autopilot.received()) == [
                (mav2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 5000.0)
            ]
            assert stream_of(link, "HIGHRES_IMU").slow_requests == 0
            assert stream_of(link, "ATTITUDE_QUATERNION").slow_requests == 1

    run(body())


def test_that_a_stream_the_autopilot_refuses_is_logged_once_and_never_asked_for_again(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """ArduCopter SITL refuses a message it has no ap_message for; asking every few seconds spams it."""
    clock = Clock(100.0)
    streams = (StreamRequest(StreamMessage.HIGHRES_IMU, 50.0), StreamRequest(StreamMessage.RAW_IMU, 200.0))

    async def body() -> None:
        async with asked_for_streams(streams, clock) as (link, autopilot):
            refusal = autopilot.mav.statustext_encode(
                mav2.MAV_SEVERITY_INFO, b"No ap_message for mavlink id (105)"
            )
            for _ in range(2):  # a second request crossing the first refusal is refused too
                failed = autopilot.mav.command_ack_encode(
                    mav2.MAV_CMD_SET_MESSAGE_INTERVAL, mav2.MAV_RESULT_FAILED, 0, 0, 1, 191
                )
                autopilot.send(autopilot.frame(failed))
                autopilot.send(autopilot.frame(refusal))
            await settle(link, lambda s: s.frames_accepted >= 5)
            assert stream_of(link, "HIGHRES_IMU").refused and not stream_of(link, "RAW_IMU").refused
            for _ in range(3):  # both silent for long: only RAW_IMU is asked for again
                clock.t_s += 10.0
                link.check_streams()
            # loopback UDP: what check_streams sent is in the peer's socket when it returns
            assert interval_requests(autopilot.received()) == [(mav2.MAVLINK_MSG_ID_RAW_IMU, 5000.0)] * 3
            assert stream_of(link, "HIGHRES_IMU").requests == 1

    with caplog.at_level(logging.INFO, logger="companion.io.mavlink_link"):
        run(body())
    refusals = [r for r in caplog.records if "cannot send HIGHRES_IMU" in r.getMessage()]
    assert len(refusals) == 1 and refusals[0].levelno == logging.WARNING
    assert "No ap_message for mavlink id (105)" in refusals[0].getMessage()
