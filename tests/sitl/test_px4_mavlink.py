"""The PX4 flavour on MAVLink: state machine in lockstep, then real UDP with pymavlink and MAVSDK clients."""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.geometry import quat_to_rotation, rotation_to_euler
from sitl.interfaces import DemandKind
from sitl.mavlink_autopilot import (
    ChangeSource,
    EventKind,
    ParamType,
    PositionNoise,
    decode_param_value,
    encode_param_value,
)
from sitl.px4 import Px4Autopilot, Px4Mode
from sitl.udp_transport import UdpEndpoint
from tests import px4_sih
from tests.readiness import BACKSTOP_S
from tests.sitl.mavlink_clients import (
    Q_SP,
    YAW0,
    Client,
    RealTimeDriver,
    acks,
    collect,
    free_udp_port,
    gcs_connection,
    heard,
    rate_hz,
    step,
    timesync_round_trip,
    wait_ack,
    wait_for,
)

OFFBOARD_MODE = (mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6.0, 0.0)  # DO_SET_MODE p1, p2, p3


# --------------------------------------------------------------------------- lockstep helpers


def armed_px4(**kwargs: Any) -> tuple[Px4Autopilot, Client]:
    """A settled, armed PX4 (ALTCTL without a position estimate) at t = 0."""
    ap = Px4Autopilot(boot_t_s=-10.0, **kwargs)
    client = Client()
    step(ap, client, 0.0)
    ap.receive(client.command(mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0), 0.0)
    assert acks(step(ap, client, 0.0), mav2.MAV_CMD_COMPONENT_ARM_DISARM) == [mav2.MAV_RESULT_ACCEPTED]
    return ap, client


def into_offboard(ap: Px4Autopilot, client: Client, rate_hz: float = 10.0, until_s: float = 1.2) -> float:
    """Stream setpoints from t = 0 and switch to OFFBOARD at ``until_s``; the last setpoint time."""
    t = 0.0
    while t <= until_s + 1e-9:
        ap.receive(client.setpoint(), t)
        step(ap, client, t)
        t += 1.0 / rate_hz
    last = t - 1.0 / rate_hz
    ap.receive(client.command(mav2.MAV_CMD_DO_SET_MODE, *OFFBOARD_MODE), last)
    assert acks(step(ap, client, last), mav2.MAV_CMD_DO_SET_MODE) == [mav2.MAV_RESULT_ACCEPTED]
    assert ap.mode is Px4Mode.OFFBOARD
    return last


# --------------------------------------------------------------------------- lockstep tests


def test_that_the_heartbeat_carries_px4_custom_modes_and_the_armed_bit() -> None:
    ap = Px4Autopilot(boot_t_s=-10.0)
    client = Client()
    (hb,) = [m for m in step(ap, client, 0.0) if m.get_type() == "HEARTBEAT"]
    assert (hb.type, hb.autopilot) == (mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_PX4)
    assert hb.custom_mode == 2 << 16  # ALTCTL: main mode 2 in bits 16–23
    assert hb.base_mode & mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == mav2.MAV_STATE_STANDBY
    ap, client = armed_px4()
    into_offboard(ap, client)
    (hb,) = [m for m in step(ap, client, 2.0) if m.get_type() == "HEARTBEAT"]
    assert hb.custom_mode == 6 << 16 and hb.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == mav2.MAV_STATE_ACTIVE
    assert Px4Mode.AUTO_LOITER.custom_mode == (4 << 16) | (3 << 24)


def test_that_heartbeats_and_default_streams_keep_their_rates_in_lockstep() -> None:
    ap = Px4Autopilot(boot_t_s=-10.0)
    client = Client()
    counts: dict[str, int] = {}
    for i in range(5000):  # 5 s at 1 kHz
        for m in step(ap, client, i * 1e-3):
            counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    assert counts["HEARTBEAT"] == 5
    assert counts["ATTITUDE"] == 500 and counts["ATTITUDE_QUATERNION"] == 250 and counts["HIGHRES_IMU"] == 250
    assert counts["SYS_STATUS"] == 25 and counts["TIMESYNC"] == 50 and counts["HOME_POSITION"] == 3
    assert "LOCAL_POSITION_NED" not in counts  # GPS-denied by default


