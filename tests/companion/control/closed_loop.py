"""The paper's translational closed loop with ideal flow measurements, for the laws' checks.

``m v̇ = −u + m g e3`` (eq 13) of a point mass over one plane, with the thrust vector ``u`` from a
law fed exact flows: ``w = v/d`` (known normal) or ``ŵ = R̂t Λ⁻¹ Λ̂ R̂tᵀ v/d`` (eq 12, unknown
normal). It has no attitude loop, camera or estimator: it checks the laws, not the product.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.integrate import solve_ivp

from companion.control.multi_aperture import parallel_thrust_floats
from companion.control.terrain import FlowGains, normal_thrust_known_normal, normal_thrust_unknown_normal
from companion.geometry import E1, E3, GRAVITY_M_S2, Vec3, float3, projector, unit, unit3f
from companion.optics.aperture import Aperture


@dataclass(frozen=True)
class NormalTrajectory:
    """Distance to the plane over time, and the Lyapunov function (19) along it."""

    t_s: NDArray[np.float64]
    d_m: NDArray[np.float64]
    d_dot_m_s: NDArray[np.float64]
    lyapunov_j: NDArray[np.float64]


def lyapunov(
    d_m: NDArray[np.float64],
    d_dot_m_s: NDArray[np.float64],
    gains: FlowGains,
    v_star_m_s: float,
    mass_kg: float,
) -> NDArray[np.float64]:
    """``L = m ḋ²/2 + kP v* g(d/d*)``, ``g(x) = x − ln x − 1`` (eq 19)."""
    x = d_m * gains.omega_star_1_s / v_star_m_s
    return np.asarray(0.5 * mass_kg * d_dot_m_s**2 + gains.k_p * v_star_m_s * (x - np.log(x) - 1.0))


def simulate_normal_dynamics(
    d0_m: float, d_dot0_m_s: float, gains: FlowGains, v_star_m_s: float, mass_kg: float, duration_s: float
) -> NormalTrajectory:
    """Eq 14 with law (15) over flat ground (``η = e3``), forward speed held at ``v*``."""
    eta = E3

    def rhs(_t: float, y: NDArray[np.float64]) -> list[float]:
        d, d_dot = y
        v = np.array([v_star_m_s, 0.0, -d_dot])  # ḋ = −⟨v, η⟩
        u_perp = normal_thrust_known_normal(v / d, eta, gains, mass_kg)
        v_perp_dot = (-u_perp + mass_kg * GRAVITY_M_S2) / mass_kg  # eq 14
        return [d_dot, -v_perp_dot]

    def touches(_t: float, y: NDArray[np.float64]) -> float:
        return float(y[0] - 1e-9)

    touches.terminal = True  # type: ignore[attr-defined]
    sol = solve_ivp(
        rhs, (0.0, duration_s), [d0_m, d_dot0_m_s], method="DOP853", rtol=1e-10, atol=1e-12, events=touches
    )
    d, d_dot = sol.y
    return NormalTrajectory(sol.t, d, d_dot, lyapunov(d, d_dot, gains, v_star_m_s, mass_kg))


@dataclass(frozen=True)
class SlopeTrajectory:
    """A flight over one tilted plane: time, position, velocity and distance to the plane."""

    t_s: NDArray[np.float64]
    p_ned_m: NDArray[np.float64]
    v_ned_m_s: NDArray[np.float64]
    d_m: NDArray[np.float64]


def slope_normal(slope_rad: float) -> Vec3:
    """Unit normal ``η`` (into the surface) of a plane rising ahead (+x) at ``slope_rad``."""
    return np.array([np.sin(slope_rad), 0.0, np.cos(slope_rad)])


def simulate_slope(
    slope_rad: float,
    eta_hat_ned: Vec3 | None,
    gains: FlowGains,
    v_star_m_s: float,
    k_v: float,
    mass_kg: float,
    d0_m: float,
    duration_s: float,
    theta0_rad: float = np.radians(20.0),
) -> SlopeTrajectory:
    """Point mass over a plane rising ahead at ``slope_rad``, starting ``d0`` above it.

    ``eta_hat_ned=None`` flies the known-normal law (15) with ``w = v/d``; otherwise the
    unknown-normal law (21) around ``η̂`` with ``ŵ`` of eq 12. The forward velocity is held at
    ``v*`` along the plane orthogonal to the law's axis by eq 34 (``Ωv = 0``).
    """
    eta = slope_normal(slope_rad)
    axis = eta if eta_hat_ned is None else unit(eta_hat_ned)
    gain = np.eye(3) if eta_hat_ned is None else Aperture.around(axis, theta0_rad).flow_gain_ned(eta)
    v_ref = v_star_m_s * unit(projector(axis) @ E1)
    law: Callable[..., float] = (
        normal_thrust_known_normal if eta_hat_ned is None else normal_thrust_unknown_normal
    )

    beta, v_ref_f = unit3f(float3(axis)), float3(v_ref)

    def rhs(_t: float, y: NDArray[np.float64]) -> NDArray[np.float64]:
        p, v = y[:3], y[3:]
        d = -float(eta @ p)  # the plane passes through the origin
        w = gain @ v / d
        u_par = parallel_thrust_floats(float3(v), v_ref_f, (0.0, 0.0, 0.0), beta, k_v, mass_kg)
        u = np.array(u_par) + law(w, axis, gains, mass_kg) * axis
        return np.concatenate([v, (-u + mass_kg * GRAVITY_M_S2 * E3) / mass_kg])

    p0 = -d0_m * eta
    sol = solve_ivp(
        rhs,
        (0.0, duration_s),
        np.concatenate([p0, v_ref]),
        method="DOP853",
        rtol=1e-9,
        atol=1e-11,
        max_step=0.1,
    )
    p, v = sol.y[:3].T, sol.y[3:].T
    return SlopeTrajectory(sol.t, p, v, -(p @ eta))
