"""The PX4 adapter through MAVSDK against the emulated PX4: a real SITL process and an in-process one."""

from __future__ import annotations

import asyncio
import json
import math
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.control.setpoint import AttitudeSetpoint
from companion.geometry import euler_to_quat
from companion.io.autopilot import AutopilotAdapter, AutopilotError, HoldMode
from companion.io.px4 import Px4Adapter, Px4Health, Px4Mode
from sitl.interfaces import DemandKind
from sitl.lockstep import flight_controller_params
from sitl.mavlink_autopilot import ChangeSource, EventKind
from sitl.px4 import Px4Autopilot
from sitl.px4 import Px4Mode as SitlMode
from sitl.scenario import load_scenario
from sitl.serving import start_serve
from sitl.udp_transport import UdpEndpoint
from tests import px4_sih
from tests.readiness import BACKSTOP_S, run
from tests.sitl.mavlink_clients import RealTimeDriver, free_udp_port

SCENARIOS = Path(__file__).resolve().parents[3] / "configs" / "scenarios"
RATE_HZ = 30.0


def level(yaw_rad: float, thrust: float) -> AttitudeSetpoint:
    return AttitudeSetpoint(euler_to_quat(0.0, 0.0, yaw_rad), thrust, False, False)


async def stream(adapter: Px4Adapter, setpoint: AttitudeSetpoint, seconds: float) -> None:
    """Send ``setpoint`` at RATE_HZ on a fixed schedule for ``seconds``."""
    loop = asyncio.get_running_loop()
    start = loop.time()
    n = 0
    while (now := loop.time()) - start < seconds:
        await adapter.send_setpoint(setpoint)
        n += 1
        await asyncio.sleep(max(start + n / RATE_HZ - now, 0.0))


async def connect_once_heard(adapter: Px4Adapter, timeout_s: float) -> None:
    """``adapter.connect(timeout_s)`` again while it fails for having heard nothing of PX4 yet (MAVSDK's
    server starting on a busy machine), up to ``BACKSTOP_S``: a verdict on what PX4 said, not on start-up."""
    deadline = time.monotonic() + BACKSTOP_S
    while True:
        try:
            await adapter.connect(timeout_s=timeout_s)
            return
        except AutopilotError as e:
            unheard = "no autopilot heartbeat" in str(e) or "sent no HEARTBEAT and SYS_STATUS" in str(e)
            if not unheard or time.monotonic() > deadline:
                raise


def serve_px4(tmp_path: Path, port: int) -> tuple[subprocess.Popen[str], Path, Path]:
    """``companion-sitl serve`` of PX4 hovering, sending to ``port``, once it is serving (until SIGINT)."""
    scenario = tmp_path / "hover-px4.yaml"
    scenario.write_text((SCENARIOS / "exp-flat-floor.yaml").read_text() + "autopilot: {flavour: px4}\n")
    report = tmp_path / "report.json"
    proc = start_serve(scenario, "--companion", f"127.0.0.1:{port}", "--report", str(report)).proc
    return proc, scenario, report


@contextmanager
def px4_replaying(port: int, words: px4_sih.SysStatusWords, *, armed: bool) -> Iterator[None]:
    """PX4's HEARTBEAT (ALTCTL) and SYS_STATUS with ``words`` to ``port``, as PX4 sends them, until exit."""
    enc = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    base = mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    heartbeat = enc.heartbeat_encode(
        mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_PX4, base, 2 << 16, mav2.MAV_STATE_STANDBY, 3
    )
    status = enc.sys_status_encode(*words, 120, 16200, -1, 100, 0, 0, 0, 0, 0, 0)
    stop = threading.Event()

    def send() -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            n = 0
            while not stop.wait(0.1):  # SYS_STATUS at 10 Hz, HEARTBEAT at 2 Hz
                for msg in (status, heartbeat) if n % 5 == 0 else (status,):
                    sock.sendto(bytes(msg.pack(enc)), ("127.0.0.1", port))
                    enc.seq = (enc.seq + 1) % 256
                n += 1

    thread = threading.Thread(target=send, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=2.0)


