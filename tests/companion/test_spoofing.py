"""With MAVLink signing, a second sender spoofing the autopilot or the GCS changes nothing; without, it does.

The spoofer talks straight to the companion's UDP port, as anyone on the link can: HEARTBEATs with
the autopilot's ids claiming ALT_HOLD (the pilot took control) or a disarmed vehicle, an
upside-down ATTITUDE_QUATERNION and nonsense RAW_IMU and ATTITUDE, the GCS's disengage command
(MAV_CMD_NAV_GUIDED_ENABLE, param1 0), a frame signed with another key; and it sends the disengage
command through the autopilot too, as a GCS's reaches the companion. First at the link and the
ArduPilot adapter against an emulated ArduCopter in this process, then the real daemon
(``companion run``) against ``companion-sitl serve`` over loopback. Each time the same spoof
without signing is shown to work, so that the test can fail. The signed flight also checks that
the key, raw or in hex, appears nowhere in the daemon's output, its flight log or its STATUSTEXTs.
"""

from __future__ import annotations

import asyncio
import json
import math
import socket
import time
from collections.abc import Iterator
from contextlib import closing, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.control.setpoint import AttitudeSetpoint
from companion.geometry import euler_to_quat, quat_to_rotation
from companion.io.ardupilot import ArduPilotAdapter
from companion.io.mavlink_link import AttitudeSample, MavlinkLink, RejectionReport
from companion.io.signing import write_key_file
from companion.measurements import ImuSample
from companion.record import AttitudeRecord, ConfigRecord, EventRecord, read_log
from sitl.ardupilot import ArduPilotCopter, CopterMode
from sitl.interfaces import DemandKind
from sitl.serving import start_serve, stop_process
from sitl.udp_transport import UdpEndpoint
from tests.companion.io.test_mavlink_link import run
from tests.companion.test_daemon_e2e import daemon_command, free_port, running_daemon, scenario_dict
from tests.readiness import BACKSTOP_S, Lines
from tests.sitl.mavlink_clients import RealTimeDriver

pytestmark = pytest.mark.integration
DAEMON_FLIGHT = pytest.mark.xdist_group("real_time_flights")  # see tests/conftest.py

ROOT = Path(__file__).resolve().parents[2]
KEY = bytes.fromhex("5f0c1d7e9a3b2c4d6e8f0a1b2c3d4e5f60718293a4b5c6d7e8f9012345678abc")
OTHER_KEY = bytes(range(100, 132))
ALT_HOLD, GUIDED_NOGPS = 2, 20
ARMED = mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav2.MAV_MODE_FLAG_SAFETY_ARMED
UPSIDE_DOWN = euler_to_quat(math.pi, 0.0, 0.0)
LEVEL_SP = AttitudeSetpoint(euler_to_quat(0.0, 0.0, 0.3), 0.365, False, False)


def tilt_deg(q: Any) -> float:
    """The angle between the body's down axis and the vertical."""
    return math.degrees(math.acos(float(np.clip(quat_to_rotation(np.asarray(q))[2, 2], -1.0, 1.0))))


