"""The slope watch: when the schedule starts, holds and ends, and what it says."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from companion.control.law import LawConfig, LawKind
from companion.control.slope_schedule import SlopeAction, SlopeLimits, SlopeSettings
from companion.control.slope_watch import SlopeEvent, SlopeWatch
from companion.estimation.slope import SlopeEstimatorConfig, steady_distance_ratio
from companion.geometry import E3
from companion.optics.aperture import Aperture
from tests.companion.control.closed_loop import slope_normal

THETA0 = math.radians(20.0)
DOWN = Aperture.around(E3, THETA0)
LAW = LawConfig(LawKind.UNKNOWN_NORMAL, 0.3, 1.5, 22.5, 7.2, 10.0)  # configs/sitl-ardupilot.yaml
SETTINGS = SlopeSettings(SlopeEstimatorConfig(), SlopeLimits(floor_m=0.55), vehicle_radius_m=0.25)


def climb(alpha_deg: float, d_m: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The flow and velocity of the steady climb over a slope, 0.3 m/s along the level."""
    a = math.radians(alpha_deg)
    v = np.array([0.3, 0.0, -0.3 * math.tan(a)])
    return DOWN.flow_gain_ned(slope_normal(a)) @ v / d_m, v


def fly(watch: SlopeWatch, alpha_deg: float, t0_s: float, seconds: float) -> list[tuple[float, LawConfig]]:
    out = []
    w, v = climb(alpha_deg)
    for k in range(round(seconds * 25)):
        t = t0_s + 0.04 * (k + 1)
        watch.fold(0, t, w, v)
        out.append((t, watch.law_to_fly()))
    return out


def test_that_the_configured_gains_fly_until_a_time_constant_of_samples_says_otherwise() -> None:
    watch = SlopeWatch(SETTINGS, LAW, [DOWN], correlated_samples=4.0)
    flown = fly(watch, 60.0, 0.0, 3.0)
    first = next(t for t, law in flown if law != LAW)
    assert 1.0 <= first <= 1.1  # τ = 1 s after the first informative sample at 0.04 s
    law = flown[-1][1]
    assert law.k_p == LAW.k_p and law.k_d < LAW.k_d and law.d_star_m > LAW.d_star_m
    tel = watch.telemetry(0.9)
    assert tel.action is SlopeAction.CLIMB and tel.event is not None
    kind, message = tel.event
    assert kind is SlopeEvent.BEYOND_GAINS
    assert "beyond the 42.0° the gains cover" in message and "(climb)" in message
    # the clearance: the pseudo-distance times cos α (1 + λ tan²α) (0.545 at 60°), less the radius
    ratio = steady_distance_ratio(math.radians(60.0), THETA0)
    assert math.isclose(ratio, 0.545, abs_tol=0.001)
    assert math.isclose(tel.clearance_m, 0.9 * ratio - 0.25, rel_tol=1e-3)
    again = watch.telemetry(1.9)
    assert again.event is None  # told once


def test_that_the_schedule_holds_while_the_estimate_is_vague_and_ends_on_a_sure_gentle_one() -> None:
    watch = SlopeWatch(SETTINGS, LAW, [DOWN], correlated_samples=4.0)
    fly(watch, 60.0, 0.0, 3.0)
    scheduled = watch.law_to_fly()
    # hover: the flows say nothing; the schedule is kept, not dropped
    for k in range(50):
        watch.fold(0, 3.0 + 0.04 * (k + 1), (0.01, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert watch.law_to_fly() == scheduled
    watch.telemetry(1.0)
    flown = fly(watch, 5.0, 5.0, 8.0)
    assert flown[-1][1] == LAW
    tel = watch.telemetry(1.5)
    assert tel.event is not None and tel.event[0] is SlopeEvent.COVERED


def test_that_the_known_normal_law_is_never_scheduled() -> None:
    law = LawConfig(LawKind.KNOWN_NORMAL, 0.3, 1.5, 22.5, 7.2, 10.0)
    watch = SlopeWatch(SETTINGS, law, [DOWN], correlated_samples=4.0)
    assert all(flown == law for _, flown in fly(watch, 60.0, 0.0, 3.0))


def test_that_an_estimate_wobbling_across_the_cover_is_told_once() -> None:
    """Near the bound the schedule is the configured gains already: it ends only 3° inside the cover."""
    exact = SlopeEstimatorConfig(flow_noise_1_s=1e-4, velocity_noise_m_s=1e-4)  # σ: the 1° floor
    watch = SlopeWatch(replace(SETTINGS, estimator=exact), LAW, [DOWN], correlated_samples=4.0)
    covered = math.degrees(watch.covered_rad)
    events = []
    t = 0.0
    for alpha in (covered - 10.0, covered + 1.0, covered - 0.5, covered + 0.5, covered - 1.0, covered - 6.0):
        for _ in range(75):
            t += 0.04
            w, v = climb(alpha)
            watch.fold(0, t, w, v)
            watch.law_to_fly()
            tel = watch.telemetry(1.0)
            if tel.event is not None:
                events.append(tel.event[0])
    assert events == [SlopeEvent.BEYOND_GAINS, SlopeEvent.COVERED]
