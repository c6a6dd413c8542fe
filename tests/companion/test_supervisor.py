"""The supervisor alone: events and a fake clock in, actions out (no event loop, no adapter, no link).

The daemon's tests drive the same object through ``Daemon``; these check its rules directly:
engagement refused while unhealthy (with the reason), each trigger engaging on its edge only, the
hand-back on the guard and on the trigger going off, a link loss that stops the setpoints and
releases when the link returns, a mode taken that ends control at once, and, over random input
histories, no setpoint ever sent from stale or non-finite data.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config import EngageSection, GuardReaction, GuardSection, load_config
from companion.control.guard import setpoint_is_finite
from companion.control.setpoint import AttitudeSetpoint, thrust_vector_to_setpoint
from companion.geometry import euler_to_quat
from companion.io.autopilot import AutopilotState, HoldMode
from companion.pipeline import GuardState, Telemetry
from companion.supervisor import (
    ENGAGE_COMMAND,
    RC_NOT_RECEIVED,
    Ack,
    Action,
    CommandResult,
    Disengagement,
    Engage,
    EngageCommand,
    EventKind,
    LogEvent,
    RebuildCore,
    Release,
    SendSetpoint,
    SetpointSource,
    StartCore,
    Stop,
    Supervisor,
)

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "sitl-ardupilot.yaml"
CFG = load_config(CONFIG)
THRUST = CFG.thrust_model(autopilot_tilt_compensation=True)
NAN_SETPOINT = AttitudeSetpoint(np.array([math.nan, 0.0, 0.0, 0.0]), 0.4, False, False)


def telemetry(t_s: float, pseudo_distance_m: float = 1.5, reason: str = "") -> Telemetry:
    """The core's telemetry of a step, as far as the supervisor reads it (at rest: no brake first)."""
    return Telemetry(
        t_s, GuardState.OK, reason, (), None, pseudo_distance_m, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.5
    )


class Rig:
    """A supervisor, a fake clock and a fake autopilot state (ArduCopter: GUIDED_NOGPS / ALT_HOLD)."""

    def __init__(self, trigger: str = "at_start", guard: GuardSection | None = None, **engage: Any) -> None:
        self.t = 100.0
        section = EngageSection.model_validate({"trigger": trigger, **engage})
        self.sup = Supervisor(
            section,
            guard or GuardSection(),
            vertical_drag_1_s=CFG.vehicle.vertical_drag_1_s,
            component_id=191,
            thrust_model=THRUST,
        )
        self.mode, self.armed, self.obeys = "ALT_HOLD", True, False
        self.heartbeat_s: float | None = self.t
        self.core_sp = thrust_vector_to_setpoint([5.0, 0.0, 29.0], 0.0, THRUST)
        self.yaw_deg = 0.0

    def ap(self) -> AutopilotState:
        hb = self.heartbeat_s
        connected = hb is not None and self.t - hb < 3.0
        in_mode = connected and self.mode == "GUIDED_NOGPS"
        return AutopilotState(self.t, connected, self.armed, self.mode, self.obeys and in_mode, hb, in_mode)

    def fresh(self, setpoint: AttitudeSetpoint | None = None, pseudo_distance_m: float = 1.5) -> None:
        """Fresh IMU, camera, attitude, HEARTBEAT and a step of the core with a setpoint."""
        s, t = self.sup, self.t
        s.imu_arrived(t)
        s.frame_arrived(t)
        s.attitude_arrived(euler_to_quat(0.0, 0.0, math.radians(self.yaw_deg)))
        s.core_stepped(t, telemetry(t, pseudo_distance_m), setpoint or self.core_sp, True)
        self.heartbeat_s = t

    def tick(self, dt: float = 0.02) -> None:
        self.t += dt

    def wait(self) -> list[Action]:
        """One waiting step; engagement attempts the autopilot accepts."""
        return self.settle(self.sup.waiting_step(self.t, self.ap(), False))

    def settle(self, actions: list[Action]) -> list[Action]:
        """Carry out engagements and releases as an autopilot that takes them would; all actions."""
        out: list[Action] = []
        todo = list(actions)
        while todo:
            a = todo.pop(0)
            out.append(a)
            if isinstance(a, Engage):
                if a.request_mode:
                    self.mode = "GUIDED_NOGPS"
                self.obeys = True
                todo = self.sup.engage_result(None, self.t, self.ap()) + todo
            elif isinstance(a, RebuildCore):
                # the shell rebuilds the core and steps it at once (the daemon's ``rebuild_core``)
                self.sup.core_stepped(self.t, telemetry(self.t), self.core_sp, True)
            elif isinstance(a, Release):
                self.mode, self.obeys = "ALT_HOLD", False
                todo = self.sup.release_result(a.hold, None, self.t, self.ap()) + todo
        return out

    def step(self) -> tuple[list[Action], Any]:
        actions, ending = self.sup.control_step(self.t, self.ap())
        return self.settle(actions), ending