def test_that_set_message_interval_is_acked_capped_and_restorable() -> None:
    ap = Px4Autopilot(boot_t_s=-10.0)
    client = Client()
    hz = mav2.MAVLINK_MSG_ID_HIGHRES_IMU
    ap.receive(client.command(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, hz, 1e6 / 500.0), 0.0)
    assert acks(step(ap, client, 0.0), mav2.MAV_CMD_SET_MESSAGE_INTERVAL) == [mav2.MAV_RESULT_ACCEPTED]
    assert ap.message_interval_s(hz) == pytest.approx(1.0 / 250.0)  # SIH's IMU sample rate cap
    ap.receive(
        client.command(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, mav2.MAVLINK_MSG_ID_SCALED_PRESSURE, 2e4), 0.0
    )
    ap.receive(client.command(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, hz, -1.0), 0.0)
    assert ap.message_interval_s(hz) is None
    assert ap.message_interval_s(mav2.MAVLINK_MSG_ID_SCALED_PRESSURE) == pytest.approx(0.02)
    ap.receive(client.command(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, hz, 0.0), 0.0)
    assert ap.message_interval_s(hz) == pytest.approx(0.02)  # back to the 50 Hz default
    ap.receive(client.command(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, mav2.MAVLINK_MSG_ID_SIMSTATE, 1e4), 0.0)
    ap.receive(client.command(mav2.MAV_CMD_REQUEST_MESSAGE, mav2.MAVLINK_MSG_ID_HOME_POSITION), 0.0)
    ap.receive(client.command(mav2.MAV_CMD_REQUEST_MESSAGE, 397.0), 0.0)  # COMPONENT_METADATA
    ap.receive(client.command(31337), 0.0)
    msgs = step(ap, client, 0.001)
    assert acks(msgs, mav2.MAV_CMD_SET_MESSAGE_INTERVAL)[-1] == mav2.MAV_RESULT_FAILED  # no SIMSTATE on PX4
    assert acks(msgs, mav2.MAV_CMD_REQUEST_MESSAGE) == [mav2.MAV_RESULT_ACCEPTED, mav2.MAV_RESULT_DENIED]
    assert any(m.get_type() == "HOME_POSITION" for m in msgs)
    assert acks(msgs, 31337) == [mav2.MAV_RESULT_UNSUPPORTED]


def test_that_timesync_requests_are_answered_with_boot_time_and_echo() -> None:
    ap = Px4Autopilot(boot_t_s=-10.0)
    client = Client()
    ap.receive(client.frame(client.enc.timesync_encode(0, 123_456_789)), 2.5)
    replies = [m for m in step(ap, client, 2.501) if m.get_type() == "TIMESYNC" and m.tc1 != 0]
    assert [(m.tc1, m.ts1) for m in replies] == [(12_500_000_000, 123_456_789)]
    ap.receive(client.frame(client.enc.timesync_encode(5, 6)), 2.6)  # a reply to its own request: no answer
    assert not [m for m in step(ap, client, 2.601) if m.get_type() == "TIMESYNC" and m.tc1 != 0]


def test_that_offboard_is_refused_until_setpoints_streamed_for_1_s_above_2_hz() -> None:
    ap, client = armed_px4()
    for i in range(6):  # 0 .. 0.5 s at 10 Hz: streaming, but not for 1 s yet
        ap.receive(client.setpoint(), i * 0.1)
    ap.receive(client.command(mav2.MAV_CMD_DO_SET_MODE, *OFFBOARD_MODE), 0.55)
    assert acks(step(ap, client, 0.55), mav2.MAV_CMD_DO_SET_MODE) == [mav2.MAV_RESULT_TEMPORARILY_REJECTED]
    assert ap.mode is Px4Mode.ALTCTL and ap.events[-1].kind is EventKind.REJECTED
    slow, client = armed_px4()
    for i in range(8):  # 1.8 Hz for 3.9 s: too slow
        slow.receive(client.setpoint(), i / 1.8)
    slow.receive(client.command(mav2.MAV_CMD_DO_SET_MODE, *OFFBOARD_MODE), 7 / 1.8 + 0.01)
    assert acks(step(slow, client, 3.91), mav2.MAV_CMD_DO_SET_MODE) == [mav2.MAV_RESULT_TEMPORARILY_REJECTED]
    for i in range(6, 11):  # 0.6 .. 1.0 s: now 1 s of stream
        ap.receive(client.setpoint(), i * 0.1)
    ap.receive(client.command(mav2.MAV_CMD_DO_SET_MODE, *OFFBOARD_MODE), 1.01)
    assert acks(step(ap, client, 1.01), mav2.MAV_CMD_DO_SET_MODE) == [mav2.MAV_RESULT_ACCEPTED]
    assert ap.mode is Px4Mode.OFFBOARD


