"""Faults in ``companion-sitl serve``: on the frames it streams, the datagrams it sends and receives.

Serve runs as a separate process; what it does is judged where a companion would see it (the
frame stream's exposure stamps, RAW_IMU stamps in the datagrams, arrival times), each stamp put on
serve's fault clock with the report's ``t0_wall_s``. The last test flies the real daemon through a
camera dropout.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import yaml
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.io.frame_stream import FrameStreamClient, FrameStreamTimeoutError
from companion.measurements import Frame
from companion.record import EventRecord, read_log
from sitl.cli import main
from sitl.faults import FAULT_KINDS, Channel, LiveFaults, PacketLoss
from sitl.serving import stop_process
from tests.companion.test_daemon_e2e import free_port
from tests.readiness import BACKSTOP_S, Lines, wait_for_line

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "configs" / "scenarios"
RAW_IMU_RATE_HZ = 200.0


def write_scenario(tmp_path: Path) -> Path:
    """The flat floor, ArduPilot, hovering still at 1.5 m."""
    d = yaml.safe_load((SCENARIOS / "exp-flat-floor.yaml").read_text())
    d["initial"] = {"p_ned_m": [0.0, 0.0, -1.5]}
    d["autopilot"] = {"flavour": "ardupilot"}
    path = tmp_path / "floor.yaml"
    path.write_text(yaml.safe_dump(d))
    return path


@contextmanager
def serving(tmp_path: Path, *args: str) -> Iterator[tuple[subprocess.Popen[str], Path]]:
    """``companion-sitl serve`` of the flat floor with ``args``; yields once it has announced itself."""
    report = tmp_path / "serve.json"
    command = [sys.executable, "-u", "-m", "sitl.cli", "serve", str(write_scenario(tmp_path))]
    proc = subprocess.Popen(
        [*command, "--report", str(report), "--quiet", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "autopilot on udp" in line, line + proc.stderr.read() if proc.stderr else line
        yield proc, report
    finally:
        err = stop_process(proc)
        assert proc.returncode == 0, err


class MavClient:
    """A companion stand-in: a UDP socket serve sends to, which asks for streams and parses datagrams."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.serve_port = free_port(socket.SOCK_DGRAM)
        self.mav = mav2.MAVLink(None, srcSystem=1, srcComponent=191)
        self.dec = mav2.MAVLink(None)
        self.dec.robust_parsing = True
        self.datagrams: list[tuple[float, list[str], float | None]] = []  # arrival, types, RAW_IMU stamp

    @property
    def args(self) -> list[str]:
        return [
            "--companion",
            f"127.0.0.1:{self.sock.getsockname()[1]}",
            "--bind",
            f"127.0.0.1:{self.serve_port}",
        ]

    def request(self, msg_id: int, rate_hz: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL to the autopilot."""
        msg = self.mav.command_long_encode(1, 1, 511, 0, msg_id, 1e6 / rate_hz, 0, 0, 0, 0, 0)
        self.sock.sendto(bytes(msg.pack(self.mav)), ("127.0.0.1", self.serve_port))

    def poll(self) -> tuple[float, list[str], float | None] | None:
        """The next datagram (arrival time, message types, RAW_IMU stamp in sim seconds), or None."""
        try:
            data = self.sock.recv(65535)
        except TimeoutError:
            return None
        msgs = self.dec.parse_buffer(data) or []
        imu = [m.time_usec * 1e-6 for m in msgs if m.get_type() == "RAW_IMU"]
        # the autopilot booted at t = 0: RAW_IMU's time_usec is the sample's time on serve's clock
        entry = (time.monotonic(), [m.get_type() for m in msgs], imu[0] if imu else None)
        self.datagrams.append(entry)
        return entry

    def start_raw_imu(self, timeout_s: float = BACKSTOP_S) -> None:
        """Ask for RAW_IMU at 200 Hz until it comes."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.request(mav2.MAVLINK_MSG_ID_RAW_IMU, RAW_IMU_RATE_HZ)
            end = time.monotonic() + 0.3
            while time.monotonic() < end:
                got = self.poll()
                if got is not None and got[2] is not None:
                    return
        raise AssertionError("no RAW_IMU from serve")

    def drain(self, proc: subprocess.Popen[str]) -> None:
        """Receive until serve has exited and nothing more waits."""
        while proc.poll() is None or self.poll() is not None:
            self.poll()

    def stamps(self, low_s: float, high_s: float) -> list[float]:
        """RAW_IMU stamps in ``[low_s, high_s)``."""
        return [s for _, _, s in self.datagrams if s is not None and low_s <= s < high_s]

    def close(self) -> None:
        self.sock.close()


def report_of(path: Path) -> dict:
    return json.loads(path.read_text())


@pytest.mark.integration
def test_that_a_camera_dropout_leaves_a_gap_in_the_streamed_frames_and_only_there(tmp_path: Path) -> None:
    """1 s dropout at 1.5 s: no frame exposed in [1.5, 2.5] s, frames of both cameras on each side."""
    with serving(
        tmp_path, "--companion", "127.0.0.1:9", "--frames-port", "0", "--duration", "4",
        "--fault", "camera_dropout:start_s=1.5,duration_s=1.0",
    ) as (proc, report_path):  # fmt: skip
        port = int(wait_for_line(proc, r"camera frames .* on tcp 127\.0\.0\.1:(\d+)").group(1))
        t_announced = time.monotonic()  # after t = 0

        async def receive() -> list[Frame]:
            got: list[Frame] = []
            async with FrameStreamClient("127.0.0.1", port, read_timeout_s=3.0, max_silence_s=2.5) as client:
                try:
                    async for frame in client:
                        got.append(frame)
                        if frame.t_stamp_s - t_announced > 3.3:  # so sim time is later still
                            break
                except FrameStreamTimeoutError:
                    pass
            return got

        frames = asyncio.run(asyncio.wait_for(receive(), timeout=20.0))
    report = report_of(report_path)
    t0 = report["t0_wall_s"]
    for cam in (0, 1):
        stamps = sorted(f.t_stamp_s - t0 for f in frames if f.camera_id == cam)
        assert not [s for s in stamps if 1.5 <= s <= 2.5], stamps
        assert len([s for s in stamps if 1.0 <= s < 1.5]) >= 5, stamps  # 25 Hz: 12 or 13
        assert len([s for s in stamps if 2.5 < s <= 3.0]) >= 5, stamps
        gap = max(b - a for a, b in itertools.pairwise(stamps))
        assert 1.0 < gap < 1.2, gap  # 1.48 s → 2.52 s: the 25 frames of 1.52 … 2.48 s missing
    (fault,) = report["faults"]
    assert fault["kind"] == "camera_dropout" and fault["source"] == "command line"
    assert fault["window_s"] == [1.5, 2.5] and fault["window_wall_s"] == pytest.approx([t0 + 1.5, t0 + 2.5])
    assert fault["effect"] == {"frames_dropped": 50} and report["frames_dropped"] == 50  # 2 × 25


@pytest.mark.integration
def test_that_half_the_datagrams_are_lost_under_50_percent_packet_loss(tmp_path: Path) -> None:
    """RAW_IMU datagrams at 200 Hz: inside the 2 s window about half arrive (binomial, ±5 sd)."""
    client = MavClient()
    try:
        with serving(
            tmp_path,
            *client.args,
            "--duration",
            "5",
            "--fault",
            "packet_loss:rate=0.5,start_s=2,duration_s=2",
        ) as (proc, report_path):
            client.start_raw_imu()
            client.drain(proc)
    finally:
        client.close()
    first = min(s for _, _, s in client.datagrams if s is not None)
    before = client.stamps(first + 0.1, 1.95)
    after = client.stamps(4.05, 4.95)
    outside_s = (1.95 - first - 0.1) + 0.9
    rate_hz = (len(before) + len(after)) / outside_s
    assert abs(rate_hz - RAW_IMU_RATE_HZ) < 0.05 * RAW_IMU_RATE_HZ, rate_hz  # nothing lost outside
    sent = rate_hz * 1.9
    arrived = len(client.stamps(2.05, 3.95))
    sd = math.sqrt(sent * 0.25)
    assert abs(arrived - sent / 2) < 5 * sd, (arrived, sent)
    (fault,) = report_of(report_path)["faults"]
    lost_imu = fault["effect"]["datagrams_lost"]["imu"]
    assert abs(lost_imu - 200) < 5 * math.sqrt(400 * 0.25), fault["effect"]  # of the 400 in the window


@pytest.mark.integration
def test_that_nothing_crosses_the_link_either_way_during_a_link_loss(tmp_path: Path) -> None:
    """1.5 s link loss at 2 s: no datagram arrives, and a request sent meanwhile never reaches serve."""
    client = MavClient()
    asked_in_window: float | None = None
    asked_after: float | None = None
    try:
        with serving(
            tmp_path, *client.args, "--duration", "5.5", "--fault", "link_loss:start_s=2,duration_s=1.5"
        ) as (proc, report_path):
            client.start_raw_imu()
            last_stamp, last_arrival = 0.0, time.monotonic()
            while proc.poll() is None:
                got = client.poll()
                now = time.monotonic()
                if got is not None:
                    last_arrival = now
                    last_stamp = got[2] if got[2] is not None else last_stamp
                    if asked_in_window is not None and asked_after is None and last_stamp > 3.8:
                        client.request(mav2.MAVLINK_MSG_ID_ATTITUDE, 50.0)  # the same, after the window
                        asked_after = now
                elif asked_in_window is None and last_stamp > 1.9 and now - last_arrival > 0.2:
                    client.request(mav2.MAVLINK_MSG_ID_ATTITUDE, 50.0)  # into the dead link
                    asked_in_window = now
    finally:
        client.close()
    assert asked_in_window is not None and asked_after is not None
    assert not client.stamps(2.0, 3.49), client.stamps(1.9, 3.6)
    assert client.stamps(1.5, 2.0) and client.stamps(3.5, 4.0)
    arrivals = [a for a, _, _ in client.datagrams]
    assert max(b - a for a, b in itertools.pairwise(arrivals)) > 1.4  # silence, wall clock
    attitude = [a for a, types, _ in client.datagrams if "ATTITUDE" in types]
    assert attitude and min(attitude) > asked_after, "the request sent during the link loss got through"
    (fault,) = report_of(report_path)["faults"]
    assert fault["effect"]["datagrams_lost"]["uplink"] == 1  # the one request
    assert abs(fault["effect"]["datagrams_lost"]["imu"] - 300) <= 2  # 200 Hz for 1.5 s


def test_that_a_live_link_fault_loses_only_its_channels_datagrams() -> None:
    """Loss on ``imu`` only: RAW_IMU datagrams go, the HEARTBEAT of the same round stays."""
    enc = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    heartbeat = bytes(enc.heartbeat_encode(2, 3, 0, 0, 4).pack(enc))
    raw_imu = bytes(enc.raw_imu_encode(1000, *([0] * 9)).pack(enc))
    loss = PacketLoss(start_s=1.0, duration_s=1.0, rate=1.0, channels=(Channel.IMU,))
    live = LiveFaults([loss], seed=0)
    assert live.downlink([heartbeat, raw_imu], 1.5, lambda frames: [b"".join(frames)]) == [heartbeat]
    assert live.downlink([heartbeat, raw_imu], 2.5, lambda frames: [b"".join(frames)]) == [heartbeat, raw_imu]
    assert live.uplink(b"x", 1.5) == [b"x"]
    assert live.report()[0]["effect"] == {"datagrams_lost": {"imu": 1}}


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--fault", "packet_loss:rate=1.5"], "--fault packet_loss:rate=1.5: rate: "),
        (["--fault", "camera_dropout:duration=1"], "--fault camera_dropout:duration=1: duration: "),
        (["--fault", "camera_dropout:duration_s=-1"], "duration_s: Input should be greater than 0"),
        (
            ["--fault", "cam_dropout:start_s=1"],
            "kind: unknown fault kind 'cam_dropout' (kinds: camera_dropout",
        ),
        (["--fault", "link_loss:start_s"], "expected key=value, got 'start_s'"),
        (["--fault", "latency_spike:sensors=[cam]"], "sensors[0]: Input should be 'camera', 'imu' or 'baro'"),
    ],
)
def test_that_a_bad_fault_on_the_command_line_is_one_clear_error_naming_the_field(
    args: list[str], says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["serve", str(SCENARIOS / "exp-flat-floor.yaml"), *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("companion-sitl: error: ") and says in err and err.count("\n") == 1, err


def test_that_a_bad_fault_file_names_the_file_and_the_entry(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    faults = tmp_path / "faults.yaml"
    faults.write_text("- {kind: camera_dropout, start_s: 3}\n- {kind: packet_loss, rate: 2}\n")
    assert main(["serve", str(SCENARIOS / "exp-flat-floor.yaml"), "--faults", str(faults)]) == 2
    err = capsys.readouterr().err
    assert f"{faults}: [1].rate: Input should be less than or equal to 1" in err and err.count("\n") == 1


def test_that_serve_help_lists_every_fault_kind(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["serve", "--help"])
    out = capsys.readouterr().out
    assert exit_.value.code == 0
    assert all(re.search(rf"^  {kind} ", out, re.MULTILINE) for kind in FAULT_KINDS), out
    assert "--fault KIND:KEY=VALUE,..." in out and "--faults FILE.yaml" in out


# the dropout is on serve's clock, which starts before the daemon does: by then the daemon has
# started, connected, rested 2 s and engaged, on a busy machine too (its start-up takes longest)
DROPOUT_START_S = 15.0


@pytest.mark.integration
@pytest.mark.xdist_group("real_time_flights")  # a daemon flight: see tests/conftest.py
def test_that_the_daemon_holds_through_a_served_camera_dropout_and_flies_on(tmp_path: Path) -> None:
    """ArduPilot, ``at_start``: the guard holds on stale_camera, clears after, and never hands back."""
    udp, tcp = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    cfg = yaml.safe_load((ROOT / "configs" / "sitl-ardupilot.yaml").read_text())
    for cam in cfg["cameras"]:
        cam["source"] = f"sitl://127.0.0.1:{tcp}"
    cfg["autopilot"]["url"] = f"udpout://127.0.0.1:{udp}"
    cfg["engage"] = {"trigger": "at_start", "rest_s": 2.0}
    config, flight_log = tmp_path / "companion.yaml", tmp_path / "flight.mcap"
    config.write_text(yaml.safe_dump(cfg))
    with serving(
        tmp_path, "--bind", f"127.0.0.1:{udp}", "--frames-port", str(tcp), "--companion", "127.0.0.1:9",
        "--fault", f"camera_dropout:start_s={DROPOUT_START_S},duration_s=1",
    ) as (_, report_path):  # fmt: skip
        daemon = subprocess.Popen(
            [sys.executable, "-m", "companion.cli", "run", "--config", str(config), "--log", str(flight_log)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
        )
        lines = Lines(daemon)
        try:
            stale = lines.wait_for("on stale_camera")
            lines.wait_for("guard_cleared", since=stale)
            time.sleep(1.5)  # flying on
            t_stop = time.monotonic()
            daemon.send_signal(signal.SIGTERM)
            daemon.wait(timeout=20.0)
        finally:
            if daemon.poll() is None:
                daemon.kill()
        err = lines.text()
    assert daemon.returncode == 0 and "Traceback" not in err, err[-3000:]
    report = report_of(report_path)
    t0 = report["t0_wall_s"]
    events: list[tuple[float, str, str]] = []
    setpoints: list[float] = []
    for record in read_log(flight_log):
        if record.topic == "/setpoint":
            setpoints.append(record.log_time_ns * 1e-9 - t0)
        elif isinstance(record.value, EventRecord):
            events.append((record.log_time_ns * 1e-9 - t0, record.value.kind, record.value.message))
    engaged = min(t for t, kind, _ in events if kind == "engaged")
    assert engaged < DROPOUT_START_S, events  # engaged before the dropout, else nothing is tested
    t_stale = min(t for t, kind, message in events if kind == "guard" and "stale_camera" in message)
    # the last frame before the dropout arrives at its start (exposed 40 ms earlier): stale 0.3 s later
    assert DROPOUT_START_S + 0.25 < t_stale < DROPOUT_START_S + 0.6, events
    t_cleared = min(t for t, kind, _ in events if kind == "guard_cleared" and t > t_stale)
    assert t_cleared < DROPOUT_START_S + 2.0, events  # frames again at the end, flow soon after
    assert not [e for e in events if e[1] in ("released", "disengaged") and e[0] < t_stop - t0], events
    held = [t for t in setpoints if t_stale <= t < t_cleared]
    assert len(held) >= 20 * (t_cleared - t_stale), "no hold setpoints while the camera was stale"
    assert len([t for t in setpoints if t_cleared < t < t_cleared + 1.0]) >= 25  # flying on
    modes = [(e["mode"], e["t_s"] - t0) for e in report["events"] if e.get("kind") == "mode_change"]
    # the SITL stamps its events on its own clock, stepped in real time: up to a few tens of ms
    # behind this process's (a hand-back 2 ms after the SIGTERM showed 17 ms before it)
    assert modes[0][0] == "GUIDED_NOGPS" and all(t > t_stop - t0 - 0.1 for m, t in modes[1:]), modes
    assert not [e for e in report["events"] if e.get("kind") == "failsafe"], report["events"]
    assert not report["collided"]
    assert report["faults"][0]["effect"] == {"frames_dropped": 50}
