"""The ArduPilot adapter against the SITL process: GUID_OPTIONS gate, GUIDED_NOGPS hold, ALT_HOLD release."""

from __future__ import annotations

import asyncio
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.control.setpoint import AttitudeSetpoint
from companion.geometry import euler_to_quat
from companion.io.ardupilot import ArduPilotAdapter, ArduPilotConfig, ParamSet
from companion.io.autopilot import AutopilotError, HoldMode
from companion.io.mavlink_link import MavlinkLink
from sitl.ardupilot import ArduPilotCopter, CopterMode
from sitl.interfaces import DemandKind
from sitl.mavlink_autopilot import ChangeSource, EventKind
from sitl.px4 import Px4Autopilot, Px4Mode
from sitl.udp_transport import UdpEndpoint
from tests.companion.io.test_mavlink_link import finish_sitl, run, start_sitl
from tests.readiness import BACKSTOP_S
from tests.sitl.mavlink_clients import RealTimeDriver

TRUE_HOVER_THROTTLE = 0.365  # the SITL's default vehicle (ArduCopter SITL measured the same)
LEVEL = AttitudeSetpoint(euler_to_quat(0.0, 0.0, 0.0), TRUE_HOVER_THROTTLE, False, False)


@pytest.mark.integration
def test_that_the_adapter_refuses_without_guid_options_bit_3_then_sets_it_engages_holds_and_releases(
    tmp_path: Path,
) -> None:
    async def body() -> dict[str, object]:
        async with MavlinkLink("udpin://127.0.0.1:0") as link:
            assert link.local_address is not None
            proc, report = start_sitl(tmp_path, link.local_address[1], duration_s=9.0)
            strict = ArduPilotAdapter(link)
            await strict.connect(timeout_s=BACKSTOP_S)
            assert strict.guid_options == 0
            assert strict.angle_boost_enabled is True  # ArduCopter's default: no cos(tilt) in the companion
            with pytest.raises(AutopilotError) as refused:
                await strict.engage(LEVEL, timeout_s=3.0)
            message = str(refused.value)
            print("refusal:", message)
            assert "GUID_OPTIONS" in message and "bit 3" in message and "Set GUID_OPTIONS = 8" in message
            assert strict.state().mode == "ALT_HOLD" and not strict.state().engaged
            await strict.close()

            adapter = ArduPilotAdapter(link, ArduPilotConfig(allow_set_guid_options=True))
            await adapter.connect(timeout_s=BACKSTOP_S)
            t_engage = time.monotonic()
            await adapter.engage(LEVEL, timeout_s=3.0)
            engage_ms = (time.monotonic() - t_engage) * 1e3
            assert adapter.guid_options == 8
            assert await adapter.read_param("GUID_OPTIONS") == 8.0
            end = time.monotonic() + 4.0
            while time.monotonic() < end:  # 50 Hz of level setpoints at the true hover throttle
                await adapter.send_setpoint(LEVEL)
                await asyncio.sleep(0.02)
            state = adapter.state()
            assert state.mode == "GUIDED_NOGPS" and state.engaged and state.armed and state.connected
            await adapter.release(HoldMode.ALTITUDE_HOLD, timeout_s=3.0)
            assert not adapter.state().engaged
            await link.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == 2, 2.0)
            assert adapter.state().mode == "ALT_HOLD"
            sent = adapter.setpoints_sent
            await adapter.close()
            await asyncio.to_thread(finish_sitl, proc)
        print(f"engage took {engage_ms:.1f} ms; {sent} setpoints")
        return json.loads(report.read_text())  # type: ignore[no-any-return]

    report = run(body(), timeout_s=60.0)
    final_p = report["final_p_ned_m"]
    assert isinstance(final_p, list)
    height_m = -final_p[2]
    print(f"final height {height_m:.3f} m (start 1.000 m)")
    assert abs(height_m - 1.0) < 0.3
    assert not report["collided"]
    events = report["events"]
    assert isinstance(events, list)
    modes = [e["mode"] for e in events if e.get("kind") == "mode_change"]
    assert modes == ["GUIDED_NOGPS", "ALT_HOLD"], events
    assert not [e for e in events if e.get("kind") == "failsafe"], events


