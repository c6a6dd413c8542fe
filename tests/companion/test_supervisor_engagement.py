"""Engagement with the real law behind the supervisor: the law's state never carries over an engagement.

The core runs from the moment the inputs are healthy, engaged or not, so the law integrates while
the autopilot flies (its forward integral winds up against a reference speed the vehicle does not
fly). The supervisor rebuilds the core at every engagement (``RebuildCore``) and the shell builds
it through the product's one route (``companion.assemble.reengaged_pipeline``). The bound tested:
the first setpoint is the level hover at the heading of engagement, and the next ones are the
fresh law's (eq 34–35, its integral started at engagement): at hover at d* (no flow), ``τ`` after
engagement, ``tan(tilt) ≤ (k_v v* + k_vi v* τ) / (m g − k_p ω*)`` (6.9° at once for the SITL
config), towards the forward heading; the wound-up law asks for up to
``atan((k_v v* + vi_max_n) / (m g − k_p ω*))`` (18°) in the direction it wound up.
"""

from __future__ import annotations

import math

import numpy as np

from companion.assemble import build_pipeline, reengaged_pipeline
from companion.config import EngageSection, GuardSection
from companion.control.setpoint import AttitudeSetpoint
from companion.geometry import GRAVITY_M_S2, euler_to_quat, quat_to_rotation
from companion.io.autopilot import AutopilotState
from companion.pipeline import GuardState, Pipeline, Telemetry
from companion.supervisor import (
    Action,
    Engage,
    EngageCommand,
    RebuildCore,
    Release,
    SendSetpoint,
    SetpointSource,
    StartCore,
    Supervisor,
)
from tests.companion.test_supervisor import CFG, THRUST

DOWN = np.array([0.0, 0.0, 1.0])
PERIOD_S = 0.04  # the cameras' 25 Hz: one core step


def tilt_deg(sp: AttitudeSetpoint) -> float:
    """The setpoint's tilt from level."""
    R = quat_to_rotation(sp.q_body_to_ned)
    return math.degrees(math.acos(max(-1.0, min(1.0, float(R[2, 2])))))


def push_heading_deg(sp: AttitudeSetpoint) -> float:
    """The heading the setpoint's thrust pushes the vehicle towards (the thrust's horizontal part)."""
    up = -quat_to_rotation(sp.q_body_to_ned)[:, 2]
    return math.degrees(math.atan2(float(up[1]), float(up[0])))


def fresh_law_tilt_bound_deg(engaged_for_s: float = 0.0) -> float:
    """Eq 34–35 at hover at d* (no flow, v = 0), ``engaged_for_s`` after the law started: the forward
    loop's ``k_v v*`` and its integral since, against the weight less the normal loop's ``k_p ω*``."""
    law = CFG.law
    omega_star = law.v_star_m_s / law.d_star_m
    horizontal = law.k_v * law.v_star_m_s + law.k_vi * law.v_star_m_s * engaged_for_s
    vertical = CFG.vehicle.mass_kg * GRAVITY_M_S2 - law.k_p * omega_star
    return math.degrees(math.atan(horizontal / vertical))


