"""Terrain following with several apertures (paper section 5, eq 29–37).

Each aperture ``i`` (observation direction ``η̂i``) gives ``ŵi ≈ v/ρi``. Their combination
defines a virtual plane of normal ``β`` at the pseudo-distance ``d = ‖Σ η̂i/ρi‖⁻¹``, and the law
regulates the forward flow ``‖w∥β‖`` to ``ω*`` while a reference velocity ``vr ⟂ β`` of norm
``v*`` turns with ``β`` so that the path is a geodesic of ``d = d*``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from companion.control.terrain import FlowGains
from companion.geometry import E3, GRAVITY_M_S2, Vec3, cross3, norm3, projector, unit

_AT_REST_1_S = 1e-9


@dataclass(frozen=True)
class CombinedFlow:
    """``β``, ``wβ`` and its normal and forward parts (eq 30–33)."""

    beta_ned: Vec3
    w_beta_ned_1_s: Vec3
    w_perp_1_s: float
    w_par_ned_1_s: Vec3


def combine_apertures(w_hat_ned: Sequence[ArrayLike], eta_hat_ned: Sequence[ArrayLike]) -> CombinedFlow:
    """``β = Σ‖ŵi‖η̂i / ‖Σ‖ŵi‖η̂i‖``, ``wβ = Σ⟨η̂i, β⟩ŵi``, ``w⊥β = ⟨β, wβ⟩``, ``w∥β = π_β wβ`` (eq 30–33)."""
    if len(w_hat_ned) == 0 or len(w_hat_ned) != len(eta_hat_ned):
        raise ValueError("need one flow per observation direction, at least one")
    W = np.array([np.asarray(w, dtype=np.float64) for w in w_hat_ned])
    H = unit(np.array([np.asarray(e, dtype=np.float64) for e in eta_hat_ned]))
    weights = np.linalg.norm(W, axis=1)
    if weights.max() < _AT_REST_1_S:
        weights = np.ones_like(weights)  # eq 30 is undefined at rest: the mean direction instead
    s = (weights[:, None] * H).sum(axis=0)
    beta = unit(s) if np.linalg.norm(s) > 1e-12 * weights.max() else H[0]  # opposite apertures
    w_beta = (H @ beta) @ W
    w_perp = float(beta @ w_beta)
    return CombinedFlow(beta, w_beta, w_perp, projector(beta) @ w_beta)


def pseudo_distance(rho_m: Sequence[float], eta_hat_ned: Sequence[ArrayLike]) -> float:
    """``d = ‖Σ η̂i/ρi‖⁻¹`` (below eq 31), from the distances ``ρi`` along each direction."""
    H = unit(np.array([np.asarray(e, dtype=np.float64) for e in eta_hat_ned]))
    inv = np.array([1.0 / r for r in rho_m])
    return float(1.0 / np.linalg.norm(inv @ H))


def pseudo_distance_from_flow(combined: CombinedFlow, v_ned_m_s: ArrayLike) -> float:
    """``‖π_β v‖ / ‖w∥β‖``: the pseudo-distance measured from flow and velocity (section 7.2.3)."""
    v_par = projector(combined.beta_ned) @ np.asarray(v_ned_m_s, dtype=np.float64)
    w_par = float(np.linalg.norm(combined.w_par_ned_1_s))
    return float(np.linalg.norm(v_par) / w_par) if w_par > 0.0 else float("inf")


def parallel_thrust(
    v_ned_m_s: ArrayLike,
    v_ref_ned_m_s: ArrayLike,
    omega_v_ned_rad_s: ArrayLike,
    beta_ned: ArrayLike,
    k_v: float,
    mass_kg: float,
) -> Vec3:
    """``u∥ = kv(π_β v − vr) − m π_β(Ωv × v) + m g π_β e3`` (eq 34)."""
    P = projector(unit(beta_ned))
    v = np.asarray(v_ned_m_s, dtype=np.float64)
    return np.asarray(
        k_v * (P @ v - np.asarray(v_ref_ned_m_s, dtype=np.float64))
        - mass_kg * (P @ cross3(np.asarray(omega_v_ned_rad_s, dtype=np.float64), v))
        + mass_kg * GRAVITY_M_S2 * (P @ E3)
    )


def normal_thrust_multi(
    combined: CombinedFlow,
    v_ned_m_s: ArrayLike,
    omega_v_ned_rad_s: ArrayLike,
    gains: FlowGains,
    mass_kg: float,
) -> float:
    """``u⊥ = kP(‖w∥β‖ − ω*) + kD w⊥β − m⟨Ωv × v − g e3, β⟩`` (eq 35)."""
    v = np.asarray(v_ned_m_s, dtype=np.float64)
    turn = cross3(np.asarray(omega_v_ned_rad_s, dtype=np.float64), v) - GRAVITY_M_S2 * E3
    return (
        gains.k_p * (norm3(combined.w_par_ned_1_s) - gains.omega_star_1_s)
        + gains.k_d * combined.w_perp_1_s
        - mass_kg * float(turn @ combined.beta_ned)
    )


def thrust_vector(
    combined: CombinedFlow,
    v_ned_m_s: ArrayLike,
    reference: ReferenceVelocity,
    gains: FlowGains,
    k_v: float,
    mass_kg: float,
) -> Vec3:
    """``u = u∥ + u⊥ β`` of eq 34–35 (N, NED; points down at hover)."""
    u_par = parallel_thrust(
        v_ned_m_s, reference.v_ref_ned_m_s, reference.omega_v_ned_rad_s, combined.beta_ned, k_v, mass_kg
    )
    u_perp = normal_thrust_multi(combined, v_ned_m_s, reference.omega_v_ned_rad_s, gains, mass_kg)
    return np.asarray(u_par + u_perp * combined.beta_ned)


@dataclass(frozen=True)
class ReferenceVelocity:
    """The reference velocity ``vr`` (``‖vr‖ = v*``, ``vr ⟂ β``) and its turn rate ``Ωv``."""

    v_ref_ned_m_s: Vec3
    omega_v_ned_rad_s: Vec3

    @staticmethod
    def start(forward_ned: ArrayLike, beta_ned: ArrayLike, v_star_m_s: float) -> ReferenceVelocity:
        """``vr`` along ``forward`` projected orthogonally to ``β``, not turning yet."""
        f = projector(unit(beta_ned)) @ np.asarray(forward_ned, dtype=np.float64)
        if np.linalg.norm(f) < 1e-9:
            raise ValueError("the forward direction is along β: no reference velocity orthogonal to it")
        return ReferenceVelocity(v_star_m_s * unit(f), np.zeros(3))

    def advance(self, beta_ned: ArrayLike, dt_s: float) -> ReferenceVelocity:
        """``vr`` turned so that ``⟨vr, β⟩ = 0`` for the new ``β``, with ``⟨Ωv, β⟩ = 0``.

        The turn is the smallest rotation that keeps ``vr`` orthogonal to ``β`` (no rotation
        about ``β``): its axis ``vr × β`` is orthogonal to ``β``, and ``Ωv`` is that rotation
        divided by ``dt``.
        """
        beta = unit(beta_ned)
        v_star = norm3(self.v_ref_ned_m_s)
        projected = self.v_ref_ned_m_s - float(beta @ self.v_ref_ned_m_s) * beta
        if norm3(projected) < 1e-9 * v_star:
            return ReferenceVelocity(self.v_ref_ned_m_s, np.zeros(3))  # β along vr: keep going
        v_new = v_star * projected / norm3(projected)
        axis = cross3(self.v_ref_ned_m_s, v_new)
        s = norm3(axis) / v_star**2
        c = float(self.v_ref_ned_m_s @ v_new) / v_star**2
        angle = float(np.arctan2(s, c))
        omega = axis / norm3(axis) * (angle / dt_s) if s > 1e-15 and dt_s > 0.0 else np.zeros(3)
        return ReferenceVelocity(v_new, omega)