def kinds(actions: list[Action]) -> list[EventKind]:
    return [a.kind for a in actions if isinstance(a, LogEvent)]


def sent(actions: list[Action]) -> list[SendSetpoint]:
    return [a for a in actions if isinstance(a, SendSetpoint)]


def engaged_rig(trigger: str = "at_start", guard: GuardSection | None = None, **engage: Any) -> Rig:
    """A rig whose supervisor flies the core's setpoints (engaged by the trigger)."""
    rig = Rig(trigger, guard, **engage)
    rig.fresh()
    rig.wait()  # the core starts
    if trigger == "mode":
        rig.mode = "GUIDED_NOGPS"
    elif trigger == "rc":
        rig.sup.rc_received(1000, rig.t)
        rig.wait()
        rig.sup.rc_received(1900, rig.t)
    elif trigger == "command":
        rig.sup.command_received(EngageCommand(1.0, "255/190", "cmd"))
    rig.wait()
    assert rig.sup.state.engaged
    rig.tick()
    rig.fresh()
    actions, ending = rig.step()
    assert ending is None and sent(actions)[0].source is SetpointSource.CORE
    return rig


# --------------------------------------------------------------------------- engagement


def test_that_the_core_starts_once_the_inputs_are_fresh_at_the_forward_heading_and_rests() -> None:
    rig = Rig(rest_s=2.0)
    assert rig.wait() == []  # nothing fresh: no core
    rig.yaw_deg = 30.0
    rig.fresh()
    (start,) = [a for a in rig.wait() if isinstance(a, StartCore)]
    assert math.degrees(start.yaw_rad) == pytest.approx(30.0) and start.rest_until_s == rig.t + 2.0
    rig.tick(1.0)
    rig.fresh()
    assert rig.sup.ready_to_engage(rig.t, rig.ap()) == (False, "the estimator rests for 1.0 s more")
    rig.tick(1.0)
    rig.fresh()
    assert rig.sup.ready_to_engage(rig.t, rig.ap()) == (True, "")


def start_of(rig: Rig) -> StartCore:
    (start,) = [a for a in rig.wait() if isinstance(a, StartCore)]
    return start


def test_that_a_core_started_in_the_air_starts_from_the_autopilot_and_rests_not_while_it_moves() -> None:
    rig = Rig(rest_s=2.0)  # armed, ALT_HOLD, not said landed: in the air
    rig.yaw_deg = 30.0
    rig.sup.velocity_arrived((0.44, 0.0, -0.01), rig.t)
    rig.fresh()
    start = start_of(rig)
    assert start.in_flight is not None and start.in_flight.v_ned_m_s == (0.44, 0.0, -0.01)
    np.testing.assert_allclose(start.in_flight.q_body_to_ned, euler_to_quat(0.0, 0.0, math.radians(30.0)))
    # moving, there is no rest: its zero-velocity updates would pull the estimate to zero
    assert start.rest_until_s == rig.t and rig.sup.ready_to_engage(rig.t, rig.ap()) == (True, "")


@pytest.mark.parametrize(
    ("situation", "in_flight", "v"),
    [
        ("disarmed", False, None),
        ("said landed", False, None),
        ("hovering still", True, (0.05, 0.0, 0.0)),
        ("velocity stale", True, None),
        ("no velocity", True, None),
    ],
)
def test_that_on_the_ground_or_still_the_core_rests_as_configured(
    situation: str, in_flight: bool, v: tuple[float, float, float] | None
) -> None:
    rig = Rig(rest_s=2.0)
    if situation == "disarmed":
        rig.armed = False
    elif situation == "said landed":
        rig.sup.landed_state_arrived(True)
    elif situation == "hovering still":
        rig.sup.velocity_arrived((0.05, 0.0, 0.0), rig.t)
    elif situation == "velocity stale":
        rig.sup.velocity_arrived((0.44, 0.0, 0.0), rig.t - 0.6)
    rig.fresh()
    start = start_of(rig)
    assert (start.in_flight is not None) is in_flight and start.rest_until_s == rig.t + 2.0
    assert start.in_flight is None or start.in_flight.v_ned_m_s == v


