"""The companion in lockstep: the product's core behind the daemon's own ``Supervisor``.

``CompanionShell`` is the lockstep's shell around the companion, as ``companion.daemon.Daemon``
is the real-time one: ``PipelineController`` (the product's ``Pipeline`` on rendered frames, IMU,
barometer and the autopilot's attitude) feeds ``companion.supervisor.Supervisor`` built from the
companion's config sections (``EngageSection``: trigger ``at_start``, forward at the scenario's
heading; ``GuardSection``: its defaults unless given), with what reached the companion after the
scenario's faults: the IMU's and the cameras' arrival times, the core's outputs, and the
autopilot's state as an adapter reports it (``AutopilotState``, from the HEARTBEATs that reached
the companion). Each update the shell asks the supervisor what to do and carries it out on the
emulated autopilot: a setpoint is a SET_ATTITUDE_TARGET frame; a release is the altitude hold
mode request (MAV_CMD_DO_SET_MODE), re-sent every update while a live HEARTBEAT still shows the
companion mode, for at most the release's timeout.

The lockstep builds its core before the flight and rests it during the pre-roll (the supervisor
adopts it at the scenario's heading, at rest until ``t = 0``; rebuilt with a fresh law at each
engagement, as the daemon's), and its autopilot is engaged before
``t = 0`` (``sitl.lockstep.engage_autopilot``): the supervisor's ``Engage`` is carried out by
checking that the HEARTBEAT shows the companion mode, armed. ``at_start`` ends the run when
control ends: from then on the companion sends nothing (after a link loss it does not come back
to release the mode, as the daemon, which has exited, does not). Only the altitude hold mode is
asked for: a ``LAND`` request after a refused hold is reported refused.

The autopilot's HEARTBEATs are taken as the product takes them: for ArduPilot through the
companion's own ``MavlinkLink`` (its real parse, system/component filter and signature checks;
``fly_guarded`` opens it on a loopback socket that carries nothing and feeds it the frames), for
PX4 — whose adapter reads them through MAVSDK — by a decoder that keeps the HEARTBEATs of the
autopilot's system and component (a stand-in: how MAVSDK treats a second sender is not modelled).
"""

from __future__ import annotations

import asyncio
import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.assemble import reengaged_pipeline
from companion.config import EngageTrigger, GuardSection
from companion.control.guard import GuardAction, GuardCause
from companion.control.setpoint import AttitudeSetpoint, ThrustModel
from companion.io.autopilot import AutopilotState, HoldMode
from companion.io.mavlink import ArduPilotCodec, Px4Codec
from companion.pipeline import GuardState, Telemetry
from companion.supervisor import (
    Ack,
    Action,
    Disengagement,
    Engage,
    LogEvent,
    RebuildCore,
    Release,
    SendSetpoint,
    StartCore,
    Stop,
    Supervisor,
)
from sitl.faults import SITL_SIGNING_KEY, SpoofHeartbeat
from sitl.lockstep import ControllerOutput, FlightResult, Observation, fly
from sitl.mavlink_autopilot import AUTOPILOT_COMPONENT_ID, AUTOPILOT_SYSTEM_ID
from sitl.perception import PRE_ROLL_S, PipelineController
from sitl.scenario import AutopilotFlavour, Scenario, companion_config
from sitl.world import World

HEARTBEAT_LOSS_S = 3.0  # the adapters' ``connected``: a HEARTBEAT within this long


class HeartbeatMonitor(Protocol):
    """The companion's view of the autopilot's HEARTBEAT: the last one accepted, and when."""

    def feed(self, frame: bytes, t_s: float) -> None:
        """One frame from the link at ``t_s``."""
        ...

    @property
    def last_heartbeat(self) -> Any:
        """The last accepted HEARTBEAT (a pymavlink message) or None."""
        ...

    @property
    def last_heartbeat_s(self) -> float | None:
        """When it arrived."""
        ...


class DecodedHeartbeats:
    """HEARTBEATs of the autopilot's system and component, unsigned (the PX4 adapter's MAVSDK stand-in)."""

    def __init__(self) -> None:
        self._mav = mav2.MAVLink(None)
        self._mav.robust_parsing = True
        self._last: Any = None
        self._last_s: float | None = None

    def feed(self, frame: bytes, t_s: float) -> None:
        """Keep the frame if it is the autopilot's HEARTBEAT."""
        for msg in self._mav.parse_buffer(frame) or []:
            if msg.get_type() == "HEARTBEAT" and (msg.get_srcSystem(), msg.get_srcComponent()) == (
                AUTOPILOT_SYSTEM_ID,
                AUTOPILOT_COMPONENT_ID,
            ):
                self._last, self._last_s = msg, t_s

    @property
    def last_heartbeat(self) -> Any:
        """The last HEARTBEAT kept."""
        return self._last

    @property
    def last_heartbeat_s(self) -> float | None:
        """When it arrived."""
        return self._last_s


