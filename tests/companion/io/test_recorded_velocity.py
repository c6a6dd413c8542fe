"""The autopilot's velocity and its aiding as the real ArduCopter SITL and PX4 SIH sent them, GPS then none.

Recorded with the product's MavlinkLink asking for ``ARDUPILOT_VELOCITY_STREAMS`` / ``PX4_VELOCITY_STREAMS``
(``tests/data/autopilots/README.md``): each autopilot on the ground, disarmed, its estimator fusing its
simulated GPS, then GPS denied by a parameter (ArduCopter ``SIM_GPS1_ENABLE 0``, PX4 SIH
``SIM_GPS_USED 0``) and 15–20 s more. What they show, and what the decoder must make of it:

- the GPS_RAW_INT fix drops 0.3 s after the denial (ArduCopter's SITL GPS: RTK fixed, 6, to none, 1);
- ArduCopter's EKF3 keeps POS_HORIZ_ABS (GPS navigation) for 7.3 s after it (its GPS timeout), then
  drops it; VELOCITY_HORIZ stays set in the constant-position mode after, and LOCAL_POSITION_NED
  stops 15 s after the denial ("EKF3 IMU0 stopped aiding"); its velocity, at rest, drifts to 0.15 m/s
  in the 7.3 s it is still flagged aided: the decoder reads GPS_LOST there, from the fix;
- PX4's EKF2 drops VELOCITY_HORIZ 5.3 s after (EKF2's GNSS timeout) and PRED_POS_HORIZ_REL 2 s later;
  meanwhile the ODOMETRY velocity sigma it reports grows from 0.12 to 0.5 m/s, and once it is in its
  constant-position mode that sigma is small again (0.03 m/s: the velocity is held at zero), quality 0
  throughout: the sigma alone would mislead, the flags and the fix do not.
"""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from companion.estimation.velocity_source import (
    VelocityInUse,
    VelocitySelector,
    VelocitySource,
    VelocitySourceConfig,
)
from companion.io.mavlink_link import ARDUPILOT_VELOCITY_STREAMS, PX4_VELOCITY_STREAMS, StreamRequest
from companion.measurements import AutopilotVelocitySample, VelocityAiding
from tests.tlog_replay import LinkReplay, Record, messages, read_tlog

ARDUCOPTER = "arducopter_plus_gps_loss.tlog"
PX4 = "px4_sih_gps_loss.tlog"


def denied_at(records: list[Record], param: str) -> float:
    """When the autopilot echoed the GPS-denying parameter (its arrival, Unix seconds)."""
    return next(m._timestamp for m in messages(records, "PARAM_VALUE") if m.param_id == param)


def replayed(records: list[Record], streams: tuple[StreamRequest, ...]) -> list[AutopilotVelocitySample]:
    """The link's velocity samples of the recording, its clock synced from a recorded TIMESYNC answer."""
    answer = next(m for m in messages(records, "TIMESYNC") if m.tc1 != 0)

    async def run() -> list[AutopilotVelocitySample]:
        got: list[Any] = []
        async with LinkReplay(records, streams=streams) as rp:
            ts1 = round(answer._timestamp * 1e9)  # as if asked and answered at once, on arrival
            rp.link.timesync.on_request_sent(ts1)
            assert rp.link.timesync.on_response(ts1, int(answer.tc1), ts1)
            rp.link.on_sample(got.append)
            rp.feed_all()
        return [s for s in got if isinstance(s, AutopilotVelocitySample)]

    return asyncio.run(asyncio.wait_for(run(), 60.0))


@pytest.fixture(scope="module")
def arducopter() -> tuple[list[AutopilotVelocitySample], float]:
    records = read_tlog(ARDUCOPTER)
    return replayed(records, ARDUPILOT_VELOCITY_STREAMS), denied_at(records, "SIM_GPS1_ENABLE")