@pytest.mark.parametrize("armed", [False, True])
def test_that_the_health_rule_accepts_what_real_px4_reports(armed: bool) -> None:
    """The attitude estimate and the pre-arm check healthy, though PX4 never reports them present."""
    health = Px4Health(*px4_sih.READY)
    assert not health.present & px4_sih.bits(px4_sih.AHRS_BIT, px4_sih.PREARM_BIT)
    assert not health.enabled & px4_sih.bits(px4_sih.AHRS_BIT, px4_sih.PREARM_BIT)
    assert health.problems(armed) == []


def test_that_the_health_rule_refuses_an_attitude_estimate_px4_reports_failing() -> None:
    assert Px4Health(*px4_sih.ATTITUDE_FAILING).problems(armed=True) == ["attitude estimate failing"]
    prearm_failing = px4_sih.ATTITUDE_FAILING.health & ~px4_sih.bits(px4_sih.PREARM_BIT)
    failing = px4_sih.ATTITUDE_FAILING._replace(health=prearm_failing)
    assert Px4Health(*failing).problems(armed=False) == [
        "attitude estimate failing",
        "pre-arm checks failing",
    ]


def test_that_the_health_rule_refuses_a_missing_or_failing_imu_and_failing_pre_arm_checks() -> None:
    ready = px4_sih.READY
    no_gyro = ready._replace(present=ready.present & ~1, enabled=ready.enabled & ~1)
    assert Px4Health(*no_gyro).problems(armed=True) == ["no gyro"]
    accel_failing = ready._replace(health=ready.health & ~2)
    assert Px4Health(*accel_failing).problems(armed=True) == ["accel failing"]
    prearm_failing = Px4Health(*ready._replace(health=ready.health & ~px4_sih.bits(px4_sih.PREARM_BIT)))
    assert prearm_failing.problems(armed=False) == ["pre-arm checks failing"]
    assert prearm_failing.problems(armed=True) == []  # in flight the pre-arm bit says nothing
    assert Px4Health(0, 0, 0).problems(armed=True) == ["no gyro", "no accel", "attitude estimate failing"]


@pytest.mark.integration
def test_that_the_adapter_connects_to_the_sys_status_real_px4_sends() -> None:
    """Real PX4's words over UDP through MAVSDK: connect() succeeds (it refused them before)."""
    port = free_udp_port()

    async def connect() -> None:
        async with Px4Adapter(f"udpin://127.0.0.1:{port}") as adapter:
            await adapter.connect(
                timeout_s=BACKSTOP_S
            )  # returns once healthy: the heartbeat is the readiness
            assert adapter.state().connected and not adapter.state().armed

    with px4_replaying(port, px4_sih.READY, armed=False):
        run(connect())


@pytest.mark.integration
def test_that_the_adapter_refuses_an_attitude_estimate_real_px4_reports_failing() -> None:
    port = free_udp_port()

    async def connect() -> None:
        async with Px4Adapter(f"udpin://127.0.0.1:{port}") as adapter:
            with pytest.raises(
                AutopilotError, match=r"PX4 is not healthy \(not healthy: attitude estimate failing\)"
            ):
                await connect_once_heard(adapter, timeout_s=5.0)  # a refusal is seen at the deadline

    with px4_replaying(port, px4_sih.ATTITUDE_FAILING, armed=True):
        run(connect())


def test_that_px4_adapter_is_an_autopilot_adapter() -> None:
    adapter: AutopilotAdapter = Px4Adapter("udpin://127.0.0.1:9")
    assert adapter.state().connected is False


