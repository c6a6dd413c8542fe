"""The configured terrain-following law: per-aperture flows and velocity in, thrust setpoint out.

One path serves every law of the paper. With one aperture ``β`` is its axis, and eq 35 is eq 15
(axis = the known normal ``η``) or eq 21 (axis = the observation direction ``η̂``) plus the
``Ωv`` feed-forward that keeps the forward loop (34) turning with the terrain; with several
apertures it is eq 30–35. The divergence-robust damping of eq 27–28 is added when ``k_d2 > 0``.

Beyond the paper: eq 13 has no aerodynamic drag, so the proportional forward loop (34) settles
short of ``v*`` on a real vehicle (rotor drag ``m k v`` against ``kv Δv``), and since ``d``
settles at ``‖v∥‖/ω*`` that error becomes a distance error. ``k_vi > 0`` adds integral action on
``π_β v − vr`` (kept in the plane orthogonal to ``β``, bounded by ``vi_max_n``) to reject it, and
``drag_1_s`` feeds forward a linear drag ``m k v`` (the vehicle's rotor drag as configured), which
otherwise also pulls the normal loop's equilibrium toward the surface when climbing a slope.
The object is a pure state machine: time and measurements come in, nothing is read from a clock.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike

from companion.control.multi_aperture import (
    CombinedFlow,
    ReferenceVelocity,
    combine_apertures,
    pseudo_distance_from_flow,
    thrust_vector,
)
from companion.control.setpoint import AttitudeSetpoint, ThrustModel, thrust_vector_to_setpoint
from companion.control.terrain import FlowGains, divergence_filter_step
from companion.geometry import Vec3, projector


class LawKind(enum.Enum):
    """Which of the paper's laws flies."""

    KNOWN_NORMAL = "known_normal"  # eq 15: one aperture realigned on the known normal η
    UNKNOWN_NORMAL = "unknown_normal"  # eq 21: one aperture around its observation direction η̂
    MULTI_APERTURE = "multi_aperture"  # eq 30–35


@dataclass(frozen=True)
class LawConfig:
    """Gains and set points of the law (gains in N·s, ``k_v`` in N·s/m)."""

    kind: LawKind
    v_star_m_s: float
    d_star_m: float
    k_p: float
    k_d: float
    k_v: float
    k_d2: float = 0.0  # eq 27's extra damping on the filtered forward flow (0: off)
    k_z_1_s: float = 1.0  # eq 28's filter rate
    k_vi: float = 0.0  # integral gain of the forward loop (N/m), 0: the paper's eq 34 as is
    vi_max_n: float = 5.0  # bound on the integral's thrust
    drag_1_s: float = 0.0  # linear drag fed forward (1/s), 0: none, as in the paper

    def __post_init__(self) -> None:
        for name in ("v_star_m_s", "d_star_m", "k_p", "k_d", "k_v", "k_z_1_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and positive, got {value!r}")
        for name in ("k_d2", "k_vi", "vi_max_n", "drag_1_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and ≥ 0, got {value!r}")

    @property
    def gains(self) -> FlowGains:
        """``kP``, ``kD`` and ``ω* = v*/d*``."""
        return FlowGains(self.k_p, self.k_d, self.v_star_m_s / self.d_star_m)


def forward_error_integral(
    integral_m: Vec3 | None,
    v_ned_m_s: Vec3,
    reference: ReferenceVelocity,
    beta_ned: Vec3,
    dt_s: float,
    config: LawConfig,
) -> Vec3:
    """``∫ (π_β v − vr) dt`` kept orthogonal to ``β`` and bounded so ``‖k_vi ∫‖ ≤ vi_max_n``."""
    integral = np.zeros(3) if integral_m is None else integral_m
    if config.k_vi <= 0.0:
        return integral
    P = projector(beta_ned)
    integral = P @ (integral + (P @ v_ned_m_s - reference.v_ref_ned_m_s) * dt_s)
    size = float(np.linalg.norm(integral)) * config.k_vi
    if size > config.vi_max_n:
        integral = integral * (config.vi_max_n / size)
    return np.asarray(integral)


