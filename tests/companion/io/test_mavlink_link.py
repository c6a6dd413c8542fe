"""The MAVLink link: URLs, filtering, signing, hostile bytes in process; streams, TIMESYNC on the SITL."""

from __future__ import annotations

import asyncio
import socket
import statistics
import subprocess
import sys
import time
from collections.abc import Coroutine
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.errors import ConfigError
from companion.io.mavlink_link import (
    AttitudeSample,
    MavlinkLink,
    TransportKind,
    parse_link_url,
)
from companion.measurements import BaroSample, ImuSample
from sitl.ardupilot import ArduPilotCopter, CopterMode
from sitl.udp_transport import UdpEndpoint
from tests.sitl.mavlink_clients import RealTimeDriver

T = TypeVar("T")
ROOT = Path(__file__).resolve().parents[3]
SCENARIO = ROOT / "configs" / "scenarios" / "exp-flat-floor.yaml"
KEY = bytes(range(32))


def run(coro: Coroutine[Any, Any, T], timeout_s: float = 60.0) -> T:
    """Run a test coroutine under a hard timeout."""

    async def bounded() -> T:
        return await asyncio.wait_for(coro, timeout_s)

    return asyncio.run(bounded())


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


def test_that_the_link_heartbeats_as_an_onboard_controller_and_filters_other_systems() -> None:
    async def body() -> None:
        async with MavlinkLink("udpin://127.0.0.1:0", source_component=191) as link:
            assert link.local_address is not None
            autopilot, spoofer = Peer(link.local_address[1]), Peer(link.local_address[1], system=42)
            try:
                autopilot.send(autopilot.heartbeat())
                spoofer.send(spoofer.heartbeat())
                spoofer.send(spoofer.frame(spoofer.mav.timesync_encode(5, 6)))
                hb = await link.wait_for(lambda m: m.get_type() == "HEARTBEAT", 2.0)
                assert hb.get_srcSystem() == 1
                await settle(link, lambda s: s.frames_foreign == 2)
                await asyncio.sleep(1.2)  # a second heartbeat of ours
                ours = [m for m in autopilot.received() if m.get_type() == "HEARTBEAT"]
                assert ours, "the link sent no heartbeat"
                assert all(m.type == mav2.MAV_TYPE_ONBOARD_CONTROLLER for m in ours)
                assert {(m.get_srcSystem(), m.get_srcComponent()) for m in ours} == {(1, 191)}
                assert all(m._header.mlen > 0 and m.get_msgbuf()[0] == 0xFD for m in ours)  # MAVLink 2
                assert link.stats.frames_accepted == 1
                assert link.last_heartbeat is hb
            finally:
                autopilot.close()
                spoofer.close()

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
                await link.wait_for(lambda m: m.get_type() == "HEARTBEAT", 15.0, "SITL heartbeat")
                await asyncio.sleep(1.5)  # streams requested and running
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
        assert stats.frames_foreign >= 30 and stats.frames_malformed > 0
        assert all(o is not None for o in offsets)
        spread_ms = (max(offsets) - min(offsets)) * 1e3  # type: ignore[type-var, operator]
        print(
            f"TIMESYNC on the SITL: offset spread {spread_ms:.3f} ms over 3 s, last rtt "
            f"{(stats.timesync.last_rtt_ns or 0) / 1e6:.2f} ms"
        )
        assert spread_ms < 2.0
        assert stats.timesync.accepted >= 40

    run(body(), timeout_s=60.0)
