"""``companion-sitl cameras`` against our SITL standing in for PX4 / ArduPilot SITL."""

from __future__ import annotations

import asyncio
import json
import math
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.errors import CompanionError
from companion.io.frame_stream import FrameStreamClient, FrameStreamServer
from sitl.ardupilot import ARDUPILOT_DEFAULT_HOME
from sitl.external_cameras import (
    ExternalCameras,
    HomeSource,
    PoseDecoder,
    PoseTrack,
    has_peer,
    load_world_and_cameras,
    mavlink2_connection,
    message_name,
    pymavlink_address,
)
from sitl.mavlink_autopilot import HomePosition, ned_to_global
from sitl.px4 import PX4_DEFAULT_HOME
from sitl.serving import start_serve, stop_process
from tests.readiness import BACKSTOP_S, wait_for_line
from tests.sitl.mavlink_clients import free_udp_port

SCENARIOS = Path(__file__).resolve().parents[2] / "configs" / "scenarios"


def _home_arg(home: HomePosition) -> str:
    """``--home=LAT,LON,ALT`` of an emulated autopilot's home (the world's origin of its SITL)."""
    return f"--home={home.lat_deg},{home.lon_deg},{home.alt_amsl_m}"


def test_that_pose_urls_are_parsed_or_refused_clearly() -> None:
    assert pymavlink_address("udpout://127.0.0.1:14550") == "udpout:127.0.0.1:14550"
    assert pymavlink_address("tcp://localhost:5760") == "tcp:localhost:5760"
    with pytest.raises(CompanionError, match="expected udpin://HOST:PORT"):
        pymavlink_address("serial:/dev/ttyS0")


