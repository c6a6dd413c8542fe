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

import abc
import enum
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Self

import numpy as np
from numpy.typing import ArrayLike

from companion.control.multi_aperture import (
    CombinedFlow,
    ReferenceVelocity,
    combine_apertures,
    pseudo_distance_from_flow,
    thrust_vector_floats,
)
from companion.control.setpoint import AttitudeSetpoint, ThrustModel, thrust_vector_to_setpoint
from companion.control.terrain import FlowGains, divergence_filter_step
from companion.geometry import Float3, Vec3, float3, norm3f, reject3f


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

    @functools.cached_property
    def gains(self) -> FlowGains:
        """``kP``, ``kD`` and ``ω* = v*/d*``."""
        return FlowGains(self.k_p, self.k_d, self.v_star_m_s / self.d_star_m)


def forward_error_integral(
    integral_m: Vec3 | None,
    v_ned_m_s: ArrayLike,
    reference: ReferenceVelocity,
    beta_ned: ArrayLike,
    dt_s: float,
    config: LawConfig,
) -> Vec3:
    """``∫ (π_β v − vr) dt`` kept orthogonal to ``β`` and bounded so ``‖k_vi ∫‖ ≤ vi_max_n``."""
    integral = np.zeros(3) if integral_m is None else integral_m
    if config.k_vi <= 0.0:
        return integral
    beta = float3(beta_ned)
    vx, vy, vz = reject3f(float3(v_ned_m_s), beta)
    rx, ry, rz = reference.v_ref_ned_m_s.tolist()
    ix, iy, iz = integral.tolist()
    i = reject3f((ix + (vx - rx) * dt_s, iy + (vy - ry) * dt_s, iz + (vz - rz) * dt_s), beta)
    size = norm3f(i) * config.k_vi
    if size > config.vi_max_n:
        scale = config.vi_max_n / size
        i = (i[0] * scale, i[1] * scale, i[2] * scale)
    return np.array(i)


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
        vx, vy, vz = reference.v_ref_ned_m_s.tolist()
        scale = v_star_override_m_s / norm3f((vx, vy, vz))
        v_ref = np.array((vx * scale, vy * scale, vz * scale))
        reference = ReferenceVelocity(v_ref, reference.omega_v_ned_rad_s)
    return reference


def forward_corrections(
    u_ned_n: Float3,
    v_ned_m_s: Float3,
    beta_ned: Float3,
    reference: ReferenceVelocity,
    integral_m: Vec3 | None,
    dt_s: float,
    config: LawConfig,
    mass_kg: float,
) -> tuple[Float3, Vec3]:
    """``u − m k v + k_vi ∫(π_β v − vr) dt``: the drag feed-forward and integral action beyond eq 34.

    Returns the corrected thrust and the updated integral (``forward_error_integral``).
    """
    ux, uy, uz = u_ned_n
    if config.drag_1_s > 0.0:
        k = mass_kg * config.drag_1_s  # thrust that cancels m k v of drag
        ux, uy, uz = ux - k * v_ned_m_s[0], uy - k * v_ned_m_s[1], uz - k * v_ned_m_s[2]
    integral = forward_error_integral(integral_m, v_ned_m_s, reference, beta_ned, dt_s, config)
    ix, iy, iz = integral.tolist()
    k_vi = config.k_vi
    return (ux + k_vi * ix, uy + k_vi * iy, uz + k_vi * iz), integral


@dataclass(frozen=True)
class LawOutput:
    """The setpoint and what explains it."""

    u_ned_n: Vec3
    setpoint: AttitudeSetpoint
    combined: CombinedFlow
    pseudo_distance_m: float
    v_ref_ned_m_s: Vec3


@dataclass(frozen=True)
class StepInputs:
    """What one law update starts from, the same for the terrain law and the linear baseline."""

    combined: CombinedFlow
    dt_s: float
    reference: ReferenceVelocity
    mass_kg: float
    v_ned_m_s: Float3
    beta_ned: Float3
    w_par_norm_1_s: float
    v_ref_ned_m_s: Float3
    omega_v_ned_rad_s: Float3


def step_inputs(
    law: ForwardLoop, t_s: float, combined: CombinedFlow, v_ned_m_s: ArrayLike, v_star_m_s: float | None
) -> StepInputs:
    """The step's time since the last, its reference velocity (advanced by ``dt``) and the flows'
    and velocity's parts that both laws take."""
    dt = 0.0 if law.t_last_s is None else t_s - law.t_last_s
    reference = next_reference(
        law.reference, law.forward_ned, combined.beta_ned, dt, law.config.v_star_m_s, v_star_m_s
    )
    return StepInputs(
        combined=combined,
        dt_s=dt,
        reference=reference,
        mass_kg=law.thrust_model.mass_kg,
        v_ned_m_s=float3(v_ned_m_s),
        beta_ned=float3(combined.beta_ned),
        w_par_norm_1_s=norm3f(combined.w_par_ned_1_s.tolist()),
        v_ref_ned_m_s=float3(reference.v_ref_ned_m_s),
        omega_v_ned_rad_s=float3(reference.omega_v_ned_rad_s),
    )


