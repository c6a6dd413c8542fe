"""Lemma 1 kept in flight: the gains and set point flown over a slope the configured ones do not cover.

Over an unknown slope ``α`` (the aperture's axis ``η̂`` against the terrain's normal, Lemma 1's
``α̃e``) the single-aperture law (21) settles at ``d → χ d*`` with the damping ``kD δ`` (eq 22–24),
and (25) is what keeps ``χ > 0`` (upper bound on ``kD/kP``) and ``δ > 0`` (lower bound). ``χ > 0``
alone is no guarantee for a vehicle of radius ``r``: it touches the terrain once ``χ d* < r``. So the
configured gains *cover* a slope when (25) holds there and ``χ d* ≥ floor`` (the vehicle's radius
plus the guard's ``min_clearance_m``, with a margin); ``covered_slope_rad`` is the steepest such.

Beyond it, at the worst plausible slope ``α_w = α̂ + k σ``, the schedule changes the least it can:
- ``χ = cos α (1 + λ tan²α) − (3/2)(kD/kP) sin α`` falls as ``kD/kP`` grows, so ``kD/kP`` is lowered
  (``kP`` kept: the thrust per unit of flow error, hence the noise flown, stays the configured one)
  to the ratio at which ``χ d*`` is the floor again, never below ``λ tan α_w / (1 − δ_margin)``, which
  keeps ``δ ≥ δ_margin cos α_w`` (a part of the damping the known normal would give) unless that
  is above half (25)'s upper bound (``χ`` half its most);
- if that ratio cannot reach the floor, ``d*`` is raised (``ω* = v*/d*`` lowered at the same ``v*``):
  the vehicle climbs to ``χ d* = floor``. Slowing down alone would not help: at a fixed ``ω*`` the
  distance settles at ``χ v*/ω*``, nearer for a slower vehicle.
Both are continuous in ``α_w`` (at the covered slope the schedule is the configured gains), so the
law's thrust does not jump when the schedule starts.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from companion.control.terrain import lemma1_chi, lemma1_gain_bounds, lemma1_holds
from companion.estimation.slope import SlopeEstimatorConfig
from companion.optics.aperture import aperture_lambda


class SlopeAction(enum.Enum):
    """What the companion does about the slope under its aperture."""

    NONE = "none"  # the configured gains cover it (or the estimate says too little yet)
    GAINS = "gains"  # kD/kP lowered inside (25) so that χ d* clears the floor
    CLIMB = "climb"  # and d* raised: kD/kP alone cannot


@dataclass(frozen=True)
class SlopeLimits:
    """What the schedule keeps: the floor for ``χ d*`` and the margins."""

    floor_m: float  # the vehicle's radius plus the guard's min_clearance_m
    floor_margin: float = 0.2  # χ d* kept at floor × (1 + this)
    # δ kept at or above this fraction of cos α: below ~0.7 the transient onto a steep slope, flown
    # with the scheduled gains from d*, dips under the floor it settles at (the law's own overshoot)
    damping_margin: float = 0.75
    sigmas: float = 1.0  # the worst plausible slope: the estimate plus this many sigmas
    max_sigma_rad: float = math.radians(10.0)  # a vaguer estimate is not acted on
    max_d_star_factor: float = 3.0  # the climb raises d* by at most this factor


@dataclass(frozen=True)
class SlopeSchedule:
    """The gains and set point to fly, and why."""

    action: SlopeAction
    k_p: float
    k_d: float
    d_star_m: float
    alpha_worst_rad: float  # the steepness the schedule is for (|α̃e|, rad)
    chi: float  # Lemma 1's χ there, with the gains flown

    def describe(self, configured_k_d: float, configured_d_star_m: float) -> str:
        """What was done, for the log."""
        if self.action is SlopeAction.NONE:
            return "gains as configured"
        said = f"kD/kP {configured_k_d / self.k_p:.3f} → {self.k_d / self.k_p:.3f}"
        if self.action is SlopeAction.CLIMB:
            said += f", d* {configured_d_star_m:.2f} → {self.d_star_m:.2f} m (climb)"
        return said + f"; χ d* = {self.chi * self.d_star_m:.2f} m"


def slope_is_covered(
    alpha_rad: float, theta0_rad: float, k_p: float, k_d: float, d_star_m: float, floor_m: float
) -> bool:
    """(25) holds at ``alpha_rad`` and the equilibrium ``χ d*`` is at least ``floor_m`` (eq 23, 25)."""
    if alpha_rad == 0.0:
        return d_star_m >= floor_m
    return (
        lemma1_holds(alpha_rad, theta0_rad, k_p, k_d)
        and lemma1_chi(alpha_rad, theta0_rad, k_p, k_d) * d_star_m >= floor_m
    )


def covered_slope_rad(theta0_rad: float, k_p: float, k_d: float, d_star_m: float, floor_m: float) -> float:
    """The steepest rising slope the gains cover (``slope_is_covered``); 0 if none.

    ``χ`` falls with the slope on (0, 90° − θ0) and (25)'s admissible set is an interval from 0
    (``steepest_guaranteed_slope_rad``), so the covered set is an interval too: bisection.
    """
    lo, hi = 0.0, math.pi / 2 - theta0_rad
    if not slope_is_covered(1e-9, theta0_rad, k_p, k_d, d_star_m, floor_m):
        return 0.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if slope_is_covered(mid, theta0_rad, k_p, k_d, d_star_m, floor_m):
            lo = mid
        else:
            hi = mid
    return lo


def worst_plausible_slope_rad(alpha_rad: float, sigma_rad: float, limits: SlopeLimits) -> float:
    """The estimate pushed ``limits.sigmas`` sigmas away from level (the steeper side, signed)."""
    return math.copysign(abs(alpha_rad) + limits.sigmas * sigma_rad, alpha_rad)


def schedule_for_slope(
    alpha_rad: float,
    sigma_rad: float,
    theta0_rad: float,
    k_p: float,
    k_d: float,
    d_star_m: float,
    limits: SlopeLimits,
) -> SlopeSchedule:
    """The gains and ``d*`` to fly over the estimated slope ``alpha_rad ± sigma_rad`` (module docstring)."""
    configured = SlopeSchedule(SlopeAction.NONE, k_p, k_d, d_star_m, 0.0, 1.0)
    if not sigma_rad <= limits.max_sigma_rad:  # nan and inf too
        return configured
    visible = math.pi / 2 - theta0_rad - math.radians(1.0)
    # (25) bounds |α̃e|: a falling slope is taken as the rising one of the same steepness
    a = min(abs(worst_plausible_slope_rad(alpha_rad, sigma_rad, limits)), visible)
    # never more than the set point itself asks on level ground: a d* below the floor is the config's
    floor = min(limits.floor_m * (1.0 + limits.floor_margin), d_star_m)
    chi_now = lemma1_chi(a, theta0_rad, k_p, k_d)
    if a == 0.0 or (lemma1_holds(a, theta0_rad, k_p, k_d) and chi_now * d_star_m >= floor):
        return SlopeSchedule(SlopeAction.NONE, k_p, k_d, d_star_m, a, chi_now)
    low, high = lemma1_gain_bounds(a, theta0_rad)
    ratio_min = low / (1.0 - limits.damping_margin)
    s = math.sin(a)
    lam = aperture_lambda(theta0_rad)
    level = math.cos(a) * (1.0 + lam * math.tan(a) ** 2)  # χ at kD/kP = 0
    # the ratio at which χ d* is the floor (χ is affine in kD/kP with slope −1.5 sin α)
    ratio_floor = (level - floor / d_star_m) / (1.5 * s)
    # the damping margin at most half (25)'s upper bound, where χ is half its value at kD/kP = 0:
    # near the edge of visibility it gives way to χ > 0
    ratio = max(min(k_d / k_p, ratio_floor), min(ratio_min, 0.5 * high))
    k_d_s = ratio * k_p
    chi = lemma1_chi(a, theta0_rad, k_p, k_d_s)
    if chi * d_star_m >= floor * (1.0 - 1e-9):
        return SlopeSchedule(SlopeAction.GAINS, k_p, k_d_s, d_star_m, a, chi)
    d_star_max = limits.max_d_star_factor * d_star_m
    d_star_s = min(floor / chi, d_star_max) if chi > 0.0 else d_star_max
    return SlopeSchedule(SlopeAction.CLIMB, k_p, k_d_s, d_star_s, a, chi)


@dataclass(frozen=True)
class SlopeSettings:
    """What the core is told for the slope (``slope:`` of the config): the estimator, the schedule's
    limits, whether it schedules at all, and the vehicle's radius the guard's clearance subtracts."""

    estimator: SlopeEstimatorConfig
    limits: SlopeLimits
    schedule: bool = True
    vehicle_radius_m: float = 0.0
