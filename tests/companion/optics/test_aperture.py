"""Λ and Λ̂ of the Appendix against the paper's table and a numerical integral over the cap."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.geometry import unit
from companion.optics.aperture import (
    Aperture,
    aperture_matrix,
    cap_area,
    cap_third_moment,
    misaligned_aperture_matrix,
)


def cap_quadrature(theta0: float, n: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """Directions and weights integrating smooth functions over the cap to machine precision."""
    x, wx = np.polynomial.legendre.leggauss(n)
    theta = 0.5 * theta0 * (x + 1.0)
    w_theta = 0.5 * theta0 * wx * np.sin(theta)
    phi = np.arange(2 * n) * (np.pi / n)
    T, P = np.meshgrid(theta, phi, indexing="ij")
    q = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], axis=-1).reshape(-1, 3)
    w = (w_theta[:, None] * np.full(2 * n, np.pi / n)[None, :]).reshape(-1)
    return q, w


def numerical_lambda_hat(eta_cap: np.ndarray, theta0: float) -> np.ndarray:
    q, w = cap_quadrature(theta0)
    proj = np.eye(3)[None] - q[:, :, None] * q[:, None, :]
    return np.einsum("k,k,kij->ij", w, q @ eta_cap, proj)


def test_that_lambda_at_20_degrees_is_the_papers_table() -> None:
    lam = aperture_matrix(np.radians(20.0))
    np.testing.assert_allclose(np.diag(lam), [0.357, 0.357, 0.021], atol=5e-4)
    assert np.count_nonzero(lam - np.diag(np.diag(lam))) == 0


def test_that_the_cap_area_is_its_solid_angle() -> None:
    _, w = cap_quadrature(np.radians(35.0))
    assert abs(w.sum() - cap_area(np.radians(35.0))) < 1e-12


@settings(max_examples=60, deadline=None)
@given(theta0_deg=st.floats(1.0, 89.0))
def test_that_lambda_equals_the_integral_over_the_cap(theta0_deg: float) -> None:
    theta0 = np.radians(theta0_deg)
    numeric = numerical_lambda_hat(np.array([0.0, 0.0, 1.0]), theta0)
    closed = aperture_matrix(theta0)
    np.testing.assert_allclose(closed, numeric, rtol=1e-6, atol=1e-6 * np.abs(numeric).max())


@settings(max_examples=100, deadline=None)
@given(
    theta0_deg=st.floats(1.0, 89.0),
    eta=st.tuples(*[st.floats(-1.0, 1.0)] * 3).filter(lambda v: np.linalg.norm(v) > 0.1),
)
def test_that_the_misaligned_matrix_equals_the_integral_over_the_cap(
    theta0_deg: float, eta: tuple[float, float, float]
) -> None:
    theta0 = np.radians(theta0_deg)
    eta_cap = unit(np.array(eta))
    numeric = numerical_lambda_hat(eta_cap, theta0)
    closed = misaligned_aperture_matrix(eta_cap, theta0)
    np.testing.assert_allclose(closed, numeric, rtol=1e-6, atol=1e-6 * np.abs(numeric).max())


def test_that_the_third_moment_equals_the_integral_over_the_cap() -> None:
    theta0 = np.radians(27.0)
    q, w = cap_quadrature(theta0)
    numeric = np.einsum("k,ki,kj,kl->ijl", w, q, q, q)
    np.testing.assert_allclose(cap_third_moment(theta0), numeric, atol=1e-13)


def test_that_cap_samples_are_uniform_in_solid_angle_and_inside_the_cap() -> None:
    ap = Aperture.around([0.3, -0.2, 1.0], np.radians(20.0))
    q = ap.sample_directions_ned(4000)
    cos_to_axis = q @ ap.axis_ned
    assert np.all(cos_to_axis >= np.cos(ap.theta0_rad) - 1e-12)
    # uniform in solid angle ⇔ cos θ uniform on [cos θ0, 1]: compare the CDF at its quartiles
    c0 = np.cos(ap.theta0_rad)
    for frac in (0.25, 0.5, 0.75):
        assert abs(np.mean(cos_to_axis >= 1.0 - frac * (1.0 - c0)) - frac) < 0.01