@dataclass(frozen=True)
class ForwardLoop(abc.ABC):
    """What every law keeps between updates (``TerrainFollower``, the linear baseline): the reference
    velocity, the last update time and the forward loop's integral, and the update they share; each
    law says which apertures it takes (``_combine``) and its thrust (``_update``)."""

    config: LawConfig
    thrust_model: ThrustModel
    forward_ned: Vec3
    reference: ReferenceVelocity | None = None
    t_last_s: float | None = None
    v_err_integral_m: Vec3 | None = None

    @classmethod
    def engage(cls, config: LawConfig, thrust_model: ThrustModel, forward_ned: ArrayLike) -> Self:
        """A law whose reference velocity starts along ``forward_ned`` at the first step."""
        return cls(config, thrust_model, np.asarray(forward_ned, dtype=np.float64))

    def step(
        self,
        t_s: float,
        w_hat_ned: Sequence[ArrayLike],
        axes_ned: Sequence[ArrayLike],
        v_ned_m_s: ArrayLike,
        yaw_rad: float,
        v_star_m_s: float | None = None,
    ) -> tuple[Self, LawOutput]:
        """One law update from the apertures' flows (each around its axis) and the velocity.

        ``v_star_m_s`` overrides the reference speed for this step (a forward speed that varies,
        Remark 2); ``ω*`` stays the configured one.
        """
        combined = self._combine(w_hat_ned, axes_ned)
        s = step_inputs(self, t_s, combined, v_ned_m_s, v_star_m_s)
        u, pseudo_distance_m, state = self._update(t_s, s)
        out = LawOutput(
            u_ned_n=np.array(u),
            setpoint=thrust_vector_to_setpoint(u, yaw_rad, self.thrust_model),
            combined=combined,
            pseudo_distance_m=pseudo_distance_m,
            v_ref_ned_m_s=s.reference.v_ref_ned_m_s,
        )
        return state, out

    @abc.abstractmethod
    def _combine(self, w_hat_ned: Sequence[ArrayLike], axes_ned: Sequence[ArrayLike]) -> CombinedFlow:
        """The apertures' flows combined into ``β`` and ``wβ`` (eq 30–33)."""

    @abc.abstractmethod
    def _update(self, t_s: float, s: StepInputs) -> tuple[Float3, float, Self]:
        """The thrust ``u``, the pseudo-distance it regulates, and the state after the update at ``t_s``."""


@dataclass(frozen=True)
class TerrainFollower(ForwardLoop):
    """The paper's law's state: the forward loop's, and the eq 28 filter."""

    z_1_s: float | None = None

    def _combine(self, w_hat_ned: Sequence[ArrayLike], axes_ned: Sequence[ArrayLike]) -> CombinedFlow:
        """Every aperture (eq 30–33); the single-aperture laws take exactly one."""
        combined = combine_apertures(w_hat_ned, axes_ned)
        if self.config.kind is not LawKind.MULTI_APERTURE and len(w_hat_ned) != 1:
            raise ValueError(f"law {self.config.kind.value} takes one aperture, got {len(w_hat_ned)}")
        return combined

    def _update(self, t_s: float, s: StepInputs) -> tuple[Float3, float, TerrainFollower]:
        """Eq 34–35, the forward corrections, then eq 27's extra damping along ``β``."""
        cfg = self.config
        dt, reference, m, v, beta = s.dt_s, s.reference, s.mass_kg, s.v_ned_m_s, s.beta_ned
        w_par_norm, v_ref, omega_v = s.w_par_norm_1_s, s.v_ref_ned_m_s, s.omega_v_ned_rad_s
        u = thrust_vector_floats(
            beta, s.combined.w_perp_1_s, w_par_norm, v, v_ref, omega_v, cfg.gains, cfg.k_v, m
        )
        (ux, uy, uz), integral = forward_corrections(u, v, beta, reference, self.v_err_integral_m, dt, cfg, m)
        z = self.z_1_s if self.z_1_s is not None else w_par_norm
        if cfg.k_d2 > 0.0:
            # eq 27's extra damping term, along β
            k = cfg.k_d2 * (w_par_norm * w_par_norm) * (z - w_par_norm)
            ux, uy, uz = ux - k * beta[0], uy - k * beta[1], uz - k * beta[2]
            z = divergence_filter_step(z, w_par_norm, cfg.k_z_1_s, dt) if dt > 0.0 else z
        state = TerrainFollower(cfg, self.thrust_model, self.forward_ned, reference, t_s, integral, z)
        return (ux, uy, uz), pseudo_distance_from_flow(s.combined, v), state