class Spoofer:
    """A second sender on the link: unsigned frames (or signed with a key it guessed) with any ids."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.autopilot = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.gcs = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.forger = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
        s = self.forger.signing
        s.secret_key, s.sign_outgoing = OTHER_KEY, True
        s.timestamp = int((time.time() - 1420070400) * 100_000) + 10**9  # far ahead: a replay-window attack
        self.dec = mav2.MAVLink(None)  # reads what the companion sends it (signed frames included)
        self.dec.robust_parsing = True
        self.heard: list[Any] = []
        self.sent = 0

    def burst(self, k: int) -> list[bytes]:
        """One round of the spoof (``k`` counts rounds: the stamps move on)."""
        ap, gcs = self.autopilot, self.gcs
        boot_ms = 10_000_000 + 50 * k  # far ahead of the autopilot's clock: never "stale"
        quad, apm = mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_ARDUPILOTMEGA
        msgs = [
            (ap, ap.heartbeat_encode(quad, apm, ARMED, ALT_HOLD, 4)),  # the pilot took control
            (ap, ap.heartbeat_encode(quad, apm, 1, GUIDED_NOGPS, 3)),  # disarmed
            (ap, ap.attitude_quaternion_encode(boot_ms, *UPSIDE_DOWN, 9.0, -9.0, 9.0, [0.0] * 4)),
            (ap, ap.attitude_encode(boot_ms, 3.0, -1.5, 2.0, 50.0, -50.0, 50.0)),
            (ap, ap.raw_imu_encode(boot_ms * 1000, 32000, -32000, 32000, 32000, -32000, 32000, 0, 0, 0)),
            (gcs, gcs.command_long_encode(1, 191, mav2.MAV_CMD_NAV_GUIDED_ENABLE, 0, 0, 0, 0, 0, 0, 0, 0)),
            (self.forger, self.forger.heartbeat_encode(2, 3, ARMED, ALT_HOLD, 4)),
        ]
        out = []
        for enc, msg in msgs:
            out.append(bytes(msg.pack(enc)))
            enc.seq = (enc.seq + 1) % 256
        return out

    def send(self, port: int, frames: list[bytes]) -> None:
        """One datagram per frame to ``127.0.0.1:port``."""
        for frame in frames:
            self.sock.sendto(frame, ("127.0.0.1", port))
            self.sent += 1

    def disengage_via_autopilot(self) -> bytes:
        """The GCS's disengage command, to be routed by the autopilot to the companion."""
        msg = self.gcs.command_long_encode(1, 191, mav2.MAV_CMD_NAV_GUIDED_ENABLE, 0, 0, 0, 0, 0, 0, 0, 0)
        frame = bytes(msg.pack(self.gcs))
        self.gcs.seq = (self.gcs.seq + 1) % 256
        return frame

    def listen(self) -> None:
        """Read what the companion sent this sender (it answers every peer on its port)."""
        while True:
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                return
            self.heard += [m for m in self.dec.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]

    def close(self) -> None:
        """Release the socket."""
        self.sock.close()


# --------------------------------------------------------------------------- the link and the adapter


@pytest.mark.parametrize("signing", [True, False], ids=["signed", "unsigned-contrast"])
def test_that_the_adapter_keeps_control_and_sees_no_spoofed_data_only_when_signing(signing: bool) -> None:
    ap = ArduPilotCopter(boot_t_s=0.0, mode=CopterMode.ALT_HOLD, armed=True, params={"GUID_OPTIONS": 8})
    if signing:
        ap.enable_signing(KEY)
    samples: list[Any] = []
    commands: list[Any] = []
    reports: list[RejectionReport] = []

    async def body() -> None:
        async with MavlinkLink("udpin://127.0.0.1:0", signing_key=KEY if signing else None) as link:
            assert link.local_address is not None
            port = link.local_address[1]
            driver = RealTimeDriver(ap, UdpEndpoint(remote=link.local_address))
            spoofer = Spoofer()
            try:
                link.on_sample(samples.append)
                link.on_command(commands.append)
                link.on_rejection(reports.append)
                adapter = ArduPilotAdapter(link)
                await adapter.connect(timeout_s=BACKSTOP_S)
                await adapter.engage(LEVEL_SP, timeout_s=2.0)
                await asyncio.sleep(0.5)
                samples.clear()
                for k in range(75):  # 1.5 s of spoofing while the setpoints stream at 50 Hz
                    spoofer.send(port, spoofer.burst(k))
                    await adapter.send_setpoint(LEVEL_SP)
                    await asyncio.sleep(0.02)
                state = adapter.state()
                if signing:
                    assert state.engaged and state.mode == "GUIDED_NOGPS" and state.armed, state
                    assert not commands
                    assert samples and all(
                        tilt_deg(s.q_body_to_ned) < 1.0 for s in samples if isinstance(s, AttitudeSample)
                    )
                    imu = [s for s in samples if isinstance(s, ImuSample)]
                    assert imu and all(abs(s.accel_frd_m_s2[2] + 9.81) < 0.1 for s in imu)
                    stats = link.stats
                    assert stats.frames_bad_signature == spoofer.sent and stats.frames_accepted > 0
                    reasons = {(r.reason.value, sender) for r in reports for sender in r.senders}
                    assert {("unsigned", (1, 1)), ("bad_signature", (1, 1))} <= reasons  # the first at once
                    assert ap.mode is CopterMode.GUIDED_NOGPS
                    assert driver.demand().kind is DemandKind.ATTITUDE_THROTTLE  # the setpoints still obeyed
                else:  # the contrast: the same spoof takes control away and feeds the estimator garbage
                    said = adapter.disengage_reason  # a spoofed ALT_HOLD or disarmed HEARTBEAT
                    assert not state.engaged and ("ALT_HOLD" in said or "disarmed" in said), (state, said)
                    assert commands and commands[0].param1 == 0.0
                    assert any(
                        tilt_deg(s.q_body_to_ned) > 170.0 for s in samples if isinstance(s, AttitudeSample)
                    )
                    assert not reports and link.stats.frames_bad_signature == 0
                await adapter.close()
            finally:
                spoofer.close()
                driver.stop()

    run(body())


