"""The autopilot's velocity and its aiding as the real ArduCopter SITL and PX4 SIH sent them, GPS then none.

Recorded with the product's MavlinkLink asking for ``ARDUPILOT_VELOCITY_STREAMS`` / ``PX4_VELOCITY_STREAMS``
(``tests/data/autopilots/README.md``): each autopilot on the ground, disarmed, its estimator fusing its
simulated GPS, then GPS denied by a parameter (ArduCopter ``SIM_GPS1_ENABLE 0``, PX4 SIH
``SIM_GPS_USED 0``) and 15–20 s more. What they show, and what the decoder must make of it:

- ArduCopter's EKF3 keeps POS_HORIZ_ABS (GPS navigation) for 7.3 s after the GPS is gone (its GPS
  timeout), then drops it; VELOCITY_HORIZ stays set in the constant-position mode after, and
  LOCAL_POSITION_NED stops 15 s after the denial ("EKF3 IMU0 stopped aiding"); its velocity, at rest,
  drifts to 0.15 m/s in the 7.3 s it is still flagged aided;
- PX4's EKF2 drops VELOCITY_HORIZ 5.3 s after (EKF2's GNSS timeout) and PRED_POS_HORIZ_REL 2 s later;
  meanwhile the ODOMETRY velocity sigma it reports grows from 0.12 to 0.5 m/s, and once it is in its
  constant-position mode that sigma is small again (0.03 m/s: the velocity is held at zero), quality 0
  throughout: the sigma alone would mislead, the flags do not.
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


def test_that_real_arducopter_is_aided_in_gps_navigation_until_ekf3_drops_it(
    arducopter: tuple[list[AutopilotVelocitySample], float],
) -> None:
    samples, t_deny = arducopter
    first, last = aided_span(samples)
    assert last - t_deny == pytest.approx(7.3, abs=0.5)  # EKF3's GPS timeout: dead-reckoned meanwhile
    after = [s for s in samples if s.t_s > last]
    assert after and all(s.aiding is VelocityAiding.NOT_AIDED for s in after)
    assert all(s.aided for s in samples if first <= s.t_s <= last)
    assert all(s.std_m_s is None for s in samples)  # LOCAL_POSITION_NED carries no sigma
    # at rest on the ground: still while the GPS is fused; dead-reckoned after the denial, still flagged
    # aided, it drifts (0.15 m/s north and east by the time EKF3 drops the flag): the companion fuses
    # that for EKF3's GPS timeout, a limit of reading the flags
    assert all(abs(v) < 0.05 for s in samples if s.t_s < t_deny for v in s.v_ned_m_s)
    drift = max(abs(v) for s in samples if t_deny < s.t_s <= last for v in s.v_ned_m_s[:2])
    assert 0.1 < drift < 0.2
    assert samples[-1].t_s - t_deny == pytest.approx(15.1, abs=0.5)  # then LOCAL_POSITION_NED stops


def test_that_real_px4_is_aided_until_ekf2_stops_fusing_gnss_and_its_sigma_alone_would_mislead(
    px4: tuple[list[AutopilotVelocitySample], float],
) -> None:
    samples, t_deny = px4
    _, last = aided_span(samples)
    assert last - t_deny == pytest.approx(5.3, abs=0.5)  # EKF2's GNSS timeout
    dead_reckoning = [s.std_m_s for s in samples if t_deny < s.t_s <= last]
    assert max(s for s in dead_reckoning if s is not None) > 0.3  # the sigma grew as it dead-reckoned
    held = [s for s in samples if s.t_s > last + 3.0]  # EKF2 holding the velocity at zero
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
    assert switches[1].t_s > t_deny and "not aided" in switches[1].why
