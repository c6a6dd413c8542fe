"""Engagement, guard and hand-back: the companion's supervision as a sans-I/O state machine.

Every shell feeds the same ``Supervisor``: the daemon from its asyncio tasks, the SITL's lockstep
shell (the fault matrix, the soak) from simulated observations. It never awaits, never reads a
clock and never touches a socket: events come in as calls (an input's arrival time, the core's
output, RC readings, the GCS's engage commands, the autopilot's state as
``companion.io.autopilot.AutopilotState``, the outcome of an engage or release attempt), each
with the time ``now_s``, and it answers with ``Action``s for the shell to carry out in order (a
setpoint to send, an engagement or a release to attempt, a command to acknowledge, an event to
log, the core to start or rebuild at a heading, the run to stop). An ``Engage`` or ``Release`` is
always the last action of a batch: what follows depends on its outcome, which the shell feeds
back (``engage_result``, ``release_result``), getting the rest of the sequence.

The rules (the daemon's module docstring says them for the operator):

- Engaging needs healthy inputs: the autopilot's HEARTBEAT, the vehicle armed, fresh IMU and
  camera, the core started and past its rest, a fresh finite setpoint from the core above the
  floor (``companion.control.guard.core_refusal``). A refusal is an event; under ``mode`` a
  companion mode selected for us goes back to the hold mode; under ``at_start`` the run stops.
- ``mode`` and ``rc`` fire on an edge (seen off since the last engagement); ``command`` engages
  on MAV_CMD_NAV_GUIDED_ENABLE param1 = 1 and hands back on 0 (under every trigger).
- At every engagement the core is rebuilt at the forward heading (``RebuildCore``): a fresh law
  (its integrators, reference and filter reset), the estimator, the cameras' last frames and the
  unchanged apertures' flows kept; the shell steps it at once, and the first setpoint sent is the
  level hover at that heading (``Engage.first``), the next ones the fresh law's.
- While engaged, every period: the autopilot leaving its companion mode (or disarming) ends
  control at once; then the trigger going off; then the guard (``Guard``) chooses the core's
  setpoint, a hold, a climb, or a hand-back. A setpoint computed from stale or non-finite data is
  never sent: the guard checks freshness and finiteness before the core's setpoint may fly.
- After a link loss no mode is requested over the dead link; when the HEARTBEAT returns the
  supervisor stays disengaged and hands a companion mode still selected back.
- ``at_start``: the run stops when control ends (failed after a link loss or a refusal).
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, replace
from typing import Any, NamedTuple

import numpy as np

from companion.config import CompanionConfig, EngageSection, EngageTrigger, GuardSection
from companion.control.guard import (
    Guard,
    GuardAction,
    GuardCause,
    GuardDecision,
    GuardEvent,
    GuardInputs,
    core_refusal,
    stale_input,
)
from companion.control.hold import episode_setpoint, level_setpoint
from companion.control.setpoint import AttitudeSetpoint, ThrustModel
from companion.geometry import quat_to_rotation, rotation_to_euler
from companion.io.autopilot import AutopilotState, HoldMode
from companion.pipeline import InFlightStart, Telemetry, estimate_is_finite
from companion.record import Severity

ENGAGE_COMMAND = 92  # MAV_CMD_NAV_GUIDED_ENABLE: "hand control over to an external controller"
RC_STALE_S = 1.0  # an RC_CHANNELS reading older than this counts as the switch off
RC_NOT_RECEIVED = (0, 0xFFFF)  # chanN_raw of a channel the receiver does not have
START_TIMEOUT_S = 30.0  # at_start: the inputs must be healthy this soon
FIRST_SETPOINT_TIMEOUT_S = 5.0  # at_start: and the core give a setpoint this soon after its rest
ENGAGE_TIMEOUT_S = 5.0
RELEASE_TIMEOUT_S = 3.0
HOLD_MODES = (HoldMode.ALTITUDE_HOLD, HoldMode.LAND)  # a hand-back asks for these in turn
AUTOPILOT_VELOCITY_MAX_AGE_S = 0.5  # the autopilot's velocity seeds the estimator if fresher than this
# at or under this speed (the autopilot's) a vehicle in the air hovers still (real ALT_HOLD drifts by
# 3-8 cm/s): the rest's zero-velocity updates are then about true; faster, there is no rest
HOVER_STILL_M_S = 0.1


class Disengagement(enum.Enum):
    """Why control ended."""

    MODE_TAKEN = "mode_taken"  # the pilot, a GCS or a failsafe changed the mode, or the vehicle disarmed
    TRIGGER_OFF = "trigger_off"  # the RC switch went down, or the GCS's disengage command
    GUARD = "guard"  # a guard reaction handed back
    LINK_LOSS = "link_loss"  # no HEARTBEAT: setpoints stopped, the autopilot's failsafe acts
    STOPPED = "stopped"  # SIGTERM / SIGINT


class Ending(NamedTuple):
    """How control ended: why, and the detail for the log."""

    why: Disengagement
    detail: str


class EventKind(enum.Enum):
    """The supervisor's events (the log's ``/events`` kinds, the STATUSTEXT's word after "companion")."""

    READY = "ready"
    NOT_READY = "not_ready"
    ENGAGED = "engaged"
    ENGAGE_REFUSED = "engage_refused"
    COMMAND_REFUSED = "command_refused"
    DISENGAGED = "disengaged"
    GUARD = "guard"
    GUARD_CLEARED = "guard_cleared"
    LINK_LOST = "link_lost"
    LINK_BACK = "link_back"
    RELEASED = "released"
    RELEASE_REFUSED = "release_refused"
    RELEASE_FAILED = "release_failed"


