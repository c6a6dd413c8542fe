"""``companion-sitl serve`` as a separate process, flown by an independent pymavlink client."""

from __future__ import annotations

import itertools
import json
import math
import subprocess
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from companion.geometry import euler_to_quat
from sitl.serving import start_serve, stop_process
from tests.readiness import BACKSTOP_S
from tests.sitl.mavlink_clients import wait_ack, wait_for

pytestmark = pytest.mark.integration

SCENARIOS = Path(__file__).resolve().parents[2] / "configs" / "scenarios"
GUIDED_NOGPS = 20
PX4_OFFBOARD = 6
GUID_TIMEOUT_S = 3.0  # the emulated ArduCopter's default


def serve_flavour(tmp_path: Path, flavour: str) -> tuple[subprocess.Popen[str], object, Path]:
    """Serve the flat floor hovering with ``flavour``'s autopilot, to a pymavlink client; its heartbeat.

    Serve runs until ``finish`` stops it (SIGINT), not for a ``--duration`` on its own clock: that
    clock starts when serve listens, and a busy machine can spend it before the test has engaged.
    """
    scenario = tmp_path / "hover.yaml"
    scenario.write_text(
        (SCENARIOS / "exp-flat-floor.yaml").read_text() + f"autopilot: {{flavour: {flavour}}}\n"
    )
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=1, source_component=191)
    port = conn.port.getsockname()[1]
    report = tmp_path / "report.json"
    options = ("--companion", f"127.0.0.1:{port}", "--report", str(report))
    proc = start_serve(scenario, *options).proc
    assert conn.wait_heartbeat(timeout=BACKSTOP_S) is not None, "no heartbeat from the SITL"
    return proc, conn, report


def finish(proc: subprocess.Popen[str]) -> None:
    """Stop serve as Ctrl-C does (it writes its report) and check that it exited 0."""
    err = stop_process(proc)
    assert proc.returncode == 0, err


def stream_level_setpoints(conn, throttle: float, seconds: float, yaw_rad: float = 0.0) -> None:
    q = euler_to_quat(0.0, 0.0, yaw_rad)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        conn.mav.set_attitude_target_send(0, 1, 1, 0b111, list(q), 0.0, 0.0, 0.0, throttle)
        conn.recv_match(blocking=True, timeout=0.05)  # keep draining the autopilot's stream