def test_that_a_non_finite_autopilot_velocity_is_dropped() -> None:
    rig = Rig()
    rig.sup.velocity_arrived((math.nan, 0.0, 0.0), rig.t)
    assert rig.sup.autopilot_velocity(rig.t) is None


@pytest.mark.parametrize(
    ("spoil", "words"),
    [
        (lambda r: setattr(r, "heartbeat_s", r.t - 2.5), "no HEARTBEAT from the autopilot for 2.50 s"),
        (lambda r: setattr(r, "armed", False), "not armed"),
        (lambda r: r.sup.imu_arrived(r.t - 0.2), "IMU stale (0.20 s)"),
        (lambda r: r.sup.frame_arrived(r.t - 0.5), "camera stale (0.50 s)"),
        (lambda r: r.sup.core_stepped(r.t, telemetry(r.t, 0.1), r.core_sp, True), "below the floor"),
        (lambda r: r.sup.core_stepped(r.t, telemetry(r.t), NAN_SETPOINT, True), "non-finite"),
    ],
)
def test_that_engaging_is_refused_while_unhealthy_with_the_reason(spoil: Any, words: str) -> None:
    rig = Rig("command")
    rig.fresh()
    rig.wait()
    spoil(rig)
    rig.sup.command_received(EngageCommand(1.0, "255/190", "cmd"))
    actions = rig.wait()
    assert not rig.sup.state.engaged and not any(isinstance(a, Engage) for a in actions)
    assert Ack("cmd", CommandResult.DENIED) in actions
    (refusal,) = [a for a in actions if isinstance(a, LogEvent) and a.kind is EventKind.ENGAGE_REFUSED]
    assert words in refusal.message


def test_that_at_start_engages_at_once_when_healthy_and_stops_when_the_autopilot_refuses() -> None:
    rig = Rig()
    rig.fresh()
    actions = rig.sup.waiting_step(rig.t, rig.ap(), False)
    assert isinstance(actions[0], StartCore) and isinstance(actions[-1], Engage) and actions[-1].request_mode
    refused = rig.sup.engage_result("GUID_OPTIONS is 0", rig.t, rig.ap())
    assert kinds(refused) == [EventKind.ENGAGE_REFUSED]
    assert refused[-1] == Stop("engage refused: GUID_OPTIONS is 0", True) and rig.sup.state.failed


@pytest.mark.parametrize("trigger", ["mode", "rc"])
def test_that_mode_and_rc_engage_on_an_edge_only(trigger: str) -> None:
    rig = Rig(trigger, rc_channel=7)

    def switch(on: bool) -> None:
        if trigger == "mode":
            rig.mode = "GUIDED_NOGPS" if on else "ALT_HOLD"
        else:
            rig.sup.rc_received(1900 if on else 1000, rig.t)

    rig.fresh()
    switch(True)  # already on at the start: not an edge
    for _ in range(3):
        rig.tick()
        rig.fresh()
        assert not any(isinstance(a, Engage) for a in rig.wait())
    switch(False)
    rig.tick()
    rig.fresh()
    assert not any(isinstance(a, Engage) for a in rig.wait())
    switch(True)
    rig.tick()
    rig.fresh()
    (engage,) = [a for a in rig.wait() if isinstance(a, Engage)]
    assert engage.request_mode is (trigger == "rc")  # under mode the pilot already switched
    assert rig.sup.state.engaged


def test_that_rc_channel_not_received_or_silent_counts_as_down() -> None:
    rig = Rig("rc", rc_channel=7)
    rig.sup.rc_received(RC_NOT_RECEIVED[1], rig.t)
    assert rig.sup.rc_switch(rig.t) == (False, "RC channel 7 not received")
    rig.sup.rc_received(1900, rig.t)
    assert rig.sup.rc_switch(rig.t)[0]
    assert rig.sup.rc_switch(rig.t + 1.5) == (False, "no RC_CHANNELS for 1.5 s")


