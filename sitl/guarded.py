"""The companion as the daemon flies it, in lockstep: the product's pipeline behind the daemon's guard.

``GuardedController`` = ``PipelineController`` (the product's ``Pipeline`` on rendered frames, IMU
and barometer) + ``companion.control.guard.Guard`` with the daemon's defaults
(``companion.config.GuardSection``), fed what reached the companion (after the scenario's faults)
and tracking what the daemon tracks: the IMU's and the cameras' arrival ages, the autopilot's
HEARTBEAT (its age and mode, from the MAVLink frames that reached the companion), the core's
last setpoint and its age. Each update, as ``Daemon.control_step``: a HEARTBEAT showing that the
autopilot left its companion mode ends control at once (no setpoint sent); else the guard's
decision flies the core's setpoint, a hold or a climb (each braking first,
``companion.control.hold``) or hands back: after a link loss by stopping (the autopilot's own
failsafe acts; when the HEARTBEAT returns with the companion mode still selected, it asks for
the hold mode), otherwise by asking for the altitude hold mode (MAV_CMD_DO_SET_MODE, re-sent
until a HEARTBEAT shows it, for at most ``RELEASE_TIMEOUT_S``).

The autopilot's HEARTBEATs are taken as the product takes them: for ArduPilot through the
companion's own ``MavlinkLink`` (its real parse, system/component filter and signature checks;
``fly_guarded`` opens it on a loopback socket that carries nothing and feeds it the frames), for
PX4 — whose adapter reads them through MAVSDK — by a decoder that keeps the HEARTBEATs of the
autopilot's system and component (a stand-in: how MAVSDK treats a second sender is not modelled).
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.config import GuardSection, VehicleConfig
from companion.control.guard import (
    Guard,
    GuardAction,
    GuardCause,
    GuardInputs,
    core_refusal,
    stale_input,
)
from companion.control.hold import episode_setpoint, level_setpoint
from companion.control.setpoint import AttitudeSetpoint, ThrustModel
from companion.pipeline import GuardState, Telemetry, estimate_is_finite
from sitl.faults import SITL_SIGNING_KEY, SpoofHeartbeat
from sitl.lockstep import ControllerOutput, FlightResult, Observation, fly
from sitl.mavlink_autopilot import AUTOPILOT_COMPONENT_ID, AUTOPILOT_SYSTEM_ID
from sitl.perception import PRE_ROLL_S, PipelineController
from sitl.scenario import AutopilotFlavour, Scenario
from sitl.world import World

RELEASE_TIMEOUT_S = 3.0  # how long the hand-back's mode request is re-sent (the adapters' release timeout)
# the companion's belief of the vertical drag (its config's default) for the guard's climb
VERTICAL_DRAG_1_S = float(VehicleConfig.model_fields["vertical_drag_1_s"].default)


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


def in_control_mode(flavour: AutopilotFlavour, heartbeat: Any) -> bool:
    """Whether the HEARTBEAT shows the companion mode, armed (as the adapters decide it)."""
    if heartbeat is None or not heartbeat.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED:
        return False
    if flavour is AutopilotFlavour.PX4:
        from companion.io.px4 import Px4Mode

        return Px4Mode.from_custom_mode(int(heartbeat.custom_mode)) is Px4Mode.OFFBOARD
    from companion.io.ardupilot import CONTROL_MODES

    return int(heartbeat.custom_mode) in CONTROL_MODES


class GuardedController:
    """The product's pipeline and the daemon's guard, as a lockstep controller (see the module)."""

    def __init__(
        self,
        scenario: Scenario,
        world: World,
        thrust_model: ThrustModel,
        heartbeats: HeartbeatMonitor,
        guard: GuardSection | None = None,
    ) -> None:
        self.core = PipelineController(scenario, world, thrust_model)
        self.cfg = guard or GuardSection()
        self.guard = Guard(self.cfg)
        self.flavour = scenario.autopilot.flavour
        self.heartbeats = heartbeats
        yaw = scenario.yaw_rad
        self.hold = level_setpoint(thrust_model, yaw)
        self.thrust_model, self.yaw_rad = thrust_model, yaw
        self.v_ned_m_s: tuple[float, ...] | None = None
        self.last_imu_s = -math.inf
        self.last_frame_s = -math.inf
        self.setpoint: AttitudeSetpoint | None = None
        self.setpoint_t_s = -math.inf
        self.pseudo_distance_m = math.nan
        self.pipeline_reason = ""
        self.estimate_finite = True
        self.engaged = False  # engages (``at_start``) at the first update it may, as the daemon does
        self.engaged_at_s = math.inf
        self.release_until_s = -math.inf  # the hold mode is asked for until then
        self.release_when_link_returns = False
        self.ended: tuple[float, str, str] | None = None  # (t, why, detail)
        self.events: list[dict[str, Any]] = []
        self._core_state = GuardState.INITIALISING
        # (t, guard action, guard cause, core's guard state) per update in flight
        self.timeline: list[tuple[float, GuardAction | None, GuardCause | None, GuardState]] = []

    def link_alive(self, now_s: float) -> tuple[bool, str]:
        """Whether the autopilot's HEARTBEAT is fresher than ``guard.link_loss_s`` (``Daemon.link_alive``)."""
        last = self.heartbeats.last_heartbeat_s
        if last is None:
            return False, "no HEARTBEAT from the autopilot yet"
        age = now_s - last
        if age > self.cfg.link_loss_s:
            return False, f"no HEARTBEAT from the autopilot for {age:.2f} s"
        return True, ""

    def ready_to_engage(self, t_s: float) -> tuple[bool, str]:
        """Whether the daemon would engage now (``Daemon.ready_to_engage``), and if not, why."""
        alive, why = self.link_alive(t_s)
        if not alive:
            return False, why
        if not in_control_mode(self.flavour, self.heartbeats.last_heartbeat):
            return False, "the autopilot is not armed in its companion mode"
        stale = stale_input(t_s - self.last_imu_s, t_s - self.last_frame_s, self.cfg)
        if stale is not None:
            return False, stale[1]
        refusal = core_refusal(self.guard_inputs(t_s, True, ""), self.cfg)
        return (False, refusal) if refusal is not None else (True, "")

    def guard_inputs(self, t_s: float, link_alive: bool, link_reason: str) -> GuardInputs:
        """What the guard looks at now (``Daemon.guard_inputs``)."""
        return GuardInputs(
            now_s=t_s,
            link_alive=link_alive,
            link_reason=link_reason,
            imu_age_s=t_s - self.last_imu_s,
            frame_age_s=t_s - self.last_frame_s,
            estimate_finite=self.estimate_finite,
            pipeline_reason=self.pipeline_reason,
            pseudo_distance_m=self.pseudo_distance_m,
            setpoint=self.setpoint,
            setpoint_age_s=t_s - self.setpoint_t_s,
            engaged_for_s=t_s - self.engaged_at_s,
            v_ned_m_s=self.v_ned_m_s,
        )

    def _event(self, t_s: float, kind: str, message: str) -> None:
        self.events.append({"t_s": t_s, "event": kind, "detail": message})

    def _disengage(self, t_s: float, why: str, detail: str) -> None:
        self.engaged = False
        self.guard.reset()
        self.ended = (t_s, why, detail)
        self._event(t_s, "disengaged", f"{why}: {detail}; setpoints stopped")

    def _observe(self, obs: Observation) -> None:
        """What the daemon's input tasks and ``pipeline_step`` keep of one update's arrivals."""
        t = obs.t_s
        for frame in obs.mavlink:
            self.heartbeats.feed(frame, t)
        if obs.imu:
            self.last_imu_s = t
        if obs.frames:
            self.last_frame_s = t
        out = self.core.step(obs)
        tel = out.telemetry
        self.pseudo_distance_m = tel.pseudo_distance_m
        self.pipeline_reason = tel.reason
        ekf = self.core.pipeline.ekf
        self.estimate_finite = estimate_is_finite(tel, ekf is not None)
        self.v_ned_m_s = tuple(float(x) for x in tel.v_ned_m_s) if ekf is not None else None
        if out.setpoint is not None:
            self.setpoint, self.setpoint_t_s = out.setpoint, t
        self._core_state = tel.guard

    def update(self, obs: Observation) -> ControllerOutput:
        """One control period: the guard's choice, or nothing once control has ended."""
        self._observe(obs)
        t = obs.t_s
        if obs.at_rest:
            return ControllerOutput(self.hold, send=False)
        hb = self.heartbeats.last_heartbeat
        alive, why = self.link_alive(t)
        if self.ended is None and not self.engaged:
            ready, _ = self.ready_to_engage(t)
            if not ready:  # the hover it streams while waiting (PX4 needs setpoints before OFFBOARD)
                return ControllerOutput(self.hold)
            self.engaged, self.engaged_at_s = True, t
            self.guard.reset()
            self._event(t, "engaged", "at start")
        if not self.engaged:
            self.timeline.append((t, None, None, self._core_state))
            in_mode = alive and in_control_mode(self.flavour, hb)
            if self.release_when_link_returns and alive:
                self.release_when_link_returns = False
                if in_mode:
                    self._event(t, "link_back", "HEARTBEAT again; handing the companion mode back")
                    self.release_until_s = t + RELEASE_TIMEOUT_S
            return ControllerOutput(self.hold, send=False, release=in_mode and t < self.release_until_s)
        if alive and not in_control_mode(self.flavour, hb):
            self.timeline.append((t, None, None, self._core_state))
            self._disengage(
                t, "mode_taken", f"the autopilot left control mode (custom_mode {hb.custom_mode})"
            )
            return ControllerOutput(self.hold, send=False)
        decision = self.guard.decide(self.guard_inputs(t, alive, why))
        self.timeline.append((t, decision.action, decision.cause, self._core_state))
        if decision.event is not None:
            self._event(t, *decision.event)
        action = decision.action
        if action is GuardAction.HAND_BACK:
            if decision.cause is GuardCause.LINK_LOSS:
                self._disengage(t, "link_loss", decision.reason)
                self.release_when_link_returns = True
                return ControllerOutput(self.hold, send=False)
            self._disengage(t, "guard", decision.reason)
            self.release_until_s = t + RELEASE_TIMEOUT_S
            return ControllerOutput(self.hold, send=False, release=True)
        if action is GuardAction.FLY:
            assert self.setpoint is not None
            return ControllerOutput(self.setpoint, self.pseudo_distance_m)
        climb = action is GuardAction.CLIMB
        sp = episode_setpoint(
            self.thrust_model,
            self.yaw_rad,
            decision.brake_v_ned_m_s,
            decision.held_for_s,
            self.cfg.climb_rate_m_s if climb else 0.0,
            VERTICAL_DRAG_1_S,
        )
        return ControllerOutput(sp, self.pseudo_distance_m)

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


