"""The ArduPilot flavour on MAVLink: state machine in lockstep, then real UDP with a pymavlink client."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.errors import ConfigError
from companion.geometry import euler_to_quat, quat_to_rotation, rotation_to_euler
from sitl.ardupilot import (
    ARDUPILOT_DEFAULT_HOME,
    ArduPilotCopter,
    CopterMode,
    HoverDrift,
    tilted_level_quaternion,
)
from sitl.interfaces import DemandKind, TruthState
from sitl.lockstep import lockstep_autopilot
from sitl.mavlink_autopilot import ChangeSource, EventKind, PositionNoise, global_to_ned, ned_to_global
from sitl.scenario import scenario_from_dict
from sitl.udp_transport import UdpEndpoint
from tests import arducopter_sitl
from tests.sitl.mavlink_clients import HOVER as HOVER_TRUTH
from tests.sitl.mavlink_clients import (
    YAW0,
    Client,
    RealTimeDriver,
    acks,
    collect,
    gcs_connection,
    heard,
    rate_hz,
    step,
    timesync_round_trip,
    wait_ack,
    wait_for,
)

SHIPPED_FLAT_FLOOR = Path(__file__).resolve().parents[2] / "configs" / "scenarios" / "exp-flat-floor.yaml"
Q_TARGET = euler_to_quat(math.radians(10.0), math.radians(-5.0), math.radians(40.0))
CUSTOM = float(mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)


def counts_over(
    ap: ArduPilotCopter, client: Client, t0: float, t1: float, dt: float = 1e-3
) -> dict[str, int]:
    """How many of each message the autopilot sends from ``t0`` (inclusive) to ``t1`` (exclusive)."""
    counts: dict[str, int] = {}
    for i in range(round((t1 - t0) / dt)):
        for m in step(ap, client, t0 + i * dt):
            counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    return counts


def request_stream(client: Client, stream_id: int, rate_hz: int, start: int = 1) -> bytes:
    """REQUEST_DATA_STREAM to system 1, component 1."""
    return client.frame(client.enc.request_data_stream_encode(1, 1, stream_id, rate_hz, start))


def guided_nogps(**kwargs: Any) -> tuple[ArduPilotCopter, Client]:
    """A settled ArduCopter, armed in GUIDED_NOGPS at t = 0."""
    ap = ArduPilotCopter(boot_t_s=-10.0, **kwargs)
    client = Client()
    step(ap, client, 0.0)
    ap.receive(client.command(mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0), 0.0)
    ap.receive(client.command(mav2.MAV_CMD_DO_SET_MODE, CUSTOM, float(CopterMode.GUIDED_NOGPS)), 0.0)
    msgs = step(ap, client, 0.0)
    assert acks(msgs, mav2.MAV_CMD_COMPONENT_ARM_DISARM) == [mav2.MAV_RESULT_ACCEPTED]
    assert acks(msgs, mav2.MAV_CMD_DO_SET_MODE) == [mav2.MAV_RESULT_ACCEPTED]
    return ap, client


def target(client: Client, thrust: float, q: np.ndarray = Q_TARGET, type_mask: int = 7) -> bytes:
    """SET_ATTITUDE_TARGET with the given thrust field."""
    return client.setpoint(q, thrust, type_mask)


# --------------------------------------------------------------------------- lockstep tests


def test_that_with_no_request_only_heartbeats_and_timesync_requests_go_out() -> None:
    ap = ArduPilotCopter(boot_t_s=0.0)
    client = Client()
    assert counts_over(ap, client, 0.0, 9.99, 0.01) == {"HEARTBEAT": 10}
    later = [m for i in range(1100) for m in step(ap, client, 9.99 + i * 0.01)]
    requests = [m for m in later if m.get_type() == "TIMESYNC"]
    assert [(m.tc1, m.ts1) for m in requests] == [(0, 10_000_000_000), (0, 20_000_000_000)]
    (hb,) = [m for m in step(ap, client, 21.0) if m.get_type() == "HEARTBEAT"]
    assert (hb.type, hb.autopilot, hb.custom_mode) == (
        mav2.MAV_TYPE_QUADROTOR,
        mav2.MAV_AUTOPILOT_ARDUPILOTMEGA,
        0,
    )
    assert (
        hb.base_mode & mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        and not hb.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED
    )


def test_that_stream_groups_set_rates_and_message_intervals_survive_them() -> None:
    ap = ArduPilotCopter(boot_t_s=-5.0)
    client = Client()
    ap.receive(request_stream(client, mav2.MAV_DATA_STREAM_EXTRA1, 10), 0.0)
    ap.receive(request_stream(client, mav2.MAV_DATA_STREAM_RAW_SENSORS, 5), 0.0)
    ap.receive(request_stream(client, mav2.MAV_DATA_STREAM_POSITION, 5), 0.0)  # no position: nothing
    c = counts_over(ap, client, 0.0, 2.0)
    assert {k: c[k] for k in ("ATTITUDE", "SIMSTATE", "AHRS2", "RAW_IMU", "SCALED_PRESSURE")} == {
        "ATTITUDE": 20,
        "SIMSTATE": 20,
        "AHRS2": 20,
        "RAW_IMU": 10,
        "SCALED_PRESSURE": 10,
    }
    assert "ATTITUDE_QUATERNION" not in c and "HIGHRES_IMU" not in c and "LOCAL_POSITION_NED" not in c
    for msg_id, hz in (
        (30, 50.0),
        (31, 200.0),
        (105, 200.0),
        (26, 25.0),
    ):  # ATTITUDE, _QUATERNION, HIGHRES, SCALED
        ap.receive(client.command(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz), 2.0)
    assert acks(step(ap, client, 2.0), mav2.MAV_CMD_SET_MESSAGE_INTERVAL) == [0, 0, 0, 0]
    ap.receive(request_stream(client, mav2.MAV_DATA_STREAM_ALL, 2), 2.001)  # later: must not undo them
    c = counts_over(ap, client, 2.001, 4.001)
    got = [c[k] for k in ("ATTITUDE", "ATTITUDE_QUATERNION", "HIGHRES_IMU", "SCALED_IMU")]
    assert got == pytest.approx([100, 400, 100, 50], abs=1)  # 50, 200, 50 (capped from 200), 25 Hz
    got = [c[k] for k in ("SIMSTATE", "VFR_HUD", "SYS_STATUS", "SYSTEM_TIME")]
    assert got == pytest.approx([4, 4, 4, 4], abs=1)
    ap.receive(request_stream(client, mav2.MAV_DATA_STREAM_ALL, 0, start=0), 4.001)
    ap.receive(client.command(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 0.0), 4.001)  # back to its stream (off)
    c = counts_over(ap, client, 4.002, 5.002)
    assert set(c) == {
        "HEARTBEAT",
        "COMMAND_ACK",
        "ATTITUDE_QUATERNION",
        "HIGHRES_IMU",
        "SCALED_IMU",
        "TIMESYNC",
    }
    assert c["TIMESYNC"] == 1  # its own request, 10 s after boot
    ap.receive(client.command(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1e4), 5.0)
    assert acks(step(ap, client, 5.0), mav2.MAV_CMD_SET_MESSAGE_INTERVAL) == [mav2.MAV_RESULT_DENIED]


def test_that_an_interval_for_a_message_without_an_ap_message_is_told_in_a_statustext_and_denied() -> None:
    """As ArduCopter SITL answers SET_MESSAGE_INTERVAL for HIL_STATE_QUATERNION (115) (recorded)."""
    ap = ArduPilotCopter(boot_t_s=-5.0)
    client = Client()
    hil = mav2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
    ap.receive(client.command(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, hil, 2e4), 0.0)
    msgs = [m for m in step(ap, client, 0.0) if m.get_type() in ("COMMAND_ACK", "STATUSTEXT")]
    assert [m.get_type() for m in msgs] == ["STATUSTEXT", "COMMAND_ACK"]  # the text first, as recorded
    assert (msgs[1].command, msgs[1].result) == (mav2.MAV_CMD_SET_MESSAGE_INTERVAL, mav2.MAV_RESULT_DENIED)
    assert (msgs[0].severity, msgs[0].text) == (mav2.MAV_SEVERITY_INFO, "No ap_message for mavlink id (115)")
    assert ap.message_interval_s(hil) is None
    assert "HIL_STATE_QUATERNION" not in counts_over(ap, client, 0.001, 0.5)
    # a message ArduPilot maps is not answered with that text, whether this emulator streams it or not
    for msg_id in (mav2.MAVLINK_MSG_ID_SIM_STATE, mav2.MAVLINK_MSG_ID_GPS_RAW_INT):
        ap.receive(client.command(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e5), 0.5)
        assert not [m for m in step(ap, client, 0.5) if m.get_type() == "STATUSTEXT"]


def test_that_timesync_is_answered_with_boot_nanoseconds() -> None:
    ap = ArduPilotCopter(boot_t_s=-10.0)
    client = Client()
    ap.receive(client.frame(client.enc.timesync_encode(0, 42)), 1.25)
    (reply,) = [m for m in step(ap, client, 1.26) if m.get_type() == "TIMESYNC" and m.tc1 != 0]
    assert (reply.tc1, reply.ts1) == (11_250_000_000, 42)


def test_that_attitude_targets_are_obeyed_only_in_guided_modes_as_climb_rates() -> None:
    ap = ArduPilotCopter(boot_t_s=-10.0)
    client = Client()
    ap.receive(client.command(mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0), 0.0)
    ap.receive(target(client, 0.9), 0.1)  # STABILIZE: ignored
    d = ap.demand(0.1)
    assert (d.kind, d.throttle) == (DemandKind.ATTITUDE_THROTTLE, pytest.approx(0.39))
    assert ap.stats.setpoints_rejected == 1
    ap, client = guided_nogps()
    assert ap.demand(0.0).kind is DemandKind.LEVEL_HOLD  # entry state: level, climb 0
    for thrust, climb in ((0.75, 1.25), (0.5, 0.0), (0.2, -0.9), (1.0, 2.5), (0.0, -1.5), (1.7, 2.5)):
        ap.receive(target(client, thrust), 0.5)
        d = ap.demand(0.5)
        assert d.kind is DemandKind.ATTITUDE_CLIMB_RATE and d.climb_rate_m_s == pytest.approx(climb), thrust
        np.testing.assert_allclose(d.q_body_to_ned, Q_TARGET, atol=1e-6)
    ap.receive(client.frame(client.enc.param_set_encode(1, 1, b"WPNAV_SPEED_UP", 100.0, 9)), 0.6)
    ap.receive(target(client, 0.75), 0.6)
    assert ap.demand(0.6).climb_rate_m_s == pytest.approx(0.5)


def test_that_guid_options_bit_3_makes_thrust_a_throttle() -> None:
    ap, client = guided_nogps()
    ap.receive(client.frame(client.enc.param_request_read_encode(1, 1, b"GUID_OPTIONS", -1)), 0.1)
    ap.receive(client.frame(client.enc.param_set_encode(1, 1, b"GUID_OPTIONS", 8.0, 6)), 0.1)
    values = [m for m in step(ap, client, 0.1) if m.get_type() == "PARAM_VALUE"]
    assert [(v.param_id, v.param_value, v.param_type) for v in values] == [
        ("GUID_OPTIONS", 0.0, 6),
        ("GUID_OPTIONS", 8.0, 6),  # ArduPilot casts integers to float (no bytewise encoding)
    ]
    ap.receive(target(client, 0.42), 0.2)
    d = ap.demand(0.2)
    assert d.kind is DemandKind.ATTITUDE_THROTTLE and d.throttle == pytest.approx(0.42)
    assert ap.thrust_is_throttle and ap.angle_boost_enabled
    ap.receive(target(client, -0.3), 0.3)
    assert ap.demand(0.3).throttle == 0.0


@pytest.mark.parametrize(
    ("q", "type_mask"),
    [
        (Q_TARGET, 7 | mav2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE),
        (1.1 * Q_TARGET, 7),  # not unit length
        (Q_TARGET, mav2.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE),  # only some body rates
        (np.zeros(4), mav2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE),  # body rates only: not emulated
    ],
)
def test_that_ill_formed_attitude_targets_are_dropped(q: np.ndarray, type_mask: int) -> None:
    ap, client = guided_nogps()
    ap.receive(target(client, 0.75), 0.1)
    ap.receive(target(client, 0.3, q, type_mask), 0.2)
    d = ap.demand(0.2)
    assert d.kind is DemandKind.ATTITUDE_CLIMB_RATE and d.climb_rate_m_s == pytest.approx(1.25)
    assert (ap.stats.setpoints_accepted, ap.stats.setpoints_rejected) == (1, 1)
    ap.receive(target(client, 0.5, 1.0002 * Q_TARGET), 0.3)  # |q|² within 1e-3 of 1: accepted
    assert ap.demand(0.3).climb_rate_m_s == 0.0


@pytest.mark.parametrize(("timeout_s", "thrust_is_throttle"), [(3.0, False), (3.0, True), (1.0, False)])
def test_that_guid_timeout_levels_holds_heading_and_stays_guided(
    timeout_s: float, thrust_is_throttle: bool
) -> None:
    params = {"GUID_TIMEOUT": timeout_s, "GUID_OPTIONS": 8 if thrust_is_throttle else 0}
    ap, client = guided_nogps(params=params)
    ap.receive(target(client, 0.6), 0.5)
    fired = None
    for i in range(1, 4000):
        t = 0.5 + i * 1e-3
        d = ap.demand(t)
        if d.kind is DemandKind.LEVEL_HOLD:
            fired = t
            break
        assert d.kind is (
            DemandKind.ATTITUDE_THROTTLE if thrust_is_throttle else DemandKind.ATTITUDE_CLIMB_RATE
        )
    assert fired is not None and timeout_s < fired - 0.5 <= timeout_s + 2e-3
    assert d.yaw_rad == pytest.approx(math.radians(40.0)) and d.climb_rate_m_s == 0.0
    assert ap.mode is CopterMode.GUIDED_NOGPS and ap.armed
    (event,) = [e for e in ap.events if e.kind is EventKind.FAILSAFE]
    assert event.t_s == fired and event.source is ChangeSource.FAILSAFE and event.mode == "GUIDED_NOGPS"
    ap.receive(target(client, 0.5), fired + 1.0)  # a new target takes over again
    assert ap.demand(fired + 1.0).kind is not DemandKind.LEVEL_HOLD


def test_that_guided_needs_a_position_estimate_and_guided_nogps_does_not() -> None:
    ap = ArduPilotCopter(boot_t_s=-10.0)
    client = Client()
    ap.receive(client.command(mav2.MAV_CMD_DO_SET_MODE, CUSTOM, float(CopterMode.GUIDED)), 0.0)
    ap.receive(client.command(mav2.MAV_CMD_DO_SET_MODE, CUSTOM, 55.0), 0.0)  # no such mode
    ap.receive(client.command(mav2.MAV_CMD_DO_SET_MODE, CUSTOM, float(CopterMode.ACRO)), 0.0)  # not emulated
    msgs = step(ap, client, 0.0)
    assert acks(msgs, mav2.MAV_CMD_DO_SET_MODE) == [mav2.MAV_RESULT_FAILED] * 3
    assert "Mode change to GUIDED failed: requires position" in [
        m.text for m in msgs if m.get_type() == "STATUSTEXT"
    ]
    ap.receive(client.frame(client.enc.set_mode_encode(1, int(CUSTOM), int(CopterMode.GUIDED_NOGPS))), 0.1)
    assert acks(step(ap, client, 0.1), mav2.MAVLINK_MSG_ID_SET_MODE) == [mav2.MAV_RESULT_ACCEPTED]
    assert ap.mode is CopterMode.GUIDED_NOGPS
    (hb,) = [m for m in step(ap, client, 1.0) if m.get_type() == "HEARTBEAT"]
    assert hb.custom_mode == 20 and not hb.base_mode & mav2.MAV_MODE_FLAG_GUIDED_ENABLED
    gps = ArduPilotCopter(boot_t_s=-10.0, position_noise=PositionNoise(), rng=np.random.default_rng(3))
    gps.receive(client.command(mav2.MAV_CMD_DO_SET_MODE, CUSTOM, float(CopterMode.GUIDED)), 0.0)
    gps.receive(request_stream(client, mav2.MAV_DATA_STREAM_POSITION, 10), 0.0)
    msgs = [m for i in range(1000) for m in step(gps, client, i * 1e-3)]
    assert acks(msgs, mav2.MAV_CMD_DO_SET_MODE) == [mav2.MAV_RESULT_ACCEPTED]
    positions = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
    assert len(positions) == 10 and all(abs(p.z + 10.0) < 3.0 for p in positions)
    assert gps.pilot_arm(True, 1.0) and gps.demand(1.0).kind is DemandKind.LEVEL_HOLD  # GUIDED, no target


def test_that_arming_needs_the_attitude_estimate_unless_forced_or_checks_are_off() -> None:
    client = Client()
    ap = ArduPilotCopter(boot_t_s=0.0)  # settles 4 s after boot
    ap.receive(client.command(mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0), 1.0)
    msgs = step(ap, client, 1.0)
    assert acks(msgs, mav2.MAV_CMD_COMPONENT_ARM_DISARM) == [mav2.MAV_RESULT_FAILED]
    assert [m.text for m in msgs if m.get_type() == "STATUSTEXT"] == ["PreArm: EKF attitude is bad"]
    ap.receive(client.command(mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 21196.0), 1.1)
    assert acks(step(ap, client, 1.1), mav2.MAV_CMD_COMPONENT_ARM_DISARM) == [mav2.MAV_RESULT_ACCEPTED]
    assert ap.armed and ap.events[-1].detail == "forced"
    relaxed = ArduPilotCopter(boot_t_s=0.0, params={"ARMING_CHECK": 0})
    assert relaxed.pilot_arm(True, 1.0)
    late = ArduPilotCopter(boot_t_s=0.0)
    assert not late.pilot_arm(True, 3.9) and late.pilot_arm(True, 4.0)
    landing = ArduPilotCopter(boot_t_s=-10.0, mode=CopterMode.LAND)
    assert not landing.pilot_arm(True, 0.0)  # LAND is not an armable mode
    assert late.pilot_arm(False, 5.0) and late.demand(5.0).kind is DemandKind.MOTORS_OFF


def test_that_simstate_and_sim_state_carry_the_true_pose() -> None:
    p = np.array([30.0, -20.0, -15.0])
    q = euler_to_quat(0.1, -0.05, 2.0)
    truth = TruthState(
        0.0, p, np.array([1.0, 2.0, -0.5]), q, np.array([0.01, 0.02, 0.03]), np.array([0, 0, -9.8])
    )
    ap = ArduPilotCopter(boot_t_s=-10.0)
    client = Client()
    ap.receive(request_stream(client, mav2.MAV_DATA_STREAM_EXTRA1, 10), 0.0)
    ap.receive(client.command(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, mav2.MAVLINK_MSG_ID_SIM_STATE, 1e5), 0.0)
    msgs = client.decode(ap.outgoing(0.0, truth, None, None))
    (simstate,) = [m for m in msgs if m.get_type() == "SIMSTATE"]
    (sim_state,) = [m for m in msgs if m.get_type() == "SIM_STATE"]
    (ahrs2,) = [m for m in msgs if m.get_type() == "AHRS2"]
    home = ARDUPILOT_DEFAULT_HOME
    back = global_to_ned(home, simstate.lat * 1e-7, simstate.lng * 1e-7, home.alt_amsl_m + 15.0)
    np.testing.assert_allclose(back, p, atol=0.02)  # degE7 resolution is about 1 cm
    assert (simstate.roll, simstate.pitch, simstate.yaw) == pytest.approx((0.1, -0.05, 2.0), abs=1e-6)
    assert (simstate.xgyro, simstate.zacc) == pytest.approx((0.01, -9.8), abs=1e-6)
    exact = global_to_ned(home, sim_state.lat_int * 1e-7, sim_state.lon_int * 1e-7, sim_state.alt)
    np.testing.assert_allclose(exact, p, atol=0.02)
    # the floats carry degE7 as ArduPilot's SIM::sim_state_send fills them (float32: ±32 at 35°)
    lat_lon = global_to_ned(home, sim_state.lat * 1e-7, sim_state.lon * 1e-7, sim_state.alt)
    np.testing.assert_allclose(lat_lon, p, atol=1.0)
    np.testing.assert_allclose([sim_state.q1, sim_state.q2, sim_state.q3, sim_state.q4], q, atol=1e-6)
    assert (sim_state.vn, sim_state.vd) == pytest.approx((1.0, -0.5))
    assert (ahrs2.lat, ahrs2.lng, ahrs2.altitude) == (0, 0, pytest.approx(home.alt_amsl_m + 15.0))


def test_that_sim_state_fills_lat_and_lon_as_the_real_one() -> None:
    real = arducopter_sitl.decode(arducopter_sitl.SIM_STATE_AT_REST)
    assert real.lat == float(np.float32(real.lat_int))  # degE7 in a float32, not degrees
    ap = ArduPilotCopter(boot_t_s=-10.0)
    client = Client()
    ap.receive(client.command(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, mav2.MAVLINK_MSG_ID_SIM_STATE, 1e5), 0.0)
    at_rest = dataclasses.replace(
        HOVER_TRUTH, p_ned_m=np.array([0.0, 0.0, -0.09]), q_body_to_ned=np.array([1.0, 0, 0, 0])
    )
    far = dataclasses.replace(HOVER_TRUTH, t_s=1.0, p_ned_m=np.array([1234.5, -678.9, -3.0]))
    ours = []
    for truth in (at_rest, far):
        frames = ap.outgoing(truth.t_s, truth, None, None)
        ours += [m for m in client.decode(frames) if m.get_type() == "SIM_STATE"]
    # where the real one stood (SITL started with --home at our default home): the same fields
    assert (ours[0].lat, ours[0].lon, ours[0].lat_int, ours[0].lon_int) == (
        real.lat,
        real.lon,
        real.lat_int,
        real.lon_int,
    )
    assert ours[0].alt == pytest.approx(real.alt, abs=1e-4)
    lat, lon, _ = ned_to_global(ARDUPILOT_DEFAULT_HOME, far.p_ned_m)
    assert (ours[1].lat_int, ours[1].lon_int) == (round(lat * 1e7), round(lon * 1e7))
    assert (ours[1].lat, ours[1].lon) == (
        float(np.float32(ours[1].lat_int)),
        float(np.float32(ours[1].lon_int)),
    )


def _home_position(ap: ArduPilotCopter, client: Client, t_s: float, p_ned_m: list[float]) -> Any:
    """The HOME_POSITION the autopilot answers MAV_CMD_REQUEST_MESSAGE with, the vehicle at ``p_ned_m``."""
    truth = dataclasses.replace(HOVER_TRUTH, t_s=t_s, p_ned_m=np.array(p_ned_m))
    client.decode(ap.outgoing(t_s, truth, None, None))  # the vehicle is there
    ap.receive(client.command(mav2.MAV_CMD_REQUEST_MESSAGE, mav2.MAVLINK_MSG_ID_HOME_POSITION), t_s)
    msgs = client.decode(ap.outgoing(t_s, truth, None, None))
    (home,) = [m for m in msgs if m.get_type() == "HOME_POSITION"]
    return home


def test_that_home_position_is_where_it_armed_as_the_real_one() -> None:
    real = arducopter_sitl.decode(arducopter_sitl.HOME_POSITION_AT_ARMING)
    gps = PositionNoise(pos_std_m=0.0, vel_std_m_s=0.0)  # HOME_POSITION needs a position estimate
    ap = ArduPilotCopter(boot_t_s=-10.0, mode=CopterMode.GUIDED_NOGPS, position_noise=gps)
    client = Client()
    before = _home_position(ap, client, 0.0, [0.0, 0.0, -0.09])
    origin = ARDUPILOT_DEFAULT_HOME
    assert (before.latitude, before.longitude, before.altitude) == (
        round(origin.lat_deg * 1e7),
        round(origin.lon_deg * 1e7),
        round(origin.alt_amsl_m * 1e3),
    )
    # armed where the body origin is 9 cm above the ground, as on the real SITL: home is there
    ap.receive(client.command(mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0), 0.1)
    armed = _home_position(ap, client, 0.1, [0.0, 0.0, -0.09])
    assert (armed.latitude, armed.longitude, armed.altitude) == (real.latitude, real.longitude, real.altitude)
    assert all(math.isnan(c) for c in armed.q) and all(math.isnan(c) for c in real.q)
    # x, y, z: the offset from the EKF origin, which is the ground here and SITL's first position there
    assert (armed.x, armed.y, armed.z) == pytest.approx((real.x, real.y, real.z - 0.09))
    # it stays there while the vehicle flies away; a new arming moves it
    flown = _home_position(ap, client, 5.0, [30.0, -20.0, -15.0])
    assert (flown.latitude, flown.altitude) == (armed.latitude, armed.altitude)
    ap.receive(client.command(mav2.MAV_CMD_COMPONENT_ARM_DISARM, 0.0), 6.0)
    step(ap, client, 6.0)
    ap.receive(client.command(mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0), 7.0)
    rearmed = _home_position(ap, client, 7.0, [30.0, -20.0, -15.0])
    lat, lon, alt = ned_to_global(origin, np.array([30.0, -20.0, -15.0]))
    assert (rearmed.latitude, rearmed.longitude, rearmed.altitude) == (
        round(lat * 1e7),
        round(lon * 1e7),
        round(alt * 1e3),
    )
    assert (rearmed.x, rearmed.y, rearmed.z) == pytest.approx((30.0, -20.0, -15.0))


def test_that_armed_at_boot_home_is_set_in_flight_at_the_origins_altitude() -> None:
    gps = PositionNoise(pos_std_m=0.0, vel_std_m_s=0.0)
    ap = ArduPilotCopter(boot_t_s=-10.0, mode=CopterMode.GUIDED_NOGPS, armed=True, position_noise=gps)
    client = Client()
    home = _home_position(ap, client, 0.0, [5.0, -3.0, -12.0])
    lat, lon, _ = ned_to_global(ARDUPILOT_DEFAULT_HOME, np.array([5.0, -3.0, 0.0]))
    assert (home.latitude, home.longitude) == (round(lat * 1e7), round(lon * 1e7))
    assert home.altitude == round(ARDUPILOT_DEFAULT_HOME.alt_amsl_m * 1e3)
    assert (home.x, home.y, home.z) == pytest.approx((5.0, -3.0, 0.0))
    later = _home_position(ap, client, 1.0, [50.0, 0.0, -20.0])
    assert (later.latitude, later.altitude) == (home.latitude, home.altitude)


def test_that_the_alt_hold_drift_leans_towards_its_azimuth() -> None:
    for azimuth in (0.0, 1.0, -2.5):
        q = tilted_level_quaternion(0.7, math.radians(0.1), azimuth)
        thrust_ned = quat_to_rotation(q) @ np.array([0.0, 0.0, -1.0])
        assert math.atan2(thrust_ned[1], thrust_ned[0]) == pytest.approx(azimuth)
        assert math.hypot(thrust_ned[0], thrust_ned[1]) == pytest.approx(math.sin(math.radians(0.1)))
        assert rotation_to_euler(quat_to_rotation(q))[2] == pytest.approx(0.7, abs=1e-3)
    drifting = ArduPilotCopter(
        boot_t_s=-10.0, mode=CopterMode.ALT_HOLD, armed=True, hover_drift=HoverDrift(0.1)
    )
    assert drifting.demand(0.0).kind is DemandKind.ATTITUDE_CLIMB_RATE
    assert drifting.demand(0.0).climb_rate_m_s == 0.0
    still = ArduPilotCopter(boot_t_s=-10.0, mode=CopterMode.ALT_HOLD, armed=True)
    assert still.demand(0.0).kind is DemandKind.LEVEL_HOLD  # today's hover: no drift by default
    with pytest.raises(ConfigError, match="tilt_deg"):
        HoverDrift(tilt_deg=-0.1)


def _alt_hold_tilt(tilt_deg: float, seed: int) -> tuple[float, float]:
    """(tilt, azimuth) of the ALT_HOLD demand of a scenario's lockstep autopilot (rad)."""
    d = yaml.safe_load(SHIPPED_FLAT_FLOOR.read_text())
    d["seed"] = seed
    d["autopilot"] = {"flavour": "ardupilot", "hover_drift_tilt_deg": tilt_deg}
    ap = lockstep_autopilot(scenario_from_dict(d), np.random.default_rng(0))
    assert isinstance(ap, ArduPilotCopter)
    assert ap.pilot_set_mode(CopterMode.ALT_HOLD, 0.0)
    demand = ap.demand(0.0)
    if demand.kind is DemandKind.LEVEL_HOLD:
        return 0.0, 0.0
    thrust_ned = quat_to_rotation(demand.q_body_to_ned) @ np.array([0.0, 0.0, -1.0])
    return math.asin(math.hypot(thrust_ned[0], thrust_ned[1])), math.atan2(thrust_ned[1], thrust_ned[0])


