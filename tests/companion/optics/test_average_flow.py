"""The average-flow estimator on synthetic flows of a plane (eq 7) seen from a moving, rotating body."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.errors import EstimationError
from companion.geometry import rotvec_to_rotation, unit
from companion.optics.aperture import Aperture
from companion.optics.average_flow import AverageFlow, FlowPoints, average_flows

THETA0 = np.radians(20.0)


def fit_alone(*args: Any, **kwargs: Any) -> AverageFlow:
    """One aperture's average flow: its bearing pairs (``FlowPoints.from_bearings``'s arguments)
    checked and fitted as a batch of one."""
    return average_flows([FlowPoints.from_bearings(*args, **kwargs)])[0]


def plane_bearings(
    aperture: Aperture,
    eta_ned: np.ndarray,
    d0_m: float,
    v_ned: np.ndarray,
    dt_s: float,
    R0: np.ndarray,
    R1: np.ndarray,
    n: int = 210,
) -> tuple[np.ndarray, np.ndarray]:
    """Bearings (body frames) of points on the plane ⟨P, η⟩ = d0, seen from 0 then from v·dt.

    Points are sampled uniformly in solid angle over the cap at the first exposure; the second
    bearing is exact geometry (eq 7 is its instantaneous form).
    """
    q0 = aperture.sample_directions_ned(n)
    P = q0 * (d0_m / (q0 @ eta_ned))[:, None]
    q1 = unit(P - v_ned * dt_s)
    return q0 @ R0, q1 @ R1


def random_rotation(rng: np.random.Generator, max_angle_rad: float) -> np.ndarray:
    axis = unit(rng.normal(size=3))
    return rotvec_to_rotation(axis * rng.uniform(0.0, max_angle_rad))


cases = st.fixed_dictionaries(
    {
        "seed": st.integers(0, 2**32 - 1),
        "tilt_deg": st.floats(0.0, 60.0),  # angle between η and η̂, within 90° − θ0
        "rot_deg": st.floats(0.0, 30.0),  # body rotation between the frames
        "motion_frac": st.floats(0.001, 0.05),  # |v| dt / d: up to 5 % of the distance per frame
    }
)


def draw_case(c: dict) -> tuple:
    rng = np.random.default_rng(c["seed"])
    eta_hat = unit(rng.normal(size=3))
    aperture = Aperture.around(eta_hat, THETA0)
    perp = unit(np.cross(eta_hat, rng.normal(size=3)))
    tilt = np.radians(c["tilt_deg"])
    eta = np.cos(tilt) * eta_hat + np.sin(tilt) * perp
    d0 = rng.uniform(0.3, 20.0)
    dt = 1.0 / rng.uniform(10.0, 100.0)
    v = unit(rng.normal(size=3)) * c["motion_frac"] * d0 / dt
    R0 = random_rotation(rng, np.pi)
    R1 = R0 @ random_rotation(rng, np.radians(c["rot_deg"]))
    return rng, aperture, eta, d0, dt, v, R0, R1


def midpoint_distance(d0: float, eta: np.ndarray, v: np.ndarray, dt: float) -> float:
    return d0 - float(eta @ v) * dt / 2.0


def along_the_normal(c: dict) -> tuple:
    """A case whose aperture looks along the plane's normal: its bearings and the true ``v/d``."""
    rng, aperture, _, d0, dt, v, R0, R1 = draw_case({**c, "tilt_deg": 0.0})
    eta = aperture.axis_ned
    p0, p1 = plane_bearings(aperture, eta, d0, v, dt, R0, R1)
    return rng, aperture, p0, p1, dt, R0, R1, v / midpoint_distance(d0, eta, v, dt)


@settings(max_examples=150, deadline=None)
@given(c=cases)
def test_that_a_known_normal_gives_v_over_d_to_half_a_percent(c: dict) -> None:
    _, aperture, p0, p1, dt, R0, R1, truth = along_the_normal(c)
    est = fit_alone(aperture, p0, p1, R0.T @ R1, dt, R1)
    assert np.linalg.norm(est.w_ned_1_s - truth) <= 0.005 * np.linalg.norm(truth)
    assert est.points_used == 210 and est.inliers >= 205  # good points are kept


@settings(max_examples=150, deadline=None)
@given(c=cases)
def test_that_an_unknown_normal_gives_the_misaligned_gain_of_eq_12(c: dict) -> None:
    _, aperture, eta, d0, dt, v, R0, R1 = draw_case(c)
    p0, p1 = plane_bearings(aperture, eta, d0, v, dt, R0, R1)
    est = fit_alone(aperture, p0, p1, R0.T @ R1, dt, R1)
    expected = aperture.flow_gain_ned(eta) @ v / midpoint_distance(d0, eta, v, dt)
    assert np.linalg.norm(est.w_ned_1_s - expected) <= 0.005 * np.linalg.norm(v / d0)