@pytest.mark.integration
@pytest.mark.parametrize(
    ("flavour", "extra"),
    [("ardupilot", [_home_arg(ARDUPILOT_DEFAULT_HOME)]), ("px4", [_home_arg(PX4_DEFAULT_HOME)])],
)
def test_that_the_cameras_follow_the_external_pose_and_stream(
    tmp_path: Path, flavour: str, extra: list[str]
) -> None:
    scenario = tmp_path / "hover.yaml"
    scenario.write_text(
        (SCENARIOS / "exp-flat-floor.yaml").read_text() + f"autopilot: {{flavour: {flavour}}}\n"
    )
    serving = start_serve(scenario, "--companion", "127.0.0.1:9")
    serve, port = serving.proc, serving.udp_port  # its pose flows from now on, until the SIGINT at the end
    report = tmp_path / "cams.json"
    cams = subprocess.Popen(
        [
            sys.executable,
            "-u",
            "-m",
            "sitl.cli",
            "cameras",
            str(scenario),
            "--pose",
            f"udpout://127.0.0.1:{port}",
            "--duration",
            "8",
            "--report",
            str(report),
            "--quiet",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        m = wait_for_line(cams, r"on tcp 127\.0\.0\.1:(\d+)")

        async def receive() -> list[int]:
            got: list[int] = []
            async with FrameStreamClient("127.0.0.1", int(m.group(1)), read_timeout_s=5.0) as client:
                end = time.monotonic() + 3.0
                async for frame in client:
                    got.append(frame.camera_id)
                    if time.monotonic() > end:
                        break
            return got

        cameras_seen = asyncio.run(asyncio.wait_for(receive(), timeout=BACKSTOP_S))
        _, err = cams.communicate(timeout=BACKSTOP_S)
        assert cams.returncode == 0, err
    finally:
        stop_process(serve)  # done with it
    r = json.loads(report.read_text())
    # the SITL hovers at (0, 0, -1) over the floor at 0: the tool must see exactly that
    assert r["last_p_ned_m"] == pytest.approx([0.0, 0.0, -1.0], abs=0.05)
    assert r["last_clearance_m"] == pytest.approx(1.0, abs=0.05)
    assert not r["collided"] and r["home_source"] == "--home"
    assert r["poses"] > 100
    assert cameras_seen.count(0) > 40 and cameras_seen.count(1) > 40  # 25 Hz each over ~3 s


# --------------------------------------------------------------------------- the pose, as sent

_HOME = ARDUPILOT_DEFAULT_HOME
_QUANTUM_M = math.radians(1e-7) * 6_371_000.0  # 1e-7° of latitude: the step of lat_int / HIL lat


def _wire(msg: Any) -> Any:
    """``msg`` as a receiver decodes it: packed as MAVLink 2 (float32 fields, int fields) and parsed."""
    sender = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    receiver = mav2.MAVLink(None)
    return receiver.parse_char(msg.pack(sender))


def _ardupilot_sim_state(p_ned_m: np.ndarray, v_ned_m_s: np.ndarray, *, ints: bool = True) -> Any:
    """SIM_STATE as ArduPilot's ``SIM::sim_state_send`` fills it: lat/lon floats in degE7, ints in degE7."""
    lat, lon, alt = ned_to_global(_HOME, p_ned_m)
    enc = mav2.MAVLink(None)
    msg = enc.sim_state_encode(
        1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -9.81, 0.0, 0.0, 0.0,
        lat * 1e7, lon * 1e7, alt, 0.0, 0.0, *v_ned_m_s.tolist(),
        round(lat * 1e7) if ints else 0, round(lon * 1e7) if ints else 0,
    )  # fmt: skip
    return _wire(msg)


def _px4_hil_state(p_ned_m: np.ndarray, v_ned_m_s: np.ndarray) -> Any:
    """HIL_STATE_QUATERNION as PX4 fills it: degE7, mm and cm/s integers."""
    lat, lon, alt = ned_to_global(_HOME, p_ned_m)
    enc = mav2.MAVLink(None)
    vx, vy, vz = (round(100.0 * c) for c in v_ned_m_s)
    msg = enc.hil_state_quaternion_encode(
        0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3),
        vx, vy, vz, 0, 0, 0, 0, -1000,
    )  # fmt: skip
    return _wire(msg)


@pytest.mark.parametrize("encode", [_ardupilot_sim_state, _px4_hil_state], ids=["ardupilot", "px4"])
def test_that_a_quantised_pose_stream_renders_a_track_without_steps(encode: Callable[..., Any]) -> None:
    v = np.array([0.3, 0.17, -0.02])  # a slow cruise: lat_int steps every ~37 ms
    p0 = np.array([2.0, -1.0, -1.5])
    rng = np.random.default_rng(19)
    decoder, track = PoseDecoder(home=_HOME), PoseTrack()
    raw_err, track_err, steps = [], [], []
    last_frame: np.ndarray | None = None
    t_frame = 0.007  # 25 Hz exposures, between the 50 Hz samples
    for k in range(400):  # 8 s
        t_sent = 0.02 * k
        sample = decoder.feed(encode(p0 + v * t_sent, v), t_sent + 0.001 * rng.random())  # arrival jitter
        assert sample is not None
        track.add(sample)
        raw_err.append(float(np.max(np.abs(sample.p_ned_m - (p0 + v * t_sent))[:2])))
        while t_frame <= t_sent:
            pose = track.at(t_frame)
            assert pose is not None
            if t_frame > 3.0:  # after the filter's start (its time constant is 0.5 s)
                track_err.append(float(np.max(np.abs(pose.p_ned_m - (p0 + v * t_frame))[:2])))
                assert last_frame is not None
                steps.append(float(np.max(np.abs(pose.p_ned_m - last_frame - v * 0.04))))
            last_frame = pose.p_ned_m
            t_frame += 0.04
    assert max(raw_err) > 0.3 * _QUANTUM_M  # the samples themselves move in steps
    assert max(track_err) < 0.25 * _QUANTUM_M  # the rendered track follows the truth under the step
    assert max(steps) < 0.05 * _QUANTUM_M  # and moves smoothly from frame to frame


@pytest.mark.parametrize("scale", [1e7, 1.0], ids=["deg_e7 floats (ArduPilot)", "degree floats (spec)"])
def test_that_sim_state_floats_are_read_in_the_unit_the_sender_used(scale: float) -> None:
    p = np.array([30.0, -20.0, -2.0])
    lat, lon, alt = ned_to_global(_HOME, p)
    enc = mav2.MAVLink(None)
    msg = enc.sim_state_encode(
        1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -9.81, 0.0, 0.0, 0.0,
        lat * scale, lon * scale, alt, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0,
    )  # fmt: skip
    sample = PoseDecoder(home=_HOME).feed(_wire(msg), 0.0)
    assert sample is not None
    # float32 degrees or degE7 near longitude 149° resolve to about a metre: no finer reading exists
    assert sample.p_ned_m == pytest.approx(p, abs=1.5)


# --------------------------------------------------------------------------- the tool on a link

_FLOOR = SCENARIOS / "exp-flat-floor.yaml"


class _Autopilot:
    """The far end of the tool's link: sends what a test gives it, answers interval requests."""

    def __init__(self, port: int, refuse: int | None = None, by_statustext: bool = True) -> None:
        self.conn = mavlink2_connection(f"udpout://127.0.0.1:{port}")
        self.refuse, self.by_statustext = refuse, by_statustext
        self.asked: list[int] = []

    def send(self, msg: Any) -> None:
        self.conn.mav.send(msg)

    def answer(self) -> None:
        """Answer each SET_MESSAGE_INTERVAL as ArduPilot (STATUSTEXT + failed ACK) or PX4 (ACK) would."""
        while (msg := self.conn.recv_match(blocking=False)) is not None:
            if msg.get_type() != "COMMAND_LONG" or msg.command != mav2.MAV_CMD_SET_MESSAGE_INTERVAL:
                continue
            msg_id = int(msg.param1)
            self.asked.append(msg_id)
            mav = self.conn.mav
            if msg_id == self.refuse and self.by_statustext:
                mav.statustext_send(
                    mav2.MAV_SEVERITY_INFO, f"No ap_message for mavlink id ({msg_id})".encode()
                )
            result = mav2.MAV_RESULT_FAILED if msg_id == self.refuse else mav2.MAV_RESULT_ACCEPTED
            if msg_id == self.refuse and not self.by_statustext:
                result = mav2.MAV_RESULT_UNSUPPORTED
            mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())