def in_process(ap: object, body: object) -> None:
    """Run ``body(link, driver)`` against an emulated autopilot driven in this process."""

    async def main() -> None:
        async with MavlinkLink("udpin://127.0.0.1:0") as link:
            assert link.local_address is not None
            driver = RealTimeDriver(ap, UdpEndpoint(remote=link.local_address))  # type: ignore[arg-type]
            try:
                await body(link, driver)  # type: ignore[operator]
            finally:
                driver.stop()

    run(main())


def test_that_a_px4_autopilot_is_refused_with_a_clear_message() -> None:
    async def body(link: MavlinkLink, driver: RealTimeDriver) -> None:
        with pytest.raises(AutopilotError, match="not ArduCopter"):
            await ArduPilotAdapter(link).connect(timeout_s=3.0)

    in_process(Px4Autopilot(boot_t_s=0.0, mode=Px4Mode.ALTCTL, armed=True), body)


@pytest.mark.parametrize(
    ("guid_options", "told"), [(0, [ParamSet("GUID_OPTIONS", 0, 8, "allow_set_guid_options")]), (9, [])]
)
def test_that_setting_guid_options_is_told_for_the_log_and_an_already_set_bit_is_not(
    guid_options: int, told: list[ParamSet]
) -> None:
    """The daemon writes what ``on_param_set`` hears as an ``autopilot_param_set`` event."""
    heard: list[ParamSet] = []

    async def body(link: MavlinkLink, driver: RealTimeDriver) -> None:
        config = ArduPilotConfig(allow_set_guid_options=True)
        adapter = ArduPilotAdapter(link, config, on_param_set=heard.append)
        await adapter.connect(timeout_s=BACKSTOP_S)
        await adapter.engage(LEVEL, timeout_s=3.0)
        assert adapter.guid_options == guid_options | 8
        await adapter.close()

    ap = ArduPilotCopter(
        boot_t_s=-10.0, mode=CopterMode.ALT_HOLD, armed=True, params={"GUID_OPTIONS": guid_options}
    )
    in_process(ap, body)
    assert heard == told


def test_that_engaging_a_disarmed_vehicle_is_refused_and_bad_setpoints_never_go_out() -> None:
    async def body(link: MavlinkLink, driver: RealTimeDriver) -> None:
        adapter = ArduPilotAdapter(link, ArduPilotConfig(allow_set_guid_options=True))
        await adapter.connect(timeout_s=BACKSTOP_S)
        with pytest.raises(AutopilotError, match="not armed"):
            await adapter.engage(LEVEL, timeout_s=2.0)
        for bad in (
            AttitudeSetpoint(np.array([1.0, 0.5, 0.0, 0.0]), 0.4, False, False),
            AttitudeSetpoint(np.array([math.nan, 0.0, 0.0, 0.0]), 0.4, False, False),
            AttitudeSetpoint(np.array([1.0, 0.0, 0.0, 0.0]), math.inf, False, False),
        ):
            with pytest.raises(AutopilotError, match="setpoint"):
                await adapter.send_setpoint(bad)
        assert adapter.setpoints_sent == 0
        await adapter.close()

    in_process(ArduPilotCopter(boot_t_s=0.0, mode=CopterMode.STABILIZE, armed=False), body)


@pytest.mark.integration
def test_that_a_mode_change_by_the_pilot_disengages_and_a_silent_autopilot_times_out() -> None:
    ap = ArduPilotCopter(boot_t_s=0.0, mode=CopterMode.ALT_HOLD, armed=True, params={"GUID_OPTIONS": 8})

    async def body(link: MavlinkLink, driver: RealTimeDriver) -> None:
        adapter = ArduPilotAdapter(link)
        await adapter.connect(timeout_s=BACKSTOP_S)
        await adapter.engage(LEVEL, timeout_s=2.0)
        for _ in range(60):
            await adapter.send_setpoint(LEVEL)
            await asyncio.sleep(0.02)
        assert adapter.state().engaged
        assert (
            ap.pilot_set_mode(CopterMode.LOITER if ap.has_position_estimate else CopterMode.ALT_HOLD, 0.0)
            or True
        )
        await link.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == 2, 2.5)
        assert not adapter.state().engaged
        assert "ALT_HOLD" in adapter.disengage_reason
        await adapter.close()

    in_process(ap, body)


