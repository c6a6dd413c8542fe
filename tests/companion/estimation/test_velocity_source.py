"""Which velocity the estimator flies on: the selector's rules, and the estimator aided by the autopilot's
velocity against the drag model's, in wind (the physics first: the drag reads the air velocity)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.estimation import Ekf, EkfConfig
from companion.estimation.ekf import ImuNoiseMode
from companion.estimation.velocity_source import (
    VelocityInUse,
    VelocitySelector,
    VelocitySource,
    VelocitySourceConfig,
)
from companion.geometry import GRAVITY_M_S2, euler_to_quat, quat_to_rotation
from companion.measurements import AutopilotVelocitySample, ImuSample, VelocityAiding

AIDED, NOT_AIDED = VelocityAiding.AIDED, VelocityAiding.NOT_AIDED


def sample(
    t: float, aiding: VelocityAiding = AIDED, v: float = 1.0, std: float | None = None
) -> AutopilotVelocitySample:
    return AutopilotVelocitySample(t, (v, 0.0, 0.0), std, aiding)


def selector(source: VelocitySource, **kw: float) -> VelocitySelector:
    return VelocitySelector(VelocitySourceConfig(source, **kw))


def test_that_drag_fuses_nothing_whatever_arrives() -> None:
    sel = selector(VelocitySource.DRAG)
    assert sel.select([sample(1.0)], 1.0) == []
    assert sel.in_use is VelocityInUse.DRAG and not sel.switches


def test_that_auto_switches_to_the_autopilot_while_aided_and_back_to_drag_saying_why() -> None:
    sel = selector(VelocitySource.AUTO, max_age_s=0.3)
    assert [f.sample.t_s for f in sel.select([sample(0.98), sample(1.0)], 1.0)] == [0.98, 1.0]
    assert sel.in_use is VelocityInUse.AUTOPILOT
    assert sel.select([sample(1.1, NOT_AIDED)], 1.1) == []
    assert sel.in_use is VelocityInUse.DRAG  # at once: the aided one of 1.0 is no longer the autopilot's word
    sel.select([sample(2.0)], 2.0)
    switches = sel.drain_switches()
    assert [(s.t_s, s.was, s.now) for s in switches] == [
        (1.0, VelocityInUse.DRAG, VelocityInUse.AUTOPILOT),
        (1.1, VelocityInUse.AUTOPILOT, VelocityInUse.DRAG),
        (2.0, VelocityInUse.DRAG, VelocityInUse.AUTOPILOT),
    ]
    assert "not aided" in switches[1].why
    assert "velocity from drag (was autopilot)" in switches[1].describe()
    assert not sel.switches


def test_that_an_older_not_aided_sample_does_not_end_a_newer_aiding() -> None:
    sel = selector(VelocitySource.AUTO)
    sel.select([sample(1.0), sample(0.99, NOT_AIDED)], 1.0)  # reordered on the link
    assert sel.in_use is VelocityInUse.AUTOPILOT


def test_that_a_silent_autopilot_is_lost_after_max_age() -> None:
    sel = selector(VelocitySource.AUTO, max_age_s=0.3)
    sel.select([sample(1.0)], 1.0)
    sel.select([], 1.29)
    assert sel.in_use is VelocityInUse.AUTOPILOT
    sel.select([], 1.31)
    assert sel.in_use is VelocityInUse.DRAG
    assert sel.switches[-1].why == "no autopilot velocity for 0.31 s"


@pytest.mark.parametrize(
    ("bad", "why"),
    [
        (sample(1.0, v=math.nan), "not finite"),
        (sample(0.5), "0.50 s old"),  # stale
        (sample(1.5), "0.50 s old"),  # stamped ahead by as much: its stamp is wrong
        (sample(1.0, VelocityAiding.GLITCH), "flags its GPS"),
        (sample(1.0, VelocityAiding.NO_STATUS), "no estimator status"),
    ],
)
def test_that_source_autopilot_without_a_usable_sample_has_no_velocity_and_says_why(
    bad: AutopilotVelocitySample, why: str
) -> None:
    sel = selector(VelocitySource.AUTOPILOT, max_age_s=0.3)
    assert sel.in_use is VelocityInUse.NONE
    assert sel.select([bad], 1.0) == []
    assert sel.in_use is VelocityInUse.NONE
    assert why in sel.why_not(1.0).replace("-0.50", "0.50")


def test_that_a_reported_sigma_is_floored_and_a_missing_one_is_the_configured() -> None:
    sel = selector(VelocitySource.AUTOPILOT, std_m_s=0.2, min_std_m_s=0.03)
    fused = sel.select([sample(1.0, std=0.001), sample(1.01, std=0.5), sample(1.02)], 1.02)
    assert [f.std_m_s for f in fused] == [0.03, 0.5, 0.2]


# --------------------------------------------------------------------------- the estimator in wind

K = 0.39  # the filter's (and here the truth's) rotor drag, 1/s
RATE_HZ = 200.0


def cruise_in_wind(
    v_ground: float,
    wind: float,
    seconds: float,
    aided: bool,
    gps_rate_hz: float = 30.0,
    gps_delay_s: float = 0.05,
    wind_state: bool = False,
) -> Ekf:
    """A vehicle cruising north at ``v_ground`` in a north wind ``wind``: level flight at constant ground
    speed, its drag ``−k (v − w)`` balanced by the pitch that tilts its thrust. The accelerometer reads the
    specific force, whose body x is that drag; the autopilot's attitude is fused (as the companion always
    does), and its velocity (the truth plus 0.05 m/s of noise)
    arrives ``gps_delay_s`` late when ``aided``; ``wind_state``: the filter with its wind state."""
    v_air = v_ground - wind
    pitch = math.asin(-K * v_air / GRAVITY_M_S2)  # nose down to fly forward against the drag
    q = euler_to_quat(0.0, pitch, 0.0)
    f_body = quat_to_rotation(q).T @ np.array([0.0, 0.0, -GRAVITY_M_S2])
    cfg = EkfConfig(
        rotor_drag_1_s=K,
        imu_noise=ImuNoiseMode.FIXED,
        fuse_autopilot_attitude=True,
        fuse_autopilot_velocity=aided,
        estimate_wind=wind_state,
    )
    ekf = Ekf.seeded_in_flight(cfg, 0.0, q, (v_ground, 0.0, 0.0), velocity_std_m_s=1.0)
    ekf.set_velocity_aided(aided)
    rng = np.random.default_rng(7)
    n_gps = 0
    for i in range(1, round(seconds * RATE_HZ) + 1):
        t = i / RATE_HZ
        ekf.step_imu(ImuSample(t, np.zeros(3), f_body + rng.normal(0.0, 0.02, 3)))
        if i % 2 == 0:  # the autopilot's attitude at 100 Hz, as the companion always fuses it
            ekf.update_autopilot_attitude(t, q)
        t_gps = n_gps / gps_rate_hz
        if aided and t >= t_gps + gps_delay_s:
            ekf.update_autopilot_velocity(t_gps, (v_ground + rng.normal(0.0, 0.05), 0.0, 0.0), 0.05)
            n_gps += 1
    return ekf


def test_that_the_drag_alone_reads_the_air_velocity_in_wind() -> None:
    wind = -3.0  # a head wind
    s = cruise_in_wind(0.5, wind, 10.0, aided=False).state()
    assert s.v_ned_m_s[0] == pytest.approx(0.5 - wind, abs=0.15)  # off the ground speed by the wind


@pytest.mark.parametrize("wind_state", [False, True], ids=["14-state", "with-wind-state"])
@pytest.mark.parametrize("wind", [-3.0, 3.0])
def test_that_aided_by_a_late_autopilot_velocity_the_estimate_is_the_ground_velocity(
    wind: float, wind_state: bool
) -> None:
    ekf = cruise_in_wind(0.5, wind, 10.0, aided=True, wind_state=wind_state)
    s = ekf.state()
    # within 3 sigmas of the truth, and the sigma that of 30 Hz samples of 0.05 m/s, not the drag's
    assert abs(s.v_ned_m_s[0] - 0.5) < 3.0 * s.v_std_ned_m_s[0]
    assert s.v_std_ned_m_s[0] < 0.05
    assert ekf.counters.autopilot_velocity.accepted > 250
    assert ekf.counters.accel.accepted == 0  # no drag update while aided