def test_that_an_attitude_setpoint_becomes_an_attitude_throttle_demand() -> None:
    ap, client = armed_px4()
    into_offboard(ap, client)
    ap.receive(client.setpoint(2.0 * Q_SP, 1.3), 1.25)  # not normalised, thrust out of range
    d = ap.demand(1.26)
    assert d.kind is DemandKind.ATTITUDE_THROTTLE and d.throttle == 1.0
    np.testing.assert_allclose(d.q_body_to_ned, Q_SP, atol=1e-6)
    ap.receive(client.setpoint(Q_SP, 0.45), 1.3)
    assert ap.demand(1.3).throttle == pytest.approx(0.45)
    disarmed = Px4Autopilot(boot_t_s=-10.0)
    assert disarmed.demand(0.0).kind is DemandKind.MOTORS_OFF


@pytest.mark.parametrize(
    ("kwargs", "params", "mode", "kind"),
    [
        ({}, {}, Px4Mode.ALTCTL, DemandKind.LEVEL_HOLD),
        ({"position_noise": PositionNoise()}, {}, Px4Mode.POSCTL, DemandKind.LEVEL_HOLD),
        ({"rc_available": False}, {}, Px4Mode.DESCEND, DemandKind.LAND),
        ({"position_noise": PositionNoise()}, {"COM_OBL_RC_ACT": 4}, Px4Mode.AUTO_LAND, DemandKind.LAND),
        ({}, {"COM_OBL_RC_ACT": 7}, Px4Mode.ALTCTL, DemandKind.MOTORS_OFF),
    ],
)
def test_that_offboard_loss_fires_after_com_of_loss_t_into_the_fallback_mode(
    kwargs: dict[str, Any], params: dict[str, float], mode: Px4Mode, kind: DemandKind
) -> None:
    ap = Px4Autopilot(boot_t_s=-10.0, params=params, **kwargs)
    client = Client()
    step(ap, client, 0.0)
    t = 0.0
    while t < 1.2:  # (no RC: arm in OFFBOARD, which PX4 allows once the signal is there)
        ap.receive(client.setpoint(), t)
        t += 0.05
    last = t - 0.05
    ap.receive(client.command(mav2.MAV_CMD_DO_SET_MODE, *OFFBOARD_MODE), last)
    ap.receive(client.command(mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0), last)
    assert ap.mode is Px4Mode.OFFBOARD and ap.armed
    fired = None
    for i in range(1, 1500):
        now = last + i * 1e-3
        d = ap.demand(now)
        if ap.mode is not Px4Mode.OFFBOARD or not ap.armed:
            fired = now
            break
        assert d.kind is DemandKind.ATTITUDE_THROTTLE
    assert fired is not None and 1.0 < fired - last <= 1.0 + 2e-3
    failsafe = [e for e in ap.events if e.kind is EventKind.FAILSAFE]
    assert len(failsafe) == 1 and failsafe[0].source is ChangeSource.FAILSAFE
    assert ap.demand(fired).kind is kind
    if kind is not DemandKind.MOTORS_OFF:
        assert ap.mode is mode
        assert ap.demand(fired).yaw_rad == pytest.approx(YAW0)  # heading held at the failsafe
        (hb,) = [m for m in step(ap, client, fired + 1.0) if m.get_type() == "HEARTBEAT"]
        assert hb.system_status == mav2.MAV_STATE_CRITICAL
    if kind is DemandKind.LAND:
        assert ap.demand(fired).climb_rate_m_s == pytest.approx(-0.7)