def test_that_a_scenario_sets_the_alt_hold_drift_seeded_by_its_seed() -> None:
    assert _alt_hold_tilt(0.0, 1) == (0.0, 0.0)  # the default: today's still hover
    tilt, azimuth = _alt_hold_tilt(0.12, 1)
    assert tilt == pytest.approx(math.radians(0.12))
    assert _alt_hold_tilt(0.12, 1)[1] == azimuth  # the same seed, the same drift
    assert _alt_hold_tilt(0.12, 2)[1] != azimuth


def test_that_parameters_answer_by_name_and_index_and_list() -> None:
    ap = ArduPilotCopter(boot_t_s=-10.0, params={"MOT_THST_HOVER": 0.365})
    client = Client()
    ap.receive(client.frame(client.enc.param_request_read_encode(1, 1, b"", 3)), 0.0)
    ap.receive(client.frame(client.enc.param_request_read_encode(1, 1, b"NOPE", -1)), 0.0)
    ap.receive(client.frame(client.enc.param_set_encode(1, 1, b"NOPE", 1.0, 9)), 0.0)
    ap.receive(client.frame(client.enc.param_request_list_encode(1, 1)), 0.0)
    values = [m for m in step(ap, client, 0.0) if m.get_type() == "PARAM_VALUE"]
    assert (values[0].param_id, values[0].param_index) == ("MOT_THST_HOVER", 3)
    assert values[0].param_value == pytest.approx(0.365)  # float32 on the wire
    names = [v.param_id for v in values[1:]]
    assert (
        names[:3] == ["GUID_OPTIONS", "GUID_TIMEOUT", "ATC_ANGLE_BOOST"]
        and len(names) == values[1].param_count
    )
    by_name = {v.param_id: v.param_value for v in values[1:]}
    assert (
        by_name["GUID_TIMEOUT"] == 3.0
        and by_name["WPNAV_SPEED_UP"] == 250.0
        and by_name["ARMING_CHECK"] == 1.0
    )
    with pytest.raises(ConfigError, match="GUID_OPTONS"):
        ArduPilotCopter(params={"GUID_OPTONS": 8})