@settings(max_examples=100, deadline=None)
@given(c=cases)
def test_that_a_quarter_of_gross_outliers_costs_less_than_three_percent(c: dict) -> None:
    rng, aperture, p0, p1, dt, R0, R1, truth = along_the_normal(c)
    bad = rng.choice(210, size=210 // 4 + 1, replace=False)
    # gross outliers: mismatched tracks, up to a few degrees of spurious image motion
    p1[bad] = unit(p1[bad] + rng.normal(scale=np.radians(3.0), size=(bad.size, 3)))
    est = fit_alone(aperture, p0, p1, R0.T @ R1, dt, R1)
    assert np.linalg.norm(est.w_ned_1_s - truth) <= 0.03 * np.linalg.norm(truth)
    assert est.inliers <= 210 - bad.size + 3


def test_that_pure_rotation_of_thirty_degrees_leaves_no_flow() -> None:
    rng = np.random.default_rng(3)
    aperture = Aperture.around([0.0, 0.0, 1.0], THETA0)
    R0 = random_rotation(rng, np.pi)
    R1 = R0 @ rotvec_to_rotation(unit(rng.normal(size=3)) * np.radians(30.0))
    p0, p1 = plane_bearings(aperture, aperture.axis_ned, 2.0, np.zeros(3), 0.04, R0, R1)
    est = fit_alone(aperture, p0, p1, R0.T @ R1, 0.04, R1)
    assert np.linalg.norm(est.w_ned_1_s) < 1e-9


def test_that_the_first_order_derotation_would_have_failed_there() -> None:
    """Why the estimator derotates with the full rotation: Ω × p at one instant leaves flow behind."""
    aperture = Aperture.around([0.0, 0.0, 1.0], THETA0)
    dR = rotvec_to_rotation(np.array([1.0, 0.0, 0.0]) * np.radians(30.0))
    p0, p1 = plane_bearings(aperture, aperture.axis_ned, 2.0, np.zeros(3), 0.04, np.eye(3), dR)
    omega = np.array([np.radians(30.0) / 0.04, 0.0, 0.0])
    residual = (p1 - p0) / 0.04 + np.cross(omega, p0)
    assert np.median(np.linalg.norm(residual, axis=1)) > 0.1 * np.linalg.norm(omega)


def test_that_too_few_points_is_a_clear_error() -> None:
    aperture = Aperture.around([0.0, 0.0, 1.0], THETA0)
    p = aperture.sample_directions_ned(5)
    with pytest.raises(EstimationError, match="only 5 usable points"):
        fit_alone(aperture, p, p, np.eye(3), 0.04, np.eye(3))


def test_that_non_finite_points_are_dropped_not_propagated() -> None:
    aperture = Aperture.around([0.0, 0.0, 1.0], THETA0)
    v = np.array([0.5, 0.0, 0.0])
    p0, p1 = plane_bearings(aperture, aperture.axis_ned, 5.0, v, 0.04, np.eye(3), np.eye(3))
    p1[:10] = np.nan
    est = fit_alone(aperture, p0, p1, np.eye(3), 0.04, np.eye(3))
    assert est.points_used == 200 and not est.inlier_mask[:10].any()
    assert np.all(np.isfinite(est.w_ned_1_s))
    np.testing.assert_allclose(est.w_ned_1_s, v / 5.0, rtol=5e-3, atol=1e-4)


def test_that_the_estimate_is_deterministic() -> None:
    aperture = Aperture.around([0.0, 0.0, 1.0], THETA0)
    rng = np.random.default_rng(9)
    p0, p1 = plane_bearings(
        aperture, aperture.axis_ned, 3.0, np.array([0.4, 0.1, 0.05]), 0.04, np.eye(3), np.eye(3)
    )
    p1[::4] = unit(p1[::4] + rng.normal(scale=0.05, size=p1[::4].shape))
    a = fit_alone(aperture, p0, p1, np.eye(3), 0.04, np.eye(3))
    b = fit_alone(aperture, p0, p1, np.eye(3), 0.04, np.eye(3))
    assert np.array_equal(a.w_ned_1_s, b.w_ned_1_s)


def test_that_directions_seeing_nothing_are_left_out_of_the_integral() -> None:
    """Half the cap sees the plane, half sees sky: ŵ is the flow integrated over the half seen."""
    from tests.companion.optics.test_aperture import cap_quadrature

    aperture = Aperture.around([1.0, 0.0, 0.2], THETA0)  # looking forward, slightly down
    eta = unit(np.array([1.0, 0.0, 0.0]))  # a wall ahead
    d0, dt, v = 3.0, 0.04, np.array([0.4, 0.1, -0.05])
    q_all = aperture.sample_directions_ned(210)
    seen = q_all @ aperture.R_cap_to_ned[:, 1] > 0.0  # one half of the cap
    P = q_all[seen] * (d0 / (q_all[seen] @ eta))[:, None]
    q1 = unit(P - v * dt)
    est = fit_alone(
        aperture,
        q_all[seen],
        q1,
        np.eye(3),
        dt,
        np.eye(3),
        empty_bearings0_body=q_all[~seen],
        empty_weights_sr=np.full(int((~seen).sum()), aperture.area_sr / 210),
    )
    q_cap, w = cap_quadrature(THETA0, n=96)
    q = q_cap @ aperture.R_cap_to_ned.T
    half = q @ aperture.R_cap_to_ned[:, 1] > 0.0
    d_mid = d0 - float(eta @ v) * dt / 2.0
    flow = (q @ eta / d_mid)[:, None] * (v - q * (q @ v)[:, None])  # π_q v ⟨q, η⟩/d
    expected = aperture.lambda_inverse_ned() @ (w[half] @ flow[half])
    assert np.linalg.norm(est.w_ned_1_s - expected) <= 0.02 * np.linalg.norm(v / d0)
    full = fit_alone(aperture, q_all[seen], q1, np.eye(3), dt, np.eye(3))
    assert np.linalg.norm(full.w_ned_1_s - expected) > 0.2 * np.linalg.norm(v / d0)  # the half matters