def test_that_throttle_ignore_setpoints_do_not_keep_offboard_alive() -> None:
    ap, client = armed_px4()
    last = into_offboard(ap, client)
    t = last
    while ap.mode is Px4Mode.OFFBOARD and t < last + 3.0:
        t += 0.02
        ap.receive(client.setpoint(type_mask=7 | mav2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE), t)
        ap.demand(t)
    assert ap.mode is Px4Mode.ALTCTL and 1.0 < t - last <= 1.03
    assert ap.stats.setpoints_rejected > 40


def test_that_com_of_loss_t_and_integer_params_travel_bytewise() -> None:
    ap, client = armed_px4()
    wire = encode_param_value(4, ParamType.INT32, bytewise=True)
    assert wire != 4.0 and decode_param_value(wire, ParamType.INT32, bytewise=True) == 4.0
    ap.receive(client.frame(client.enc.param_set_encode(1, 1, b"COM_OBL_RC_ACT", wire, 6)), 0.0)
    ap.receive(client.frame(client.enc.param_set_encode(1, 1, b"COM_OF_LOSS_T", 0.5, 9)), 0.0)
    ap.receive(client.frame(client.enc.param_request_read_encode(1, 1, b"NO_SUCH_PARAM", -1)), 0.0)
    values = [m for m in step(ap, client, 0.0) if m.get_type() == "PARAM_VALUE"]
    assert [(v.param_id, v.param_type) for v in values] == [("COM_OBL_RC_ACT", 6), ("COM_OF_LOSS_T", 9)]
    assert decode_param_value(values[0].param_value, ParamType.INT32, True) == 4.0
    assert ap.param("COM_OF_LOSS_T") == 0.5 and ap.param("COM_OBL_RC_ACT") == 4.0
    last = into_offboard(ap, client)
    t = last
    while ap.mode is Px4Mode.OFFBOARD:
        t += 1e-3
        ap.demand(t)
    assert 0.5 < t - last <= 0.502 and ap.mode is Px4Mode.DESCEND  # Land without a position


def test_that_the_pilot_takes_the_mode_back_and_modes_needing_position_are_refused() -> None:
    ap, client = armed_px4()
    into_offboard(ap, client)
    assert ap.pilot_set_mode(Px4Mode.ALTCTL, 1.3)
    assert ap.events[-1].source is ChangeSource.PILOT and ap.mode is Px4Mode.ALTCTL
    ap.receive(client.command(mav2.MAV_CMD_DO_SET_MODE, 1.0, 4.0, 3.0), 1.4)  # AUTO.LOITER
    assert acks(step(ap, client, 1.4), mav2.MAV_CMD_DO_SET_MODE) == [mav2.MAV_RESULT_TEMPORARILY_REJECTED]
    ap.receive(client.command(mav2.MAV_CMD_NAV_LAND), 1.5)
    assert acks(step(ap, client, 1.5), mav2.MAV_CMD_NAV_LAND) == [mav2.MAV_RESULT_ACCEPTED]
    assert ap.mode is Px4Mode.DESCEND and ap.demand(1.5).kind is DemandKind.LAND
    early = Px4Autopilot(boot_t_s=0.0, ekf_settle_s=2.0)
    early.receive(client.command(mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 21196.0), 1.0)
    assert acks(step(early, client, 1.0), mav2.MAV_CMD_COMPONENT_ARM_DISARM) == [
        mav2.MAV_RESULT_TEMPORARILY_REJECTED  # PX4 runs the checks even for a forced external arm
    ]
    (status,) = [m for m in step(early, client, 1.25) if m.get_type() == "SYS_STATUS"]
    assert not status.onboard_control_sensors_health & mav2.MAV_SYS_STATUS_PREARM_CHECK
    (status,) = [m for m in step(early, client, 2.5) if m.get_type() == "SYS_STATUS"]
    assert status.onboard_control_sensors_health & mav2.MAV_SYS_STATUS_PREARM_CHECK


def sys_status_words(ap: Px4Autopilot, client: Client, t_s: float) -> px4_sih.SysStatusWords:
    """The sensor words of the SYS_STATUS the emulator sends at ``t_s``."""
    (status,) = [m for m in step(ap, client, t_s) if m.get_type() == "SYS_STATUS"]
    return px4_sih.SysStatusWords(
        status.onboard_control_sensors_present,
        status.onboard_control_sensors_enabled,
        status.onboard_control_sensors_health,
    )