def rc_values(msgs: list[Any]) -> list[int]:
    """Channels 1–18 of the one RC_CHANNELS among ``msgs``."""
    (rc,) = [m for m in msgs if m.get_type() == "RC_CHANNELS"]
    assert rc.chancount == 16
    return [getattr(rc, f"chan{i}_raw") for i in range(1, 19)]


def test_that_rc_channels_carry_the_pilots_switches_in_their_group_or_at_an_interval() -> None:
    ap = ArduPilotCopter(boot_t_s=-5.0)
    client = Client()
    assert "RC_CHANNELS" not in counts_over(ap, client, 0.0, 1.0, 0.01)  # not without a request
    ap.receive(request_stream(client, mav2.MAV_DATA_STREAM_RC_CHANNELS, 5), 1.0)
    assert counts_over(ap, client, 1.0, 2.0, 0.01)["RC_CHANNELS"] == 5
    ap.receive(client.command(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 65, 1e5), 2.0)
    assert counts_over(ap, client, 2.0, 3.0, 0.01)["RC_CHANNELS"] == 10
    ap.pilot_set_rc(7, 1900, 3.0)
    values = rc_values(step(ap, client, 3.1))
    assert values[:4] == [1500] * 4 and values[6] == 1900 and values[4] == 1000 and values[16:] == [65535] * 2
    with pytest.raises(ConfigError, match="channel"):
        ap.pilot_set_rc(19, 1500, 3.1)
    with pytest.raises(ConfigError, match="pwm_us"):
        ap.pilot_set_rc(7, 3000, 3.1)


