"""The safety guard: whether the core's setpoint may be flown, and if not, what to fly instead.

Pure and clocked by its inputs, so that every shell applies the same rules: the daemon every
period while engaged, the SITL's lockstep runs (the fault matrix) every controller update. In
order, each cause with its configured reaction (``guard.*`` of the config): link loss (no
autopilot HEARTBEAT for ``link_loss_s``), stale IMU, stale camera, non-finite values (estimate
or setpoint; an estimate the airframe cannot have, finite as it may be, counts as non-finite: the
core flags it, ``companion.pipeline.estimate_is_finite``), estimated clearance below
``min_clearance_m`` (its climb lasts until the estimate has stayed ``clearance_margin_m`` above
that for ``clearance_confirm_s``, flow or no flow: near an edge the estimate jumps), no fresh
setpoint from the core (no texture, too few inliers, out of view).
``hold`` flies a level hover, ``climb`` a level steady climb, ``hand_back`` releases now; a hold
or climb lasting ``hand_back_after_s`` hands back.

Every episode starts with a brake: a hold or climb first decelerates the velocity (all three axes) of
the last trusted estimate at the episode's start, open loop (``companion.control.hold``), and a
hand-back is preceded by that brake and ``BRAKE_SETTLE_S`` level, so that what the autopilot
holds once the companion lets go (its hold mode, or after a link loss the last setpoint until its
own timeout) starts from a vehicle not coasting toward the terrain ahead.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from companion.control.guard_settings import GuardReaction, GuardSettings
from companion.control.hold import BRAKE_SETTLE_S, braking_time_s
from companion.control.setpoint import AttitudeSetpoint


class GuardCause(enum.Enum):
    """Why the guard acts, in the order it checks (each has a configured reaction)."""

    LINK_LOSS = "link_loss"  # no HEARTBEAT from the autopilot for guard.link_loss_s
    STALE_IMU = "stale_imu"
    STALE_CAMERA = "stale_camera"
    NON_FINITE = "non_finite"  # NaN/inf in the estimate or the setpoint, or an implausible estimate
    LOW_CLEARANCE = "low_clearance"  # estimated distance below guard.min_clearance_m
    NO_FLOW = "no_flow"  # no fresh setpoint from the core: no texture, too few inliers, out of view


class GuardAction(enum.Enum):
    """What to fly this period."""

    FLY = "fly"  # the core's setpoint
    HOLD = "hold"
    CLIMB = "climb"
    HAND_BACK = "hand_back"


class GuardEvent(enum.StrEnum):
    """What a decision tells the log when the guard's state changes (the log's event kinds)."""

    ACTING = "guard"  # an episode began, or its cause changed
    CLEARED = "guard_cleared"  # the core's setpoint flies again


@dataclass(frozen=True)
class GuardInputs:
    """What the guard looks at, at one instant (ages in s; ``inf``: never received)."""

    now_s: float
    link_alive: bool
    link_reason: str  # why the link is dead, when it is
    imu_age_s: float
    frame_age_s: float
    estimate_finite: bool  # the estimate may be flown on: finite, and plausible for the airframe
    pipeline_reason: str  # why the core gave no setpoint (its telemetry's reason)
    pseudo_distance_m: float
    setpoint: AttitudeSetpoint | None  # the core's last setpoint
    setpoint_age_s: float
    engaged_for_s: float
    v_ned_m_s: tuple[float, ...] | None = None  # the core's velocity estimate (None: none)
    # ‖π_β v‖: the speed along the terrain the pseudo-distance is measured with (inf: not known)
    parallel_speed_m_s: float = math.inf
    # the core's estimated clearance: the orthogonal distance to the surface as tilted as estimated,
    # less the vehicle's radius (nan: none, the pseudo-distance is read instead)
    clearance_m: float = math.nan


@dataclass(frozen=True)
class GuardDecision:
    """This period's choice and, when the guard's state changed, the event that says so."""

    action: GuardAction
    cause: GuardCause | None = None
    reason: str = ""  # why (for a hand-back: what lasted how long)
    event: tuple[GuardEvent, str] | None = None  # (kind, message) to log
    brake_v_ned_m_s: tuple[float, ...] | None = None  # the velocity the episode brakes
    held_for_s: float = 0.0  # since the episode began


def setpoint_is_finite(sp: AttitudeSetpoint) -> bool:
    """A unit, finite quaternion and a finite thrust in 0..1."""
    q = np.asarray(sp.q_body_to_ned, dtype=np.float64)
    return (
        q.shape == (4,)
        and bool(np.all(np.isfinite(q)))
        and abs(float(np.linalg.norm(q)) - 1.0) < 1e-3
        and math.isfinite(sp.thrust_norm)
        and 0.0 <= sp.thrust_norm <= 1.0
    )


def stale_input(imu_age_s: float, frame_age_s: float, cfg: GuardSettings) -> tuple[GuardCause, str] | None:
    """The IMU or the cameras older than their limit (the IMU first), or None."""
    if imu_age_s > cfg.stale_imu_s:
        return GuardCause.STALE_IMU, f"IMU stale ({imu_age_s:.2f} s)"
    if frame_age_s > cfg.stale_camera_s:
        return GuardCause.STALE_CAMERA, f"camera stale ({frame_age_s:.2f} s)"
    return None


def _bad_estimate(inp: GuardInputs) -> str:
    """What is said of an estimate not to be flown on, with the core's reason (which names it)."""
    return "non-finite or implausible estimate" + (f" ({inp.pipeline_reason})" if inp.pipeline_reason else "")