def test_that_the_command_engages_in_progress_then_accepted_and_says_ready_once() -> None:
    rig = Rig("command")
    rig.fresh()
    actions = rig.wait()
    assert kinds(actions) == [EventKind.READY]
    assert f"command {ENGAGE_COMMAND} to component 191" in actions[-1].message  # type: ignore[union-attr]
    rig.tick()
    rig.fresh()
    assert kinds(rig.wait()) == []  # said once
    rig.sup.command_received(EngageCommand(1.0, "255/190", "cmd"))
    rig.tick()
    rig.fresh()
    actions = rig.wait()
    acks = [a.result for a in actions if isinstance(a, Ack)]
    assert acks == [CommandResult.IN_PROGRESS, CommandResult.ACCEPTED] and rig.sup.state.engaged
    assert kinds(actions) == [EventKind.ENGAGED]


def test_that_the_core_is_rebuilt_at_every_engagement_at_its_heading_the_first_setpoint_level() -> None:
    rig = Rig("command")
    rig.fresh()
    rig.wait()
    for yaw_deg in (1.0, 40.0):  # a heading that barely moved is rebuilt too: the law starts afresh
        rig.yaw_deg = yaw_deg
        rig.fresh()
        rig.sup.command_received(EngageCommand(1.0, "255/190", f"at {yaw_deg}"))
        actions = rig.wait()
        (rebuild,) = [a for a in actions if isinstance(a, RebuildCore)]
        (engage,) = [a for a in actions if isinstance(a, Engage)]
        assert math.degrees(rebuild.yaw_rad) == pytest.approx(yaw_deg)
        assert actions.index(rebuild) < actions.index(engage) and rig.sup.state.engaged
        level = rig.sup.level_setpoint(rebuild.yaw_rad)  # the level hover first
        assert np.array_equal(engage.first.q_body_to_ned, level.q_body_to_ned)
        assert engage.first.thrust_norm == level.thrust_norm
        ending = rig.sup.control_step(rig.t, replace(rig.ap(), engaged=False))[1]
        assert ending is not None
        rig.settle(rig.sup.disengage(ending, rig.t, rig.ap()))


# --------------------------------------------------------------------------- while engaged


def test_that_a_mode_taken_ends_control_at_once_with_nothing_sent() -> None:
    rig = engaged_rig("mode")
    rig.tick()
    rig.fresh()
    rig.mode = "LOITER"
    actions, ending = rig.step()
    assert sent(actions) == [] and ending is not None and ending.why is Disengagement.MODE_TAKEN
    assert "LOITER" in ending.detail
    after = rig.settle(rig.sup.disengage(ending, rig.t, rig.ap()))
    assert not any(isinstance(a, Release) for a in after)  # the pilot has it: not fought
    assert kinds(after) == [EventKind.DISENGAGED]


def test_that_the_guard_hands_back_into_altitude_hold_then_land() -> None:
    rig = engaged_rig(guard=GuardSection(stale_input=GuardReaction.HAND_BACK))
    rig.tick()
    rig.fresh()
    rig.sup.imu_arrived(rig.t - 0.2)
    actions, ending = rig.step()
    assert sent(actions) == [] and ending is not None and ending.why is Disengagement.GUARD
    after = rig.sup.disengage(ending, rig.t, rig.ap())
    assert after[-1] == Release(HoldMode.ALTITUDE_HOLD)
    after = rig.sup.release_result(HoldMode.ALTITUDE_HOLD, "refused", rig.t, rig.ap())
    assert kinds(after) == [EventKind.RELEASE_REFUSED] and after[-1] == Release(HoldMode.LAND)
    after = rig.sup.release_result(HoldMode.LAND, None, rig.t, rig.ap())
    assert kinds(after) == [EventKind.RELEASED] and after[-1] == Stop(f"guard: {ending.detail}", False)


