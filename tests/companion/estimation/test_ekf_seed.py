"""The EKF started in the air: seeded from the autopilot's velocity and attitude, or not.

The SITL vehicle cruises north at 0.44 m/s (the speed the issue's real PX4 flight had when the
companion started) under the emulated autopilot's inner loop; the filter starts 20 s into the
cruise on the SITL IMU, barometer and autopilot attitude (fused, as the product's config does),
never fed the autopilot's velocity after its start. Seeded (``Ekf.seeded_in_flight``, from the
autopilot's attitude and its velocity with 0.05 m/s of noise), it reads the speed at once; started
as on the ground (levelled from gravity, at zero velocity), it reads zero and the drag pulls it in
only over seconds (``1/k`` ≈ 2.6 s), while the law would fly it.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.estimation import Ekf, EkfConfig, attitude_from_gravity
from tests.companion.estimation.test_ekf import (
    AutopilotEvent,
    BaroEvent,
    ImuEvent,
    Plan,
    Recording,
    _event_time_s,
    fly,
)

SPEED_M_S = 0.44
START_S = 20.0  # into the cruise: the ramp (2 s) and the autopilot's loop settled
CONFIG = EkfConfig(fuse_autopilot_attitude=True)


@pytest.fixture(scope="module")
def cruise() -> Recording:
    plan = Plan(
        duration_s=START_S + 6.0,
        ground_s=0.0,
        cruise_start_s=0.0,
        speed_m_s=SPEED_M_S,
        turns=(),
        climbs=(),
    )
    return fly(plan, seed=2, autopilot=True)


def speed_errors(rec: Recording, seeded: bool) -> tuple[np.ndarray, np.ndarray]:
    """The horizontal velocity error after each IMU sample from ``START_S`` on, and its times."""
    events = [e for e in rec.events if _event_time_s(e) >= START_S]
    first_ap = next(e for e in events if isinstance(e, AutopilotEvent))
    first_imu = next(e for e in events if isinstance(e, ImuEvent))
    t0 = first_imu.sample.t_s
    if seeded:
        ekf = Ekf.seeded_in_flight(CONFIG, t0, first_ap.q_body_to_ned, first_ap.v_ned_m_s)
    else:
        ekf = Ekf(CONFIG, t0, attitude_from_gravity(first_imu.sample.accel_frd_m_s2, 0.0))
    t, err = [], []
    for e in events:
        if isinstance(e, ImuEvent) and e.sample.t_s > t0:
            ekf.step_imu(e.sample)
            s = ekf.state()
            j = rec.index(np.array([s.t_s]))[0]
            t.append(s.t_s - t0)
            err.append(float(np.linalg.norm(s.v_ned_m_s[:2] - rec.v_ned[j, :2])))
        elif isinstance(e, BaroEvent):
            ekf.update_baro(e.sample)
        elif isinstance(e, AutopilotEvent):
            ekf.update_autopilot_attitude(e.t_s, e.q_body_to_ned)
    return np.array(t), np.array(err)


def test_that_the_cruise_flies_the_speed_of_the_issue(cruise: Recording) -> None:
    j = cruise.index(np.array([START_S]))[0]
    assert float(np.linalg.norm(cruise.v_ned[j, :2])) == pytest.approx(SPEED_M_S, abs=0.02)


# the seed's horizontal error is the norm of two 0.05 m/s noises: 0.15 m/s is three of its sigmas
TOLERANCE_M_S = 0.15


def test_that_a_filter_seeded_in_flight_reads_the_speed_at_once(cruise: Recording) -> None:
    """Within the tolerance from its first sample and through the first 5 s."""
    t, err = speed_errors(cruise, seeded=True)
    assert float(np.max(err[t < 5.0])) < TOLERANCE_M_S, float(np.max(err[t < 5.0]))


def test_that_a_filter_started_as_on_the_ground_does_not(cruise: Recording) -> None:
    """Zero velocity: off by nearly the whole speed at once, and beyond the tolerance for 5 s."""
    t, err = speed_errors(cruise, seeded=False)
    assert err[0] > 0.8 * SPEED_M_S, err[0]
    assert float(np.min(err[t < 5.0])) > TOLERANCE_M_S, float(np.min(err[t < 5.0]))