@pytest.mark.integration
def test_that_px4_adapter_engages_holds_and_hands_back_against_the_sitl_process(tmp_path: Path) -> None:
    port = free_udp_port()
    proc, scenario_path, report_path = serve_px4(tmp_path, port)
    scenario = load_scenario(scenario_path)
    hover = flight_controller_params(scenario).thrust_curve.true_hover_throttle
    sp = level(scenario.yaw_rad, hover)
    figures: dict[str, float] = {}

    async def fly() -> None:
        adapter = Px4Adapter(f"udpin://127.0.0.1:{port}")
        try:
            t0 = time.monotonic()
            await adapter.connect(timeout_s=BACKSTOP_S)  # PX4's attitude estimate settles first
            figures["connect_s"] = time.monotonic() - t0
            st = adapter.state()
            assert st.connected and st.armed and st.mode == "ALTCTL" and not st.engaged
            t0 = time.monotonic()
            await adapter.engage(sp, timeout_s=4.0)
            figures["engage_s"] = time.monotonic() - t0
            assert adapter.state().engaged and adapter.state().mode == "OFFBOARD"
            sent0 = adapter.link_stats().setpoints_sent
            await stream(adapter, sp, 5.0)
            stats = adapter.link_stats()
            figures["sent_hz"] = (stats.setpoints_sent - sent0) / 5.0
            assert adapter.state().engaged, "PX4 left OFFBOARD while setpoints streamed"
            t0 = time.monotonic()
            await adapter.release(HoldMode.ALTITUDE_HOLD, timeout_s=3.0)
            figures["release_s"] = time.monotonic() - t0
            st = adapter.state()
            assert st.mode == "ALTCTL" and not st.engaged and st.armed
            assert st.last_heartbeat_s is not None and st.t_s - st.last_heartbeat_s < 2.0
        finally:
            await adapter.close()
            await adapter.close()  # twice is safe
        with pytest.raises(AutopilotError, match="closed"):
            await adapter.send_setpoint(sp)

    try:
        asyncio.run(asyncio.wait_for(fly(), timeout=BACKSTOP_S))
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=BACKSTOP_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5.0)
    assert proc.returncode == 0, err + out
    report = json.loads(report_path.read_text())
    figures["final_height_m"] = -report["final_p_ned_m"][2]
    print(f"PX4 adapter vs SITL process: {figures}")
    assert figures["connect_s"] < 5.0
    assert 27.0 <= figures["sent_hz"] <= 31.0
    assert not report["collided"]
    modes = [(e["kind"], e["mode"], e["source"]) for e in report["events"]]
    assert ("mode_change", "OFFBOARD", "gcs") in modes
    assert ("mode_change", "ALTCTL", "gcs") in modes
    assert modes.index(("mode_change", "ALTCTL", "gcs")) > modes.index(("mode_change", "OFFBOARD", "gcs"))
    assert not [e for e in report["events"] if e["kind"] in ("failsafe", "rejected")], report["events"]
    assert abs(-report["final_p_ned_m"][2] - (-scenario.initial.p_ned_m[2])) < 0.3


