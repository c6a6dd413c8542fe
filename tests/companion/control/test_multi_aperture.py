"""Several apertures: β, wβ, pseudo-distance and the turning reference velocity (eq 30–39)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.control.multi_aperture import (
    ReferenceVelocity,
    combine_apertures,
    pseudo_distance,
    pseudo_distance_from_flow,
)
from companion.geometry import unit

E = np.eye(3)


@settings(max_examples=100, deadline=None)
@given(
    d=st.tuples(st.floats(0.1, 50.0), st.floats(0.1, 50.0), st.floats(0.1, 50.0)),
    v=st.tuples(*[st.floats(-2.0, 2.0)] * 3).filter(lambda v: np.linalg.norm(v) > 1e-3),
)
def test_that_the_corner_matches_eq_39(d: tuple[float, float, float], v: tuple[float, float, float]) -> None:
    d1, d2, d3 = d
    vel = np.array(v)
    combined = combine_apertures([vel / d1, vel / d2, vel / d3], [E[0], E[1], E[2]])
    d_closed = d1 * d2 * d3 / np.sqrt((d1 * d2) ** 2 + (d1 * d3) ** 2 + (d2 * d3) ** 2)
    np.testing.assert_allclose(combined.beta_ned, [d_closed / d1, d_closed / d2, d_closed / d3], rtol=1e-12)
    assert pseudo_distance([d1, d2, d3], [E[0], E[1], E[2]]) == pytest.approx(d_closed, rel=1e-12)
    np.testing.assert_allclose(combined.w_beta_ned_1_s, vel / d_closed, rtol=1e-10, atol=1e-14)  # eq 40
    if np.linalg.norm(np.cross(vel, combined.beta_ned)) > 1e-3:
        assert pseudo_distance_from_flow(combined, vel) == pytest.approx(d_closed, rel=1e-9)


def test_that_the_corridor_pseudo_distance_is_remark_3() -> None:
    d1, d2 = 1.2, 3.0
    assert pseudo_distance([d1, d2], [E[1], -E[1]]) == pytest.approx(d1 * d2 / abs(d1 - d2))


def test_that_one_aperture_reduces_to_the_single_law_quantities() -> None:
    v = np.array([0.5, 0.0, 0.1])
    c = combine_apertures([v / 5.0], [E[2]])
    np.testing.assert_allclose(c.beta_ned, E[2])
    assert c.w_perp_1_s == pytest.approx(0.1 / 5.0)
    np.testing.assert_allclose(c.w_par_ned_1_s, [0.1, 0.0, 0.0])


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_that_the_reference_velocity_stays_orthogonal_to_beta_without_turning_about_it(seed: int) -> None:
    rng = np.random.default_rng(seed)
    beta = unit(rng.normal(size=3))
    ref = ReferenceVelocity.start(rng.normal(size=3), beta, v_star_m_s=0.5)
    for _ in range(50):
        beta = unit(beta + rng.normal(scale=0.05, size=3))
        ref = ref.advance(beta, dt_s=0.04)
        assert abs(ref.v_ref_ned_m_s @ beta) < 1e-12  # ⟨vr, β⟩ = 0
        assert abs(ref.omega_v_ned_rad_s @ beta) < 1e-9 * max(1.0, np.linalg.norm(ref.omega_v_ned_rad_s))
        assert np.linalg.norm(ref.v_ref_ned_m_s) == pytest.approx(0.5, rel=1e-12)


def test_that_beta_at_rest_is_the_mean_observation_direction() -> None:
    c = combine_apertures([np.zeros(3), np.zeros(3)], [E[2], E[0]])
    np.testing.assert_allclose(c.beta_ned, unit(E[0] + E[2]))
    assert np.linalg.norm(c.w_beta_ned_1_s) == 0.0