class LinkHeartbeats:
    """The companion's ``MavlinkLink`` (open, its reader idle) fed the frames, on the simulated clock."""

    def __init__(self, link: Any, clock: list[float]) -> None:
        self.link = link
        self._clock = clock

    def feed(self, frame: bytes, t_s: float) -> None:
        """The link's own parse, filters and signature check decide."""
        self._clock[0] = t_s
        self.link.feed(frame)

    @property
    def last_heartbeat(self) -> Any:
        """The link's last accepted HEARTBEAT."""
        return self.link.last_heartbeat

    @property
    def last_heartbeat_s(self) -> float | None:
        """When it arrived (simulated time)."""
        t: float | None = self.link.last_heartbeat_s
        return t


def _codec(flavour: AutopilotFlavour) -> type[Px4Codec] | type[ArduPilotCodec]:
    """The flavour's codec: how the adapters read a HEARTBEAT's mode."""
    return Px4Codec if flavour is AutopilotFlavour.PX4 else ArduPilotCodec


def in_control_mode(flavour: AutopilotFlavour, heartbeat: Any) -> bool:
    """Whether the HEARTBEAT shows the companion mode, armed (as the adapters decide it)."""
    if heartbeat is None or not heartbeat.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED:
        return False
    return _codec(flavour).in_control_mode(int(heartbeat.custom_mode))


def mode_name(flavour: AutopilotFlavour, heartbeat: Any) -> str:
    """The autopilot's own name of the mode a HEARTBEAT shows (as the adapters report it)."""
    return "UNKNOWN" if heartbeat is None else _codec(flavour).mode_name(int(heartbeat.custom_mode))


def lockstep_supervisor(
    scenario: Scenario, thrust_model: ThrustModel, guard: GuardSection | None = None
) -> Supervisor:
    """The daemon's supervisor built from what the scenario tells the companion (its guard replaced by
    ``guard`` when given), engaging ``at_start`` with forward fixed at the scenario's heading: the
    lockstep flies from its start, at that heading."""
    told = companion_config(scenario)
    engage = told.engage.model_copy(
        update={"trigger": EngageTrigger.AT_START, "forward": math.degrees(scenario.yaw_rad)}
    )
    told = told.model_copy(update={"engage": engage, "guard": guard or told.guard})
    return Supervisor.for_config(told, thrust_model)


@dataclass
class _PendingRelease:
    """A release under way: the mode request re-sent until a HEARTBEAT shows it, or the timeout."""

    hold: HoldMode
    until_s: float


@dataclass(frozen=True)
class GuardedUpdate:
    """One update of a ``CompanionShell`` as an observer sees it (``fly_guarded``'s ``on_update``)."""

    obs: Observation
    output: ControllerOutput
    action: GuardAction | None  # None: the guard did not decide (at rest, waiting to engage, ended)
    cause: GuardCause | None
    engaged: bool
    telemetry: Telemetry | None  # the core's, this update
    events: tuple[dict[str, Any], ...]  # the shell's events of this update


UpdateObserver = Callable[[GuardedUpdate], None]


