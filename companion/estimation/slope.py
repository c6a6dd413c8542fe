"""The terrain's unknown tilt under an aperture, estimated online from its flow and the velocity.

Model (paper eq 12 and Appendix): over a plane of unit normal ``η`` at orthogonal distance ``d`` an
aperture around ``η̂`` measures ``ŵ = R̂t Λ⁻¹ Λ̂ R̂tᵀ v/d``. In the frame whose z axis is ``η̂`` and
whose x axis is the velocity along the terrain ``π_η̂ v`` (so ``vy = 0``), with the plane tilted by
``α`` in that x–z plane (Lemma 1's ``α̃e`` with ``α̃a = 0``; positive: the terrain rises ahead),
``Λ⁻¹ Λ̂`` is ``[[cos α, 0, −λ sin α], [0, cos α, 0], [−sin α/2, 0, cos α]]``, so

    ŵx d = cos α vx − λ sin α vz,        ŵz d = −sin α vx / 2 + cos α vz.

Eliminating the unknown ``d`` leaves one constraint per sample, linear in ``(cos α, sin α)``:
``G cos α = H sin α`` with ``G = ŵx vz − ŵz vx`` and ``H = ŵx vx/2 − λ ŵz vz``, hence
``tan α = G/H``. It is kinematics alone: it holds in transients as in the steady climb, for any
gains and set point, and it needs no steady state (in the steady climb it reduces to the ratio
of divergent to forward flow, ``ŵz/ŵx = −(3/2) tan α / (1 + λ tan²α)``).

Observability: the sample says something only while the vehicle moves along the terrain and the
flow is above its noise, ``√(G² + H²) ≫`` its noise (``sample_slope``'s sigma, propagated to first
order from the flow's and velocity's noise); at hover ``G`` and ``H`` vanish and the sample's
sigma is infinite. The tilt across the velocity (``α̃a ≠ 0``) is not observable in level flight
(it does not change ``d`` either); what is estimated is the tilt along the direction of travel,
the one Lemma 1 bounds. ``SlopeEstimate`` fuses the samples by inverse-variance weighting with an
exponential forgetting of ``time_constant_s``; consecutive flows share frames (the tracker's
baseline), so the fused sigma counts ``correlated_samples`` of them as one.

Pure and deterministic: time comes in with the samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from numpy.typing import ArrayLike

from companion.geometry import dot3f, float3, norm3f, unit3f
from companion.optics.aperture import aperture_lambda

# below this the along-terrain speed has no direction to define the sample's frame
_STILL_M_S = 1e-6


@dataclass(frozen=True)
class SlopeSample:
    """One sample's tilt along the direction of travel (rad, + rising ahead), its sigma, and the
    orthogonal distance it implies (m; nan when the flow gives none)."""

    alpha_rad: float
    sigma_rad: float
    distance_m: float


UNINFORMATIVE = SlopeSample(0.0, math.inf, math.nan)


def sample_slope(
    w_hat_ned_1_s: ArrayLike,
    v_ned_m_s: ArrayLike,
    axis_ned: ArrayLike,
    theta0_rad: float,
    flow_noise_1_s: float,
    velocity_noise_m_s: float,
) -> SlopeSample:
    """``tan α = G/H`` from one flow ``ŵ`` around ``η̂`` and the velocity (module docstring), with the
    sigma that the flow's and velocity's noise (per component) give it to first order."""
    w, v, z = float3(w_hat_ned_1_s), float3(v_ned_m_s), unit3f(float3(axis_ned))
    if not all(math.isfinite(c) for c in (*w, *v)):
        return UNINFORMATIVE
    vz = dot3f(v, z)
    along = (v[0] - vz * z[0], v[1] - vz * z[1], v[2] - vz * z[2])
    vx = norm3f(along)
    if vx < _STILL_M_S:
        return UNINFORMATIVE
    x = (along[0] / vx, along[1] / vx, along[2] / vx)
    wx, wz = dot3f(w, x), dot3f(w, z)
    lam = aperture_lambda(theta0_rad)
    g = wx * vz - wz * vx
    h = 0.5 * wx * vx - lam * wz * vz
    rho = math.hypot(g, h)
    if rho == 0.0:
        return UNINFORMATIVE
    alpha = math.atan(g / h) if h != 0.0 else math.copysign(0.5 * math.pi, g)
    c, s = math.cos(alpha), math.sin(alpha)
    # e(α) = G cos α − H sin α = 0 at the estimate, and |∂e/∂α| = ρ there: σα = σe / ρ
    de_dwx, de_dwz = vz * c - 0.5 * vx * s, -vx * c + lam * vz * s
    de_dvx, de_dvz = -wz * c - 0.5 * wx * s, wx * c + lam * wz * s
    var_e = (de_dwx**2 + de_dwz**2) * flow_noise_1_s**2 + (de_dvx**2 + de_dvz**2) * velocity_noise_m_s**2
    sigma = math.sqrt(var_e) / rho
    # d from both components at this α: the least-squares fit of ŵ d = M(α) v
    mx, mz = c * vx - lam * s * vz, -0.5 * s * vx + c * vz
    w2 = wx * wx + wz * wz
    distance = (mx * wx + mz * wz) / w2 if w2 > 0.0 else math.nan
    return SlopeSample(alpha, sigma, distance if distance > 0.0 else math.nan)


@dataclass(frozen=True)
class SlopeEstimatorConfig:
    """How samples are weighed and forgotten."""

    flow_noise_1_s: float = 0.02  # per component of ŵ (1/s)
    velocity_noise_m_s: float = 0.05  # per component of the velocity estimate (m/s)
    time_constant_s: float = 1.0  # the forgetting of older samples
    correlated_samples: float = 4.0  # consecutive flows sharing frames, counted as one
    min_sigma_rad: float = math.radians(1.0)  # the model's own error (a plane, a cap seen whole)


@dataclass(frozen=True)
class SlopeEstimate:
    """The fused tilt along the direction of travel and what it was fused from (weights in 1/rad²)."""

    config: SlopeEstimatorConfig
    theta0_rad: float
    t_s: float | None = None
    weight: float = 0.0  # Σ decayed 1/σi²
    weighted_alpha: float = 0.0  # Σ decayed αi/σi²
    distance_m: float = math.nan  # the latest sample's orthogonal distance
    informed_since_s: float | None = None  # the first informative sample's instant

    @property
    def settled(self) -> bool:
        """Informed for a time constant at least: what it says is more than its first few samples."""
        since, t = self.informed_since_s, self.t_s
        return since is not None and t is not None and t - since >= self.config.time_constant_s

    @property
    def alpha_rad(self) -> float:
        """The fused tilt (rad); 0 before any informative sample."""
        return self.weighted_alpha / self.weight if self.weight > 0.0 else 0.0

    @property
    def sigma_rad(self) -> float:
        """Its sigma (rad): infinite before any informative sample."""
        if self.weight <= 0.0:
            return math.inf
        return max(math.sqrt(self.config.correlated_samples / self.weight), self.config.min_sigma_rad)

    def update(
        self, t_s: float, w_hat_ned_1_s: ArrayLike, v_ned_m_s: ArrayLike, axis_ned: ArrayLike
    ) -> SlopeEstimate:
        """The estimate with one more flow folded in at ``t_s`` (older samples decayed)."""
        c = self.config
        s = sample_slope(
            w_hat_ned_1_s, v_ned_m_s, axis_ned, self.theta0_rad, c.flow_noise_1_s, c.velocity_noise_m_s
        )
        decay = 1.0 if self.t_s is None else math.exp(-max(t_s - self.t_s, 0.0) / c.time_constant_s)
        weight, weighted = self.weight * decay, self.weighted_alpha * decay
        since = self.informed_since_s
        if math.isfinite(s.sigma_rad) and s.sigma_rad > 0.0:
            k = 1.0 / (s.sigma_rad * s.sigma_rad)
            weight, weighted = weight + k, weighted + k * s.alpha_rad
            since = t_s if since is None else since
        return SlopeEstimate(c, self.theta0_rad, t_s, weight, weighted, s.distance_m, since)


def distance_at_slope(
    w_hat_ned_1_s: ArrayLike, v_ned_m_s: ArrayLike, axis_ned: ArrayLike, theta0_rad: float, alpha_rad: float
) -> float:
    """The orthogonal distance to a plane tilted by ``alpha_rad`` along the direction of travel that
    the flow ``ŵ`` and velocity say (the least-squares ``d`` of ``ŵ d = M(α) v``); nan at hover."""
    w, v, z = float3(w_hat_ned_1_s), float3(v_ned_m_s), unit3f(float3(axis_ned))
    vz = dot3f(v, z)
    along = (v[0] - vz * z[0], v[1] - vz * z[1], v[2] - vz * z[2])
    vx = norm3f(along)
    if not (vx >= _STILL_M_S and all(math.isfinite(c) for c in w)):
        return math.nan
    x = (along[0] / vx, along[1] / vx, along[2] / vx)
    wx, wz = dot3f(w, x), dot3f(w, z)
    lam, c, s = aperture_lambda(theta0_rad), math.cos(alpha_rad), math.sin(alpha_rad)
    mx, mz = c * vx - lam * s * vz, -0.5 * s * vx + c * vz
    w2 = wx * wx + wz * wz
    d = (mx * wx + mz * wz) / w2 if w2 > 0.0 else math.nan
    return d if d > 0.0 else math.nan


def steady_distance_ratio(alpha_rad: float, theta0_rad: float) -> float:
    """``d / ρ = cos α (1 + λ tan²α)``: the orthogonal distance over the pseudo-distance ``‖π_η̂ v‖/‖ŵ∥‖``
    in the steady climb along a plane tilted by ``α`` (eq 12, ``v`` along the plane); at most 1 while
    the plane is in view."""
    c = math.cos(alpha_rad)
    return c + aperture_lambda(theta0_rad) * math.sin(alpha_rad) ** 2 / c if c > 0.0 else 0.0