# --------------------------------------------------------------------------- the daemon over UDP


@dataclass(frozen=True)
class Served:
    """A running ``companion-sitl serve`` and the files of one daemon flight."""

    config: Path
    report: Path
    log: Path
    daemon_port: int
    sitl_port: int
    key: Path | None


@contextmanager
def served(tmp_path: Path, signing: bool) -> Iterator[Served]:
    """The ramp scenario served in real time (ArduPilot), and a daemon config listening on a known port."""
    daemon_port = free_port(socket.SOCK_DGRAM)
    key = tmp_path / "mavlink.key" if signing else None
    if key is not None:
        write_key_file(key, KEY)
    scenario = tmp_path / "ramp.yaml"
    scenario.write_text(yaml.safe_dump(scenario_dict("ardupilot")))
    report = tmp_path / "sitl.json"
    options = ["--frames-port", "0", "--companion", f"127.0.0.1:{daemon_port}", "--report", str(report)]
    if key is not None:
        options += ["--signing-key-file", str(key)]
    sitl = start_serve(scenario, *options, frames=True, cwd=ROOT)
    try:
        cfg = yaml.safe_load((ROOT / "configs" / "sitl-ardupilot.yaml").read_text())
        for cam in cfg["cameras"]:
            cam["source"] = f"sitl://127.0.0.1:{sitl.frames_port}"
        cfg["autopilot"]["url"] = f"udpin://127.0.0.1:{daemon_port}"  # the spoofer needs its address
        if key is not None:
            cfg["autopilot"]["signing_key_file"] = str(key)
        cfg["engage"] = {"trigger": "at_start", "rest_s": 1.0}
        rig = Served(
            tmp_path / "companion.yaml", report, tmp_path / "flight.mcap", daemon_port, sitl.udp_port, key
        )
        rig.config.write_text(yaml.safe_dump(cfg))
        yield rig
    finally:
        err = stop_process(sitl.proc)
        assert sitl.proc.returncode == 0, err


def spoof_for(rig: Served, spoofer: Spoofer, duration_s: float, lines: Lines | None = None) -> None:
    """Spoof at 20 Hz for ``duration_s`` (straight to the daemon, and through the autopilot)."""
    end, k = time.monotonic() + duration_s, 0
    while time.monotonic() < end:
        spoofer.send(rig.daemon_port, spoofer.burst(k))
        spoofer.send(rig.sitl_port, [spoofer.disengage_via_autopilot()])
        spoofer.listen()
        k += 1
        time.sleep(0.05)