class CompanionShell:
    """The product's core and the daemon's supervisor, as a lockstep controller (see the module)."""

    def __init__(
        self,
        scenario: Scenario,
        world: World,
        thrust_model: ThrustModel,
        heartbeats: HeartbeatMonitor,
        guard: GuardSection | None = None,
        on_update: UpdateObserver | None = None,
    ) -> None:
        self.core = PipelineController(scenario, world, thrust_model)
        self.told = companion_config(scenario)
        self._last_obs: Observation | None = None
        self.on_update = on_update
        self.supervisor = lockstep_supervisor(scenario, thrust_model, guard)
        # the core was built at the scenario's heading and rests in the pre-roll, until t = 0
        self.supervisor.adopt_core(self.core.pipeline.config.yaw_rad, 0.0)
        assert self.supervisor.hold is not None
        self.hold: AttitudeSetpoint = self.supervisor.hold
        self.flavour = scenario.autopilot.flavour
        self.heartbeats = heartbeats
        self.taken = False  # the autopilot obeys the companion (the adapter's own engaged flag)
        self.stopped = False  # the supervisor stopped the run: the companion sends nothing more
        self.releasing: _PendingRelease | None = None
        self.ended: tuple[float, str, str] | None = None  # (t, why, detail)
        self.events: list[dict[str, Any]] = []
        self._core_state = GuardState.INITIALISING
        self._send: AttitudeSetpoint | None = None  # this update's setpoint
        self._release = False  # this update's mode request
        # (t, guard action, guard cause, core's guard state) per update in flight
        self.timeline: list[tuple[float, GuardAction | None, GuardCause | None, GuardState]] = []

    @property
    def engaged(self) -> bool:
        """Whether the companion is in control."""
        return self.supervisor.state.engaged

    def autopilot_state(self, t_s: float) -> AutopilotState:
        """What an adapter would report now, from the last HEARTBEAT that reached the companion."""
        hb = self.heartbeats.last_heartbeat
        last = self.heartbeats.last_heartbeat_s
        connected = last is not None and t_s - last < HEARTBEAT_LOSS_S
        armed = hb is not None and bool(hb.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED)
        in_mode = in_control_mode(self.flavour, hb)
        return AutopilotState(
            t_s, connected, armed, mode_name(self.flavour, hb), self.taken and in_mode, last, in_mode
        )

    def _observe(self, obs: Observation) -> None:
        """What the daemon's input tasks and ``pipeline_step`` feed the supervisor of one update."""
        t, sup = obs.t_s, self.supervisor
        self._last_obs = obs
        for frame in obs.mavlink:
            self.heartbeats.feed(frame, t)
        if obs.imu:
            sup.imu_arrived(t)
        if obs.frames:
            sup.frame_arrived(t)
        for _, q in obs.attitude:
            sup.attitude_arrived(q)
        out = self.core.step(obs, setpoint_flown=sup.core_setpoints_flown())
        sup.core_stepped(t, out.telemetry, out.setpoint, self.core.pipeline.ekf is not None)
        self._core_state = out.telemetry.guard
        self.events += self.core.events
        self.core.events.clear()

    def _carry_out(self, actions: Sequence[Action], t_s: float) -> None:
        """Do what the supervisor says, in order; an engagement's outcome is fed back at once, a
        release's once a HEARTBEAT shows it (``_progress_release``)."""
        todo = deque(actions)
        sup = self.supervisor
        while todo:
            action = todo.popleft()
            more: list[Action] = []
            if isinstance(action, SendSetpoint):
                self._send = action.setpoint
            elif isinstance(action, LogEvent):
                self.events.append({"t_s": t_s, "event": action.kind.value, "detail": action.message})
            elif isinstance(action, Ack):
                pass  # no GCS in the lockstep
            elif isinstance(action, RebuildCore):
                self._rebuild_core(action, t_s)
            elif isinstance(action, StartCore):
                # the core is adopted at the forward heading before the flight: never started here
                raise RuntimeError(f"the lockstep's core cannot be started: {action}")
            elif isinstance(action, Engage):
                hb = self.heartbeats.last_heartbeat
                error = None
                if in_control_mode(self.flavour, hb):
                    self.taken = True
                else:
                    mode = mode_name(self.flavour, hb)
                    error = f"cannot engage: the autopilot is in {mode}, not armed in its companion mode"
                more = sup.engage_result(error, t_s, self.autopilot_state(t_s))
            elif isinstance(action, Release):
                assert not todo, "a release ends the supervisor's batch"
                if action.hold is not HoldMode.ALTITUDE_HOLD:
                    error = f"the lockstep's uplink asks for the altitude hold only, not {action.hold.value}"
                    more = sup.release_result(action.hold, error, t_s, self.autopilot_state(t_s))
                else:
                    self.releasing = _PendingRelease(action.hold, t_s + action.timeout_s)
                    self._release = True
            elif isinstance(action, Stop):
                self.stopped = True
            todo.extendleft(reversed(more))

    def _rebuild_core(self, action: RebuildCore, t_s: float) -> None:
        """The daemon's rebuild at engagement: a fresh law, stepped at once on nothing new."""
        core, obs = self.core, self._last_obs
        assert obs is not None
        core.pipeline = reengaged_pipeline(self.told, core.thrust_model, action.yaw_rad, core.pipeline)
        core.config = core.pipeline.config
        out = core.step(
            replace(obs, frames=(), imu=(), baro=(), mavlink=(), attitude=()), setpoint_flown=False
        )
        self.supervisor.core_stepped(t_s, out.telemetry, out.setpoint, core.pipeline.ekf is not None)

    def _progress_release(self, t_s: float, ap: AutopilotState) -> None:
        """Re-send the mode request while a live HEARTBEAT shows the companion mode; report the outcome."""
        pending = self.releasing
        assert pending is not None
        alive = self.supervisor.link_alive(t_s, ap)[0]
        if alive and not ap.in_control_mode:
            self.releasing = None
            self.taken = False
            self._carry_out(self.supervisor.release_result(pending.hold, None, t_s, ap), t_s)
        elif t_s < pending.until_s:
            self._release = alive
        else:
            self.releasing = None
            error = f"no HEARTBEAT showed {pending.hold.value} within the release timeout"
            self._carry_out(self.supervisor.release_result(pending.hold, error, t_s, ap), t_s)

    def update(self, obs: Observation) -> ControllerOutput:
        """One control period (``_update``), then ``on_update`` told what it decided."""
        if self.on_update is None:
            return self._update(obs)
        n_timeline, n_events = len(self.timeline), len(self.events)
        out = self._update(obs)
        decided = len(self.timeline) > n_timeline
        _, action, cause, _ = self.timeline[-1] if decided else (0.0, None, None, None)
        events = tuple(self.events[n_events:])
        self.on_update(GuardedUpdate(obs, out, action, cause, self.engaged, self.core.last_telemetry, events))
        return out

    def _update(self, obs: Observation) -> ControllerOutput:
        """The supervisor's choice carried out, or nothing once the run has stopped."""
        self._observe(obs)
        if obs.at_rest:
            return ControllerOutput(self.hold, send=False)
        t, sup = obs.t_s, self.supervisor
        self._send, self._release = None, False
        ap = self.autopilot_state(t)
        if self.stopped or self.releasing is not None:
            self.timeline.append((t, None, None, self._core_state))
            if not self.stopped:
                self._progress_release(t, ap)
            return self._output()
        if not sup.state.engaged:
            self._carry_out(sup.waiting_step(t, ap, self.flavour is AutopilotFlavour.PX4), t)
            if not sup.state.engaged:
                if self.ended is not None or self.stopped:
                    self.timeline.append((t, None, None, self._core_state))
                return self._output()
            ap = self.autopilot_state(t)
        actions, ending = sup.control_step(t, ap)
        decision = sup.last_decision
        action = None if decision is None else decision.action
        cause = None if decision is None else decision.cause
        self.timeline.append((t, action, cause, self._core_state))
        self._carry_out(actions, t)
        if ending is not None:
            self.ended = (t, ending.why.value, ending.detail)
            if ending.why is Disengagement.MODE_TAKEN:
                self.taken = False  # the adapters drop their engaged flag on the HEARTBEAT that shows it
            self._carry_out(sup.disengage(ending, t, self.autopilot_state(t)), t)
        return self._output()

    def _output(self) -> ControllerOutput:
        if self._send is None:
            return ControllerOutput(self.hold, send=False, release=self._release)
        return ControllerOutput(self._send, self.supervisor.state.pseudo_distance_m, release=self._release)

    def summary(self) -> dict[str, Any]:
        """The guard's timeline in short, how control ended, and the events."""
        acted = [
            (t, a.value, c.value if c else None)
            for t, a, c, _ in self.timeline
            if a not in (None, GuardAction.FLY)
        ]
        return {
            "ended": None
            if self.ended is None
            else {"t_s": self.ended[0], "why": self.ended[1], "detail": self.ended[2]},
            "guard_updates": len(acted),
            "timeline": [
                (t, a.value if a else "stopped", c.value if c else None, s.value)
                for t, a, c, s in self.timeline
            ],
            "events": self.events,
        }