@dataclass(frozen=True)
class GuardedUpdate:
    """One update of a ``GuardedController`` as an observer sees it (``fly_guarded``'s ``on_update``)."""

    obs: Observation
    output: ControllerOutput
    action: GuardAction | None  # None: the guard did not decide (at rest, waiting to engage, ended)
    cause: GuardCause | None
    engaged: bool
    telemetry: Telemetry | None  # the core's, this update
    events: tuple[dict[str, Any], ...]  # the controller's events of this update


UpdateObserver = Callable[[GuardedUpdate], None]


class _Observed:
    """A ``GuardedController`` whose every update is also handed to ``on_update`` (a soak's recorder)."""

    def __init__(self, inner: GuardedController, on_update: UpdateObserver) -> None:
        self.inner = inner
        self.on_update = on_update

    def update(self, obs: Observation) -> ControllerOutput:
        """The inner update, then the observer."""
        c = self.inner
        n_timeline, n_events = len(c.timeline), len(c.events)
        out = c.update(obs)
        _, action, cause, _ = c.timeline[-1] if len(c.timeline) > n_timeline else (0.0, None, None, None)
        events = tuple(c.events[n_events:])
        self.on_update(GuardedUpdate(obs, out, action, cause, c.engaged, c.core.last_telemetry, events))
        return out

    def summary(self) -> dict[str, Any]:
        """The inner controller's."""
        return self.inner.summary()


def _guarded(
    heartbeats: HeartbeatMonitor, guard: GuardSection | None, on_update: UpdateObserver | None = None
) -> Callable[[Scenario, World, ThrustModel], GuardedController | _Observed]:
    def make(scenario: Scenario, world: World, thrust_model: ThrustModel) -> GuardedController | _Observed:
        controller = GuardedController(scenario, world, thrust_model, heartbeats, guard)
        return controller if on_update is None else _Observed(controller, on_update)

    return make


def _fly(
    scenario: Scenario,
    heartbeats: HeartbeatMonitor,
    guard: GuardSection | None,
    pre_roll_s: float,
    on_update: UpdateObserver | None = None,
) -> FlightResult:
    return fly(
        scenario,
        _guarded(heartbeats, guard, on_update),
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
    """``scenario`` flown by the guarded pipeline through the emulated autopilot, with its faults.

    ``on_update`` is called after every controller update (pre-roll included) with what it decided.
    """
    if scenario.autopilot.flavour is AutopilotFlavour.ARDUPILOT:
        return asyncio.run(_fly_on_link(scenario, guard, pre_roll_s, on_update))
    return _fly(scenario, DecodedHeartbeats(), guard, pre_roll_s, on_update)