class CommandResult(enum.Enum):
    """The COMMAND_ACK's result (values of MAV_RESULT)."""

    ACCEPTED = 0
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


class SetpointSource(enum.Enum):
    """What a setpoint sent is."""

    CORE = "core"  # the core's, the guard letting it fly
    HOLD = "hold"  # the guard's level hold (braking first)
    CLIMB = "climb"  # the guard's level climb (braking first)
    PRESTREAM = "prestream"  # a level hold streamed before PX4's OFFBOARD may be selected


@dataclass(frozen=True)
class EngageCommand:
    """MAV_CMD_NAV_GUIDED_ENABLE from a GCS; ``handle`` is the shell's, to acknowledge it by."""

    param1: float
    source: str  # "system/component" of the sender
    handle: Any = None


@dataclass(frozen=True)
class EngageRequest:
    """A trigger that fired."""

    source: str  # what asked, for the log
    request_mode: bool  # switch the mode ourselves (False: the pilot or a GCS already did)
    command: Any = None  # the GCS's command to acknowledge when done (trigger command): its handle


# ---------------------------------------------------------------------------- actions


@dataclass(frozen=True)
class SendSetpoint:
    """Send this setpoint to the autopilot now."""

    setpoint: AttitudeSetpoint
    source: SetpointSource


@dataclass(frozen=True)
class Engage:
    """Take control from ``first`` (``request_mode``: switch the mode); feed back ``engage_result``."""

    first: AttitudeSetpoint
    request_mode: bool
    timeout_s: float = ENGAGE_TIMEOUT_S


@dataclass(frozen=True)
class Release:
    """Hand control back in ``hold``; feed back ``release_result``."""

    hold: HoldMode
    timeout_s: float = RELEASE_TIMEOUT_S


@dataclass(frozen=True)
class Ack:
    """Acknowledge the GCS's command (by its handle) with ``result``."""

    handle: Any
    result: CommandResult


@dataclass(frozen=True)
class LogEvent:
    """Log an event (and tell the GCS)."""

    kind: EventKind
    message: str
    severity: Severity = Severity.INFO


@dataclass(frozen=True)
class StartCore:
    """Build the core with its apertures fixed in NED at ``yaw_rad``; it rests until ``rest_until_s``;
    ``in_flight``: started in the air, its estimator starts from what the autopilot said."""

    yaw_rad: float
    rest_until_s: float
    in_flight: InFlightStart | None = None


@dataclass(frozen=True)
class RebuildCore:
    """Rebuild the core at ``yaw_rad`` (the heading of engagement) with a fresh law
    (``companion.assemble.reengaged_pipeline``), then step it at once on what has arrived, telling
    ``core_stepped``: the guard then finds the fresh law's setpoint at the first control step."""

    yaw_rad: float


@dataclass(frozen=True)
class Stop:
    """End the run (``failed``: exit 3), for ``reason``."""

    reason: str
    failed: bool


Action = SendSetpoint | Engage | Release | Ack | LogEvent | StartCore | RebuildCore | Stop


class _AfterRelease(enum.Enum):
    """What a release was for: what follows its outcome."""

    NOTHING = "nothing"  # a release of its own (the link back outside a step, the run's end)
    POLL = "poll"  # the waiting step's link back: poll the trigger next
    REFUSAL = "refusal"  # a refused engagement's hand-back
    DISENGAGE = "disengage"  # the hand-back after a disengagement


# ---------------------------------------------------------------------------- state


@dataclass
class SupervisorState:
    """What the supervisor knows of the inputs and of its own engagement (times on the shell's clock)."""

    last_imu_s: float = -math.inf
    last_frame_s: float = -math.inf
    last_attitude_q: np.ndarray | None = None
    setpoint: AttitudeSetpoint | None = None  # the core's last setpoint
    setpoint_t_s: float = -math.inf
    pipeline_reason: str = ""  # why the core gave no setpoint (its telemetry's reason)
    estimate_finite: bool = True
    pseudo_distance_m: float = math.nan
    v_ned_m_s: tuple[float, ...] | None = None  # the core's velocity estimate (None: it has no EKF)
    parallel_speed_m_s: float = math.inf  # ‖π_β v‖ of that estimate (inf: no EKF, or no β yet)
    autopilot_v_ned_m_s: tuple[float, float, float] | None = None  # the autopilot's velocity estimate
    autopilot_v_t_s: float = -math.inf  # when it arrived
    on_ground: bool | None = None  # the autopilot's landed state (EXTENDED_SYS_STATE); None: not said
    rc_us: int | None = None  # the engage switch's channel, as RC_CHANNELS last said
    rc_t_s: float = -math.inf
    engaged: bool = False
    exit_reason: str = ""
    failed: bool = False  # stopped by a failure (not a signal or a deliberate hand-back): exit 3