def test_that_a_gcs_rc_override_holds_for_rc_override_time_and_is_released_by_0() -> None:
    ap = ArduPilotCopter(boot_t_s=-5.0)
    gcs = Client()  # system 255: ArduPilot's MAV_GCS_SYSID
    ap.receive(gcs.command(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 65, 1e5), 0.0)
    ignore = [65535] * 8 + [0] * 10
    override = list(ignore)
    override[6], override[9] = 1950, 1200  # channels 7 and 10
    ap.receive(gcs.frame(gcs.enc.rc_channels_override_encode(1, 1, *override)), 0.0)
    values = rc_values(step(ap, gcs, 0.1))
    assert values[6] == 1950 and values[9] == 1200 and values[7] == 1000
    assert rc_values(step(ap, gcs, 2.9))[6] == 1950
    assert rc_values(step(ap, gcs, 3.2))[6] == 1000  # RC_OVERRIDE_TIME = 3 s without a refresh
    ap.receive(gcs.frame(gcs.enc.rc_channels_override_encode(1, 1, *override)), 3.2)
    release = list(ignore)
    release[6] = 0
    ap.receive(gcs.frame(gcs.enc.rc_channels_override_encode(1, 1, *release)), 3.25)
    values = rc_values(step(ap, gcs, 3.31))
    assert values[6] == 1000 and values[9] == 1200  # 7 released, 10 still overridden
    other = mav2.MAVLink(None, srcSystem=42, srcComponent=1)
    frame = bytes(other.rc_channels_override_encode(1, 1, *override[:6], 1111, *override[7:]).pack(other))
    ap.receive(frame, 3.3)
    assert rc_values(step(ap, gcs, 3.45))[6] == 1000  # only the GCS's system overrides


