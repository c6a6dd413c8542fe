"""The approach of earlier optic-flow work, for comparison: a height estimate into a linear PD.

Height is estimated as ``ρ = ‖v∥‖/‖w∥‖`` (forward speed over forward flow, as in Garratt and
Chahl, 2008, and the paper's section 7.2.1) and regulated by a linear PD along the aperture's
axis, with ``ρ̇ = −w⊥ ρ`` from the divergent flow. Its gains are the paper's law linearised at
``d*`` (``kP ω*/d*`` and ``kD/d*``), so both behave the same near the set point and differ only in
large transients, where the nonlinear law's ``1/d`` terms give it the no-collision guarantee.
The forward loop is the same as the paper's law's (eq 34 with the same integral and drag terms).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from numpy.typing import ArrayLike

from companion.control.law import ForwardLoop, LawConfig, StepInputs, forward_corrections
from companion.control.multi_aperture import CombinedFlow, combine_apertures, parallel_thrust_floats
from companion.geometry import GRAVITY_M_S2, Float3, float3, norm3f, reject3f

_RHO_MAX_FACTOR = 10.0  # ρ is clipped to 10 d*: with no forward flow it is unbounded


def height_estimate_m(w_par_norm_1_s: float, v_par_norm_m_s: float, d_star_m: float) -> float:
    """``ρ = ‖v∥‖/‖w∥‖``, clipped to ``[0, 10 d*]`` where the flow vanishes."""
    rho_max = _RHO_MAX_FACTOR * d_star_m
    if w_par_norm_1_s <= v_par_norm_m_s / rho_max:
        return rho_max
    return v_par_norm_m_s / w_par_norm_1_s


def linear_normal_thrust(
    rho_m: float, w_perp_1_s: float, axis_ned: ArrayLike, config: LawConfig, mass_kg: float
) -> float:
    """``u⊥ = m g⟨e3, η̂⟩ + (kP ω*/d*)(d* − ρ) + (kD/d*) w⊥ ρ``: the linear PD on ``ρ``."""
    d_star = config.d_star_m
    k_p_lin = config.k_p * (config.v_star_m_s / d_star) / d_star
    k_d_lin = config.k_d / d_star
    return (
        mass_kg * GRAVITY_M_S2 * float3(axis_ned)[2]
        + k_p_lin * (d_star - rho_m)
        + k_d_lin * w_perp_1_s * rho_m
    )


@dataclass(frozen=True)
class LinearBaseline(ForwardLoop):
    """The baseline's state: the forward loop's alone (``ForwardLoop``'s ``step`` contract)."""

    def _combine(self, w_hat_ned: Sequence[ArrayLike], axes_ned: Sequence[ArrayLike]) -> CombinedFlow:
        """The first aperture only (earlier work used one camera looking down)."""
        return combine_apertures(w_hat_ned[:1], axes_ned[:1])

    def _update(self, t_s: float, s: StepInputs) -> tuple[Float3, float, LinearBaseline]:
        """The forward loop of eq 34 and the linear PD on ``ρ``, then the forward corrections."""
        cfg = self.config
        dt, reference, m, v, beta = s.dt_s, s.reference, s.mass_kg, s.v_ned_m_s, s.beta_ned
        v_ref, omega_v = s.v_ref_ned_m_s, s.omega_v_ned_rad_s
        rho = height_estimate_m(s.w_par_norm_1_s, norm3f(reject3f(v, beta)), cfg.d_star_m)
        ux, uy, uz = parallel_thrust_floats(v, v_ref, omega_v, beta, cfg.k_v, m)
        u_perp = linear_normal_thrust(rho, s.combined.w_perp_1_s, beta, cfg, m)
        u = (ux + u_perp * beta[0], uy + u_perp * beta[1], uz + u_perp * beta[2])
        u, integral = forward_corrections(u, v, beta, reference, self.v_err_integral_m, dt, cfg, m)
        return u, rho, LinearBaseline(cfg, self.thrust_model, self.forward_ned, reference, t_s, integral)