def _fly(
    scenario: Scenario,
    heartbeats: HeartbeatMonitor,
    guard: GuardSection | None,
    pre_roll_s: float,
    on_update: UpdateObserver | None = None,
) -> FlightResult:
    return fly(
        scenario,
        lambda s, w, tm: CompanionShell(s, w, tm, heartbeats, guard, on_update),
        measurement="rendered",
        controller_name="guarded_pipeline",
        render=True,
        sensors=True,
        pre_roll_s=pre_roll_s,
        autopilot=True,
    )


async def _fly_on_link(
    scenario: Scenario, guard: GuardSection | None, pre_roll_s: float, on_update: UpdateObserver | None
) -> FlightResult:
    from companion.io.mavlink_link import MavlinkLink

    signing = any(isinstance(f, SpoofHeartbeat) and f.signing for f in scenario.faults)
    clock = [0.0]
    async with MavlinkLink(
        "udpin://127.0.0.1:0",
        streams=(),
        signing_key=SITL_SIGNING_KEY if signing else None,
        clock=lambda: clock[0],
    ) as link:
        # the flight runs without yielding: the link's own tasks stay idle, only ``feed`` is used
        return _fly(scenario, LinkHeartbeats(link, clock), guard, pre_roll_s, on_update)


def fly_guarded(
    scenario: Scenario,
    guard: GuardSection | None = None,
    pre_roll_s: float = PRE_ROLL_S,
    on_update: UpdateObserver | None = None,
) -> FlightResult:
    """``scenario`` flown by the product's core and supervisor through the emulated autopilot, faults and all.

    ``on_update`` is called after every shell update (pre-roll included) with what it decided.
    """
    if scenario.autopilot.flavour is AutopilotFlavour.ARDUPILOT:
        return asyncio.run(_fly_on_link(scenario, guard, pre_roll_s, on_update))
    return _fly(scenario, DecodedHeartbeats(), guard, pre_roll_s, on_update)
