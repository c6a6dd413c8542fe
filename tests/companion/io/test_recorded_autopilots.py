"""The product's adapters and link against what the real PX4 SITL and ArduCopter SITL sent.

The tlogs under ``tests/data/autopilots/`` (see the README there) hold the bytes the real autopilots
sent to the companion's own MavlinkLink; ``tests.tlog_replay`` hands them, unchanged, to the link's
decoder at their recorded instants or sends them over loopback UDP, answering the requests the
adapters make with the recorded replies.
"""

from __future__ import annotations

import asyncio
import itertools
import math
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.geometry import quat_to_rotation
from companion.io.ardupilot import ArduPilotAdapter
from companion.io.mavlink_link import (
    ARDUPILOT_STREAMS,
    SLOW_STREAM_FRACTION,
    AttitudeSample,
    MavlinkLink,
    Sample,
    StreamRequest,
    StreamStats,
)
from companion.io.px4 import SENSOR_AHRS, SENSOR_PREARM_CHECK, Px4Adapter, Px4Health, Px4Mode
from companion.measurements import BaroSample, ImuSample
from tests import px4_sih
from tests.readiness import BACKSTOP_S, run
from tests.sitl.mavlink_clients import free_udp_port
from tests.tlog_replay import (
    RECORDED_PX4_STREAMS,
    LinkReplay,
    Record,
    RecordedAutopilot,
    autopilot_system,
    messages,
    read_tlog,
)

PX4 = "px4_sih_onboard_connect.tlog"
ARDUCOPTER = "arducopter_plus_connect.tlog"
PX4_SYSTEM = 3  # PX4 SITL instance 2 (``px4 -i 2``) is system 3


def rate_on_autopilot_clock(records: list[Record], name: str) -> float:
    """A stream's rate counted on the autopilot's own stamps (what it sends at, whatever the link did)."""
    msgs = messages(records, name)
    stamps = [m.time_usec * 1e-6 if hasattr(m, "time_usec") else m.time_boot_ms * 1e-3 for m in msgs]
    return (len(stamps) - 1) / (stamps[-1] - stamps[0])


def stream(stats: tuple[StreamStats, ...], name: str) -> StreamStats:
    (s,) = [s for s in stats if s.message == name]
    return s


# --------------------------------------------------------------------------- the recordings


@pytest.mark.parametrize(
    ("name", "autopilot", "system"),
    [(PX4, mav2.MAV_AUTOPILOT_PX4, PX4_SYSTEM), (ARDUCOPTER, mav2.MAV_AUTOPILOT_ARDUPILOTMEGA, 1)],
)
def test_that_the_recordings_hold_whole_frames_of_the_real_autopilot(
    name: str, autopilot: int, system: int
) -> None:
    records = read_tlog(name)
    assert all(b.t_s >= a.t_s for a, b in itertools.pairwise(records))
    assert {r.sender for r in records} == {(system, 1)}
    heartbeats = messages(records, "HEARTBEAT")
    assert heartbeats and {(hb.autopilot, hb.type) for hb in heartbeats} == {
        (autopilot, mav2.MAV_TYPE_QUADROTOR)
    }
    assert all(r.frame[0] == mav2.PROTOCOL_MARKER_V2 for r in records)  # both speak MAVLink 2 to us


# --------------------------------------------------------------------------- PX4


def test_that_the_health_rule_judges_every_sys_status_of_the_real_px4_healthy() -> None:
    """Finding 1: PX4 reports the AHRS and pre-arm bits healthy, never present or enabled."""
    statuses = messages(read_tlog(PX4), "SYS_STATUS")
    assert len(statuses) >= 10
    for st in statuses:
        health = Px4Health(
            st.onboard_control_sensors_present,
            st.onboard_control_sensors_enabled,
            st.onboard_control_sensors_health,
        )
        assert not health.present & (SENSOR_AHRS | SENSOR_PREARM_CHECK)
        assert not health.enabled & (SENSOR_AHRS | SENSOR_PREARM_CHECK)
        assert health.problems(armed=False) == []


def test_that_the_px4_sys_status_words_the_tests_use_are_the_ones_real_px4_sent() -> None:
    """tests.px4_sih.READY (what the adapter's and the emulator's tests take as real PX4) is the recording."""
    words = {
        px4_sih.SysStatusWords(
            st.onboard_control_sensors_present,
            st.onboard_control_sensors_enabled,
            st.onboard_control_sensors_health,
        )
        for st in messages(read_tlog(PX4), "SYS_STATUS")
    }
    assert words == {px4_sih.READY}


def test_that_the_real_px4_heartbeat_decodes_to_its_mode() -> None:
    """PX4 SIH boots into AUTO.LOITER (main mode 4, sub mode 3), disarmed."""
    (mode,) = {Px4Mode.from_custom_mode(hb.custom_mode) for hb in messages(read_tlog(PX4), "HEARTBEAT")}
    assert mode is Px4Mode.AUTO_LOITER


