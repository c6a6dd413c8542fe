"""The slope under each aperture across a flight, and the law flown over it: one object for every shell.

``SlopeWatch`` folds each aperture's new flow into its slope estimate (``companion.estimation.slope``),
gives the law's config for this update (``companion.control.slope_schedule``: under the unknown-normal
law only, Lemma 1's; the others fly their gains as configured), the clearance the guard reads, and an
event when the schedule's action changes. The core (``companion.pipeline``) and the SITL's law on
exact flows (``sitl.lockstep.OracleController``) both use it, so that the law is the same in both.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

from numpy.typing import ArrayLike

from companion.control.law import LawConfig, LawKind
from companion.control.slope_schedule import (
    SlopeAction,
    SlopeSchedule,
    SlopeSettings,
    covered_slope_rad,
    schedule_for_slope,
)
from companion.estimation.slope import SlopeEstimate, steady_distance_ratio
from companion.optics.aperture import Aperture

# the schedule ends once the worst plausible slope is this far inside the gains' cover
HYSTERESIS_RAD = math.radians(3.0)


class SlopeEvent(enum.Enum):
    """What is said when the slope schedule starts, changes or ends (the log's event kinds)."""

    BEYOND_GAINS = "slope_beyond_gains"  # the configured gains do not cover the slope: what is done
    COVERED = "slope_covered"  # they do again: the configured gains fly


@dataclass(frozen=True)
class SlopeTelemetry:
    """The tilt under each aperture (rad, + rising ahead, along the travel; sigma inf: unknown yet),
    the slope the configured gains cover, the schedule flown and the clearance the guard reads."""

    alpha_rad: tuple[float, ...]
    sigma_rad: tuple[float, ...]
    covered_rad: float
    action: SlopeAction
    k_d: float  # as flown
    d_star_m: float  # as flown
    # the estimated orthogonal distance to the surface less the vehicle's radius (nan: none)
    clearance_m: float
    event: tuple[SlopeEvent, str] | None = None  # when the schedule's action changed this update


def schedule_floor_m(settings: SlopeSettings, d_star_m: float) -> float:
    """The ``χ d*`` the schedule keeps (``schedule_for_slope``'s floor with its margin)."""
    lim = settings.limits
    return min(lim.floor_m * (1.0 + lim.floor_margin), d_star_m)


class SlopeWatch:
    """The apertures' slope estimates, the schedule flown, and what was last said of it."""

    def __init__(
        self,
        settings: SlopeSettings,
        law: LawConfig,
        apertures: Sequence[Aperture],
        correlated_samples: float,
    ) -> None:
        self.settings = settings
        self.law = law
        self.apertures = tuple(apertures)
        est = replace(settings.estimator, correlated_samples=correlated_samples)
        self.estimates = [SlopeEstimate(est, a.theta0_rad) for a in self.apertures]
        self.action = SlopeAction.NONE
        self.schedule: SlopeSchedule | None = None
        a0 = self.apertures[0]
        self.covered_rad = covered_slope_rad(
            a0.theta0_rad, law.k_p, law.k_d, law.d_star_m, schedule_floor_m(settings, law.d_star_m)
        )
        # Lemma 1 is the single-aperture law's around its observation direction (eq 21)
        self.schedules = settings.schedule and law.kind is LawKind.UNKNOWN_NORMAL and len(self.apertures) == 1
        # the pseudo-distance is along the aperture's axis under eq 21 alone: the known-normal law's flow
        # is realigned on the normal (its pseudo-distance is the orthogonal distance), the multi-aperture
        # law's is the combination's, which no one aperture's slope corrects
        self.tilted = law.kind is LawKind.UNKNOWN_NORMAL and len(self.apertures) == 1

    def fold(self, i: int, t_s: float, w_hat_ned_1_s: ArrayLike, v_ned_m_s: ArrayLike) -> None:
        """Aperture ``i``'s flow of instant ``t_s`` folded in (once: a flow already folded is skipped)."""
        est = self.estimates[i]
        if est.t_s is None or t_s > est.t_s:
            self.estimates[i] = est.update(t_s, w_hat_ned_1_s, v_ned_m_s, self.apertures[i].axis_ned)

    def law_to_fly(self) -> LawConfig:
        """The law's config for this update: as configured, or with the schedule's ``kD`` and ``d*``."""
        if not self.schedules:
            self.schedule = None
            return self.law
        law, est, limits = self.law, self.estimates[0], self.settings.limits
        schedule = schedule_for_slope(
            est.alpha_rad, est.sigma_rad, self.apertures[0].theta0_rad, law.k_p, law.k_d, law.d_star_m, limits
        )
        last = self.schedule
        acting = last is not None and last.action is not SlopeAction.NONE
        if not est.settled and not acting:
            # the first flows after a start or an engagement say little and may be wild: wait a time
            # constant of them (the law flies its configured gains meanwhile, as it did before)
            schedule = replace(schedule, action=SlopeAction.NONE, k_d=law.k_d, d_star_m=law.d_star_m)
        vague = not est.sigma_rad <= limits.max_sigma_rad
        if vague and acting and last is not None:
            # an estimate gone vague (the cap over an edge, a slowdown) is no sign the slope is behind:
            # the schedule holds until a sure one says the configured gains cover it
            schedule = last
        elif (
            acting
            and schedule.action is SlopeAction.NONE
            and schedule.alpha_worst_rad > self.covered_rad - HYSTERESIS_RAD
        ):
            # just inside the cover the schedule is the configured gains already (it is continuous):
            # it ends only clear of the bound, not on every wobble of the estimate across it
            schedule = replace(schedule, action=SlopeAction.GAINS)
        self.schedule = schedule
        if schedule.action is SlopeAction.NONE:
            return law
        return replace(law, k_d=schedule.k_d, d_star_m=schedule.d_star_m)

    def telemetry(self, pseudo_distance_m: float) -> SlopeTelemetry:
        """This update's telemetry (the clearance from the law's pseudo-distance), and the event when
        the schedule's action changed since the last."""
        law, est = self.law, self.estimates[0]
        a0, schedule = self.apertures[0], self.schedule
        clearance = pseudo_distance_m
        sure = est.sigma_rad <= self.settings.limits.max_sigma_rad
        if self.tilted and sure and math.isfinite(clearance):
            # the orthogonal distance to the plane as tilted as estimated: on a slope the pseudo-distance
            # along the aperture reads long, by 1/(cos α (1 + λ tan²α)) in the steady climb. That ratio,
            # not the instantaneous fit (``distance_at_slope``), which takes the vertical velocity too:
            # the estimator's is the first to go wrong (IMU spikes read 0.14 m at 1.5 m)
            clearance *= steady_distance_ratio(est.alpha_rad, a0.theta0_rad)
        action = SlopeAction.NONE if schedule is None else schedule.action
        event = None
        if action is not self.action and schedule is not None:
            event = self._event(schedule)
            self.action = action
        return SlopeTelemetry(
            alpha_rad=tuple(e.alpha_rad for e in self.estimates),
            sigma_rad=tuple(e.sigma_rad for e in self.estimates),
            covered_rad=self.covered_rad,
            action=action,
            k_d=law.k_d if schedule is None else schedule.k_d,
            d_star_m=law.d_star_m if schedule is None else schedule.d_star_m,
            clearance_m=clearance - self.settings.vehicle_radius_m,
            event=event,
        )

    def _event(self, schedule: SlopeSchedule) -> tuple[SlopeEvent, str]:
        """What to say of a new schedule: the slope, what the gains cover, and what is done."""
        law, est = self.law, self.estimates[0]
        configured = f"kD/kP {law.k_d / law.k_p:.3f}, d* {law.d_star_m:.2f} m"
        said = f"slope {math.degrees(est.alpha_rad):.1f}° ± {math.degrees(est.sigma_rad):.1f}°"
        if schedule.action is SlopeAction.NONE:
            return SlopeEvent.COVERED, f"{said} covered again: {configured}"
        return SlopeEvent.BEYOND_GAINS, (
            f"{said} ({math.degrees(schedule.alpha_worst_rad):.1f}° at worst) beyond the "
            f"{math.degrees(self.covered_rad):.1f}° the gains cover ({configured}): "
            + schedule.describe(law.k_d, law.d_star_m)
        )