def test_that_sys_status_carries_the_bits_real_px4_sends() -> None:
    """SIH's set (GPS, no RC, in Hold): the attitude estimate and the pre-arm bit healthy, never present
    or enabled; before the estimate settled, the estimate failing as PX4 reports it (enabled, not healthy)."""
    client = Client()
    sih = Px4Autopilot(
        boot_t_s=0.0,
        ekf_settle_s=2.0,
        mode=Px4Mode.AUTO_LOITER,
        rc_available=False,
        position_noise=PositionNoise(),
    )
    assert sys_status_words(sih, client, 1.0) == px4_sih.ATTITUDE_FAILING._replace(
        health=px4_sih.ATTITUDE_FAILING.health & ~px4_sih.bits(px4_sih.PREARM_BIT)  # nor can it arm
    )
    assert sys_status_words(sih, client, 2.5) == px4_sih.READY
    with_rc = Px4Autopilot(boot_t_s=-10.0, rc_available=True, position_noise=PositionNoise())
    rc = mav2.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
    words = sys_status_words(with_rc, client, 0.0)
    assert words == px4_sih.SysStatusWords(
        px4_sih.PRESENT | rc, px4_sih.PRESENT | rc, px4_sih.READY.health | rc
    )


def test_that_rc_channels_go_out_only_on_request_and_only_with_an_rc_receiver() -> None:
    ap, client = armed_px4()
    assert not [m for m in step(ap, client, 1.0) if m.get_type() == "RC_CHANNELS"]
    ap.receive(client.command(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 65, 2e5), 1.0)
    assert acks(step(ap, client, 1.0), mav2.MAV_CMD_SET_MESSAGE_INTERVAL) == [mav2.MAV_RESULT_ACCEPTED]
    ap.pilot_set_rc(8, 1800, 1.0)
    (rc,) = [m for m in step(ap, client, 1.2) if m.get_type() == "RC_CHANNELS"]
    assert rc.chan8_raw == 1800 and rc.chan1_raw == 1500
    no_rc = Px4Autopilot(boot_t_s=-10.0, rc_available=False)
    no_rc.receive(client.command(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 65, 2e5), 1.0)
    assert not [m for t in (1.0, 1.2, 1.4) for m in step(no_rc, client, t) if m.get_type() == "RC_CHANNELS"]