def parallel_speed(telemetry: Telemetry) -> float:
    """``‖π_β v‖``: the estimated speed along the terrain the pseudo-distance is measured with (inf: no β)."""
    if telemetry.beta_ned is None:
        return math.inf
    v = np.asarray(telemetry.v_ned_m_s, dtype=np.float64)
    beta = np.asarray(telemetry.beta_ned, dtype=np.float64)
    return float(np.linalg.norm(v - float(v @ beta) * beta))


def heading_rad(q_body_to_ned: np.ndarray) -> float:
    """The yaw of an attitude."""
    return rotation_to_euler(quat_to_rotation(q_body_to_ned))[2]


class Supervisor:
    """Engagement, guard and hand-back (see the module): events and the clock in, actions out."""

    def __init__(
        self,
        engage: EngageSection,
        guard: GuardSection,
        *,
        vertical_drag_1_s: float,
        component_id: int,
        thrust_model: ThrustModel | None = None,
        state: SupervisorState | None = None,
    ) -> None:
        self.engage_cfg = engage
        self.guard_cfg = guard
        self.vertical_drag_1_s = vertical_drag_1_s
        self.component_id = component_id  # the companion's own (where the GCS sends the command)
        self.thrust_model = thrust_model  # None until the autopilot says how it takes thrust
        # a shell may hand in its own state (a subclass, with fields of its own): it reads it there
        self.state = state if state is not None else SupervisorState()
        self.guard = Guard(guard)
        self.core_yaw_rad: float | None = None  # the core's heading; None: not started
        self.rest_until_s = -math.inf
        self.hold: AttitudeSetpoint | None = None  # level at the core's heading, hover thrust
        self.engaged_at_s = math.inf
        self.commands: deque[EngageCommand] = deque(maxlen=16)  # not yet answered
        self.disengage_command: EngageCommand | None = None  # answered after the hand-back
        self.trigger_seen_off = False  # mode and rc fire on an edge: seen off since the last engagement
        self.ready_announced = False
        self.release_after_link_loss = False
        self.last_decision: GuardDecision | None = None  # the guard's, in the last control step
        self._t0_s: float | None = None  # the first waiting step
        self._prestream_needed = False
        self._engaging: EngageRequest | None = None
        self._release_holds: list[HoldMode] = []
        self._after_release = _AfterRelease.NOTHING
        self._ending: Ending | None = None
        # since the core's last step: None nothing sent; True only the core's setpoints, flown
        self._core_flown: bool | None = None

    @classmethod
    def for_config(
        cls,
        cfg: CompanionConfig,
        thrust_model: ThrustModel | None = None,
        state: SupervisorState | None = None,
    ) -> Supervisor:
        """The supervisor of a companion config."""
        return cls(
            cfg.engage,
            cfg.guard,
            vertical_drag_1_s=cfg.vehicle.vertical_drag_1_s,
            component_id=cfg.autopilot.own_component_id,
            thrust_model=thrust_model,
            state=state,
        )

    # ------------------------------------------------------------------ events in
    def imu_arrived(self, now_s: float) -> None:
        """An IMU sample arrived."""
        self.state.last_imu_s = now_s

    def frame_arrived(self, now_s: float) -> None:
        """A camera frame arrived."""
        self.state.last_frame_s = now_s

    def attitude_arrived(self, q_body_to_ned: np.ndarray) -> None:
        """The autopilot's attitude estimate arrived."""
        self.state.last_attitude_q = q_body_to_ned

    def velocity_arrived(self, v_ned_m_s: tuple[float, float, float], now_s: float) -> None:
        """The autopilot's NED velocity estimate arrived (non-finite ones are dropped)."""
        if all(math.isfinite(x) for x in v_ned_m_s):
            self.state.autopilot_v_ned_m_s, self.state.autopilot_v_t_s = v_ned_m_s, now_s

    def landed_state_arrived(self, on_ground: bool | None) -> None:
        """The autopilot's landed state: on the ground, in the air, or None (it does not know)."""
        self.state.on_ground = on_ground

    def rc_received(self, channel_us: int, now_s: float) -> None:
        """The engage switch's channel as RC_CHANNELS says it (``RC_NOT_RECEIVED``: the receiver has none)."""
        self.state.rc_us, self.state.rc_t_s = channel_us, now_s

    def command_received(self, command: EngageCommand) -> None:
        """An engage command from the GCS: answered at the next waiting or control step."""
        self.commands.append(command)

    def core_stepped(
        self, now_s: float, telemetry: Telemetry, setpoint: AttitudeSetpoint | None, has_ekf: bool
    ) -> None:
        """The core's output of one step (``has_ekf``: the core estimates its velocity)."""
        s = self.state
        s.pseudo_distance_m = telemetry.pseudo_distance_m
        s.pipeline_reason = telemetry.reason
        s.v_ned_m_s = tuple(float(x) for x in telemetry.v_ned_m_s) if has_ekf else None
        s.parallel_speed_m_s = parallel_speed(telemetry) if has_ekf else math.inf
        s.estimate_finite = estimate_is_finite(telemetry, has_ekf)
        if setpoint is not None:
            s.setpoint, s.setpoint_t_s = setpoint, now_s
        self._adopt_hover_throttle(telemetry.hover_throttle)

    def _adopt_hover_throttle(self, hover_throttle: float) -> None:
        """The guard's holds and climbs fly the hover throttle the core learnt (a sagging battery's,
        not the config's), once it is one the thrust model can fly."""
        m = self.thrust_model
        if m is None or not math.isfinite(hover_throttle) or hover_throttle == m.hover_throttle:
            return
        if m.throttle_min < hover_throttle < m.throttle_max:
            self.thrust_model = replace(m, hover_throttle=hover_throttle)

    def core_setpoints_flown(self) -> bool:
        """Whether, since the core's last step, control was engaged and every setpoint sent was the
        core's (the guard flying it); asked once per step, for the core's next inputs
        (``PipelineInputs.setpoint_flown``: the hover throttle is learnt only then)."""
        flown, self._core_flown = self._core_flown is True, None
        return flown

    def adopt_core(self, yaw_rad: float, rest_until_s: float) -> None:
        """A core the shell built itself at ``yaw_rad``, resting until ``rest_until_s`` (the lockstep's)."""
        self.core_yaw_rad, self.rest_until_s = yaw_rad, rest_until_s
        self.hold = self.level_setpoint(yaw_rad)

    # ------------------------------------------------------------------ what it sees
    def at_rest(self, now_s: float) -> bool:
        """Whether the core is in its rest (the estimator told the vehicle is still)."""
        return now_s < self.rest_until_s

    def inputs_fresh(self, now_s: float) -> tuple[bool, str]:
        """Whether the IMU and the cameras are fresh enough to fly on, and if not, why."""
        s = self.state
        stale = stale_input(now_s - s.last_imu_s, now_s - s.last_frame_s, self.guard_cfg)
        return (True, "") if stale is None else (False, stale[1])

    def link_alive(self, now_s: float, ap: AutopilotState | None) -> tuple[bool, str]:
        """Whether the autopilot's HEARTBEAT is fresher than ``guard.link_loss_s``."""
        if ap is None:
            return False, "no autopilot adapter"
        last = ap.last_heartbeat_s
        if last is None:
            return False, "no HEARTBEAT from the autopilot yet"
        age = now_s - last
        if not ap.connected or age > self.guard_cfg.link_loss_s:
            return False, f"no HEARTBEAT from the autopilot for {age:.2f} s"
        return True, ""

    def guard_inputs(self, now_s: float, ap: AutopilotState | None) -> GuardInputs:
        """What the guard looks at now."""
        s = self.state
        alive, why = self.link_alive(now_s, ap)
        return GuardInputs(
            now_s=now_s,
            link_alive=alive,
            link_reason=why,
            imu_age_s=now_s - s.last_imu_s,
            frame_age_s=now_s - s.last_frame_s,
            estimate_finite=s.estimate_finite,
            pipeline_reason=s.pipeline_reason,
            pseudo_distance_m=s.pseudo_distance_m,
            setpoint=s.setpoint,
            setpoint_age_s=now_s - s.setpoint_t_s,
            engaged_for_s=now_s - self.engaged_at_s,
            v_ned_m_s=s.v_ned_m_s,
            parallel_speed_m_s=s.parallel_speed_m_s,
        )

    def ready_to_engage(self, now_s: float, ap: AutopilotState | None) -> tuple[bool, str]:
        """Whether engaging now is safe, and if not, why (for the refusal's STATUSTEXT)."""
        if ap is None:
            return False, "no autopilot"
        alive, why = self.link_alive(now_s, ap)
        if not alive:
            return False, why
        if not ap.armed:
            return False, "the vehicle is not armed (the companion arms nothing)"
        fresh, why = self.inputs_fresh(now_s)
        if not fresh:
            return False, why
        if self.core_yaw_rad is None or self.state.last_attitude_q is None:
            return False, "the core has not started (no attitude from the autopilot yet)"
        if now_s < self.rest_until_s:
            return False, f"the estimator rests for {self.rest_until_s - now_s:.1f} s more"
        refusal = core_refusal(self.guard_inputs(now_s, ap), self.guard_cfg)
        return (False, refusal) if refusal is not None else (True, "")

    def rc_switch(self, now_s: float) -> tuple[bool, str]:
        """Whether the engage switch is up, and its reading for the log (stale or missing: down)."""
        s, e = self.state, self.engage_cfg
        if s.rc_us is None or now_s - s.rc_t_s > RC_STALE_S:
            return False, f"no RC_CHANNELS for {now_s - s.rc_t_s:.1f} s"
        if s.rc_us in RC_NOT_RECEIVED:
            return False, f"RC channel {e.rc_channel} not received"
        up = s.rc_us >= e.rc_threshold_us
        return up, f"RC channel {e.rc_channel} at {s.rc_us} µs ({'≥' if up else '<'} {e.rc_threshold_us} µs)"

    def forward_yaw(self) -> float:
        """Forward: the config's fixed yaw, else the heading now."""
        forward = self.engage_cfg.forward
        if isinstance(forward, float):
            return math.radians(forward)
        q = self.state.last_attitude_q
        return heading_rad(q) if q is not None else 0.0

    def level_setpoint(self, yaw_rad: float) -> AttitudeSetpoint:
        """Level at ``yaw_rad`` with the thrust of hover."""
        assert self.thrust_model is not None
        return level_setpoint(self.thrust_model, yaw_rad)

    def commanded_yaw(self) -> float:
        """The heading the core and the guard's setpoints hold."""
        return self.core_yaw_rad if self.core_yaw_rad is not None else 0.0

    # ------------------------------------------------------------------ waiting
    def waiting_step(self, now_s: float, ap: AutopilotState, prestream_needed: bool) -> list[Action]:
        """One period while not engaged: start the core when healthy, the start's deadlines, a link
        that came back, the trigger (and its commands), readiness, the prestream, an engagement.

        ``prestream_needed``: the autopilot takes its companion mode only while setpoints stream.
        """
        if self._t0_s is None:
            self._t0_s = now_s
        self._prestream_needed = prestream_needed
        actions = self.start_core_when_healthy(now_s, ap)
        failed = self.start_failed(now_s, ap)
        if failed:
            return actions + failed
        back = self.release_when_link_returns(now_s, ap, poll_after=True)
        if back and isinstance(back[-1], Release):
            return actions + back  # the trigger is polled once the release is done
        return actions + back + self._poll(now_s, ap)

    def _poll(self, now_s: float, ap: AutopilotState) -> list[Action]:
        request, actions = self.poll_trigger(now_s, ap)
        if request is None:
            actions += self.announce_readiness(now_s, ap)
            return actions + self.prestream(now_s, ap, self._prestream_needed)
        return actions + self.engage(request, now_s, ap)

    def start_core_when_healthy(self, now_s: float, ap: AutopilotState | None = None) -> list[Action]:
        """Start the core (at the forward heading now) once the inputs are healthy; it runs from then.

        In the air (``airborne``) its estimator starts from the autopilot's attitude and velocity,
        and rests only while that velocity says the vehicle hovers still (``rest_at_start``)."""
        if self.core_yaw_rad is not None or self.thrust_model is None:
            return []
        if not self.inputs_fresh(now_s)[0] or self.state.last_attitude_q is None:
            return []
        yaw = self.forward_yaw()
        self.core_yaw_rad = yaw
        self.hold = self.level_setpoint(yaw)
        in_flight = self.in_flight_start(now_s, ap)
        self.rest_until_s = now_s + self.rest_at_start(in_flight)
        return [StartCore(yaw, self.rest_until_s, in_flight)]

    def airborne(self, ap: AutopilotState | None) -> bool:
        """Whether the vehicle is taken to be in the air: armed, and the autopilot not saying it is
        on the ground (disarmed, or said landed: on the ground, the at-rest start)."""
        return ap is not None and ap.armed and self.state.on_ground is not True

    def autopilot_velocity(self, now_s: float) -> tuple[float, float, float] | None:
        """The autopilot's velocity if it arrived within ``AUTOPILOT_VELOCITY_MAX_AGE_S``."""
        s = self.state
        fresh = now_s - s.autopilot_v_t_s <= AUTOPILOT_VELOCITY_MAX_AGE_S
        return s.autopilot_v_ned_m_s if fresh else None

    def in_flight_start(self, now_s: float, ap: AutopilotState | None) -> InFlightStart | None:
        """What the estimator starts from in the air (None: on the ground, the at-rest start)."""
        q = self.state.last_attitude_q
        if not self.airborne(ap) or q is None:
            return None
        qf = tuple(float(c) for c in q)
        return InFlightStart((qf[0], qf[1], qf[2], qf[3]), self.autopilot_velocity(now_s))

    def rest_at_start(self, in_flight: InFlightStart | None) -> float:
        """How long the new core rests: as configured on the ground, and in the air while the
        autopilot's velocity says it hovers still or says nothing; not at all while it moves (the
        rest's zero-velocity updates would pull the estimate to zero, and its biases with it)."""
        v = None if in_flight is None else in_flight.v_ned_m_s
        if v is not None and math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2) > HOVER_STILL_M_S:
            return 0.0
        return self.engage_cfg.rest_s

    def start_failed(self, now_s: float, ap: AutopilotState | None) -> list[Action]:
        """``at_start``: the inputs or the core's first setpoint too late: the event and the stop."""
        if self.engage_cfg.trigger is not EngageTrigger.AT_START:
            return []
        t0 = self._t0_s if self._t0_s is not None else now_s
        if self.core_yaw_rad is None and now_s - t0 > START_TIMEOUT_S:
            stale = self.inputs_fresh(now_s)[1]
            why = f"inputs never became healthy: {stale or 'no attitude from the autopilot'}"
        elif self.core_yaw_rad is not None and now_s > self.rest_until_s + FIRST_SETPOINT_TIMEOUT_S:
            ready, why = self.ready_to_engage(now_s, ap)
            if ready:
                return []
        else:
            return []
        self.state.exit_reason, self.state.failed = why, True
        return [LogEvent(EventKind.NOT_READY, why, Severity.ERROR), Stop(why, True)]

    def command_while_waiting(
        self, cmd: EngageCommand, now_s: float, ap: AutopilotState
    ) -> tuple[EngageRequest | None, list[Action]]:
        """Answer an engage command while not engaged; the request when it may engage."""
        p1, trigger = cmd.param1, self.engage_cfg.trigger
        if p1 == 0.0:
            return None, [Ack(cmd.handle, CommandResult.ACCEPTED)]  # nothing engaged: nothing to hand back
        if p1 != 1.0:
            return None, [
                Ack(cmd.handle, CommandResult.DENIED),
                LogEvent(
                    EventKind.COMMAND_REFUSED, f"param1 {p1}: 1 engages, 0 hands back", Severity.WARNING
                ),
            ]
        if trigger is not EngageTrigger.COMMAND:
            return None, [
                Ack(cmd.handle, CommandResult.DENIED),
                LogEvent(
                    EventKind.ENGAGE_REFUSED, f"the engage trigger is {trigger.value}", Severity.WARNING
                ),
            ]
        ok, why = self.ready_to_engage(now_s, ap)
        if not ok:
            return None, [
                Ack(cmd.handle, CommandResult.DENIED),
                LogEvent(EventKind.ENGAGE_REFUSED, why, Severity.WARNING),
            ]
        request = EngageRequest(f"GCS command from {cmd.source}", True, cmd.handle)
        return request, [Ack(cmd.handle, CommandResult.IN_PROGRESS)]

    def poll_trigger(self, now_s: float, ap: AutopilotState) -> tuple[EngageRequest | None, list[Action]]:
        """The trigger, checked once while not engaged (commands answered, edges tracked)."""
        trigger = self.engage_cfg.trigger
        request: EngageRequest | None = None
        actions: list[Action] = []
        if self.commands:
            request, actions = self.command_while_waiting(self.commands.popleft(), now_s, ap)
        if trigger is EngageTrigger.AT_START:
            ready = self.ready_to_engage(now_s, ap)[0]
            return (EngageRequest("at start", True) if ready else None), actions
        if trigger is EngageTrigger.MODE:
            if not ap.in_control_mode:
                self.trigger_seen_off = True
                return None, actions
            if not self.trigger_seen_off:
                return None, actions
            self.trigger_seen_off = False
            return EngageRequest(f"{ap.mode} selected by the pilot or a GCS", request_mode=False), actions
        if trigger is EngageTrigger.RC:
            up, reading = self.rc_switch(now_s)
            if not up:
                self.trigger_seen_off = True
                return None, actions
            if not self.trigger_seen_off:
                return None, actions
            self.trigger_seen_off = False
            return EngageRequest(reading, request_mode=True), actions
        return request, actions

    def announce_readiness(self, now_s: float, ap: AutopilotState) -> list[Action]:
        """One ``ready`` event when the companion can be engaged, again after each end."""
        if self.ready_announced or not self.ready_to_engage(now_s, ap)[0]:
            return []
        self.ready_announced = True
        e = self.engage_cfg
        how = {
            EngageTrigger.AT_START: "engaging",
            EngageTrigger.MODE: "select the autopilot's companion mode",
            EngageTrigger.RC: f"RC channel {e.rc_channel} above {e.rc_threshold_us} µs",
            EngageTrigger.COMMAND: f"command {ENGAGE_COMMAND} to component {self.component_id}",
        }[e.trigger]
        return [LogEvent(EventKind.READY, f"trigger {e.trigger.value}: {how}")]

    def prestream(self, now_s: float, ap: AutopilotState, prestream_needed: bool) -> list[Action]:
        """PX4 under ``mode``: a level hold at the current heading while ready, so OFFBOARD can be taken."""
        if self.engage_cfg.trigger is not EngageTrigger.MODE or not prestream_needed:
            return []
        q = self.state.last_attitude_q
        if q is None or self.thrust_model is None or not self.ready_to_engage(now_s, ap)[0]:
            return []
        return [SendSetpoint(self.level_setpoint(heading_rad(q)), SetpointSource.PRESTREAM)]

    def engage(self, request: EngageRequest, now_s: float, ap: AutopilotState) -> list[Action]:
        """Engage on ``request`` if healthy: the core at the heading now, then the ``Engage`` to attempt."""
        ok, why = self.ready_to_engage(now_s, ap)
        self._engaging = request
        if not ok:
            return self._refuse(why, ap)
        # every engagement starts a fresh law at the heading now: what it integrated while the
        # autopilot flew is no error of ours, and flown at once it tilts the vehicle wherever it
        # wound up; the setpoint it gave is dropped, the rebuilt core's first step gives the next
        yaw = self.forward_yaw()
        self.core_yaw_rad = yaw
        self.state.setpoint, self.state.setpoint_t_s = None, -math.inf
        self.hold = self.level_setpoint(yaw)
        # the first setpoint is the level hover the autopilot was flying
        return [RebuildCore(yaw), Engage(self.hold, request.request_mode)]

    def engage_result(self, error: str | None, now_s: float, ap: AutopilotState | None) -> list[Action]:
        """The outcome of the ``Engage`` (``error``: why the autopilot refused, None: engaged)."""
        request = self._engaging
        assert request is not None
        if error is not None:
            return self._refuse(error, ap)
        self._engaging = None
        self.state.engaged = True
        self.guard.reset()
        self.engaged_at_s = now_s
        actions: list[Action] = []
        if request.command is not None:
            actions.append(Ack(request.command, CommandResult.ACCEPTED))
        heading = math.degrees(self.commanded_yaw())
        actions.append(LogEvent(EventKind.ENGAGED, f"{request.source}; heading {heading:.1f}°"))
        return actions

    def _refuse(self, why: str, ap: AutopilotState | None) -> list[Action]:
        """Say no: event and ack; a companion mode selected for us goes back to the hold mode."""
        request = self._engaging
        assert request is not None
        self._engaging = None
        actions: list[Action] = [LogEvent(EventKind.ENGAGE_REFUSED, why, Severity.ERROR)]
        if request.command is not None:
            actions.append(Ack(request.command, CommandResult.FAILED))
        if self.engage_cfg.trigger is EngageTrigger.AT_START:
            self.state.exit_reason = f"engage refused: {why}"
            self.state.failed = True
        if not request.request_mode and ap is not None and ap.in_control_mode:
            return actions + self.hand_back(_AfterRelease.REFUSAL)
        return actions + self._after_refusal()

    def _after_refusal(self) -> list[Action]:
        if self.engage_cfg.trigger is EngageTrigger.AT_START:
            return [Stop(self.state.exit_reason, self.state.failed)]
        return []

    def release_when_link_returns(
        self, now_s: float, ap: AutopilotState | None, *, poll_after: bool = False
    ) -> list[Action]:
        """After a link loss: stay disengaged, and hand a companion mode still selected back."""
        if not self.release_after_link_loss or ap is None or not self.link_alive(now_s, ap)[0]:
            return []
        self.release_after_link_loss = False
        message = f"HEARTBEAT again ({ap.mode}); disengaged until the trigger engages again"
        actions: list[Action] = [LogEvent(EventKind.LINK_BACK, message)]
        if ap.in_control_mode:
            after = _AfterRelease.POLL if poll_after else _AfterRelease.NOTHING
            return actions + self.hand_back(after)
        return actions

    # ------------------------------------------------------------------ engaged
    def control_step(self, now_s: float, ap: AutopilotState) -> tuple[list[Action], Ending | None]:
        """One period while engaged: end on a mode change or the trigger, else fly the guard's choice.

        On an ending nothing is sent; the shell then calls ``disengage`` with it.
        """
        self.last_decision = None
        if self.link_alive(now_s, ap)[0] and not ap.engaged:
            said = ap.disengage_reason
            detail = f"the autopilot left control mode: {ap.mode}{'' if ap.armed else ', disarmed'}" + (
                f" ({said})" if said else ""
            )
            return [], Ending(Disengagement.MODE_TAKEN, detail)
        actions, off = self._trigger_off(now_s)
        if off:
            return actions, Ending(Disengagement.TRIGGER_OFF, off)
        decision = self.guard.decide(self.guard_inputs(now_s, ap))
        self.last_decision = decision
        if decision.event is not None:
            kind, message = decision.event
            severity = Severity.INFO if kind is GuardEvent.CLEARED else Severity.WARNING
            actions.append(LogEvent(EventKind(kind.value), message, severity))
        if decision.action is GuardAction.FLY:
            assert self.state.setpoint is not None
            actions.append(SendSetpoint(self.state.setpoint, SetpointSource.CORE))
            if self._core_flown is None:
                self._core_flown = True
            return actions, None
        self._core_flown = False  # the guard reacts: what is flown is not the core's
        assert self.hold is not None
        if decision.action is GuardAction.HAND_BACK:
            lost = self.guard.cause is GuardCause.LINK_LOSS
            return actions, Ending(
                Disengagement.LINK_LOSS if lost else Disengagement.GUARD, self.guard.reason
            )
        climb = decision.action is GuardAction.CLIMB
        assert self.thrust_model is not None
        sp = episode_setpoint(
            self.thrust_model,
            self.commanded_yaw(),
            decision.brake_v_ned_m_s,
            decision.held_for_s,
            self.guard_cfg.climb_rate_m_s if climb else 0.0,
            self.vertical_drag_1_s,
        )
        actions.append(SendSetpoint(sp, SetpointSource.CLIMB if climb else SetpointSource.HOLD))
        return actions, None

    def _trigger_off(self, now_s: float) -> tuple[list[Action], str]:
        """Why the trigger now asks to hand back ('' while it does not), checked while engaged."""
        actions: list[Action] = []
        while self.commands:
            cmd = self.commands.popleft()
            if cmd.param1 == 1.0:
                actions.append(Ack(cmd.handle, CommandResult.ACCEPTED))  # engaged already
            elif cmd.param1 == 0.0:
                actions.append(Ack(cmd.handle, CommandResult.IN_PROGRESS))
                self.disengage_command = cmd
                return actions, f"GCS command from {cmd.source}"
            else:
                actions.append(Ack(cmd.handle, CommandResult.DENIED))
        if self.engage_cfg.trigger is EngageTrigger.RC:
            up, reading = self.rc_switch(now_s)
            if not up:
                return actions, reading
        return actions, ""

    def disengage(self, ending: Ending, now_s: float, ap: AutopilotState | None) -> list[Action]:
        """Log the end, hand back where the trigger or the guard asked, and wait for the trigger again."""
        why, detail = ending
        self.state.engaged = False
        self._core_flown = False
        self.guard.reset()
        self.engaged_at_s = math.inf
        self.trigger_seen_off, self.ready_announced = False, False
        self._ending = ending
        actions: list[Action] = [
            LogEvent(EventKind.DISENGAGED, f"{why.value}: {detail}; setpoints stopped", Severity.WARNING)
        ]
        if why in (Disengagement.TRIGGER_OFF, Disengagement.GUARD):
            return actions + self.hand_back(_AfterRelease.DISENGAGE)
        if why is Disengagement.LINK_LOSS:
            self.release_after_link_loss = True
            actions.append(
                LogEvent(
                    EventKind.LINK_LOST,
                    "the autopilot's own failsafe takes over (PX4 offboard loss, ArduCopter GUID_TIMEOUT)",
                    Severity.ERROR,
                )
            )
        return actions + self._finish_disengage(False)

    def _finish_disengage(self, released: bool) -> list[Action]:
        ending = self._ending
        assert ending is not None
        self._ending = None
        actions: list[Action] = []
        if self.disengage_command is not None:
            result = CommandResult.ACCEPTED if released else CommandResult.FAILED
            actions.append(Ack(self.disengage_command.handle, result))
            self.disengage_command = None
        if self.engage_cfg.trigger is EngageTrigger.AT_START:
            self.state.exit_reason = f"{ending.why.value}: {ending.detail}"
            self.state.failed = ending.why is Disengagement.LINK_LOSS
            actions.append(Stop(self.state.exit_reason, self.state.failed))
        return actions

    # ------------------------------------------------------------------ hand-back
    def hand_back(self, after: _AfterRelease = _AfterRelease.NOTHING) -> list[Action]:
        """Release control: altitude hold, else land (``release_result`` says how each went)."""
        self._release_holds = list(HOLD_MODES)
        self._after_release = after
        return [Release(self._release_holds.pop(0))]

    def release_result(
        self, hold: HoldMode, error: str | None, now_s: float, ap: AutopilotState | None
    ) -> list[Action]:
        """The outcome of a ``Release`` (``error``: why the autopilot did not take ``hold``)."""
        if error is None:
            self.state.engaged = False
            actions: list[Action] = [LogEvent(EventKind.RELEASED, f"control handed back ({hold.value})")]
            return actions + self._released_then(True, now_s, ap)
        actions = [LogEvent(EventKind.RELEASE_REFUSED, error, Severity.WARNING)]
        if self._release_holds:
            return [*actions, Release(self._release_holds.pop(0))]
        actions.append(
            LogEvent(
                EventKind.RELEASE_FAILED,
                "the autopilot took neither hold nor land; its failsafe will act",
                Severity.ERROR,
            )
        )
        return actions + self._released_then(False, now_s, ap)

    def _released_then(self, released: bool, now_s: float, ap: AutopilotState | None) -> list[Action]:
        """What follows a release, by what it was for."""
        after, self._after_release = self._after_release, _AfterRelease.NOTHING
        if after is _AfterRelease.REFUSAL:
            return self._after_refusal()
        if after is _AfterRelease.DISENGAGE:
            # a stale IMU is often the first sign of a lost link: hand back properly when it returns
            self.release_after_link_loss = not released and not self.link_alive(now_s, ap)[0]
            return self._finish_disengage(released)
        if after is _AfterRelease.POLL and ap is not None:
            return self._poll(now_s, ap)
        return []