def measuring_speed_m_s(
    floor_m: float, distance_m: float, flow_noise_1_s: float, velocity_noise_m_s: float, sigmas: float = 3.0
) -> float:
    """The speed along the terrain from which a pseudo-distance read at ``distance_m`` falls below
    ``floor_m`` by noise alone less often than ``sigmas`` sigmas.

    ``ρ̂ = (v + n_v)/(v/d + n_w)`` reads below the floor ``f`` when ``v (1 − f/d) < f n_w − n_v``, a
    Gaussian of sigma ``√(f² σ_w² + σ_v²)``: the rule may read ``ρ̂`` once
    ``v ≥ k √(f² σ_w² + σ_v²) / (1 − f/d)``. Below, the ratio is the two noises' (at hover the
    issue's 0.17–0.3 m read at 1.5 m: ``σ_v ≈ 0.25 m · σ_w``).
    """
    if not distance_m > floor_m:
        return math.inf
    return sigmas * math.hypot(floor_m * flow_noise_1_s, velocity_noise_m_s) / (1.0 - floor_m / distance_m)


def estimated_clearance_m(inp: GuardInputs) -> float:
    """What the low-clearance rule reads: the core's clearance (orthogonal distance to the tilted
    surface less the radius) when it has one, else the pseudo-distance along the apertures.

    On a slope the pseudo-distance ``‖π_β v‖/‖ŵ∥‖`` reads long, by ``1/(cos α (1 + λ tan²α))`` in the
    steady climb (1.8× at 60°): the vehicle's edge would touch before it crossed the floor.
    """
    return inp.clearance_m if math.isfinite(inp.clearance_m) else inp.pseudo_distance_m


def too_low(inp: GuardInputs, cfg: GuardSettings) -> bool:
    """The estimated clearance below ``min_clearance_m`` while the speed along the terrain measures it.

    ``‖π_β v‖ / ‖w∥β‖`` (section 7.2.3) is a ratio of two figures that both go to zero at hover, where
    it reads anything: below ``clearance_min_speed_m_s`` it is no measurement of the distance, and
    no approach is under way that the flow could show (the normal loop, eq 35, acts on the flow).
    """
    measured = inp.parallel_speed_m_s >= cfg.clearance_min_speed_m_s
    return measured and estimated_clearance_m(inp) < cfg.min_clearance_m  # nan compares False


def guard_check(inp: GuardInputs, cfg: GuardSettings) -> tuple[GuardCause, str] | None:
    """The first thing wrong, in the guard's order; None when the core's setpoint may be flown."""
    if not inp.link_alive:
        return GuardCause.LINK_LOSS, inp.link_reason
    stale = stale_input(inp.imu_age_s, inp.frame_age_s, cfg)
    if stale is not None:
        return stale
    sp = inp.setpoint
    if not inp.estimate_finite:
        return GuardCause.NON_FINITE, _bad_estimate(inp)
    if sp is not None and not setpoint_is_finite(sp):
        return GuardCause.NON_FINITE, "non-finite setpoint"
    if too_low(inp, cfg):
        return GuardCause.LOW_CLEARANCE, (
            f"estimated distance {estimated_clearance_m(inp):.2f} m below the floor {cfg.min_clearance_m} m"
        )
    if sp is None or inp.setpoint_age_s > cfg.stale_camera_s:
        return GuardCause.NO_FLOW, f"no fresh setpoint from the core ({inp.pipeline_reason or 'no flow'})"
    return None


def core_refusal(inp: GuardInputs, cfg: GuardSettings) -> str | None:
    """Why the core's output cannot be engaged on (no fresh setpoint, non-finite, too low), or None."""
    sp = inp.setpoint
    if sp is None or inp.setpoint_age_s > cfg.stale_camera_s:
        return f"no setpoint from the core: {inp.pipeline_reason or 'no flow seen'}"
    if not inp.estimate_finite:
        return _bad_estimate(inp)
    if not setpoint_is_finite(sp):
        return "non-finite setpoint"
    if too_low(inp, cfg):
        return (
            f"estimated distance {estimated_clearance_m(inp):.2f} m below the floor {cfg.min_clearance_m} m"
        )
    return None