def _tool(port: int, clock: list[float], logs: list[str], **kw: Any) -> ExternalCameras:
    world, cameras = load_world_and_cameras(str(_FLOOR))
    return ExternalCameras(
        world, cameras, f"udpin://127.0.0.1:{port}", FrameStreamServer(), clock=lambda: clock[0],
        log=logs.append, **kw,
    )  # fmt: skip


def _poll_until(tool: ExternalCameras, done: Callable[[], bool], peer: _Autopilot | None = None) -> None:
    """Poll the tool (and let the peer answer) until ``done``; loopback delivers in microseconds."""
    end = time.monotonic() + BACKSTOP_S
    while not done():
        assert time.monotonic() < end, "the tool never received what was sent"
        tool.poll()
        if peer is not None:
            peer.answer()
        time.sleep(0.0005)


def test_that_clearance_is_signed_and_a_collision_is_an_event_and_in_the_summary() -> None:
    port, clock = free_udp_port(), [0.0]
    logs: list[str] = []
    tool = _tool(port, clock, logs, home=_HOME)
    peer = _Autopilot(port)
    # resting on the ground, flying, touching down hard, under the floor, clear again, under again
    heights = [0.08, 1.0, 0.1, -0.65, 1.0, -0.3]
    for k, h in enumerate(heights):
        clock[0] = 0.6 * k  # samples further apart than the track's gap: each is taken as it is
        peer.send(_ardupilot_sim_state(np.array([0.0, 0.0, -h]), np.zeros(3)))
        _poll_until(tool, lambda n=k + 1: tool.stats.poses == n)  # type: ignore[misc]
    r = tool.report()
    assert r["min_clearance_m"] == pytest.approx(-0.65, abs=0.01)
    assert r["collided"] and r["collisions"] == 2
    hits = [e for e in r["events"] if e["event"] == "collision"]
    assert [round(e["clearance_m"], 2) for e in hits] == [0.1, -0.3]
    assert sum("COLLISION: clearance +0.10 m" in line for line in logs) == 1
    assert "COLLIDED (2×)" in tool.summary_line() and "min clearance -0.650 m" in tool.summary_line()


