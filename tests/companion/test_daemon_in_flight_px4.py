"""The in-flight start on real PX4 traffic: 1.5 s of a PX4 SIH cruise north at 0.4 m/s (PX4 main,
``px4_sitl_nofft``, SIH quadx, AUTO.LOITER repositioning at 0.5 m/s), recorded on its onboard link
with the SIH display link's truth (``HIL_STATE_QUATERNION``) beside it:
``data/px4_sih_cruise_0p45_1p5s.tlog``.

The daemon takes PX4's LOCAL_POSITION_NED and EXTENDED_SYS_STATE (in the air) as they come, so the
core it starts reads PX4's velocity at its first IMU sample. The start can be no better than PX4's
own estimate, which is off SIH's truth by 0.12 m/s north and 0.17 east at that instant (0.23 m/s;
tested below 0.25); a core started as on the ground reads zero, off by the whole 0.39 m/s. (What the
filter does over the next seconds on SIH's IMU, whose noise is ~100 times what it assumes, is the
EKF noise work's, not the start's.)
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from pymavlink import mavutil

from companion.daemon import Daemon
from companion.measurements import ImuSample
from companion.pipeline import PipelineInputs
from tests.companion.test_daemon_guard import Clock, config, daemon

DATA = Path(__file__).resolve().parent / "data" / "px4_sih_cruise_0p45_1p5s.tlog"


def recorded() -> list[tuple[float, Any]]:
    """(wall time, message) of the recording, in order."""
    log = mavutil.mavlink_connection(str(DATA), dialect="common")
    out = []
    while (msg := log.recv_match()) is not None:
        out.append((float(msg._timestamp), msg))
    return out


def truth_speed_at(messages: list[tuple[float, Any]], wall_s: float) -> np.ndarray:
    """SIH's true horizontal velocity nearest to ``wall_s``."""
    truth = [(t, m) for t, m in messages if m.get_type() == "HIL_STATE_QUATERNION"]
    _, m = min(truth, key=lambda tm: abs(tm[0] - wall_s))
    return np.array([m.vx, m.vy]) * 0.01


def feed(d: Daemon, clock: Clock, messages: list[tuple[float, Any]]) -> tuple[float, ImuSample]:
    """The onboard link's messages into the daemon until its core starts; the wall time then and the
    first IMU sample after it."""
    for wall, m in messages:
        clock.t = wall
        kind = m.get_type()
        if kind == "HIL_STATE_QUATERNION":
            continue  # the truth, not the companion's
        if kind == "HIGHRES_IMU":
            sample = ImuSample(
                m.time_usec * 1e-6, np.array([m.xgyro, m.ygyro, m.zgyro]), np.array([m.xacc, m.yacc, m.zacc])
            )
            if d.pipeline is not None:
                return wall, sample
            d.on_sample(sample)
        elif kind == "ATTITUDE_QUATERNION":
            d.on_sample(
                SimpleNamespace(t_s=m.time_boot_ms * 1e-3, q_body_to_ned=np.array([m.q1, m.q2, m.q3, m.q4]))
            )
        else:
            d.on_message(m)
        d.state.last_frame_s = clock.t  # the cameras are fresh
        if wall > messages[0][0] + 0.5:  # half a second of traffic first
            d.start_pipeline_when_healthy()
    raise AssertionError("the core never started on the recording")


def first_velocity_error(in_flight: bool) -> tuple[float, Daemon]:
    d, clock, _, _ = daemon(config(engage={"rest_s": 2.0}))
    d.pipeline_factory = None  # the real core
    messages = recorded()
    if not in_flight:
        d.supervisor.landed_state_arrived(True)  # as if on the ground
        d.on_message = lambda m: None  # type: ignore[method-assign]
    wall, sample = feed(d, clock, messages)
    assert d.pipeline is not None
    d.state.imu.clear()  # the samples before the start: the core starts on the next
    d.pipeline.step(PipelineInputs(sample.t_s, imu=[sample]))
    assert d.pipeline.ekf is not None
    v = np.asarray(d.pipeline.ekf.state().v_ned_m_s[:2])
    return float(np.linalg.norm(v - truth_speed_at(messages, wall))), d


def test_that_the_recording_is_a_cruise_at_0p4_m_s_in_the_air() -> None:
    messages = recorded()
    speeds = [
        np.linalg.norm([m.vx, m.vy]) * 0.01 for _, m in messages if m.get_type() == "HIL_STATE_QUATERNION"
    ]
    assert min(speeds) > 0.35 and max(speeds) < 0.5
    assert {m.landed_state for _, m in messages if m.get_type() == "EXTENDED_SYS_STATE"} == {2}  # in air


def test_that_a_core_started_on_px4s_traffic_in_the_air_reads_px4s_speed_at_once() -> None:
    err, d = first_velocity_error(in_flight=True)
    assert d.pipeline is not None and d.pipeline.in_flight is not None
    assert not d.supervisor.at_rest(d.clock())  # moving: no rest
    assert d.pipeline.in_flight.v_ned_m_s == d.supervisor.state.autopilot_v_ned_m_s  # PX4's, as sent
    assert err < 0.25, err


def test_that_one_started_as_on_the_ground_is_off_by_the_whole_speed() -> None:
    err, d = first_velocity_error(in_flight=False)
    assert d.pipeline is not None and d.pipeline.in_flight is None
    assert err > 0.35, err