def test_that_frames_for_the_companion_are_forwarded_not_answered_and_its_replies_go_back() -> None:
    """Routing on the one link: the GCS's command to component 191 and the companion's ack and text."""
    ap = ArduPilotCopter(boot_t_s=-5.0)
    gcs = Client()
    companion = mav2.MAVLink(None, srcSystem=1, srcComponent=191)
    step(ap, gcs, 0.0)
    to_companion = gcs.frame(gcs.enc.command_long_encode(1, 191, 92, 0, 1, 0, 0, 0, 0, 0, 0))
    ap.receive(to_companion, 0.1)
    out = ap.outgoing(0.1, HOVER_TRUTH)
    assert to_companion in out  # the very frame, source 255/190 kept
    assert not [m for m in gcs.decode(out) if m.get_type() == "COMMAND_ACK"]  # not the autopilot's to ack
    ack = bytes(companion.command_ack_encode(92, 0, 0, 0, 255, 190).pack(companion))
    text = bytes(companion.statustext_encode(4, b"companion engaged").pack(companion))
    beat = bytes(companion.heartbeat_encode(18, 8, 0, 0, 4).pack(companion))
    for frame in (ack, text, beat):
        ap.receive(frame, 0.2)
    out = ap.outgoing(0.2, HOVER_TRUTH)
    assert ack in out and text in out and beat not in out  # broadcasts of other components stay
    assert ap.stats.frames_forwarded == 3
    ap.receive(gcs.command(mav2.MAV_CMD_DO_SET_MODE, CUSTOM, float(CopterMode.GUIDED_NOGPS)), 0.3)
    assert acks(step(ap, gcs, 0.3), mav2.MAV_CMD_DO_SET_MODE) == [mav2.MAV_RESULT_ACCEPTED]  # ours: handled
    assert ap.mode is CopterMode.GUIDED_NOGPS and ap.events[-1].source is ChangeSource.GCS