class HoverShell:
    """A shell around a real core hovering at d* over a flat floor (the autopilot holds: v = 0, no
    flow) that carries out the supervisor's actions as the daemon does, the core built as it builds it."""

    def __init__(self) -> None:
        self.t = 10.0
        self.yaw_deg = 0.0
        self.sup = Supervisor(
            EngageSection.model_validate({"trigger": "command", "rest_s": 0.0}),
            GuardSection(),
            vertical_drag_1_s=CFG.vehicle.vertical_drag_1_s,
            component_id=191,
            thrust_model=THRUST,
        )
        self.pipeline: Pipeline | None = None
        self.mode, self.obeys = "ALT_HOLD", False
        self.sent: list[SendSetpoint] = []

    def ap(self) -> AutopilotState:
        in_mode = self.mode == "GUIDED_NOGPS"
        return AutopilotState(self.t, True, True, self.mode, self.obeys and in_mode, self.t, in_mode)

    def step_core(self) -> None:
        """One step of the core's law on what hovering gives (the flows and the EKF stood in by the
        hover's: no flow, no velocity), told to the supervisor."""
        s, t = self.sup, self.t
        s.imu_arrived(t)
        s.frame_arrived(t)
        s.attitude_arrived(euler_to_quat(0.0, 0.0, math.radians(self.yaw_deg)))
        if self.pipeline is None:
            return
        yaw = self.pipeline.config.yaw_rad
        law, out = self.pipeline.follower.step(t, [np.zeros(3)], [DOWN], np.zeros(3), yaw)
        self.pipeline.follower = law
        tel = Telemetry(
            t, GuardState.OK, "", (), None, out.pseudo_distance_m, (1.0, 0.0, 0.0, 0.0), (0.0,) * 3, -1.5
        )
        s.core_stepped(t, tel, out.setpoint, True)

    def carry_out(self, actions: list[Action]) -> None:
        todo = list(actions)
        while todo:
            a = todo.pop(0)
            more: list[Action] = []
            if isinstance(a, StartCore):
                self.pipeline = build_pipeline(CFG, THRUST, a.yaw_rad)
            elif isinstance(a, RebuildCore):
                assert self.pipeline is not None
                self.pipeline = reengaged_pipeline(CFG, THRUST, a.yaw_rad, self.pipeline)
                self.step_core()  # stepped at once, as the daemon does
            elif isinstance(a, Engage):
                self.sent.append(SendSetpoint(a.first, SetpointSource.HOLD))
                self.mode, self.obeys = "GUIDED_NOGPS", True
                more = self.sup.engage_result(None, self.t, self.ap())
            elif isinstance(a, Release):
                self.mode, self.obeys = "ALT_HOLD", False
                more = self.sup.release_result(a.hold, None, self.t, self.ap())
            elif isinstance(a, SendSetpoint):
                self.sent.append(a)
            todo = more + todo

    def wait_for(self, seconds: float) -> None:
        """Disengaged for ``seconds``: the core runs on, its law integrating."""
        for _ in range(round(seconds / PERIOD_S)):
            self.t += PERIOD_S
            self.step_core()
            self.carry_out(self.sup.waiting_step(self.t, self.ap(), False))

    def engage(self) -> list[SendSetpoint]:
        """The GCS's engage command, then 0.2 s engaged: the setpoints sent, the first first."""
        self.sent = []
        self.sup.command_received(EngageCommand(1.0, "255/190", "engage"))
        self.carry_out(self.sup.waiting_step(self.t, self.ap(), False))
        assert self.sup.state.engaged
        for _ in range(5):
            actions, ending = self.sup.control_step(self.t, self.ap())
            assert ending is None
            self.carry_out(actions)
            self.t += PERIOD_S
            self.step_core()
        return self.sent

    def hand_back(self) -> None:
        self.sup.command_received(EngageCommand(0.0, "255/190", "disengage"))
        actions, ending = self.sup.control_step(self.t, self.ap())
        assert ending is not None
        self.carry_out(actions + self.sup.disengage(ending, self.t, self.ap()))
        assert not self.sup.state.engaged


def assert_engaged_near_level(sent: list[SendSetpoint], yaw_deg: float) -> None:
    first, *then = sent
    assert first.source is SetpointSource.HOLD and tilt_deg(first.setpoint) < 1e-6
    assert then and all(s.source is SetpointSource.CORE for s in then)  # the fresh law at once: no guard
    for k, s in enumerate(then):
        bound = fresh_law_tilt_bound_deg(k * PERIOD_S)
        assert tilt_deg(s.setpoint) <= bound + 0.05, (k, tilt_deg(s.setpoint), bound)
        assert abs(math.remainder(push_heading_deg(s.setpoint) - yaw_deg, 360.0)) < 1.0


def test_that_the_first_setpoints_of_each_engagement_are_the_fresh_laws_near_level() -> None:
    shell = HoverShell()
    shell.wait_for(20.0)  # the core started, its law winding up for 20 s before the first engagement
    wound = shell.sup.state.setpoint
    assert wound is not None and tilt_deg(wound) > fresh_law_tilt_bound_deg() + 3.0  # what was left behind
    assert_engaged_near_level(shell.engage(), 0.0)
    shell.hand_back()
    shell.yaw_deg = 1.0  # the pilot turned a little: the core is rebuilt at that heading too
    shell.wait_for(20.0)
    assert_engaged_near_level(shell.engage(), 1.0)
    shell.hand_back()
    shell.yaw_deg = -120.0
    shell.wait_for(20.0)
    assert_engaged_near_level(shell.engage(), -120.0)


def test_that_the_wound_up_law_would_have_tilted_the_vehicle_past_the_bound() -> None:
    """The same hover with the core's law carried over an engagement: what the reset prevents."""
    pipeline = build_pipeline(CFG, THRUST, 0.0)
    law = pipeline.follower
    for k in range(500):
        law, out = law.step(k * PERIOD_S, [np.zeros(3)], [DOWN], np.zeros(3), 0.0)
    assert tilt_deg(out.setpoint) > fresh_law_tilt_bound_deg() + 3.0
    pipeline.follower = law
    fresh = reengaged_pipeline(CFG, THRUST, 0.0, pipeline).follower
    assert fresh.v_err_integral_m is None and fresh.reference is None and fresh.t_last_s is None