@pytest.mark.integration
def test_that_the_px4_adapter_connects_through_mavsdk_to_the_recorded_real_px4() -> None:
    """The recording over UDP to MAVSDK: the adapter sees PX4's heartbeat and judges it healthy."""
    port = free_udp_port()

    async def connect() -> None:
        async with Px4Adapter(f"udpin://127.0.0.1:{port}") as adapter:
            with RecordedAutopilot(read_tlog(PX4), port):
                await adapter.connect(timeout_s=BACKSTOP_S)  # returns once healthy (exit 3 before the fix)
                state = adapter.state()
                assert state.connected and not state.armed and adapter.mode is Px4Mode.AUTO_LOITER

    run(connect())


def test_that_the_link_measures_the_rates_real_px4_sends_and_asks_again_for_the_slow_imu() -> None:
    """Real SIH sends HIGHRES_IMU at 125 Hz when asked for 200 (a 4 ms IMU: PX4 sends on every second
    sample); the link measures that, asks again (bounded), and leaves the streams at rate alone."""
    records = read_tlog(PX4)

    async def replay() -> tuple[StreamStats, ...]:
        async with LinkReplay(records, streams=RECORDED_PX4_STREAMS) as rp:
            rp.feed_until(messages(records, "HIGHRES_IMU")[-1]._timestamp + 1e-6)
            return rp.link.stats.streams

    streams = run(replay())
    for name in ("HIGHRES_IMU", "ATTITUDE_QUATERNION", "SCALED_PRESSURE"):
        real_hz = rate_on_autopilot_clock(records, name)
        assert stream(streams, name).rate_hz == pytest.approx(real_hz, rel=0.03), name
    imu = stream(streams, "HIGHRES_IMU")
    assert imu.rate_hz == pytest.approx(125.0, rel=0.03)
    assert imu.rate_hz < SLOW_STREAM_FRACTION * imu.requested_hz and imu.slow_requests >= 1
    for name in ("ATTITUDE_QUATERNION", "SCALED_PRESSURE"):
        assert stream(streams, name).slow_requests == 0, name
        assert stream(streams, name).rate_hz >= SLOW_STREAM_FRACTION * stream(streams, name).requested_hz


def test_that_the_link_reads_the_setpoint_timeout_real_px4_answers() -> None:
    """COM_OF_LOSS_T as real PX4 sends it (a REAL32 parameter, not bytewise-encoded): 1 s."""
    records = read_tlog(PX4)

    async def replay() -> float:
        from companion.io.params import read_param

        async with LinkReplay(records) as rp:
            reading = asyncio.ensure_future(read_param(rp.link, "COM_OF_LOSS_T", 2.0))
            await asyncio.sleep(0)  # the request is out and its waiter registered
            rp.feed_all()
            return await reading

    assert run(replay()) == 1.0


# --------------------------------------------------------------------------- ArduCopter


def test_that_the_ardupilot_adapter_decodes_the_real_heartbeat_mode_and_params() -> None:
    """ArduCopter at boot: STABILIZE, disarmed; GUID_OPTIONS 0, ATC_ANGLE_BOOST 1 and GUID_TIMEOUT 3 s
    picked out of the PARAM_VALUEs it broadcasts while it calibrates."""
    records = read_tlog(ARDUCOPTER)

    async def replay() -> tuple[Any, ...]:
        async with LinkReplay(records) as rp:
            adapter = ArduPilotAdapter(rp.link)
            reads = [
                asyncio.ensure_future(adapter.read_param(name, 2.0))
                for name in ("GUID_OPTIONS", "ATC_ANGLE_BOOST", "GUID_TIMEOUT")
            ]
            await asyncio.sleep(0)
            rp.feed_all()
            values = await asyncio.gather(*reads)
            return (adapter.state(), *values)

    state, guid_options, angle_boost, guid_timeout = run(replay())
    assert state.connected and not state.armed and state.mode == "STABILIZE" and not state.in_control_mode
    assert (guid_options, angle_boost, guid_timeout) == (0.0, 1.0, 3.0)
    others = [m.param_id for m in messages(records, "PARAM_VALUE")]
    assert len(others) > 3  # the unasked ones did not answer the reads


@pytest.mark.integration
def test_that_the_ardupilot_adapter_connects_to_the_recorded_real_arducopter() -> None:
    """Over UDP: HEARTBEAT, the two parameter reads and a TIMESYNC round trip, as on the real one."""
    port = free_udp_port()

    async def connect() -> tuple[Any, bool | None, int | None]:
        async with MavlinkLink(f"udpin://127.0.0.1:{port}", streams=ARDUPILOT_STREAMS) as link:
            adapter = ArduPilotAdapter(link)
            with RecordedAutopilot(read_tlog(ARDUCOPTER), port) as peer:
                await adapter.connect(timeout_s=BACKSTOP_S)
                assert {"PARAM_REQUEST_READ", "TIMESYNC"} <= set(peer.answered)
                return adapter.state(), adapter.angle_boost_enabled, adapter.guid_options

    state, boost, guid_options = run(connect())
    assert state.connected and state.mode == "STABILIZE" and boost is True and guid_options == 0