# --------------------------------------------------------------------------- real time over UDP


@pytest.fixture
def ardupilot_link() -> Iterator[tuple[RealTimeDriver, Any]]:
    """A real-time ArduCopter listening on an ephemeral port, a pymavlink ``udpout`` client on it."""
    endpoint = UdpEndpoint()
    port = endpoint.local_address[1]
    driver = RealTimeDriver(ArduPilotCopter(boot_t_s=-5.0), endpoint)  # first TIMESYNC request at t = 5 s
    conn = gcs_connection(f"udpout:127.0.0.1:{port}")
    conn.mav.heartbeat_send(mav2.MAV_TYPE_GCS, mav2.MAV_AUTOPILOT_INVALID, 0, 0, 0)  # let it learn the peer
    with heard(driver, conn) as link:
        yield link


@pytest.mark.integration
def test_that_a_pymavlink_client_sees_heartbeats_streams_intervals_and_timesync_over_udp(
    ardupilot_link: tuple[RealTimeDriver, Any],
) -> None:
    driver, conn = ardupilot_link
    quiet = collect(conn, 2.1)
    assert {m.get_type() for _, m in quiet} == {"HEARTBEAT"}
    beats = [m for _, m in quiet]
    assert all(
        b.autopilot == mav2.MAV_AUTOPILOT_ARDUPILOTMEGA and b.type == mav2.MAV_TYPE_QUADROTOR for b in beats
    )
    conn.mav.request_data_stream_send(1, 1, mav2.MAV_DATA_STREAM_EXTRA1, 20, 1)
    conn.mav.request_data_stream_send(1, 1, mav2.MAV_DATA_STREAM_RAW_SENSORS, 10, 1)
    for msg_id, hz in ((31, 100.0), (105, 200.0)):  # ATTITUDE_QUATERNION, HIGHRES_IMU (capped at 50 Hz)
        conn.mav.command_long_send(
            1, 1, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 1e6 / hz, 0, 0, 0, 0, 0
        )
        assert wait_ack(conn, mav2.MAV_CMD_SET_MESSAGE_INTERVAL) == mav2.MAV_RESULT_ACCEPTED
    samples = collect(conn, 2.2)
    measured = {
        mtype: rate_hz(samples, mtype)
        for mtype in ("ATTITUDE", "SIMSTATE", "RAW_IMU", "ATTITUDE_QUATERNION", "HIGHRES_IMU")
    }
    print(f"ArduPilot over UDP, measured rates (Hz): {measured}")
    for mtype, want in (
        ("ATTITUDE", 20.0),
        ("SIMSTATE", 20.0),
        ("RAW_IMU", 10.0),
        ("ATTITUDE_QUATERNION", 100.0),
        ("HIGHRES_IMU", 50.0),
    ):
        assert want * 0.9 <= measured[mtype] <= want * 1.1, mtype
    heartbeat_rate = rate_hz(quiet + samples, "HEARTBEAT")
    assert 0.9 <= heartbeat_rate <= 1.1
    reply, rtt, sent = timesync_round_trip(conn)
    print(f"ArduPilot heartbeat {heartbeat_rate:.3f} Hz, TIMESYNC round trip {rtt * 1e3:.2f} ms")
    assert rtt < 0.05 and reply.tc1 * 1e-9 == pytest.approx(sent - driver.t0 + 5.0, abs=0.05)