def test_that_malformed_bytes_are_dropped_and_counted_never_raised() -> None:
    ap, client = armed_px4()
    rng = np.random.default_rng(7)
    good = client.command(mav2.MAV_CMD_REQUEST_MESSAGE, mav2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    corrupt = bytearray(good)
    corrupt[-1] ^= 0xFF  # bad CRC
    for _ in range(200):
        ap.receive(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes(), 0.1)
    ap.receive(bytes(corrupt), 0.1)
    ap.receive(good[:10], 0.1)  # truncated
    ap.receive(b"\xfd" + bytes(30), 0.1)
    stats = ap.stats
    assert stats.frames_malformed >= 200
    ap.receive(good + client.command(31337), 0.2)  # a clean datagram right after still works
    msgs = step(ap, client, 0.2)
    assert acks(msgs, mav2.MAV_CMD_REQUEST_MESSAGE) == [mav2.MAV_RESULT_ACCEPTED]
    assert acks(msgs, 31337) == [mav2.MAV_RESULT_UNSUPPORTED]
    (version,) = [m for m in msgs if m.get_type() == "AUTOPILOT_VERSION"]
    assert version.flight_sw_version >> 16 == (1 << 8) | 15
    assert version.capabilities & mav2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE


@pytest.mark.slow
def test_that_the_optional_local_position_is_seeded_gps_like_noise() -> None:
    def positions(seed: int) -> np.ndarray:
        ap = Px4Autopilot(boot_t_s=-10.0, position_noise=PositionNoise(), rng=np.random.default_rng(seed))
        client = Client()
        out = []
        for i in range(15_000):  # 60 s at 250 Hz, LOCAL_POSITION_NED at 30 Hz
            out += [
                (m.x, m.y, m.z + 10.0)
                for m in step(ap, client, i * 4e-3)
                if m.get_type() == "LOCAL_POSITION_NED"
            ]
        return np.array(out)

    a, b = positions(1), positions(1)
    np.testing.assert_array_equal(a, b)
    assert len(a) == pytest.approx(1800, abs=2)
    assert 0.2 < float(np.sqrt(np.mean(a**2))) < 1.0  # 0.5 m per axis, correlated over 10 s
    assert float(np.max(np.abs(np.diff(a, axis=0)))) < 0.2  # no white jumps between samples
    assert not np.array_equal(a, positions(2))


# --------------------------------------------------------------------------- real time over UDP


@pytest.fixture
def px4_link() -> Iterator[tuple[RealTimeDriver, Any]]:
    """A real-time PX4 sending to a pymavlink ``udpin`` client (as PX4 SITL sends to 14540)."""
    conn = gcs_connection("udpin:127.0.0.1:0")
    port = conn.port.getsockname()[1]
    driver = RealTimeDriver(Px4Autopilot(boot_t_s=-10.0), UdpEndpoint(remote=("127.0.0.1", port)))
    with heard(driver, conn) as link:
        yield link


@pytest.mark.integration
def test_that_a_pymavlink_client_sees_heartbeats_rates_and_timesync_over_udp(
    px4_link: tuple[RealTimeDriver, Any],
) -> None:
    driver, conn = px4_link
    conn.mav.command_long_send(1, 1, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 26, 1e6 / 100.0, 0, 0, 0, 0, 0)
    assert wait_ack(conn, mav2.MAV_CMD_SET_MESSAGE_INTERVAL) == mav2.MAV_RESULT_ACCEPTED  # SCALED_IMU
    conn.mav.command_long_send(1, 1, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 29, 1e6 / 25.0, 0, 0, 0, 0, 0)
    assert wait_ack(conn, mav2.MAV_CMD_SET_MESSAGE_INTERVAL) == mav2.MAV_RESULT_ACCEPTED  # SCALED_PRESSURE
    samples = collect(conn, 3.2)
    beats = [m for _, m in samples if m.get_type() == "HEARTBEAT"]
    assert beats and all(b.autopilot == mav2.MAV_AUTOPILOT_PX4 and b.custom_mode == 2 << 16 for b in beats)
    wanted = {"HEARTBEAT": 1.0, "SCALED_IMU": 100.0, "SCALED_PRESSURE": 25.0, "ATTITUDE_QUATERNION": 50.0}
    measured = {mtype: rate_hz(samples, mtype) for mtype in wanted}
    print(f"PX4 over UDP, measured rates (Hz): {measured}")
    for mtype, want in wanted.items():
        assert want * 0.9 <= measured[mtype] <= want * 1.1, mtype
    reply, rtt, sent = timesync_round_trip(conn)
    offset_s = reply.tc1 * 1e-9 - (sent - driver.t0 + 10.0)
    print(f"PX4 TIMESYNC round trip {rtt * 1e3:.2f} ms, tc1 {offset_s:+.4f} s from the send instant")
    assert rtt < 0.05
    assert reply.tc1 * 1e-9 == pytest.approx(sent - driver.t0 + 10.0, abs=0.05)


@pytest.mark.integration
def test_that_arming_offboard_setpoints_and_the_loss_failsafe_work_over_udp(
    px4_link: tuple[RealTimeDriver, Any],
) -> None:
    driver, conn = px4_link

    def setpoint() -> float:
        conn.mav.set_attitude_target_send(0, 1, 1, 7, list(Q_SP), 0.0, 0.0, 0.0, 0.6)
        return time.monotonic() - driver.t0

    conn.mav.command_long_send(1, 1, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    assert wait_ack(conn, mav2.MAV_CMD_COMPONENT_ARM_DISARM) == mav2.MAV_RESULT_ACCEPTED
    setpoint()
    conn.mav.command_long_send(1, 1, mav2.MAV_CMD_DO_SET_MODE, 0, *OFFBOARD_MODE, 0, 0, 0, 0)
    assert wait_ack(conn, mav2.MAV_CMD_DO_SET_MODE) == mav2.MAV_RESULT_TEMPORARILY_REJECTED
    start = time.monotonic()
    while time.monotonic() - start < 1.15:
        setpoint()
        time.sleep(0.05)
    conn.mav.command_long_send(1, 1, mav2.MAV_CMD_DO_SET_MODE, 0, *OFFBOARD_MODE, 0, 0, 0, 0)
    assert wait_ack(conn, mav2.MAV_CMD_DO_SET_MODE) == mav2.MAV_RESULT_ACCEPTED
    d = driver.demand()
    assert d.kind is DemandKind.ATTITUDE_THROTTLE and d.throttle == pytest.approx(0.6)
    np.testing.assert_allclose(d.q_body_to_ned, Q_SP, atol=1e-6)
    beat = None
    start = time.monotonic()
    while beat is None and time.monotonic() - start < 2.5:  # keep the stream up until a heartbeat shows it
        last = setpoint()
        msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.05)
        beat = msg if msg is not None and msg.custom_mode == 6 << 16 else None
    assert beat is not None and beat.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED
    deadline = time.monotonic() + 2.5
    while time.monotonic() < deadline:
        with driver.lock:
            failsafes = [e for e in driver.ap.events if e.kind is EventKind.FAILSAFE]
        if failsafes:
            break
        time.sleep(0.01)
    assert failsafes, "no offboard-loss failsafe"
    print(f"PX4 offboard-loss failsafe fired {failsafes[0].t_s - last:.4f} s after the last setpoint")
    # the driver stamps a datagram with its loop's start, up to one 1 ms period before it was sent
    assert 1.0 - 2e-3 <= failsafes[0].t_s - last <= 1.1
    with driver.lock:
        assert driver.ap.mode is Px4Mode.ALTCTL
    assert driver.demand().kind is DemandKind.LEVEL_HOLD
    # heartbeats queued before the failsafe may still be in the socket: wait for one that says it
    beat = wait_for(conn, lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == 2 << 16, 3.0)
    assert beat.system_status == mav2.MAV_STATE_CRITICAL


@pytest.mark.integration
def test_that_mavsdk_connects_arms_runs_offboard_and_stops_cleanly() -> None:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import Attitude, OffboardAsync, OffboardError
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    port = free_udp_port()
    ap = Px4Autopilot(boot_t_s=-10.0, position_noise=PositionNoise())  # Hold (offboard.stop) needs one
    driver = RealTimeDriver(ap, UdpEndpoint(remote=("127.0.0.1", port)))

    async def fly() -> None:
        config = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        async with Mavsdk(config) as mavsdk:
            await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
            system = await mavsdk.first_autopilot(timeout_s=BACKSTOP_S)
            assert system is not None
            telemetry, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            for _ in range(50):
                if (await telemetry.health()).is_armable:
                    break
                await asyncio.sleep(0.1)
            else:
                raise AssertionError("never armable")
            await action.arm()
            await offboard.set_attitude(Attitude(5.0, 0.0, 30.0, 0.6))
            with pytest.raises(OffboardError):
                await offboard.start()  # the stream has not lasted 1 s yet
            await asyncio.sleep(1.2)
            await offboard.start()
            await asyncio.sleep(1.0)
            d = driver.demand()
            assert d.kind is DemandKind.ATTITUDE_THROTTLE and d.throttle == pytest.approx(0.6, abs=1e-6)
            roll, _, yaw = rotation_to_euler(quat_to_rotation(d.q_body_to_ned))
            assert (math.degrees(roll), math.degrees(yaw)) == pytest.approx((5.0, 30.0), abs=1e-3)
            await offboard.stop()

    try:
        asyncio.run(asyncio.wait_for(fly(), timeout=BACKSTOP_S + 30.0))
        time.sleep(1.3)  # longer than COM_OF_LOSS_T: no failsafe after a clean stop
        with driver.lock:
            kinds = [(e.kind, e.mode) for e in ap.events]
            stats = ap.stats
    finally:
        driver.stop()
    assert kinds == [
        (EventKind.ARMED, "POSCTL"),
        (EventKind.REJECTED, "POSCTL"),
        (EventKind.MODE_CHANGE, "OFFBOARD"),
        (EventKind.MODE_CHANGE, "AUTO_LOITER"),
    ]
    assert stats.setpoints_accepted >= 40 and stats.frames_malformed == 0