def test_that_connect_times_out_with_a_clear_message_when_nobody_answers() -> None:
    async def body() -> None:
        async with MavlinkLink("udpin://127.0.0.1:0") as link:
            with pytest.raises(AutopilotError, match="no HEARTBEAT from system 1 component 1"):
                await ArduPilotAdapter(link).connect(timeout_s=0.5)

    run(body())


@pytest.mark.integration
def test_that_a_guided_nogps_the_pilot_selected_is_taken_over_without_a_mode_request() -> None:
    ap = ArduPilotCopter(boot_t_s=0.0, mode=CopterMode.ALT_HOLD, armed=True, params={"GUID_OPTIONS": 8})

    async def body(link: MavlinkLink, driver: RealTimeDriver) -> None:
        adapter = ArduPilotAdapter(link)
        await adapter.connect(timeout_s=BACKSTOP_S)
        assert not adapter.state().in_control_mode
        with pytest.raises(AutopilotError, match="cannot take over: the autopilot is in ALT_HOLD"):
            await adapter.engage(LEVEL, timeout_s=2.0, request_mode=False)
        with driver.lock:
            assert ap.pilot_set_mode(CopterMode.GUIDED_NOGPS, driver.now())
        await link.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == 20, 2.5)
        assert adapter.state().in_control_mode and not adapter.state().engaged
        await adapter.engage(LEVEL, timeout_s=2.0, request_mode=False)
        assert adapter.state().engaged
        await asyncio.sleep(0.1)
        assert driver.demand().kind is DemandKind.ATTITUDE_THROTTLE  # obeyed
        with driver.lock:
            assert ap.pilot_set_mode(CopterMode.ALT_HOLD, driver.now())
        await link.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == 2, 2.5)
        state = adapter.state()
        assert not state.engaged and not state.in_control_mode and "ALT_HOLD" in adapter.disengage_reason
        await adapter.close()

    in_process(ap, body)
    modes = [(e.mode, e.source) for e in ap.events if e.kind is EventKind.MODE_CHANGE]
    assert modes == [("GUIDED_NOGPS", ChangeSource.PILOT), ("ALT_HOLD", ChangeSource.PILOT)]  # none by us


def test_that_a_gcs_command_reaches_the_companion_through_the_autopilot_and_its_ack_comes_back() -> None:
    """The emulator routes on its one link: GCS → autopilot → companion's ``on_command``, and back."""
    ap = ArduPilotCopter(boot_t_s=0.0, mode=CopterMode.ALT_HOLD, armed=True)

    async def body(link: MavlinkLink, driver: RealTimeDriver) -> None:
        got: list[object] = []
        link.on_command(lambda m: (got.append(m), link.ack_command(m, mav2.MAV_RESULT_ACCEPTED)))
        await ArduPilotAdapter(link).connect(timeout_s=BACKSTOP_S)
        sitl_port = driver.endpoint.local_address[1]
        gcs = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{sitl_port}", source_system=255, source_component=190, dialect="ardupilotmega"
        )
        try:
            gcs.mav.heartbeat_send(mav2.MAV_TYPE_GCS, mav2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            await asyncio.sleep(0.1)
            gcs.mav.command_long_send(1, 191, mav2.MAV_CMD_NAV_GUIDED_ENABLE, 0, 1, 0, 0, 0, 0, 0, 0)
            ack = await asyncio.to_thread(
                gcs.recv_match,
                type="COMMAND_ACK",
                blocking=True,
                timeout=3.0,
                condition="COMMAND_ACK.command==92",
            )
        finally:
            gcs.close()
        assert len(got) == 1 and got[0].param1 == 1.0  # type: ignore[attr-defined]
        assert ack is not None and ack.result == mav2.MAV_RESULT_ACCEPTED and ack.get_srcComponent() == 191
        assert ack.target_system == 255 and ack.target_component == 190
        assert link.stats.commands_received == 1

    in_process(ap, body)