def drain(conn, seconds: float) -> None:
    """Read (and drop) what the autopilot sends for ``seconds``, so that its stream does not queue."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        conn.recv_match(blocking=True, timeout=0.05)


def test_that_ardupilot_guided_nogps_holds_then_falls_back_after_guid_timeout(tmp_path: Path) -> None:
    proc, conn, report_path = serve_flavour(tmp_path, "ardupilot")
    try:
        conn.mav.param_set_send(1, 1, b"GUID_OPTIONS", 8.0, mavutil.mavlink.MAV_PARAM_TYPE_INT32)
        conn.mav.command_long_send(1, 1, 176, 0, 1, GUIDED_NOGPS, 0, 0, 0, 0, 0)
        assert wait_ack(conn, 176, timeout_s=3.0) == 0
        stream_level_setpoints(conn, throttle=0.365, seconds=3.0)  # the true hover throttle
        # GUID_TIMEOUT (3 s) without a target: ArduCopter levels and holds, which only its log says
        drain(conn, seconds=GUID_TIMEOUT_S + 2.0)
    finally:
        conn.close()
    finish(proc)
    report = json.loads(report_path.read_text())
    assert not report["collided"]
    assert abs(-report["final_p_ned_m"][2] - 1.0) < 0.3  # held its height (started at 1 m)
    kinds = [(e.get("kind"), e.get("mode")) for e in report["events"]]
    assert ("mode_change", "GUIDED_NOGPS") in kinds
    failsafes = [e for e in report["events"] if e.get("kind") == "failsafe"]
    assert failsafes, report["events"]


def test_that_px4_offboard_is_taken_and_lost_after_com_of_loss_t(tmp_path: Path) -> None:
    proc, conn, report_path = serve_flavour(tmp_path, "px4")
    try:
        stream_level_setpoints(conn, throttle=0.5, seconds=1.3)  # PX4 wants > 2 Hz for 1 s first
        conn.mav.command_long_send(1, 1, 176, 0, 1, PX4_OFFBOARD, 0, 0, 0, 0, 0)
        result = wait_ack(conn, 176, timeout_s=3.0)
        stream_level_setpoints(conn, throttle=0.5, seconds=2.0)
        # COM_OF_LOSS_T (1 s) without a setpoint: PX4's HEARTBEAT says CRITICAL while in the failsafe
        critical = wait_for(
            conn,
            lambda m: m.get_type() == "HEARTBEAT" and m.system_status == mavutil.mavlink.MAV_STATE_CRITICAL,
            BACKSTOP_S,
        )
        assert critical is not None
    finally:
        conn.close()
    finish(proc)
    assert result == 0
    report = json.loads(report_path.read_text())
    assert not report["collided"]
    assert abs(-report["final_p_ned_m"][2] - 1.0) < 0.5
    modes = [e.get("mode") for e in report["events"] if e.get("kind") == "mode_change"]
    assert "OFFBOARD" in modes
    assert any(e.get("kind") == "failsafe" for e in report["events"])
    assert math.isfinite(report["min_clearance_m"])


def test_that_serve_streams_both_cameras_at_rate_with_their_latency(tmp_path: Path) -> None:
    """Frames of the down and forward cameras, 25 Hz each, stamped at exposure on CLOCK_MONOTONIC."""
    import asyncio

    from companion.io.frame_stream import FrameStreamClient

    scenario = tmp_path / "cams.yaml"
    scenario.write_text((SCENARIOS / "exp-flat-floor.yaml").read_text())
    serving = start_serve(scenario, "--companion", "127.0.0.1:9", "--frames-port", "0", frames=True)
    proc, port = serving.proc, serving.frames_port
    try:
        assert port is not None

        async def receive() -> list[tuple[float, int, int, tuple[int, int]]]:
            got = []
            async with FrameStreamClient("127.0.0.1", port, read_timeout_s=2.0) as client:
                end = time.monotonic() + 2.0
                async for frame in client:
                    got.append(
                        (time.monotonic(), frame.camera_id, frame.seq, frame.image.shape, frame.t_stamp_s)
                    )
                    if time.monotonic() > end:
                        break
            return got

        frames = asyncio.run(asyncio.wait_for(receive(), timeout=BACKSTOP_S))
    finally:
        stop_process(proc)
    for cam in (0, 1):
        mine = [f for f in frames if f[1] == cam]
        assert len(mine) >= 40, len(mine)  # about 2 s of them
        stamps = [f[4] for f in mine]  # the rate on serve's exposure stamps, not on arrival: frames
        rate_hz = (len(stamps) - 1) / (stamps[-1] - stamps[0])  # queued before the client read come at once
        assert rate_hz == pytest.approx(25.0, rel=0.05), rate_hz
        assert all(f[3] == (120, 160) for f in mine)
        seqs = [f[2] for f in mine]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        age = sorted(arrived - t_exp for arrived, *_, t_exp in mine)
        median_age = age[len(age) // 2]
        assert 0.035 < median_age < 0.080, median_age  # configured latency 40 ms, plus delivery


def test_that_served_attitude_messages_carry_the_autopilots_boot_time(tmp_path: Path) -> None:
    """ATTITUDE / ATTITUDE_QUATERNION stamps advance with the autopilot's clock, as IMU samples do.

    (They were stamped with physics time against a wall-clock boot: always 0, so a companion
    dropped all but the first as stale.)
    """
    proc, conn, _ = serve_flavour(tmp_path, "ardupilot")
    try:
        conn.mav.command_long_send(1, 1, 511, 0, 31, 20_000, 0, 0, 0, 0, 0)  # ATTITUDE_QUATERNION at 50 Hz
        stamps: list[int] = []
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            msg = conn.recv_match(type="ATTITUDE_QUATERNION", blocking=True, timeout=0.2)
            if msg is not None:
                stamps.append(int(msg.time_boot_ms))
    finally:
        conn.close()
    finish(proc)
    assert len(stamps) > 20, stamps
    assert all(b > a for a, b in itertools.pairwise(stamps)), stamps[:10]
    assert 500 < stamps[-1] - stamps[0] < 2500  # about the 2 s they were received over