def next_reference(
    reference: ReferenceVelocity | None,
    forward_ned: Vec3,
    beta_ned: Vec3,
    dt_s: float,
    v_star_m_s: float,
    v_star_override_m_s: float | None = None,
) -> ReferenceVelocity:
    """The reference velocity for this update: started along ``forward``, then turned with ``β``.

    ``v_star_override_m_s`` rescales it for this update (a forward speed that varies, Remark 2).
    """
    if reference is None:
        reference = ReferenceVelocity.start(forward_ned, beta_ned, v_star_m_s)
    elif dt_s > 0.0:
        reference = reference.advance(beta_ned, dt_s)
    if v_star_override_m_s is not None:
        scale = v_star_override_m_s / float(np.linalg.norm(reference.v_ref_ned_m_s))
        reference = ReferenceVelocity(reference.v_ref_ned_m_s * scale, reference.omega_v_ned_rad_s)
    return reference


@dataclass(frozen=True)
class LawOutput:
    """The setpoint and what explains it."""

    u_ned_n: Vec3
    setpoint: AttitudeSetpoint
    combined: CombinedFlow
    pseudo_distance_m: float
    v_ref_ned_m_s: Vec3


@dataclass(frozen=True)
class TerrainFollower:
    """The law's state: the reference velocity, the eq 28 filter, and the last update time."""

    config: LawConfig
    thrust_model: ThrustModel
    forward_ned: Vec3
    reference: ReferenceVelocity | None = None
    z_1_s: float | None = None
    t_last_s: float | None = None
    v_err_integral_m: Vec3 | None = None

    @staticmethod
    def engage(config: LawConfig, thrust_model: ThrustModel, forward_ned: ArrayLike) -> TerrainFollower:
        """A follower whose reference velocity starts along ``forward_ned`` at the first step."""
        return TerrainFollower(config, thrust_model, np.asarray(forward_ned, dtype=np.float64))

    def step(
        self,
        t_s: float,
        w_hat_ned: Sequence[ArrayLike],
        axes_ned: Sequence[ArrayLike],
        v_ned_m_s: ArrayLike,
        yaw_rad: float,
        v_star_m_s: float | None = None,
    ) -> tuple[TerrainFollower, LawOutput]:
        """One law update from the apertures' flows (each around its axis) and the velocity.

        ``v_star_m_s`` overrides the reference speed for this step (a forward speed that varies,
        Remark 2); ``ω*`` stays the configured one.
        """
        combined = combine_apertures(w_hat_ned, axes_ned)
        if self.config.kind is not LawKind.MULTI_APERTURE and len(w_hat_ned) != 1:
            raise ValueError(f"law {self.config.kind.value} takes one aperture, got {len(w_hat_ned)}")
        dt = 0.0 if self.t_last_s is None else t_s - self.t_last_s
        reference = next_reference(
            self.reference, self.forward_ned, combined.beta_ned, dt, self.config.v_star_m_s, v_star_m_s
        )
        cfg = self.config
        v = np.asarray(v_ned_m_s, dtype=np.float64)
        u = thrust_vector(combined, v, reference, cfg.gains, cfg.k_v, self.thrust_model.mass_kg)
        if cfg.drag_1_s > 0.0:
            u = u - self.thrust_model.mass_kg * cfg.drag_1_s * v  # thrust that cancels m k v of drag
        integral = forward_error_integral(self.v_err_integral_m, v, reference, combined.beta_ned, dt, cfg)
        u = u + cfg.k_vi * integral
        w_par_norm = float(np.linalg.norm(combined.w_par_ned_1_s))
        z = self.z_1_s if self.z_1_s is not None else w_par_norm
        if cfg.k_d2 > 0.0:
            # eq 27's extra damping term, along β
            u = u - cfg.k_d2 * w_par_norm**2 * (z - w_par_norm) * combined.beta_ned
            z = divergence_filter_step(z, w_par_norm, cfg.k_z_1_s, dt) if dt > 0.0 else z
        setpoint = thrust_vector_to_setpoint(u, yaw_rad, self.thrust_model)
        out = LawOutput(
            u_ned_n=u,
            setpoint=setpoint,
            combined=combined,
            pseudo_distance_m=pseudo_distance_from_flow(combined, v),
            v_ref_ned_m_s=reference.v_ref_ned_m_s,
        )
        return replace(self, reference=reference, z_1_s=z, t_last_s=t_s, v_err_integral_m=integral), out
