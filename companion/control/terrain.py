"""Single-aperture terrain-following laws and their robustness bounds (paper section 4).

All thrusts are components of ``u = T R e3`` (N), the thrust vector of the translational dynamics
``m v̇ = −u + m g e3`` (eq 13), which points down at hover. Flows are in 1/s, gains in N·s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from companion.geometry import E3, GRAVITY_M_S2, Vec3, projector, unit
from companion.optics.aperture import aperture_lambda


@dataclass(frozen=True)
class FlowGains:
    """The flow law's gains (N·s) and its set point ``ω* = v*/d*`` (1/s)."""

    k_p: float
    k_d: float
    omega_star_1_s: float

    def __post_init__(self) -> None:
        if not (self.k_p > 0.0 and self.k_d > 0.0 and self.omega_star_1_s > 0.0):
            raise ValueError(f"k_p, k_d and omega_star must be positive, got {self}")


def split_flow(w_ned: ArrayLike, axis_ned: ArrayLike) -> tuple[Vec3, float]:
    """``(w∥, w⊥) = (π_η w, ⟨w, η⟩)``: forward flow and divergence (``w⊥ = −ḋ/d``)."""
    w = np.asarray(w_ned, dtype=np.float64)
    eta = unit(axis_ned)
    return projector(eta) @ w, float(w @ eta)


def normal_thrust_known_normal(
    w_ned: ArrayLike, eta_ned: ArrayLike, gains: FlowGains, mass_kg: float
) -> float:
    """``u⊥ = kP(‖w∥‖ − ω*) + kD w⊥ + m g ⟨e3, η⟩`` (eq 15)."""
    w_par, w_perp = split_flow(w_ned, eta_ned)
    eta = unit(eta_ned)
    return (
        gains.k_p * (float(np.linalg.norm(w_par)) - gains.omega_star_1_s)
        + gains.k_d * w_perp
        + mass_kg * GRAVITY_M_S2 * float(E3 @ eta)
    )


def normal_thrust_unknown_normal(
    w_hat_ned: ArrayLike, eta_hat_ned: ArrayLike, gains: FlowGains, mass_kg: float
) -> float:
    """``u⊥ = kP(‖ŵ∥‖ − ω*) + kD ŵ⊥ + m g ⟨e3, η̂⟩`` around the observation direction (eq 21)."""
    return normal_thrust_known_normal(w_hat_ned, eta_hat_ned, gains, mass_kg)


@dataclass(frozen=True)
class DivergenceRobustGains:
    """Gains of Proposition 2: ``kP``, ``kD1``, ``kD2`` (N·s, N·s, N·s³), ``kz`` (1/s), ``ω*``."""

    k_p: float
    k_d1: float
    k_d2: float
    k_z_1_s: float
    omega_star_1_s: float


def normal_thrust_divergence_robust(
    w_ned: ArrayLike, eta_ned: ArrayLike, z_1_s: float, gains: DivergenceRobustGains, mass_kg: float
) -> float:
    """``u⊥ = kP(‖w∥‖ − ω*) + kD1 w⊥ − kD2 ‖w∥‖² (z − ‖w∥‖) + m g ⟨e3, η⟩`` (eq 27)."""
    w_par, w_perp = split_flow(w_ned, eta_ned)
    w_par_norm = float(np.linalg.norm(w_par))
    return (
        gains.k_p * (w_par_norm - gains.omega_star_1_s)
        + gains.k_d1 * w_perp
        - gains.k_d2 * w_par_norm**2 * (z_1_s - w_par_norm)
        + mass_kg * GRAVITY_M_S2 * float(E3 @ unit(eta_ned))
    )


def divergence_filter_step(z_1_s: float, w_par_norm_1_s: float, k_z_1_s: float, dt_s: float) -> float:
    """``ż = −kz (z − ‖w∥‖)`` (eq 28), integrated exactly over ``dt`` with ``‖w∥‖`` held."""
    return w_par_norm_1_s + (z_1_s - w_par_norm_1_s) * math.exp(-k_z_1_s * dt_s)


def lemma1_chi(alpha_e_tilde_rad: float, theta0_rad: float, k_p: float, k_d: float) -> float:
    """``χ = cos α̃e + λ sin α̃e tan α̃e − (3 kD / 2 kP) sin α̃e``: ``d → χ d*`` (eq 23)."""
    a = alpha_e_tilde_rad
    lam = aperture_lambda(theta0_rad)
    return math.cos(a) + lam * math.sin(a) * math.tan(a) - 1.5 * (k_d / k_p) * math.sin(a)


def lemma1_delta(alpha_e_tilde_rad: float, theta0_rad: float, k_p: float, k_d: float) -> float:
    """``δ = cos α̃e − λ (kP/kD) sin α̃e``: the damping factor of eq 22 (eq 24)."""
    a = alpha_e_tilde_rad
    return math.cos(a) - aperture_lambda(theta0_rad) * (k_p / k_d) * math.sin(a)


def lemma1_gain_bounds(alpha_e_tilde_rad: float, theta0_rad: float) -> tuple[float, float]:
    """``(λ tan|α̃e|, (2/3)(cot|α̃e| + λ tan|α̃e|))``: ``kD/kP`` must lie strictly between (eq 25)."""
    a = abs(alpha_e_tilde_rad)
    lam = aperture_lambda(theta0_rad)
    if a == 0.0:
        return 0.0, math.inf
    low = lam * math.tan(a)
    high = (2.0 / 3.0) * (1.0 / math.tan(a) + lam * math.tan(a))
    return low, high


def lemma1_holds(alpha_e_tilde_rad: float, theta0_rad: float, k_p: float, k_d: float) -> bool:
    """Whether the gains keep the no-collision guarantee on an unknown slope ``α̃e`` (eq 25).

    Also requires the plane to stay inside the visible half-space of the cap (``|α̃e| < 90° − θ0``).
    """
    if abs(alpha_e_tilde_rad) >= math.pi / 2 - theta0_rad:
        return False
    low, high = lemma1_gain_bounds(alpha_e_tilde_rad, theta0_rad)
    return low < k_d / k_p < high


def steepest_guaranteed_slope_rad(theta0_rad: float, k_p: float, k_d: float) -> float:
    """The largest unknown slope ``|α̃e|`` for which (25) still holds with these gains.

    Both bounds are monotonic in ``|α̃e|`` on (0, 90° − θ0): the lower grows, the upper shrinks
    while ``cot`` dominates, so the admissible set is an interval from 0 found by bisection.
    """
    hi = math.pi / 2 - theta0_rad
    lo = 0.0
    if not lemma1_holds(1e-9, theta0_rad, k_p, k_d):
        return 0.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if lemma1_holds(mid, theta0_rad, k_p, k_d):
            lo = mid
        else:
            hi = mid
    return lo