@DAEMON_FLIGHT
def test_that_with_signing_a_spoofer_cannot_change_what_the_daemon_does_and_no_secret_is_logged(
    tmp_path: Path,
) -> None:
    with closing(Spoofer()) as spoofer, served(tmp_path, signing=True) as rig:
        with running_daemon(daemon_command(rig.config, rig.log), cwd=ROOT) as (daemon, lines):
            lines.wait_for("engaged: at start")
            time.sleep(3.0)  # past the adapter's 2.5 s trust in its own mode request
            t_spoof = time.monotonic()
            spoof_for(rig, spoofer, 3.0)
            time.sleep(0.5)
            t_end = time.monotonic()
            spoofer.listen()
        err = lines.text()
    assert daemon.returncode == 0 and "Traceback" not in err, err[-3000:]
    ended = [line for line in err.splitlines() if "disengaged:" in line]
    assert len(ended) == 1 and "disengaged: stopped" in ended[0], err[-3000:]  # by SIGTERM only
    assert "released: control handed back" in err, err[-3000:]
    report = json.loads(rig.report.read_text())
    modes = [e["mode"] for e in report["events"] if e.get("kind") == "mode_change"]
    assert modes == ["GUIDED_NOGPS", "ALT_HOLD"], modes  # the daemon's engagement and its hand-back
    assert report["link"]["signing"] and report["link"]["frames_bad_signature"] > 0  # the routed spoof
    assert not report["collided"]

    setpoints, events, attitude, configs = [], [], [], []
    for record in read_log(rig.log):
        t_s = record.log_time_ns * 1e-9
        if isinstance(record.value, AttitudeSetpoint):
            setpoints.append((t_s, record.value))
        elif isinstance(record.value, EventRecord):
            events.append(record.value)
        elif isinstance(record.value, AttitudeRecord):
            attitude.append(record.value)
        elif isinstance(record.value, ConfigRecord):
            configs.append(record.value.text)
    tilt_max_deg = yaml.safe_load(rig.config.read_text())["vehicle"]["tilt_max_deg"]
    during = [sp for t, sp in setpoints if t_spoof <= t <= t_end]
    assert len(during) >= 30 * (t_end - t_spoof), len(during)  # the stream never stopped
    times = [t for t, _ in setpoints if t_spoof <= t <= t_end]
    assert max(np.diff(times)) < 0.5  # never a gap the autopilot would notice (GUID_TIMEOUT 3 s)
    for sp in during:
        assert np.all(np.isfinite(sp.q_body_to_ned)) and 0.0 < sp.thrust_norm < 1.0
        assert tilt_deg(sp.q_body_to_ned) <= tilt_max_deg + 0.1
    before = [tilt_deg(sp.q_body_to_ned) for t, sp in setpoints if t < t_spoof]
    assert max(tilt_deg(sp.q_body_to_ned) for sp in during) <= max(before) + 5.0  # flying as before
    assert attitude and max(tilt_deg(a.q_body_to_ned) for a in attitude) < 30.0  # no spoofed attitude
    rejected = [e.message for e in events if e.kind == "link_rejected"]
    print("\n".join(rejected))
    assert any("from 1/1" in m and "unsigned" in m for m in rejected), rejected
    assert any("255/190" in m for m in rejected) and any("bad or replayed signature" in m for m in rejected)
    assert len(rejected) <= 3 * (2 + (t_end - t_spoof) / 5.0)  # rate-limited: a report per reason per 5 s
    assert "link_rejected" in err  # the journal has them too

    # no secret anywhere: the daemon's stderr (the journal), the raw log file, its STATUSTEXTs
    statustexts = [m.text for m in spoofer.heard if m.get_type() == "STATUSTEXT"]
    assert any("link_rejected" in t for t in statustexts), statustexts[:5]
    secrets = (KEY, KEY.hex().encode(), KEY.hex().upper().encode())
    blob = rig.log.read_bytes()
    for secret in secrets:
        assert secret not in blob
        assert secret.decode("latin-1") not in err
        assert all(secret.decode("latin-1") not in t for t in statustexts)
    assert rig.key is not None
    assert configs and all(str(rig.key) in c and KEY.hex() not in c for c in configs)  # the path only


@DAEMON_FLIGHT
def test_that_without_signing_the_same_spoof_takes_control_away(tmp_path: Path) -> None:
    """The contrast: what the signed flight shrugs off disengages an unsigned one within seconds."""
    with closing(Spoofer()) as spoofer, served(tmp_path, signing=False) as rig:
        with running_daemon(daemon_command(rig.config, rig.log), cwd=ROOT) as (daemon, lines):
            lines.wait_for("engaged: at start")
            time.sleep(3.0)
            t_spoof = time.monotonic()
            spoof_for(rig, spoofer, 1.0)
            t_disengaged = lines.when("disengaged", 5.0)
            daemon.wait(timeout=20.0)  # at_start: the daemon exits when control ends
        err = lines.text()
    (said,) = [line for line in err.splitlines() if "disengaged:" in line]
    print(f"within {t_disengaged - t_spoof:.2f} s of the spoof's start: {said}")
    assert "Traceback" not in err and "link_rejected" not in err, err[-3000:]
    assert "mode_taken" in said or "trigger_off" in said, said  # a spoofed HEARTBEAT or command
    report = json.loads(rig.report.read_text())
    assert not report["link"]["signing"] and report["link"]["frames_bad_signature"] == 0
