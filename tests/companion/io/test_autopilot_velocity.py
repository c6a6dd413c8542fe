"""The autopilot's velocity estimate and its aiding, decoded as ArduPilot's and PX4's estimators set them."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.geometry import euler_to_quat
from companion.io.mavlink.velocity import (
    EKF_GPS_GLITCHING,
    VelocityDecoder,
    ardupilot_aiding,
    decode_velocity,
    px4_aiding,
)
from companion.io.mavlink_link import ARDUPILOT_VELOCITY_STREAMS, PX4_VELOCITY_STREAMS, MavlinkLink
from companion.measurements import AutopilotVelocitySample, VelocityAiding
from tests.companion.io.test_mavlink_link import Clock, close, opened

ENC = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
ZERO21 = [0.0] * 21

# ArduPilot EKF3 (AP_NavEKF3_Control.cpp updateFilterStatus) in GPS navigation: attitude, velocities,
# relative and absolute position, height, predicted positions
AP_GPS_NAV = (
    mav2.EKF_ATTITUDE
    | mav2.EKF_VELOCITY_HORIZ
    | mav2.EKF_VELOCITY_VERT
    | mav2.EKF_POS_HORIZ_REL
    | mav2.EKF_POS_HORIZ_ABS
    | mav2.EKF_POS_VERT_ABS
    | mav2.EKF_PRED_POS_HORIZ_REL
    | mav2.EKF_PRED_POS_HORIZ_ABS
)
# ... dead-reckoning on the drag (EK3_DRAG_*) after GPS is lost: horiz_vel and horiz_pos_rel stay set
# (someHorizRefData and doingWindRelNav are true), horiz_pos_abs does not (no GPS navigation)
AP_DRAG_NAV = mav2.EKF_ATTITUDE | mav2.EKF_VELOCITY_HORIZ | mav2.EKF_VELOCITY_VERT | mav2.EKF_POS_HORIZ_REL
# ... with no horizontal aiding at all: constant-position mode
AP_NO_AIDING = mav2.EKF_ATTITUDE | mav2.EKF_VELOCITY_VERT | mav2.EKF_POS_VERT_ABS | mav2.EKF_CONST_POS_MODE
# PX4 EKF2 (get_ekf_soln_status) fusing GNSS
PX4_GNSS = (
    mav2.ESTIMATOR_ATTITUDE
    | mav2.ESTIMATOR_VELOCITY_HORIZ
    | mav2.ESTIMATOR_VELOCITY_VERT
    | mav2.ESTIMATOR_POS_HORIZ_REL
    | mav2.ESTIMATOR_POS_HORIZ_ABS
    | mav2.ESTIMATOR_POS_VERT_ABS
    | mav2.ESTIMATOR_PRED_POS_HORIZ_REL
    | mav2.ESTIMATOR_PRED_POS_HORIZ_ABS
)
# ... dead-reckoning after GNSS loss, before EKF2_NOAID_TOUT: velocity_horiz still set, no aiding source
PX4_DEAD_RECKONING = PX4_GNSS & ~(mav2.ESTIMATOR_PRED_POS_HORIZ_REL | mav2.ESTIMATOR_PRED_POS_HORIZ_ABS)


@pytest.mark.parametrize(
    ("flags", "aiding"),
    [
        (AP_GPS_NAV, VelocityAiding.AIDED),
        (AP_DRAG_NAV, VelocityAiding.NOT_AIDED),  # air-relative: not the ground velocity
        (AP_NO_AIDING, VelocityAiding.NOT_AIDED),
        (AP_GPS_NAV | mav2.EKF_CONST_POS_MODE, VelocityAiding.NOT_AIDED),
        (AP_GPS_NAV | EKF_GPS_GLITCHING, VelocityAiding.GLITCH),
        (AP_GPS_NAV | mav2.EKF_UNINITIALIZED, VelocityAiding.GLITCH),
    ],
)
def test_that_ardupilot_is_aided_only_in_gps_navigation(flags: int, aiding: VelocityAiding) -> None:
    assert ardupilot_aiding(flags) is aiding


@pytest.mark.parametrize(
    ("flags", "aiding"),
    [
        (PX4_GNSS, VelocityAiding.AIDED),
        (PX4_GNSS | mav2.ESTIMATOR_CONST_POS_MODE, VelocityAiding.AIDED),  # EKF2 at rest on the ground
        (PX4_DEAD_RECKONING, VelocityAiding.NOT_AIDED),
        (mav2.ESTIMATOR_ATTITUDE, VelocityAiding.NOT_AIDED),
        (PX4_GNSS | mav2.ESTIMATOR_GPS_GLITCH, VelocityAiding.GLITCH),
        (PX4_GNSS | mav2.ESTIMATOR_ACCEL_ERROR, VelocityAiding.GLITCH),
    ],
)
def test_that_px4_is_aided_only_while_a_horizontal_source_is_fused(
    flags: int, aiding: VelocityAiding
) -> None:
    assert px4_aiding(flags) is aiding


def odometry(
    v: tuple[float, float, float],
    *,
    frame: int = mav2.MAV_FRAME_LOCAL_NED,
    q: list[float] | None = None,
    vel_var: float = 0.04,
    quality: int = 0,
    t_us: int = 12_345_678,
) -> Any:
    cov = list(ZERO21)
    cov[0] = cov[6] = cov[11] = vel_var
    return ENC.odometry_encode(
        t_us,
        mav2.MAV_FRAME_LOCAL_NED,
        frame,
        0,
        0,
        0,
        q or [1, 0, 0, 0],
        *v,
        0,
        0,
        0,
        ZERO21,
        cov,
        0,
        1,
        quality,
    )


def test_that_px4_odometry_gives_the_ned_velocity_its_sigma_and_its_instant() -> None:
    d = decode_velocity(odometry((1.0, -2.0, 0.5), vel_var=0.0225))
    assert d is not None
    assert d.v_ned_m_s == pytest.approx((1.0, -2.0, 0.5))
    assert d.std_m_s == pytest.approx(0.15)
    assert d.t_autopilot_s == pytest.approx(12.345678)
    assert not d.failed


def test_that_a_body_frame_odometry_is_rotated_by_its_own_attitude() -> None:
    q = euler_to_quat(0.0, 0.0, math.pi / 2)  # heading east: body forward is NED east
    d = decode_velocity(odometry((2.0, 0.0, 0.0), frame=mav2.MAV_FRAME_BODY_FRD, q=[float(c) for c in q]))
    assert d is not None
    assert d.v_ned_m_s == pytest.approx((0.0, 2.0, 0.0), abs=1e-9)


def test_that_an_odometry_without_a_variance_has_no_sigma_and_quality_minus_one_is_a_failure() -> None:
    d = decode_velocity(odometry((1.0, 0.0, 0.0), vel_var=float("nan")))
    assert d is not None and d.std_m_s is None
    failed = decode_velocity(odometry((1.0, 0.0, 0.0), quality=-1))
    assert failed is not None and failed.failed
    sample = VelocityDecoder().sample(failed, 1.0, 1.0)
    assert sample.aiding is VelocityAiding.GLITCH and not sample.aided


@pytest.mark.parametrize("bad", [math.nan, math.inf, 150.0])
def test_that_a_non_finite_or_impossible_velocity_is_not_decoded(bad: float) -> None:
    assert decode_velocity(ENC.local_position_ned_encode(1000, 0, 0, 0, bad, 0, 0)) is None
    assert decode_velocity(odometry((0.0, bad, 0.0))) is None


def test_that_the_status_stands_for_its_timeout_then_is_unknown() -> None:
    dec = VelocityDecoder(status_timeout_s=1.5)
    assert dec.aiding(0.0) is VelocityAiding.NO_STATUS
    assert dec.status(ENC.ekf_status_report_encode(AP_GPS_NAV, 0.1, 0.1, 0.1, 0, 0, 0), 10.0)
    assert dec.aiding(11.4) is VelocityAiding.AIDED
    assert dec.aiding(11.6) is VelocityAiding.NO_STATUS
    assert not dec.status(ENC.heartbeat_encode(2, 3, 0, 0, 0), 12.0)


def gps(fix: int) -> Any:
    return ENC.gps_raw_int_encode(1, fix, 0, 0, 0, 100, 100, 0, 0, 10 if fix >= 3 else 0)


def test_that_a_gps_that_loses_its_fix_ends_the_aiding_before_the_estimator_says_so() -> None:
    dec = VelocityDecoder(status_timeout_s=1.5)
    dec.status(ENC.ekf_status_report_encode(AP_GPS_NAV, 0.1, 0.1, 0.1, 0, 0, 0), 10.0)
    assert dec.gps(gps(mav2.GPS_FIX_TYPE_3D_FIX), 10.0)
    assert dec.aiding(10.1) is VelocityAiding.AIDED
    dec.gps(gps(mav2.GPS_FIX_TYPE_NO_FIX), 10.2)
    dec.status(ENC.ekf_status_report_encode(AP_GPS_NAV, 0.1, 0.1, 0.1, 0, 0, 0), 10.3)  # EKF3 still says GPS
    assert dec.aiding(10.3) is VelocityAiding.GPS_LOST
    dec.gps(gps(mav2.GPS_FIX_TYPE_3D_FIX), 11.0)
    assert dec.aiding(11.0) is VelocityAiding.AIDED


def test_that_a_gps_that_never_had_a_fix_leaves_the_flags_to_judge() -> None:
    dec = VelocityDecoder()
    dec.status(ENC.estimator_status_encode(1, PX4_GNSS, 0.1, 0.1, 0.1, 0, 0, 0, 0.5, 0.5), 1.0)
    dec.gps(gps(mav2.GPS_FIX_TYPE_NO_GPS), 1.0)  # none fitted, or indoors: aided by vision, say
    assert dec.aiding(1.1) is VelocityAiding.AIDED
    assert not dec.gps(ENC.heartbeat_encode(2, 3, 0, 0, 0), 1.2)


def synced(link: MavlinkLink, companion_s: float, autopilot_s: float) -> None:
    """One TIMESYNC round trip: autopilot time ``autopilot_s`` at companion time ``companion_s``."""
    ts1 = round(companion_s * 1e9)
    link.timesync.on_request_sent(ts1)
    assert link.timesync.on_response(ts1, round(autopilot_s * 1e9), ts1)


def frame(msg: Any) -> bytes:
    return bytes(msg.pack(ENC))


def test_that_the_link_delivers_arducopters_local_position_on_the_companion_clock_with_its_aiding() -> None:
    clock = Clock(100.0)
    link, loop = opened(clock, streams=ARDUPILOT_VELOCITY_STREAMS)
    got: list[Any] = []
    link.on_sample(got.append)
    try:
        synced(link, 100.0, 40.0)
        link.feed(frame(ENC.local_position_ned_encode(40_000, 0, 0, -2, 0.4, 0.1, -0.2)))
        link.feed(frame(ENC.ekf_status_report_encode(AP_GPS_NAV, 0.1, 0.1, 0.1, 0, 0, 0)))
        clock.t_s = 100.05
        link.feed(frame(ENC.local_position_ned_encode(40_050, 0, 0, -2, 0.5, 0.1, -0.2)))
        link.feed(frame(ENC.ekf_status_report_encode(AP_DRAG_NAV, 0.1, 0.1, 0.1, 0, 0, 0)))
        link.feed(frame(ENC.local_position_ned_encode(40_100, 0, 0, -2, 0.6, 0.1, -0.2)))
    finally:
        close(link, loop)
    vel = [s for s in got if isinstance(s, AutopilotVelocitySample)]
    assert [s.aiding for s in vel] == [
        VelocityAiding.NO_STATUS,
        VelocityAiding.AIDED,
        VelocityAiding.NOT_AIDED,
    ]
    assert [s.t_s for s in vel] == pytest.approx([100.0, 100.05, 100.1])
    assert vel[1].v_ned_m_s == pytest.approx((0.5, 0.1, -0.2))
    assert vel[1].std_m_s is None  # LOCAL_POSITION_NED carries none


def test_that_the_link_takes_px4s_odometry_with_its_sigma_and_estimator_status() -> None:
    clock = Clock(50.0)
    link, loop = opened(clock, streams=PX4_VELOCITY_STREAMS)
    got: list[Any] = []
    link.on_sample(got.append)
    try:
        synced(link, 50.0, 20.0)
        link.feed(frame(ENC.estimator_status_encode(19_990_000, PX4_GNSS, 0.1, 0.1, 0.1, 0, 0, 0, 0.5, 0.5)))
        link.feed(frame(odometry((1.0, 2.0, 0.0), vel_var=0.01, t_us=20_000_000)))
    finally:
        close(link, loop)
    (s,) = [s for s in got if isinstance(s, AutopilotVelocitySample)]
    assert s.aided and s.t_s == pytest.approx(50.0)
    assert s.std_m_s == pytest.approx(0.1)
    assert np.allclose(s.v_ned_m_s, (1.0, 2.0, 0.0))


def test_that_without_the_velocity_streams_the_link_decodes_no_velocity() -> None:
    clock = Clock(100.0)
    link, loop = opened(clock, streams=())
    got: list[Any] = []
    link.on_sample(got.append)
    try:
        synced(link, 100.0, 40.0)
        link.feed(frame(ENC.local_position_ned_encode(40_000, 0, 0, -2, 0.4, 0.1, -0.2)))
    finally:
        close(link, loop)
    assert not [s for s in got if isinstance(s, AutopilotVelocitySample)]