@pytest.mark.integration
def test_that_the_emulator_gets_the_exact_quaternion_at_our_rate_only_and_land_hands_back() -> None:
    """In-process emulator: its counters give the rate PX4 saw (no MAVSDK re-sends of its own)."""
    port = free_udp_port()
    ap = Px4Autopilot(boot_t_s=-10.0, mode=SitlMode.ALTCTL, armed=True)
    driver = RealTimeDriver(ap, UdpEndpoint(remote=("127.0.0.1", port)))
    q = euler_to_quat(math.radians(7.0), math.radians(-4.0), math.radians(33.0))
    sp = AttitudeSetpoint(q, 0.42, False, False)
    got: dict[str, float] = {}

    async def fly() -> None:
        async with Px4Adapter(f"udpin://127.0.0.1:{port}") as adapter:
            await adapter.connect(timeout_s=BACKSTOP_S)
            assert adapter.connect_time_s is not None
            got["connect_s"] = adapter.connect_time_s
            await adapter.engage(sp, timeout_s=4.0)
            assert (
                adapter.engage_time_s is not None and adapter.engage_time_s < 2.5
            )  # 1.1 s pre-stream, 1 Hz heartbeat
            got["engage_s"] = adapter.engage_time_s
            d = driver.demand()
            assert d.kind is DemandKind.ATTITUDE_THROTTLE
            np.testing.assert_allclose(d.q_body_to_ned, q, atol=1e-6)  # float32 on the wire
            assert d.throttle == pytest.approx(0.42, abs=1e-6)
            with driver.lock:
                n0, t0 = ap.stats.setpoints_accepted, time.monotonic()
            await stream(adapter, sp, 2.0)
            with driver.lock:
                n1, t1 = ap.stats.setpoints_accepted, time.monotonic()
            got["seen_hz"] = (n1 - n0) / (t1 - t0)
            await asyncio.sleep(0.3)  # silence: anything arriving now would be someone else's re-send
            with driver.lock:
                got["resent"] = ap.stats.setpoints_accepted - n1
            await adapter.release(HoldMode.LAND, timeout_s=3.0)
            assert adapter.mode is Px4Mode.AUTO_LAND and not adapter.state().engaged

    try:
        run(fly())
        with driver.lock:
            events = [(e.kind, e.mode) for e in ap.events]
    finally:
        driver.stop()
    print(f"PX4 adapter vs in-process emulator: {got}")
    assert 27.0 <= got["seen_hz"] <= 32.0
    assert got["resent"] == 0
    assert (EventKind.MODE_CHANGE, "OFFBOARD") in events
    assert (EventKind.MODE_CHANGE, "DESCEND") in events  # Land without a position is Descend
    assert not [e for e in events if e[0] is EventKind.FAILSAFE]


@pytest.mark.integration
def test_that_refusals_carry_what_px4_said() -> None:
    port = free_udp_port()
    ap = Px4Autopilot(boot_t_s=-10.0, mode=SitlMode.STABILIZED, armed=True, rc_available=False)
    driver = RealTimeDriver(ap, UdpEndpoint(remote=("127.0.0.1", port)))
    sp = level(0.0, 0.5)

    async def fly() -> None:
        async with Px4Adapter(f"udpin://127.0.0.1:{port}") as adapter:
            await adapter.connect(timeout_s=BACKSTOP_S)
            adapter._prestream_s = 0.0  # too short on purpose: PX4 must refuse
            with pytest.raises(AutopilotError, match="TEMPORARILY_REJECTED: Offboard rejected: no offboard"):
                await adapter.engage(sp, timeout_s=3.0)
            assert not adapter.state().engaged
            adapter._prestream_s = 1.1
            await adapter.engage(sp, timeout_s=4.0)
            with pytest.raises(AutopilotError, match=r"ALTCTL rejected: no manual control.*COM_OBL_RC_ACT"):
                await adapter.release(HoldMode.ALTITUDE_HOLD, timeout_s=3.0)
            await adapter.release(HoldMode.LAND, timeout_s=3.0)  # the daemon's fallback
            assert adapter.mode is Px4Mode.AUTO_LAND

    try:
        run(fly())
    finally:
        driver.stop()


def test_that_engage_before_connect_raises_a_clear_error() -> None:
    async def go() -> None:
        adapter = Px4Adapter("udpin://127.0.0.1:9")
        with pytest.raises(AutopilotError, match=r"cannot engage before connect\(\)"):
            await adapter.engage(level(0.0, 0.5), timeout_s=1.0)
        with pytest.raises(AutopilotError, match="before connect"):
            await adapter.send_setpoint(level(0.0, 0.5))
        await adapter.close()
        await adapter.close()

    asyncio.run(asyncio.wait_for(go(), timeout=10.0))


@pytest.mark.integration
def test_that_a_silent_autopilot_makes_connect_time_out_clearly() -> None:
    port = free_udp_port()

    async def go() -> float:
        async with Px4Adapter(f"udpin://127.0.0.1:{port}") as adapter:
            t0 = time.monotonic()
            with pytest.raises(AutopilotError, match=r"no autopilot heartbeat within 1\.5 s"):
                await adapter.connect(timeout_s=1.5)
            took = time.monotonic() - t0
            with pytest.raises(AutopilotError, match="no autopilot heartbeat"):  # retry: port was freed
                await adapter.connect(timeout_s=0.5)
            return took

    took = asyncio.run(asyncio.wait_for(go(), timeout=10.0))
    assert 1.4 < took < 2.5


