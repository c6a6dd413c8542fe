"""The bridge's pose reader and request bookkeeping against what the real SITLs sent (recorded tlogs)."""

from __future__ import annotations

import copy
import itertools
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.geometry import quat_to_rotation
from sitl.external_cameras import PoseDecoder, PoseSample, PoseTrack, StreamRequests, sim_state_lat_lon
from sitl.mavlink_autopilot import HomePosition, global_to_ned
from tests.tlog_replay import messages, read_tlog

# both SITLs were started with this home (their simulated ground): the world's origin, --home
HOME = HomePosition(-35.363262, 149.165237, 584.0)
FLOAT32_DEGE7_STEP_M = 32 * 1e-7 * math.pi / 180.0 * 6_378_137.0  # float32 at 3.5e8: 32 degE7 ≈ 0.36 m


def hover_records() -> list:
    return read_tlog("arducopter_plus_hover_sim_state.tlog")


def decoded(msgs: list) -> list[PoseSample]:
    decoder = PoseDecoder(home=HOME)
    out = [decoder.feed(m, m._timestamp) for m in msgs]
    return [s for s in out if s is not None]


def test_that_real_arducopter_sim_state_floats_carry_dege7_and_the_ints_the_fine_position() -> None:
    """As ArduPilot's SIM::sim_state_send fills it: lat/lon floats ×1e7, lat_int/lon_int 1e-7°."""
    for m in messages(hover_records(), "SIM_STATE"):
        assert abs(m.lat - m.lat_int) <= 32 and abs(m.lon - m.lon_int) <= 64  # float32 rounding only
        assert sim_state_lat_lon(m, HOME) == (m.lat_int / 1e7, m.lon_int / 1e7)


def test_that_the_pose_from_real_sim_state_is_where_arducopters_own_estimate_puts_it() -> None:
    """The true pose (SIM_STATE) against the EKF's GLOBAL_POSITION_INT of the same second: within the
    estimate's error (decimetres), which a degrees/degE7 or a metres/millimetres mix-up would exceed
    by orders of magnitude."""
    records = hover_records()
    poses = decoded(messages(records, "SIM_STATE"))
    assert len(poses) >= 40
    truth = np.mean([p.p_ned_m for p in poses], axis=0)
    ekf = np.mean(
        [
            global_to_ned(HOME, g.lat / 1e7, g.lon / 1e7, g.alt / 1e3)
            for g in messages(records, "GLOBAL_POSITION_INT")
        ],
        axis=0,
    )
    assert -truth[2] == pytest.approx(2.54, abs=0.02)  # hovering ≈ 2.5 m above the ground it was given
    assert np.linalg.norm(truth[:2] - ekf[:2]) < 0.5
    assert abs(truth[2] - ekf[2]) < 0.15
    for p in poses:
        assert float(np.linalg.norm(p.q_body_to_ned)) == pytest.approx(1.0, abs=1e-9)
        tilt_deg = math.degrees(math.acos(min(1.0, quat_to_rotation(p.q_body_to_ned)[2, 2])))
        assert tilt_deg < 2.0  # level hover
        assert p.v_ned_m_s is not None and float(np.linalg.norm(p.v_ned_m_s)) < 0.5


def test_that_without_lat_int_the_real_dege7_floats_are_read_as_dege7() -> None:
    """An older sender without the MAVLink 2 extension: the floats, read as degE7, within float32's step."""
    for m in messages(hover_records(), "SIM_STATE"):
        fine = global_to_ned(HOME, *sim_state_lat_lon(m, HOME), m.alt)
        old = copy.copy(m)
        old.lat_int, old.lon_int = 0, 0
        coarse = global_to_ned(HOME, *sim_state_lat_lon(old, HOME), m.alt)
        assert np.linalg.norm(coarse - fine) <= FLOAT32_DEGE7_STEP_M


def test_that_the_track_of_the_real_sim_state_is_smooth_where_its_positions_step() -> None:
    """Finding 7 on real data: the recorded positions move in 1e-7° (≈ 1 cm) steps; the track, sampled
    every millisecond as a camera could be, never jumps by more than a millimetre."""
    poses = decoded(messages(hover_records(), "SIM_STATE"))
    raw_steps = [float(np.linalg.norm(b.p_ned_m - a.p_ned_m)) for a, b in itertools.pairwise(poses)]
    assert max(raw_steps) > 0.005  # the quantisation is in the real data
    track, last = PoseTrack(), None
    t_s, t_end_s, i = poses[0].t_arrival_s, poses[-1].t_arrival_s, 0
    while t_s <= t_end_s:
        while i < len(poses) and poses[i].t_arrival_s <= t_s:
            track.add(poses[i])
            i += 1
        pose = track.at(t_s)
        assert pose is not None
        if last is not None:
            assert float(np.linalg.norm(pose.p_ned_m - last)) < 0.001
        last = pose.p_ned_m
        t_s += 0.001


def test_that_the_pose_from_real_px4_hil_state_quaternion_is_the_ground_at_home() -> None:
    """SIH's display link at rest: degE7 lat/lon, mm altitude, quaternion (−1, 0, 0, 0): origin, level."""
    msgs = messages(read_tlog("px4_sih_display_hil_state.tlog"), "HIL_STATE_QUATERNION")
    poses = decoded(msgs)
    assert len(poses) == len(msgs) >= 40
    for p in poses:
        assert np.linalg.norm(p.p_ned_m) < 0.05  # SIH rests on the ground it was given as home
        assert np.allclose(quat_to_rotation(p.q_body_to_ned), np.eye(3), atol=1e-6)


def test_that_the_real_arducopter_refusal_stops_the_bridge_asking_for_that_message() -> None:
    """Finding 6: the STATUSTEXT and the DENIED ack as real ArduCopter sent them, in its order."""
    records = read_tlog("arducopter_plus_connect.tlog")
    hil_state = mav2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
    requests = StreamRequests()
    requests.start_round([(hil_state, 50.0)])
    assert requests.next_request(0.0) == (hil_state, 50.0)
    refused = []
    for m in messages(records, "STATUSTEXT", "COMMAND_ACK"):
        if m.get_type() == "STATUSTEXT":
            refused.append(requests.on_statustext(str(m.text)))
        elif m.command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL and m.result != mav2.MAV_RESULT_ACCEPTED:
            refused.append(requests.on_ack(m.result))
    assert [r for r in refused if r is not None] == [hil_state]  # once, whichever came first
    for round_s in (5.0, 10.0, 15.0):
        requests.start_round([(hil_state, 50.0)])
        assert requests.next_request(round_s) is None