def test_that_the_trigger_going_off_hands_back_and_acks_the_disengage_command() -> None:
    rig = engaged_rig("command")
    rig.sup.command_received(EngageCommand(1.0, "255/190", "again"))
    rig.sup.command_received(EngageCommand(0.0, "255/190", "off"))
    rig.tick()
    rig.fresh()
    actions, ending = rig.sup.control_step(rig.t, rig.ap())
    assert actions == [Ack("again", CommandResult.ACCEPTED), Ack("off", CommandResult.IN_PROGRESS)]
    assert ending is not None and ending.why is Disengagement.TRIGGER_OFF
    after = rig.settle(rig.sup.disengage(ending, rig.t, rig.ap()))
    assert [a for a in after if isinstance(a, Release)] == [Release(HoldMode.ALTITUDE_HOLD)]
    assert after[-1] == Ack("off", CommandResult.ACCEPTED) and not rig.sup.state.engaged


def test_that_the_rc_switch_lowered_hands_back() -> None:
    rig = engaged_rig("rc", rc_channel=7)
    rig.tick()
    rig.fresh()
    rig.sup.rc_received(1100, rig.t)
    _, ending = rig.step()
    assert ending is not None and ending.why is Disengagement.TRIGGER_OFF and "1100 µs" in ending.detail


def test_that_a_link_loss_stops_the_setpoints_and_releases_when_the_link_returns() -> None:
    rig = engaged_rig("mode")
    rig.tick(3.0)  # silence: no HEARTBEAT, no inputs
    actions, ending = rig.step()
    assert sent(actions) == [] and ending is not None and ending.why is Disengagement.LINK_LOSS
    after = rig.settle(rig.sup.disengage(ending, rig.t, rig.ap()))
    assert kinds(after) == [EventKind.DISENGAGED, EventKind.LINK_LOST]
    assert not any(isinstance(a, Release) for a in after)  # no request over a dead link
    rig.tick(0.5)
    assert rig.wait() == []  # still silent: nothing to do
    rig.tick(0.5)
    rig.fresh()  # back, the autopilot still in GUIDED_NOGPS
    back = rig.wait()
    assert kinds(back)[:2] == [EventKind.LINK_BACK, EventKind.RELEASED]
    assert [a for a in back if isinstance(a, Release)] == [Release(HoldMode.ALTITUDE_HOLD)]
    assert not rig.sup.state.engaged and not any(isinstance(a, Engage | SendSetpoint) for a in back)


def test_that_at_start_stops_failed_after_a_link_loss() -> None:
    rig = engaged_rig()
    rig.tick(3.0)
    _, ending = rig.step()
    assert ending is not None
    after = rig.sup.disengage(ending, rig.t, rig.ap())
    assert (
        isinstance(after[-1], Stop) and after[-1].failed and rig.sup.state.exit_reason.startswith("link_loss")
    )


# --------------------------------------------------------------------------- never from bad data

EPISODE = st.fixed_dictionaries(
    {
        "dt": st.sampled_from([0.005, 0.02, 0.04, 0.15, 0.5]),
        "imu": st.booleans(),
        "frame": st.booleans(),
        "heartbeat": st.booleans(),
        "core": st.sampled_from(["setpoint", "none", "nan_setpoint", "nan_estimate", "low"]),
    }
)


@settings(max_examples=60, deadline=None)
@given(st.lists(EPISODE, min_size=1, max_size=60), st.sampled_from(list(GuardReaction)))
def test_that_no_setpoint_is_ever_sent_from_stale_or_non_finite_data(
    episodes: list[dict[str, Any]], reaction: GuardReaction
) -> None:
    guard = GuardSection(stale_input=reaction, no_flow=reaction, non_finite=reaction, low_clearance=reaction)
    rig = engaged_rig(guard=guard)
    s = rig.sup
    for e in episodes:
        rig.tick(e["dt"])
        t = rig.t
        if e["imu"]:
            s.imu_arrived(t)
        if e["frame"]:
            s.frame_arrived(t)
        if e["heartbeat"]:
            rig.heartbeat_s = t
        core = e["core"]
        if core == "setpoint":
            s.core_stepped(t, telemetry(t), rig.core_sp, True)
        elif core == "nan_setpoint":
            s.core_stepped(t, telemetry(t), NAN_SETPOINT, True)
        elif core == "nan_estimate":
            tel = replace(telemetry(t), v_ned_m_s=(math.nan, 0.0, 0.0))
            s.core_stepped(t, tel, rig.core_sp, True)
        elif core == "low":
            s.core_stepped(t, telemetry(t, 0.1), rig.core_sp, True)
        else:
            s.core_stepped(t, telemetry(t, math.nan, "no fresh flow in any aperture"), None, True)
        if not s.state.engaged:
            return
        inputs = s.guard_inputs(t, rig.ap())
        actions, ending = rig.step()
        for a in sent(actions):
            assert setpoint_is_finite(a.setpoint)
            if a.source is SetpointSource.CORE:  # the core's setpoint only on fresh, finite data
                assert inputs.link_alive and inputs.estimate_finite
                assert inputs.imu_age_s <= guard.stale_imu_s and inputs.frame_age_s <= guard.stale_camera_s
                assert inputs.setpoint_age_s <= guard.stale_camera_s
                # not below the floor (a step with no flow has no estimate, NaN: the last setpoint,
                # still fresh, flies on until it is stale_camera_s old)
                assert not inputs.pseudo_distance_m < guard.min_clearance_m
        if ending is not None:
            assert sent(actions) == []
            rig.settle(s.disengage(ending, t, rig.ap()))