@pytest.mark.integration
def test_that_arming_modes_attitude_targets_and_guid_timeout_work_over_udp(
    ardupilot_link: tuple[RealTimeDriver, Any],
) -> None:
    driver, conn = ardupilot_link
    conn.mav.command_long_send(
        1, 1, mav2.MAV_CMD_DO_SET_MODE, 0, CUSTOM, float(CopterMode.GUIDED), 0, 0, 0, 0, 0
    )
    assert wait_ack(conn, mav2.MAV_CMD_DO_SET_MODE) == mav2.MAV_RESULT_FAILED
    conn.mav.command_long_send(1, 1, mav2.MAV_CMD_DO_SET_MODE, 0, CUSTOM, 20.0, 0, 0, 0, 0, 0)
    assert wait_ack(conn, mav2.MAV_CMD_DO_SET_MODE) == mav2.MAV_RESULT_ACCEPTED
    conn.mav.command_long_send(1, 1, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    assert wait_ack(conn, mav2.MAV_CMD_COMPONENT_ARM_DISARM) == mav2.MAV_RESULT_ACCEPTED
    beat = wait_for(
        conn, lambda m: m.get_type() == "HEARTBEAT" and m.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED, 1.5
    )
    assert beat.custom_mode == int(CopterMode.GUIDED_NOGPS)

    def send_target(thrust: float) -> float:
        conn.mav.set_attitude_target_send(0, 1, 1, 7, list(Q_TARGET), 0.0, 0.0, 0.0, thrust)
        return time.monotonic() - driver.t0

    send_target(0.7)
    time.sleep(0.05)
    d = driver.demand()
    assert d.kind is DemandKind.ATTITUDE_CLIMB_RATE and d.climb_rate_m_s == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_allclose(d.q_body_to_ned, Q_TARGET, atol=1e-6)
    conn.mav.param_set_send(1, 1, b"GUID_OPTIONS", 8.0, mav2.MAV_PARAM_TYPE_INT32)
    value = wait_for(conn, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "GUID_OPTIONS")
    assert value.param_value == 8.0
    last = send_target(0.42)
    time.sleep(0.05)
    d = driver.demand()
    assert d.kind is DemandKind.ATTITUDE_THROTTLE and d.throttle == pytest.approx(0.42, abs=1e-6)
    deadline = time.monotonic() + 4.0
    failsafes: list[Any] = []
    while not failsafes and time.monotonic() < deadline:
        time.sleep(0.01)
        with driver.lock:
            failsafes = [e for e in driver.ap.events if e.kind is EventKind.FAILSAFE]
    assert failsafes, "no GUID_TIMEOUT fallback"
    print(f"ArduPilot GUID_TIMEOUT fired {failsafes[0].t_s - last:.4f} s after the last target")
    # the driver stamps a datagram with its loop's start, up to one 1 ms period before it was sent
    assert 3.0 - 2e-3 <= failsafes[0].t_s - last <= 3.1
    d = driver.demand()  # level at the attitude target's heading (40°), not the vehicle's (YAW0)
    assert d.kind is DemandKind.LEVEL_HOLD and d.yaw_rad == pytest.approx(math.radians(40.0))
    assert abs(d.yaw_rad - YAW0) > 0.1
    with driver.lock:
        assert driver.ap.mode is CopterMode.GUIDED_NOGPS and driver.ap.armed
    beat = wait_for(conn, lambda m: m.get_type() == "HEARTBEAT", 1.5)
    assert beat.custom_mode == 20 and beat.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED  # unchanged
