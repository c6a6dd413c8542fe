"""Terrain following with several apertures (paper section 5, eq 29–37).

Each aperture ``i`` (observation direction ``η̂i``) gives ``ŵi ≈ v/ρi``. Their combination
defines a virtual plane of normal ``β`` at the pseudo-distance ``d = ‖Σ η̂i/ρi‖⁻¹``, and the law
regulates the forward flow ``‖w∥β‖`` to ``ω*`` while a reference velocity ``vr ⟂ β`` of norm
``v*`` turns with ``β`` so that the path is a geodesic of ``d = d*``.

The law runs at the camera rate inside the SITL's lockstep loop, so it computes on float 3-tuples
(``companion.geometry``'s ``*3f`` helpers): numpy arrays only where results leave a function.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from companion.control.terrain import FlowGains
from companion.geometry import (
    GRAVITY_M_S2,
    Float3,
    Vec3,
    cross3f,
    dot3f,
    float3,
    norm3f,
    reject3f,
    unit3f,
)

_AT_REST_1_S = 1e-9
_ZERO3: Float3 = (0.0, 0.0, 0.0)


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
    W = [float3(w) for w in w_hat_ned]
    H = [unit3f(float3(e)) for e in eta_hat_ned]
    weights = [norm3f(w) for w in W]
    top = max(weights)
    if top < _AT_REST_1_S and all(k < _AT_REST_1_S for k in weights):  # all: NaN is not at rest
        weights, top = [1.0] * len(W), 1.0  # eq 30 is undefined at rest: the mean direction instead
    sx = sy = sz = 0.0
    for k, (hx, hy, hz) in zip(weights, H, strict=True):
        sx += k * hx
        sy += k * hy
        sz += k * hz
    s_norm = norm3f((sx, sy, sz))
    if s_norm > 1e-12 * top:
        bx, by, bz = sx / s_norm, sy / s_norm, sz / s_norm
    else:
        bx, by, bz = H[0]  # opposite apertures
    ox = oy = oz = 0.0
    for (hx, hy, hz), (wx, wy, wz) in zip(H, W, strict=True):
        c = hx * bx + hy * by + hz * bz
        ox += c * wx
        oy += c * wy
        oz += c * wz
    w_perp = bx * ox + by * oy + bz * oz
    w_par = (ox - w_perp * bx, oy - w_perp * by, oz - w_perp * bz)
    return CombinedFlow(np.array((bx, by, bz)), np.array((ox, oy, oz)), w_perp, np.array(w_par))


def pseudo_distance(rho_m: Sequence[float], eta_hat_ned: Sequence[ArrayLike]) -> float:
    """``d = ‖Σ η̂i/ρi‖⁻¹`` (below eq 31), from the distances ``ρi`` along each direction."""
    if len(rho_m) == 0:
        raise ValueError("need at least one distance and its direction")
    sx = sy = sz = 0.0
    for r, e in zip(rho_m, eta_hat_ned, strict=True):
        hx, hy, hz = unit3f(float3(e))
        k = 1.0 / r
        sx += k * hx
        sy += k * hy
        sz += k * hz
    s_norm = norm3f((sx, sy, sz))
    return 1.0 / s_norm if s_norm != 0.0 else math.inf  # Σ = 0: opposite directions at equal ranges


def pseudo_distance_from_flow(combined: CombinedFlow, v_ned_m_s: ArrayLike) -> float:
    """``‖π_β v‖ / ‖w∥β‖``: the pseudo-distance measured from flow and velocity (section 7.2.3)."""
    v_par = reject3f(float3(v_ned_m_s), combined.beta_ned.tolist())
    w_par = norm3f(combined.w_par_ned_1_s.tolist())
    return norm3f(v_par) / w_par if w_par > 0.0 else float("inf")


def parallel_thrust_floats(
    v: Float3, v_ref: Float3, omega_v: Float3, beta: Float3, k_v: float, mass_kg: float
) -> Float3:
    """``u∥ = kv(π_β v − vr) − m π_β(Ωv × v) + m g π_β e3`` (eq 34) on float 3-tuples, ``β`` a unit vector."""
    pv = reject3f(v, beta)
    pt = reject3f(cross3f(omega_v, v), beta)
    pe = reject3f((0.0, 0.0, 1.0), beta)
    m, mg = mass_kg, mass_kg * GRAVITY_M_S2
    return (
        k_v * (pv[0] - v_ref[0]) - m * pt[0] + mg * pe[0],
        k_v * (pv[1] - v_ref[1]) - m * pt[1] + mg * pe[1],
        k_v * (pv[2] - v_ref[2]) - m * pt[2] + mg * pe[2],
    )


def _normal_thrust(
    w_par_norm: float, w_perp: float, v: Float3, omega_v: Float3, beta: Float3, gains: FlowGains, m: float
) -> float:
    """``u⊥ = kP(‖w∥β‖ − ω*) + kD w⊥β − m⟨Ωv × v − g e3, β⟩`` (eq 35)."""
    tx, ty, tz = cross3f(omega_v, v)
    return (
        gains.k_p * (w_par_norm - gains.omega_star_1_s)
        + gains.k_d * w_perp
        - m * dot3f((tx, ty, tz - GRAVITY_M_S2), beta)
    )


def thrust_vector_floats(
    beta: Float3,
    w_perp: float,
    w_par_norm: float,
    v: Float3,
    v_ref: Float3,
    omega_v: Float3,
    gains: FlowGains,
    k_v: float,
    mass_kg: float,
) -> Float3:
    """``u = u∥ + u⊥ β`` of eq 34–35 on float 3-tuples, from ``β``, ``w⊥β`` and ``‖w∥β‖``."""
    px, py, pz = parallel_thrust_floats(v, v_ref, omega_v, beta, k_v, mass_kg)
    u_perp = _normal_thrust(w_par_norm, w_perp, v, omega_v, beta, gains, mass_kg)
    return (px + u_perp * beta[0], py + u_perp * beta[1], pz + u_perp * beta[2])


def thrust_vector(
    combined: CombinedFlow,
    v_ned_m_s: ArrayLike,
    reference: ReferenceVelocity,
    gains: FlowGains,
    k_v: float,
    mass_kg: float,
) -> Vec3:
    """``u = u∥ + u⊥ β`` of eq 34–35 (N, NED; points down at hover)."""
    beta, v = combined.beta_ned.tolist(), float3(v_ned_m_s)
    v_ref, omega_v = reference.v_ref_ned_m_s.tolist(), reference.omega_v_ned_rad_s.tolist()
    w_par_norm = norm3f(combined.w_par_ned_1_s.tolist())
    u = thrust_vector_floats(beta, combined.w_perp_1_s, w_par_norm, v, v_ref, omega_v, gains, k_v, mass_kg)
    return np.array(u)


@dataclass(frozen=True)
class ReferenceVelocity:
    """The reference velocity ``vr`` (``‖vr‖ = v*``, ``vr ⟂ β``) and its turn rate ``Ωv``."""

    v_ref_ned_m_s: Vec3
    omega_v_ned_rad_s: Vec3

    @staticmethod
    def start(forward_ned: ArrayLike, beta_ned: ArrayLike, v_star_m_s: float) -> ReferenceVelocity:
        """``vr`` along ``forward`` projected orthogonally to ``β``, not turning yet."""
        f = reject3f(float3(forward_ned), unit3f(float3(beta_ned)))
        if norm3f(f) < 1e-9:
            raise ValueError("the forward direction is along β: no reference velocity orthogonal to it")
        fx, fy, fz = unit3f(f)
        return ReferenceVelocity(np.array((v_star_m_s * fx, v_star_m_s * fy, v_star_m_s * fz)), np.zeros(3))

    def advance(self, beta_ned: ArrayLike, dt_s: float) -> ReferenceVelocity:
        """``vr`` turned so that ``⟨vr, β⟩ = 0`` for the new ``β``, with ``⟨Ωv, β⟩ = 0``.

        The turn is the smallest rotation that keeps ``vr`` orthogonal to ``β`` (no rotation
        about ``β``): its axis ``vr × β`` is orthogonal to ``β``, and ``Ωv`` is that rotation
        divided by ``dt``.
        """
        beta = unit3f(float3(beta_ned))
        v_ref = self.v_ref_ned_m_s.tolist()
        v_star = norm3f(v_ref)
        if v_star == 0.0:
            raise ValueError("the reference velocity is zero: it has no direction to turn")
        projected = reject3f(v_ref, beta)
        p_norm = norm3f(projected)
        if p_norm < 1e-9 * v_star:
            return ReferenceVelocity(self.v_ref_ned_m_s, np.zeros(3))  # β along vr: keep going
        v_new = (
            v_star * projected[0] / p_norm,
            v_star * projected[1] / p_norm,
            v_star * projected[2] / p_norm,
        )
        axis = cross3f(v_ref, v_new)
        a_norm = norm3f(axis)
        s = a_norm / (v_star * v_star)
        c = dot3f(v_ref, v_new) / (v_star * v_star)
        if s > 1e-15 and dt_s > 0.0:
            rate = math.atan2(s, c) / dt_s
            omega = (axis[0] / a_norm * rate, axis[1] / a_norm * rate, axis[2] / a_norm * rate)
        else:
            omega = _ZERO3
        return ReferenceVelocity(np.array(v_new), np.array(omega))
