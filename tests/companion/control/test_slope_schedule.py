"""Lemma 1 kept in flight: gains and d* scheduled over a slope the configured gains do not cover."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.control.slope_schedule import (
    SlopeAction,
    SlopeLimits,
    covered_slope_rad,
    schedule_for_slope,
    slope_is_covered,
)
from companion.control.terrain import FlowGains, lemma1_chi, lemma1_delta, lemma1_gain_bounds, lemma1_holds
from companion.geometry import E3
from tests.companion.control.closed_loop import simulate_slope

THETA0 = math.radians(20.0)
K_P, K_D, D_STAR, V_STAR = 22.5, 7.2, 1.5, 0.3  # configs/sitl-ardupilot.yaml
RADIUS, MIN_CLEARANCE = 0.25, 0.3
LIMITS = SlopeLimits(floor_m=RADIUS + MIN_CLEARANCE)


@settings(max_examples=300, deadline=None)
@given(
    alpha_deg=st.floats(-68.0, 68.0),
    sigma_deg=st.floats(0.0, 10.0),
    ratio=st.floats(0.02, 3.0),
    d_star_m=st.floats(0.5, 10.0),
    floor_m=st.floats(0.05, 1.5),
)
def test_that_the_schedule_keeps_25_and_the_floor_at_the_worst_plausible_slope(
    alpha_deg: float, sigma_deg: float, ratio: float, d_star_m: float, floor_m: float
) -> None:
    limits = SlopeLimits(floor_m=floor_m)
    s = schedule_for_slope(
        math.radians(alpha_deg), math.radians(sigma_deg), THETA0, 10.0, 10.0 * ratio, d_star_m, limits
    )
    a = s.alpha_worst_rad
    assert s.k_p == 10.0 and s.k_d > 0.0
    assert a >= 0.0 and lemma1_holds(a, THETA0, s.k_p, s.k_d)
    chi_d = lemma1_chi(a, THETA0, s.k_p, s.k_d) * s.d_star_m
    reached = chi_d >= min(floor_m * (1 + limits.floor_margin), d_star_m) * (1 - 1e-9)
    assert reached or s.d_star_m == pytest.approx(limits.max_d_star_factor * d_star_m)
    if s.action is SlopeAction.NONE:
        assert (s.k_d, s.d_star_m) == (10.0 * ratio, d_star_m)
    else:
        damped = lemma1_delta(a, THETA0, s.k_p, s.k_d) >= limits.damping_margin * math.cos(a) - 1e-9
        assert damped or s.k_d / s.k_p >= 0.5 * lemma1_gain_bounds(a, THETA0)[1] * (1 - 1e-9)
        # kD is raised only where the configured one gives less than the damping margin
        under_damped = lemma1_delta(a, THETA0, 10.0, 10.0 * ratio) < limits.damping_margin * math.cos(a)
        assert s.k_d <= 10.0 * ratio * (1 + 1e-12) or under_damped
        assert s.d_star_m >= d_star_m


def test_that_the_shipped_gains_cover_60_degrees_by_25_but_not_by_the_vehicle_radius() -> None:
    """(25) holds at 60° for kD/kP = 0.32 (up to 67.9°), but χ d* = 0.19 m is inside a 0.25 m radius."""
    a = math.radians(60.0)
    assert lemma1_holds(a, THETA0, K_P, K_D)
    assert lemma1_chi(a, THETA0, K_P, K_D) * D_STAR == pytest.approx(0.194, abs=0.001)
    covered = covered_slope_rad(THETA0, K_P, K_D, D_STAR, LIMITS.floor_m * (1 + LIMITS.floor_margin))
    assert math.degrees(covered) == pytest.approx(42.0, abs=0.1)
    assert slope_is_covered(covered - 1e-6, THETA0, K_P, K_D, D_STAR, 0.66)
    assert not slope_is_covered(covered + 1e-3, THETA0, K_P, K_D, D_STAR, 0.66)


def test_that_the_schedule_starts_from_the_configured_gains_at_the_covered_slope() -> None:
    """Continuous in the slope: no jump of the law's thrust when the schedule begins."""
    covered = covered_slope_rad(THETA0, K_P, K_D, D_STAR, LIMITS.floor_m * (1 + LIMITS.floor_margin))
    below = schedule_for_slope(covered - 1e-4, 0.0, THETA0, K_P, K_D, D_STAR, LIMITS)
    above = schedule_for_slope(covered + 1e-4, 0.0, THETA0, K_P, K_D, D_STAR, LIMITS)
    assert below.action is SlopeAction.NONE and above.action is SlopeAction.GAINS
    assert above.k_d == pytest.approx(K_D, rel=1e-3)
    steep = schedule_for_slope(math.radians(60.0), math.radians(2.0), THETA0, K_P, K_D, D_STAR, LIMITS)
    assert steep.action is SlopeAction.CLIMB and steep.d_star_m > D_STAR


def test_that_a_vague_estimate_is_not_acted_on() -> None:
    s = schedule_for_slope(math.radians(60.0), math.inf, THETA0, K_P, K_D, D_STAR, LIMITS)
    assert s.action is SlopeAction.NONE and (s.k_d, s.d_star_m) == (K_D, D_STAR)


def test_that_the_law_on_60_degrees_touches_with_the_shipped_gains_and_clears_with_the_schedule() -> None:
    """Eq 21 in closed loop (point mass, exact flows): d → χ d*, 0.19 m configured, the floor scheduled."""
    a = math.radians(60.0)
    configured = simulate_slope(a, E3, FlowGains(K_P, K_D, V_STAR / D_STAR), V_STAR, 10.0, 3.0, 1.5, 25.0)
    assert configured.d_m[-1] == pytest.approx(lemma1_chi(a, THETA0, K_P, K_D) * D_STAR, rel=0.02)
    assert configured.d_m[-1] < RADIUS
    s = schedule_for_slope(a, 0.0, THETA0, K_P, K_D, D_STAR, LIMITS)
    flown = simulate_slope(a, E3, FlowGains(s.k_p, s.k_d, V_STAR / s.d_star_m), V_STAR, 10.0, 3.0, 1.5, 25.0)
    assert flown.d_m[-1] == pytest.approx(s.chi * s.d_star_m, rel=0.02)
    # flown level into the slope from d*, the transient dips below the settled χ d*, keeps most of the floor
    assert flown.d_m.min() > RADIUS + 0.8 * MIN_CLEARANCE