def test_that_bad_setpoints_are_refused_before_they_reach_px4() -> None:
    async def go() -> None:
        adapter = Px4Adapter("udpin://127.0.0.1:9")
        adapter._connected, adapter._direct = True, object()  # never reaches the link
        for sp in (
            AttitudeSetpoint(np.array([math.nan, 0.0, 0.0, 0.0]), 0.5, False, False),
            AttitudeSetpoint(np.zeros(4), 0.5, False, False),
            AttitudeSetpoint(np.array([1.0, 0.0, 0.0, 0.0]), 1.5, False, False),
        ):
            with pytest.raises(AutopilotError, match="refusing to send setpoint"):
                await adapter.send_setpoint(sp)

    asyncio.run(go())


@pytest.mark.parametrize(
    ("custom_mode", "mode"),
    [(2 << 16, Px4Mode.ALTCTL), (6 << 16, Px4Mode.OFFBOARD), ((4 << 16) | (6 << 24), Px4Mode.AUTO_LAND)],
)
def test_that_heartbeat_custom_modes_decode_to_px4_modes(custom_mode: int, mode: Px4Mode) -> None:
    assert Px4Mode.from_custom_mode(custom_mode) is mode


@pytest.mark.integration
def test_that_an_offboard_the_pilot_selects_after_our_prestream_is_taken_over_and_lost_to_the_pilot() -> None:
    """Mode trigger: stream a hold (PX4 refuses OFFBOARD before), the pilot selects it, take over."""
    port = free_udp_port()
    ap = Px4Autopilot(boot_t_s=-10.0, mode=SitlMode.ALTCTL, armed=True)
    driver = RealTimeDriver(ap, UdpEndpoint(remote=("127.0.0.1", port)))
    hold = level(0.3, 0.5)

    async def fly() -> None:
        async with Px4Adapter(f"udpin://127.0.0.1:{port}") as adapter:
            await adapter.connect(timeout_s=BACKSTOP_S)
            assert adapter.mode_needs_setpoints_first
            with driver.lock:
                assert not ap.pilot_set_mode(SitlMode.OFFBOARD, driver.now())  # nothing streams yet
            with pytest.raises(AutopilotError, match="cannot take over: PX4 is in ALTCTL"):
                await adapter.engage(hold, timeout_s=2.0, request_mode=False)
            await stream(adapter, hold, 1.2)  # the daemon's hold while it waits
            with driver.lock:
                assert ap.pilot_set_mode(SitlMode.OFFBOARD, driver.now())
            async with asyncio.timeout(2.5):
                while not adapter.state().in_control_mode:
                    await stream(adapter, hold, 0.05)
            assert not adapter.state().engaged  # selected, not yet ours
            await adapter.engage(level(0.3, 0.42), timeout_s=2.0, request_mode=False)
            assert adapter.state().engaged
            await stream(adapter, level(0.3, 0.42), 0.3)
            assert driver.demand().throttle == pytest.approx(0.42, abs=1e-6)
            with driver.lock:
                assert ap.pilot_set_mode(SitlMode.ALTCTL, driver.now())
            async with asyncio.timeout(2.5):
                while adapter.state().engaged:
                    await stream(adapter, level(0.3, 0.42), 0.05)
            with driver.lock:  # still streaming: the pilot may select OFFBOARD again ...
                assert ap.pilot_set_mode(SitlMode.OFFBOARD, driver.now())
            async with asyncio.timeout(2.5):
                while not adapter.state().in_control_mode:
                    await stream(adapter, hold, 0.05)
            assert not adapter.state().engaged  # ... but it is not ours until engage() again

    try:
        run(fly())
        with driver.lock:
            events = [(e.kind, e.mode, e.source) for e in ap.events]
    finally:
        driver.stop()
    assert not [e for e in events if e[0] is EventKind.MODE_CHANGE and e[2] is not ChangeSource.PILOT]