@pytest.mark.parametrize(
    ("v_ned_m_s", "refused"),
    [((0.02, -0.01, 0.0), False), ((0.0, 0.0, 0.3), False), ((0.3, 0.0, 0.0), True)],
)
def test_that_a_low_pseudo_distance_at_hover_is_no_reason_to_refuse_engagement(
    v_ned_m_s: tuple[float, float, float], refused: bool
) -> None:
    """Over a floor (β down) a hover's 0.23 m is noise; so is a climb's (no speed along the floor)."""
    rig = Rig("command")
    rig.fresh()
    rig.wait()
    tel = replace(telemetry(rig.t, 0.23), beta_ned=(0.0, 0.0, 1.0), v_ned_m_s=v_ned_m_s)
    rig.sup.core_stepped(rig.t, tel, rig.core_sp, True)
    rig.sup.command_received(EngageCommand(1.0, "255/190", "cmd"))
    rig.wait()
    assert rig.sup.state.engaged is not refused


def test_that_the_core_s_setpoints_are_said_flown_only_while_the_guard_flies_them_alone() -> None:
    waiting = Rig()
    waiting.fresh()
    waiting.wait()
    assert not waiting.sup.core_setpoints_flown()  # before engagement the autopilot flies itself
    rig = engaged_rig()  # its last step sent the core's setpoint
    assert rig.sup.core_setpoints_flown()
    assert not rig.sup.core_setpoints_flown()  # asked once per step: nothing sent since
    rig.tick()
    rig.fresh()
    rig.step()
    rig.tick()
    rig.sup.imu_arrived(rig.t - 0.2)  # stale: the guard holds within the same period
    actions, _ = rig.step()
    assert [a.source for a in sent(actions)] == [SetpointSource.HOLD]
    assert not rig.sup.core_setpoints_flown()  # a hold among them: the hover is not learnt
    rig.tick()
    rig.fresh()
    actions, _ = rig.step()
    assert [a.source for a in sent(actions)] == [SetpointSource.CORE]
    assert rig.sup.core_setpoints_flown()


def test_that_the_guard_s_hold_flies_the_hover_throttle_the_core_learnt() -> None:
    rig = engaged_rig()
    configured = rig.sup.thrust_model.hover_throttle if rig.sup.thrust_model else math.nan
    for learnt in (math.nan, 0.95):  # none yet, or none the thrust model can fly: the config's kept
        rig.sup.core_stepped(rig.t, replace(telemetry(rig.t), hover_throttle=learnt), rig.core_sp, True)
        assert rig.sup.thrust_model is not None and rig.sup.thrust_model.hover_throttle == configured
    rig.tick()
    rig.fresh()
    rig.sup.core_stepped(rig.t, replace(telemetry(rig.t), hover_throttle=0.42), rig.core_sp, True)
    rig.sup.imu_arrived(rig.t - 0.2)  # stale: the guard holds, level at rest
    actions, _ = rig.step()
    (hold,) = sent(actions)
    assert hold.source is SetpointSource.HOLD
    assert hold.setpoint.thrust_norm == pytest.approx(0.42, rel=1e-9) and configured != 0.42
