"""Spherical-cap apertures and their flow-integration matrices (paper section 3.2 and Appendix).

An aperture is the cap of half-angle ``θ0`` of the unit sphere around an observation direction.
In the cap's frame (its axis is z) the integral of the translational flow of a plane with normal
``η`` is ``−Λ̂ V / d`` with ``Λ̂ = ∫ ⟨q, η⟩ π_q dA``; ``Λ`` is the aligned case ``η = z``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.geometry import Mat3, Vec3, frame_with_z_axis, unit


def aperture_lambda(theta0_rad: float) -> float:
    """``λ = sin²θ0 / (4 − sin²θ0)`` of the Appendix."""
    s2 = np.sin(theta0_rad) ** 2
    return float(s2 / (4.0 - s2))


def cap_area(theta0_rad: float) -> float:
    """Solid angle of the cap, ``2π (1 − cos θ0)`` steradians."""
    return float(2.0 * np.pi * (1.0 - np.cos(theta0_rad)))


def _check_theta0(theta0_rad: float) -> None:
    if not 0.0 < theta0_rad < np.pi / 2:
        raise ValueError(f"aperture half-angle must be in (0, 90°), got {np.degrees(theta0_rad):.3f}°")


def aperture_matrix(theta0_rad: float) -> Mat3:
    """``Λ = (π sin⁴θ0 / 4) diag(1/λ, 1/λ, 2)`` in the cap's frame (Appendix, eq 9 generalised)."""
    _check_theta0(theta0_rad)
    k = np.pi * np.sin(theta0_rad) ** 4 / 4.0
    lam = aperture_lambda(theta0_rad)
    return np.diag([k / lam, k / lam, 2.0 * k])


def misaligned_aperture_matrix(eta_in_cap: ArrayLike, theta0_rad: float) -> Mat3:
    """``Λ̂`` of the Appendix for a plane of unit normal ``η = (b, c, a)`` in the cap's frame."""
    _check_theta0(theta0_rad)
    b, c, a = unit(eta_in_cap)
    k = np.pi * np.sin(theta0_rad) ** 4 / 4.0
    lam = aperture_lambda(theta0_rad)
    return k * np.array([[a / lam, 0.0, -b], [0.0, a / lam, -c], [-b, -c, 2.0 * a]])


def cap_first_moment(theta0_rad: float) -> Vec3:
    """``∫ q dA = π sin²θ0 e3`` in the cap's frame (what the rotational flow integrates against)."""
    return np.array([0.0, 0.0, np.pi * np.sin(theta0_rad) ** 2])


def cap_third_moment(theta0_rad: float) -> NDArray[np.float64]:
    """``T_ijk = ∫ q_i q_j q_k dA`` over the cap, in its frame; only xxz, yyz and zzz survive."""
    c0 = np.cos(theta0_rad)
    t_xxz = np.pi * np.sin(theta0_rad) ** 4 / 4.0
    t_zzz = np.pi * (1.0 - c0**4) / 2.0
    T = np.zeros((3, 3, 3))
    for i, j, k in ((0, 0, 2), (0, 2, 0), (2, 0, 0)):
        T[i, j, k] = t_xxz
    for i, j, k in ((1, 1, 2), (1, 2, 1), (2, 1, 1)):
        T[i, j, k] = t_xxz
    T[2, 2, 2] = t_zzz
    return T


@dataclass(frozen=True)
class Aperture:
    """An observation cap: inertial (NED) axis ``η̂`` and half-angle ``θ0``.

    ``R_cap_to_ned`` is the Appendix's ``R̂t``: its third column is ``η̂``; its first column is the
    projection of ``x_hint_ned`` (default north), which fixes the cap's azimuth reference.
    """

    axis_ned: Vec3
    theta0_rad: float
    R_cap_to_ned: Mat3

    @staticmethod
    def around(axis_ned: ArrayLike, theta0_rad: float, x_hint_ned: ArrayLike | None = None) -> Aperture:
        """The aperture of half-angle ``theta0_rad`` around ``axis_ned``."""
        _check_theta0(theta0_rad)
        R = frame_with_z_axis(axis_ned, x_hint_ned)
        return Aperture(axis_ned=R[:, 2].copy(), theta0_rad=float(theta0_rad), R_cap_to_ned=R)

    @property
    def area_sr(self) -> float:
        """Solid angle of the cap."""
        return cap_area(self.theta0_rad)

    def lambda_inverse_ned(self) -> Mat3:
        """``R̂t Λ⁻¹ R̂tᵀ``: turns a cap integral of translational flow into ``v/d`` (eq 10–11)."""
        lam_inv = np.diag(1.0 / np.diag(aperture_matrix(self.theta0_rad)))
        return np.asarray(self.R_cap_to_ned @ lam_inv @ self.R_cap_to_ned.T)

    def flow_gain_ned(self, eta_ned: ArrayLike) -> Mat3:
        """``R̂t Λ⁻¹ Λ̂ R̂tᵀ`` of eq 12: ``ŵ = flow_gain_ned(η) @ v/d`` for a plane of normal ``η``."""
        eta_cap = self.R_cap_to_ned.T @ unit(eta_ned)
        lam_inv = np.diag(1.0 / np.diag(aperture_matrix(self.theta0_rad)))
        lam_hat = misaligned_aperture_matrix(eta_cap, self.theta0_rad)
        return np.asarray(self.R_cap_to_ned @ lam_inv @ lam_hat @ self.R_cap_to_ned.T)

    def sample_directions_ned(self, n: int, rng: np.random.Generator | None = None) -> NDArray[np.float64]:
        """``n`` unit vectors uniform in solid angle over the cap (a Fibonacci spiral, or random).

        With ``rng`` the points are i.i.d. uniform; without, a deterministic low-discrepancy spiral
        whose points each stand for the same solid angle ``area / n``.
        """
        if n <= 0:
            raise ValueError("need at least one point")
        c0 = np.cos(self.theta0_rad)
        if rng is None:
            k = np.arange(n) + 0.5
            cos_t = 1.0 - (1.0 - c0) * k / n
            phi = k * np.pi * (3.0 - np.sqrt(5.0))
        else:
            cos_t = 1.0 - (1.0 - c0) * rng.random(n)
            phi = 2.0 * np.pi * rng.random(n)
        sin_t = np.sqrt(np.clip(1.0 - cos_t**2, 0.0, None))
        q_cap = np.column_stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t])
        return np.asarray(q_cap @ self.R_cap_to_ned.T)