def test_that_the_world_origin_is_home_unless_home_position_is_asked_for() -> None:
    p = np.array([0.0, 0.0, -1.0])
    estimate = HomePosition(_HOME.lat_deg, _HOME.lon_deg, _HOME.alt_amsl_m + 0.48)  # armed 0.48 m up
    enc = mav2.MAVLink(None)
    home_msg = _wire(
        enc.home_position_encode(
            round(estimate.lat_deg * 1e7), round(estimate.lon_deg * 1e7), round(estimate.alt_amsl_m * 1e3),
            0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0,
        )
    )  # fmt: skip
    given = PoseDecoder(home=_HOME)
    given.feed(home_msg, 0.0)
    s = given.feed(_ardupilot_sim_state(p, np.zeros(3)), 0.0)
    assert s is not None and s.p_ned_m == pytest.approx(p, abs=0.01)  # HOME_POSITION changes nothing
    asked = PoseDecoder(home_source=HomeSource.AUTOPILOT)
    assert asked.feed(_ardupilot_sim_state(p, np.zeros(3)), 0.0) is None  # no origin yet
    asked.feed(home_msg, 0.0)
    s = asked.feed(_ardupilot_sim_state(p, np.zeros(3)), 0.0)
    assert s is not None and s.p_ned_m == pytest.approx(p + np.array([0.0, 0.0, 0.48]), abs=0.01)
    with pytest.raises(CompanionError, match="no world origin: pass --home"):
        _tool(free_udp_port(), [0.0], [])
    # with --home, the tool says once how far the autopilot's home sits from it
    port, clock = free_udp_port(), [0.0]
    logs: list[str] = []
    tool = _tool(port, clock, logs, home=_HOME)
    peer = _Autopilot(port)
    for _ in range(3):
        peer.send(home_msg)
    _poll_until(tool, lambda: tool.decoder.messages.get("HOME_POSITION", 0) == 3)
    assert [e["event"] for e in tool.report()["events"]] == ["home_mismatch"]
    assert sum("(+0.00, +0.00, -0.48) m from --home" in line for line in logs) == 1


@pytest.mark.parametrize(
    ("refused", "by_statustext"),
    [(mav2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, True), (mav2.MAVLINK_MSG_ID_SIM_STATE, False)],
    ids=["ArduPilot: STATUSTEXT + failed ACK", "ACK only"],
)
def test_that_a_refused_message_is_asked_for_once_and_said_once(refused: int, by_statustext: bool) -> None:
    port, clock = free_udp_port(), [0.0]
    logs: list[str] = []
    tool = _tool(port, clock, logs, home=_HOME)
    peer = _Autopilot(port, refuse=refused, by_statustext=by_statustext)
    peer.send(
        mav2.MAVLink(None).heartbeat_encode(mav2.MAV_TYPE_QUADROTOR, 3, 0, 0, 0)
    )  # the tool learns where we are
    other = next(i for i in (108, 115) if i != refused)
    for second in range(12):  # twelve request rounds (one a second while no pose flows)
        clock[0] = float(second)
        _poll_until(tool, lambda s=second: peer.asked.count(other) == s + 1, peer)  # type: ignore[misc]
    assert peer.asked.count(refused) == 1  # asked once, refused, never again
    assert tool.report()["refused_messages"] == [refused]
    assert sum(f"refuses {message_name(refused)}" in line for line in logs) == 1


def test_that_a_refusal_never_stops_a_message_that_flows() -> None:
    port, clock = free_udp_port(), [0.0]
    logs: list[str] = []
    tool = _tool(port, clock, logs, home=_HOME)
    sim_state = mav2.MAVLINK_MSG_ID_SIM_STATE
    peer = _Autopilot(port, refuse=sim_state, by_statustext=False)  # a failed ACK that is not about it
    assert not has_peer(tool.conn)
    for round_ in range(3):  # a request round each 5 s once the pose flows
        clock[0] = 5.0 * round_
        peer.send(_ardupilot_sim_state(np.array([0.0, 0.0, -1.0]), np.zeros(3)))
        _poll_until(tool, lambda r=round_: peer.asked.count(sim_state) == r + 1, peer)  # type: ignore[misc]
    assert tool.report()["refused_messages"] == [] and not any("refuses" in line for line in logs)