def reaction(cause: GuardCause, cfg: GuardSettings) -> GuardReaction:
    """The configured reaction to ``cause``."""
    return {
        GuardCause.LINK_LOSS: cfg.link_loss,
        GuardCause.STALE_IMU: cfg.stale_input,
        GuardCause.STALE_CAMERA: cfg.stale_input,
        GuardCause.NON_FINITE: cfg.non_finite,
        GuardCause.LOW_CLEARANCE: cfg.low_clearance,
        GuardCause.NO_FLOW: cfg.no_flow,
    }[cause]


class Guard:
    """The guard's memory across periods: since when, on what, and why it acts."""

    def __init__(self, cfg: GuardSettings) -> None:
        self.cfg = cfg
        self.since_s: float | None = None
        self.cause: GuardCause | None = None
        self.reason = ""
        self.brake_v_ned_m_s: tuple[float, ...] | None = None
        self.clear_since_s: float | None = None  # a low-clearance episode's estimate clear since

    def reset(self) -> None:
        """Forget the last episode (at engagement and disengagement)."""
        self.since_s, self.cause, self.clear_since_s = None, None, None

    def _still_low(self, inp: GuardInputs) -> tuple[GuardCause, str] | None:
        """A low-clearance episode going on until its estimate is confirmed clear, or None once it is.

        Only where nothing worse is wrong: with no flow at all (no estimate) the climb goes on.
        """
        g, now, d = self.cfg, inp.now_s, estimated_clearance_m(inp)
        clear_m = g.min_clearance_m + g.clearance_margin_m
        if d >= clear_m:  # nan compares False
            self.clear_since_s = now if self.clear_since_s is None else self.clear_since_s
        else:
            self.clear_since_s = None
        if self.clear_since_s is not None and now - self.clear_since_s >= g.clearance_confirm_s - 1e-9:
            return None
        return GuardCause.LOW_CLEARANCE, (
            f"estimated distance {d:.2f} m, not yet {clear_m:.2f} m for {g.clearance_confirm_s:g} s"
        )

    def decide(self, inp: GuardInputs) -> GuardDecision:
        """This period's action: the core's setpoint, or the reaction to the first thing wrong."""
        g, now = self.cfg, inp.now_s
        found = guard_check(inp, g)
        if self.cause is GuardCause.LOW_CLEARANCE and (found is None or found[0] is GuardCause.NO_FLOW):
            found = self._still_low(inp)
        elif found is not None and found[0] is GuardCause.LOW_CLEARANCE:
            self.clear_since_s = None
        if found is None:
            event = None
            if self.since_s is not None:
                event = (GuardEvent.CLEARED, f"after {now - self.since_s:.2f} s")
            self.since_s, self.cause, self.clear_since_s = None, None, None
            return GuardDecision(GuardAction.FLY, event=event)
        cause, why = found
        if cause is GuardCause.NO_FLOW and inp.setpoint is None and inp.engaged_for_s <= g.stale_camera_s:
            # the core, rebuilt at the heading of engagement, has not stepped yet
            return GuardDecision(GuardAction.HOLD, cause, why)
        react = reaction(cause, g)
        if self.since_s is None:
            self.since_s = now
            v = inp.v_ned_m_s
            trusted = inp.estimate_finite and v is not None and all(math.isfinite(x) for x in v)
            self.brake_v_ned_m_s = v if trusted else None
        held = now - self.since_s
        event = None
        if cause is not self.cause:
            self.cause, self.reason = cause, why
            event = (GuardEvent.ACTING, f"{react.value} on {cause.value}: {why}")
        brake = self.brake_v_ned_m_s
        if react is GuardReaction.HAND_BACK:
            brake_s = braking_time_s(brake)
            if brake_s > 0.0 and held < brake_s + BRAKE_SETTLE_S:
                return GuardDecision(
                    GuardAction.HOLD, cause, f"braking before the hand-back: {why}", event, brake, held
                )
            return GuardDecision(GuardAction.HAND_BACK, cause, self.reason, event)
        if held > g.hand_back_after_s:
            self.reason = f"{react.value} for {held:.1f} s on {cause.value}: {why}"
            return GuardDecision(GuardAction.HAND_BACK, cause, self.reason, event)
        action = GuardAction.CLIMB if react is GuardReaction.CLIMB else GuardAction.HOLD
        return GuardDecision(action, cause, why, event, brake, held)
