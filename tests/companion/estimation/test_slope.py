"""The terrain's tilt under an aperture, from the Appendix's flow model (eq 12) and the law's own flight."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.control.terrain import FlowGains
from companion.estimation.slope import (
    SlopeEstimate,
    SlopeEstimatorConfig,
    distance_at_slope,
    sample_slope,
    steady_distance_ratio,
)
from companion.geometry import E3
from companion.optics.aperture import Aperture, aperture_lambda
from tests.companion.control.closed_loop import simulate_slope, slope_normal

THETA0 = math.radians(20.0)
DOWN = Aperture.around(E3, THETA0)


def tilted_normal(alpha_rad: float, azimuth_rad: float) -> np.ndarray:
    """The unit normal (into the surface) of a plane rising at ``alpha_rad`` toward ``azimuth_rad``."""
    s = math.sin(alpha_rad)
    return np.array([s * math.cos(azimuth_rad), s * math.sin(azimuth_rad), math.cos(alpha_rad)])


@settings(max_examples=200, deadline=None)
@given(
    alpha_deg=st.floats(-65.0, 65.0),
    azimuth_rad=st.floats(-math.pi, math.pi),
    speed_m_s=st.floats(0.05, 3.0),
    v_down_m_s=st.floats(-2.0, 2.0),
    d_m=st.floats(0.2, 30.0),
)
def test_that_one_flow_gives_the_tilt_and_distance_of_any_visible_plane(
    alpha_deg: float, azimuth_rad: float, speed_m_s: float, v_down_m_s: float, d_m: float
) -> None:
    """Kinematics only: any velocity along the slope's azimuth, any climb or sink, no steady state."""
    alpha = math.radians(alpha_deg)
    eta = tilted_normal(alpha, azimuth_rad)
    v = np.array([speed_m_s * math.cos(azimuth_rad), speed_m_s * math.sin(azimuth_rad), v_down_m_s])
    w = DOWN.flow_gain_ned(eta) @ v / d_m
    s = sample_slope(w, v, E3, THETA0, 0.02, 0.05)
    assert s.alpha_rad == pytest.approx(alpha, abs=1e-9)
    if math.isfinite(s.distance_m):
        assert s.distance_m == pytest.approx(d_m, rel=1e-9)


def test_that_the_steady_climb_reads_as_the_ratio_of_divergent_to_forward_flow() -> None:
    """In the steady climb (v along the plane) ŵ⊥/‖ŵ∥‖ = −(3/2) tan α / (1 + λ tan²α), whatever d and v."""
    lam = aperture_lambda(THETA0)
    for alpha_deg in (5.0, 25.0, 45.0, 60.0):
        a = math.radians(alpha_deg)
        v = np.array([0.3, 0.0, -0.3 * math.tan(a)])  # along the plane rising ahead
        w = DOWN.flow_gain_ned(slope_normal(a)) @ v / 1.1
        ratio = w[2] / w[0]
        assert ratio == pytest.approx(-1.5 * math.tan(a) / (1.0 + lam * math.tan(a) ** 2), rel=1e-9)
        assert sample_slope(w, v, E3, THETA0, 0.02, 0.05).alpha_rad == pytest.approx(a, abs=1e-9)


def test_that_at_hover_a_flow_says_nothing_of_the_slope() -> None:
    s = sample_slope((0.01, -0.02, 0.03), (0.0, 0.0, 0.0), E3, THETA0, 0.02, 0.05)
    assert math.isinf(s.sigma_rad)
    est = SlopeEstimate(SlopeEstimatorConfig(), THETA0).update(0.0, (0.01, -0.02, 0.03), (0.0, 0.0, 0.0), E3)
    assert math.isinf(est.sigma_rad) and est.alpha_rad == 0.0


