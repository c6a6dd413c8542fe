"""Proposition 1, Lemma 1 and Proposition 2 in closed loop with ideal measurements."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.control.terrain import (
    DivergenceRobustGains,
    FlowGains,
    divergence_filter_step,
    lemma1_chi,
    lemma1_delta,
    lemma1_gain_bounds,
    lemma1_holds,
    normal_thrust_divergence_robust,
    normal_thrust_known_normal,
    steepest_guaranteed_slope_rad,
)
from companion.geometry import E3, GRAVITY_M_S2
from tests.companion.control.closed_loop import simulate_normal_dynamics, simulate_slope

MASS = 0.85  # the paper's X4-flyer
THETA0 = math.radians(20.0)
D_STAR, V_STAR = 1.5, 0.3  # section 7.2.1
GAINS = FlowGains(k_p=6.4, k_d=2.0, omega_star_1_s=V_STAR / D_STAR)


def test_that_the_law_holds_hover_at_the_set_point() -> None:
    w = np.array([V_STAR / D_STAR, 0.0, 0.0])
    assert normal_thrust_known_normal(w, E3, GAINS, MASS) == pytest.approx(MASS * GRAVITY_M_S2)


@pytest.mark.slow
@settings(max_examples=100, deadline=None)
@given(d0_ratio=st.floats(0.05, 20.0), d_dot0=st.floats(-3.0, 3.0))
def test_that_proposition_1_keeps_d_positive_and_converges(d0_ratio: float, d_dot0: float) -> None:
    traj = simulate_normal_dynamics(d0_ratio * D_STAR, d_dot0, GAINS, V_STAR, MASS, duration_s=300.0)
    assert traj.t_s[-1] == pytest.approx(300.0), "the trajectory touched the surface"
    assert np.all(traj.d_m > 0.0)
    # L̇ = −kD ḋ²/d ≤ 0 (eq 20): it never increases beyond the integrator's error
    increase = np.max(np.diff(traj.lyapunov_j))
    assert increase <= 1e-7 * max(traj.lyapunov_j[0], 1.0)
    assert abs(traj.d_m[-1] - D_STAR) <= 0.01 * D_STAR


def test_that_the_closest_approach_is_bounded_by_the_initial_energy() -> None:
    """L(t) ≤ L(0) gives a floor on d (proof of Prop 1): check it on a hard dive."""
    traj = simulate_normal_dynamics(0.05 * D_STAR, -3.0, GAINS, V_STAR, MASS, duration_s=60.0)
    x = np.geomspace(1e-12, 1.0, 200000)
    g = x - np.log(x) - 1.0
    floor = x[np.argmax(g <= traj.lyapunov_j[0] / (GAINS.k_p * V_STAR))] * D_STAR
    assert traj.d_m.min() >= floor * (1 - 1e-6)
    assert traj.d_m.min() > 0.0


def test_that_the_experiments_gain_bounds_match_the_paper() -> None:
    """25 % ramp, θ0 = 20°: the paper prints 2.67 > kD/kP > 0.0073.

    The closed-form λ = sin²θ0/(4 − sin²θ0) = 0.0301 gives a lower bound of 0.00753; the paper's
    0.0073 is what λ ≈ sin²θ0/4 gives. We keep the exact λ.
    """
    low, high = lemma1_gain_bounds(math.atan(0.25), THETA0)
    assert high == pytest.approx(2.67, abs=0.005)
    assert low == pytest.approx(0.0073, abs=0.0003)


def test_that_gains_outside_the_bounds_are_reported_outside() -> None:
    slope = math.atan(0.25)
    assert lemma1_holds(slope, THETA0, k_p=1.0, k_d=0.5)
    assert not lemma1_holds(slope, THETA0, k_p=1.0, k_d=3.0)  # kD/kP = 3 > 2.67
    assert not lemma1_holds(slope, THETA0, k_p=1.0, k_d=0.005)  # below λ tan α
    assert not lemma1_holds(math.radians(75.0), THETA0, k_p=1.0, k_d=0.5)  # plane out of the cap
    assert lemma1_chi(slope, THETA0, 1.0, 3.0) < 0.0 or lemma1_delta(slope, THETA0, 1.0, 0.005) < 0.0


def test_that_the_steepest_guaranteed_slope_sits_on_the_bound() -> None:
    a = steepest_guaranteed_slope_rad(THETA0, GAINS.k_p, GAINS.k_d)
    assert lemma1_holds(a * 0.999, THETA0, GAINS.k_p, GAINS.k_d)
    assert not lemma1_holds(a * 1.001 + 1e-9, THETA0, GAINS.k_p, GAINS.k_d)
    low, high = lemma1_gain_bounds(a, THETA0)
    assert min(abs(GAINS.k_d / GAINS.k_p - high), abs(GAINS.k_d / GAINS.k_p - low)) < 1e-6 or math.isclose(
        a, math.pi / 2 - THETA0, rel_tol=1e-9
    )


@pytest.mark.slow
@pytest.mark.parametrize("slope_percent", [10.0, 25.0, 50.0, -25.0])
def test_that_lemma_1_settles_at_chi_d_star_on_an_unknown_slope(slope_percent: float) -> None:
    slope = math.atan(slope_percent / 100.0)
    assert lemma1_holds(slope, THETA0, GAINS.k_p, GAINS.k_d)
    traj = simulate_slope(slope, E3, GAINS, V_STAR, k_v=20.0, mass_kg=MASS, d0_m=D_STAR, duration_s=120.0)
    chi = lemma1_chi(slope, THETA0, GAINS.k_p, GAINS.k_d)
    assert np.all(traj.d_m > 0.0)
    assert abs(traj.d_m[-1] - chi * D_STAR) <= 0.01 * chi * D_STAR


@pytest.mark.slow
def test_that_the_known_normal_law_settles_at_d_star_on_the_slope() -> None:
    """Fig 7: one aperture, known normal, 25 % slope, v* = 0.5, ω* = 0.1 (d* = 5 m)."""
    gains = FlowGains(k_p=20.0, k_d=10.0, omega_star_1_s=0.1)
    traj = simulate_slope(
        math.atan(0.25), None, gains, 0.5, k_v=20.0, mass_kg=MASS, d0_m=2.0, duration_s=200.0
    )
    assert abs(traj.d_m[-1] - 5.0) <= 0.01 * 5.0


def test_that_the_divergence_filter_integrates_eq_28_exactly() -> None:
    z = 0.0
    for _ in range(100):
        z = divergence_filter_step(z, 0.2, k_z_1_s=2.0, dt_s=0.01)
    assert z == pytest.approx(0.2 * (1.0 - math.exp(-2.0)), rel=1e-12)


@pytest.mark.slow
def test_that_proposition_2_damps_a_disturbed_climb() -> None:
    """Eq 27–28 with a tiny kD1: the filtered forward-flow term supplies the damping."""
    gains = DivergenceRobustGains(k_p=6.4, k_d1=0.1, k_d2=30.0, k_z_1_s=1.0, omega_star_1_s=0.2)
    dt, d, d_dot, z = 0.002, 0.75, 0.0, 0.4
    d_min = d
    for _ in range(int(60.0 / dt)):
        v = np.array([V_STAR, 0.0, -d_dot])
        w = v / d
        u_perp = normal_thrust_divergence_robust(w, E3, z, gains, MASS)
        z = divergence_filter_step(z, float(np.hypot(w[0], w[1])), gains.k_z_1_s, dt)
        d_ddot = -(-u_perp + MASS * GRAVITY_M_S2) / MASS
        d_dot += d_ddot * dt
        d += d_dot * dt
        d_min = min(d_min, d)
    assert d_min > 0.0
    assert abs(d - D_STAR) < 0.01 * D_STAR and abs(d_dot) < 0.01