def test_that_the_link_measures_the_rates_real_arducopter_sends_at_the_companions_request() -> None:
    """RAW_IMU 200 Hz, ATTITUDE_QUATERNION 100 Hz, SCALED_PRESSURE 20 Hz: all as asked, none asked again."""
    records = read_tlog(ARDUCOPTER)

    async def replay() -> tuple[StreamStats, ...]:
        async with LinkReplay(records, streams=ARDUPILOT_STREAMS) as rp:
            rp.feed_until(messages(records, "RAW_IMU")[-1]._timestamp + 1e-6)
            return rp.link.stats.streams

    streams = run(replay())
    for name, asked_hz in (("RAW_IMU", 200.0), ("ATTITUDE_QUATERNION", 100.0), ("SCALED_PRESSURE", 20.0)):
        s = stream(streams, name)
        assert s.rate_hz == pytest.approx(rate_on_autopilot_clock(records, name), rel=0.03), name
        assert s.rate_hz == pytest.approx(asked_hz, rel=0.05), name
        assert s.slow_requests == 0, name


def test_that_the_real_arducopter_refusal_of_a_message_it_has_not_is_a_statustext_and_denied() -> None:
    """SET_MESSAGE_INTERVAL of HIL_STATE_QUATERNION (115): STATUSTEXT "No ap_message for mavlink id
    (115)" and MAV_RESULT_DENIED, as the link's refusal pattern expects."""
    from companion.io.mavlink_link import _REFUSAL_TEXT

    records = read_tlog(ARDUCOPTER)
    texts = [str(m.text) for m in messages(records, "STATUSTEXT")]
    refusals = [int(m.group(1)) for t in texts if (m := _REFUSAL_TEXT.search(t)) is not None]
    assert refusals == [mav2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION]
    results = [
        m.result for m in messages(records, "COMMAND_ACK") if m.command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL
    ]
    assert mav2.MAV_RESULT_DENIED in results and set(results) == {
        mav2.MAV_RESULT_ACCEPTED,
        mav2.MAV_RESULT_DENIED,
    }


def test_that_the_real_imu_and_baro_decode_to_physical_values() -> None:
    """At rest on the ground: |accel| ≈ g from RAW_IMU (mG), 945 hPa at 584 m from SCALED_PRESSURE."""
    records = read_tlog(ARDUCOPTER)
    for imu in messages(records, "RAW_IMU"):
        g = math.sqrt(imu.xacc**2 + imu.yacc**2 + imu.zacc**2) / 1000.0
        assert g == pytest.approx(1.0, abs=0.02)
    for baro in messages(records, "SCALED_PRESSURE"):
        assert baro.press_abs == pytest.approx(945.0, abs=2.0)  # ISA at 584 m: 945.0 hPa


@pytest.mark.integration
@pytest.mark.parametrize(
    ("name", "flavour_streams"), [(PX4, RECORDED_PX4_STREAMS), (ARDUCOPTER, ARDUPILOT_STREAMS)]
)
def test_that_the_link_decodes_the_real_imu_attitude_and_baro_into_si_samples(
    name: str, flavour_streams: tuple[StreamRequest, ...]
) -> None:
    """The recorded streams over UDP (TIMESYNC answered as recorded): at rest on the ground the link's
    samples read |specific force| = g (PX4 HIGHRES_IMU in m/s², ArduPilot RAW_IMU in mG), a level
    attitude, and the ISA pressure at 584 m."""
    port = free_udp_port()
    records = read_tlog(name)

    async def collect() -> list[Sample]:
        got: list[Sample] = []
        system = autopilot_system(records)
        async with MavlinkLink(
            f"udpin://127.0.0.1:{port}", streams=flavour_streams, target_system=system
        ) as link:
            link.on_sample(got.append)
            with RecordedAutopilot(records, port, speed=2.0) as peer:
                assert await asyncio.to_thread(peer.wait_done, BACKSTOP_S)
        return got

    samples = run(collect())
    imu = [s for s in samples if isinstance(s, ImuSample)]
    att = [s for s in samples if isinstance(s, AttitudeSample)]
    baro = [s for s in samples if isinstance(s, BaroSample)]
    assert len(imu) > 100 and len(att) > 50 and len(baro) > 10
    for s in imu:
        assert float(np.linalg.norm(s.accel_frd_m_s2)) == pytest.approx(9.81, abs=0.3)
        assert float(np.linalg.norm(s.gyro_frd_rad_s)) < 0.05
    for s in att:
        assert quat_to_rotation(s.q_body_to_ned)[2, 2] > math.cos(math.radians(2.0))  # level
    for s in baro:
        assert s.pressure_pa == pytest.approx(94_500.0, abs=200.0)  # ISA at 584 m: 94 500 Pa