def test_that_the_sample_sigma_is_the_spread_of_the_noisy_estimate() -> None:
    """First-order propagation of the flow's and velocity's noise: within 15 % of a Monte Carlo spread."""
    rng = np.random.default_rng(16)
    a, d = math.radians(40.0), 1.5
    v = np.array([0.3, 0.0, -0.3 * math.tan(a)])
    w = DOWN.flow_gain_ned(slope_normal(a)) @ v / d
    sw, sv = 0.004, 0.01
    predicted = sample_slope(w, v, E3, THETA0, sw, sv).sigma_rad
    draws = [
        sample_slope(w + rng.normal(0, sw, 3), v + rng.normal(0, sv, 3), E3, THETA0, sw, sv).alpha_rad
        for _ in range(4000)
    ]
    assert float(np.mean(draws)) == pytest.approx(a, abs=0.2 * predicted)
    assert float(np.std(draws)) == pytest.approx(predicted, rel=0.15)


def test_that_the_fused_estimate_follows_a_change_of_slope_within_its_time_constant() -> None:
    cfg = SlopeEstimatorConfig(time_constant_s=1.0)
    est = SlopeEstimate(cfg, THETA0)
    t = 0.0
    for alpha_deg, seconds in ((10.0, 5.0), (50.0, 6.0)):
        a = math.radians(alpha_deg)
        v = np.array([0.3, 0.0, -0.3 * math.tan(a)])
        w = DOWN.flow_gain_ned(slope_normal(a)) @ v / 1.5
        for _ in range(round(seconds * 25)):
            t += 0.04
            est = est.update(t, w, v, E3)
    assert est.alpha_rad == pytest.approx(math.radians(50.0), abs=math.radians(0.5))
    # τ = 1 s at 25 Hz, four flows to an independent one: about six samples' worth
    one = sample_slope(w, v, E3, THETA0, cfg.flow_noise_1_s, cfg.velocity_noise_m_s).sigma_rad
    assert est.sigma_rad == pytest.approx(one / math.sqrt(25 * 1.0 / 4), rel=0.1)


def test_that_the_law_in_flight_over_a_slope_is_read_at_every_instant() -> None:
    """The unknown-normal law (21) flown from 0.6 d* over 40°: transients and all, every sample the slope."""
    a = math.radians(40.0)
    gains = FlowGains(22.5, 7.2, 0.3 / 1.5)
    traj = simulate_slope(a, E3, gains, 0.3, 10.0, 3.0, d0_m=0.9, duration_s=20.0)
    gain = DOWN.flow_gain_ned(slope_normal(a))
    moving = np.linalg.norm(traj.v_ned_m_s[:, :2], axis=1) > 0.05
    assert np.count_nonzero(moving) > 50
    for v, d in zip(traj.v_ned_m_s[moving], traj.d_m[moving], strict=True):
        s = sample_slope(gain @ v / d, v, E3, THETA0, 0.02, 0.05)
        assert s.alpha_rad == pytest.approx(a, abs=1e-6)
        assert s.distance_m == pytest.approx(d, rel=1e-6)


def test_that_on_a_steep_climb_the_distance_at_the_slope_is_the_orthogonal_one() -> None:
    """The pseudo-distance ‖π_η̂ v‖/‖ŵ∥‖ reads d / (cos α (1 + λ tan²α)): 1.83 d at 60°."""
    a, d = math.radians(60.0), 0.45
    v = np.array([0.3, 0.0, -0.3 * math.tan(a)])
    w = DOWN.flow_gain_ned(slope_normal(a)) @ v / d
    pseudo = 0.3 / math.hypot(w[0], w[1])
    lam = aperture_lambda(THETA0)
    assert pseudo == pytest.approx(d / (math.cos(a) * (1 + lam * math.tan(a) ** 2)), rel=1e-9)
    assert pseudo > 1.8 * d
    assert distance_at_slope(w, v, E3, THETA0, a) == pytest.approx(d, rel=1e-9)
    assert math.isnan(distance_at_slope(w, (0.0, 0.0, 0.0), E3, THETA0, a))


def test_that_the_steady_distance_ratio_is_the_pseudo_distance_s_shortfall() -> None:
    lam = aperture_lambda(THETA0)
    for alpha_deg in (0.0, 14.0, 45.0, 60.0):
        a = math.radians(alpha_deg)
        assert steady_distance_ratio(a, THETA0) == pytest.approx(math.cos(a) * (1 + lam * math.tan(a) ** 2))
    assert steady_distance_ratio(0.0, THETA0) == 1.0