@pytest.fixture(scope="module")
def px4() -> tuple[list[AutopilotVelocitySample], float]:
    records = read_tlog(PX4)
    return replayed(records, PX4_VELOCITY_STREAMS), denied_at(records, "SIM_GPS_USED")


def aided_span(samples: list[AutopilotVelocitySample]) -> tuple[float, float]:
    """The first and last instants of the samples read as aided."""
    aided = [s.t_s for s in samples if s.aided]
    return aided[0], aided[-1]


def test_that_real_arducopter_is_not_aided_once_its_gps_loses_the_fix_though_ekf3_still_says_so(
    arducopter: tuple[list[AutopilotVelocitySample], float],
) -> None:
    samples, t_deny = arducopter
    first, last = aided_span(samples)
    assert 0.0 < last - t_deny < 0.5  # GPS_RAW_INT: RTK fix (6) to none (1) 0.3 s after the denial
    assert all(s.aided for s in samples if first <= s.t_s <= last)
    assert all(s.std_m_s is None for s in samples)  # LOCAL_POSITION_NED carries no sigma
    assert all(abs(v) < 0.05 for s in samples if s.aided for v in s.v_ned_m_s)  # at rest on the ground
    # EKF3 keeps POS_HORIZ_ABS (GPS navigation) for its GPS timeout, dead-reckoning a velocity that
    # drifts to 0.15 m/s at rest: without GPS_RAW_INT that would be fused as aided
    lost = [s for s in samples if s.aiding is VelocityAiding.GPS_LOST]
    assert lost[-1].t_s - t_deny == pytest.approx(7.3, abs=0.5)
    drift = max(abs(v) for s in lost for v in s.v_ned_m_s[:2])
    assert 0.1 < drift < 0.2
    after = [s for s in samples if s.t_s > lost[-1].t_s]
    assert after and all(s.aiding is VelocityAiding.NOT_AIDED for s in after)  # then the flags too
    assert samples[-1].t_s - t_deny == pytest.approx(15.1, abs=0.5)  # and LOCAL_POSITION_NED stops


def test_that_real_px4_is_not_aided_once_its_gps_loses_the_fix_and_its_sigma_alone_would_mislead(
    px4: tuple[list[AutopilotVelocitySample], float],
) -> None:
    samples, t_deny = px4
    _, last = aided_span(samples)
    assert 0.0 < last - t_deny < 1.0  # GPS_RAW_INT lost the fix within a second
    lost = [s for s in samples if s.aiding is VelocityAiding.GPS_LOST]
    assert lost[-1].t_s - t_deny == pytest.approx(5.3, abs=0.7)  # EKF2's GNSS timeout: then the flags
    assert max(s.std_m_s for s in lost if s.std_m_s is not None) > 0.3  # its sigma grew, dead-reckoning
    held = [s for s in samples if s.t_s > lost[-1].t_s + 3.0]  # EKF2 holding the velocity at zero
    assert held and all(not s.aided for s in held)
    assert all(s.std_m_s is not None and s.std_m_s < 0.05 for s in held)  # small sigma, not aided


@pytest.mark.parametrize("which", ["arducopter", "px4"])
def test_that_auto_follows_the_real_autopilots_aiding_with_one_switch_each_way(
    which: str, request: pytest.FixtureRequest
) -> None:
    samples, t_deny = request.getfixturevalue(which)
    sel = VelocitySelector(VelocitySourceConfig(VelocitySource.AUTO))
    for s in samples:  # one step per sample, at its arrival (its stamp + the link's latency, ~0)
        sel.select([s], s.t_s)
    switches = sel.drain_switches()
    assert [(s.was, s.now) for s in switches] == [
        (VelocityInUse.DRAG, VelocityInUse.AUTOPILOT),
        (VelocityInUse.AUTOPILOT, VelocityInUse.DRAG),
    ]
    assert 0.0 < switches[1].t_s - t_deny < 1.0 and "lost its fix" in switches[1].why
