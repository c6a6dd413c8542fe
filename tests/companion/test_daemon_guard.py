"""The daemon's guard: every cause, with every reaction, is triggered and does what the config says.

The daemon is driven one control period at a time (``control_step``; the supervisor's other steps
through the daemon's ``carry_out``) with an injected clock, a fake autopilot adapter and a fake
link that records STATUSTEXT and COMMAND_ACK; the engagement triggers are in
``test_daemon_engagement.py``, the flights over real processes in ``test_daemon_e2e.py``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from companion.assemble import build_pipeline
from companion.config import CompanionConfig, GuardReaction, load_config
from companion.control.guard import GuardCause
from companion.control.hold import BRAKE_DECEL_M_S2
from companion.control.setpoint import AttitudeSetpoint, thrust_vector_to_setpoint
from companion.daemon import Daemon
from companion.geometry import E3, GRAVITY_M_S2, euler_to_quat, quat_to_rotation, rotation_to_euler
from companion.io.autopilot import AutopilotError, AutopilotState, HoldMode
from companion.measurements import Frame, ImuSample
from companion.pipeline import ApertureStatus, GuardState, PipelineInputs, PipelineOutput, Telemetry
from companion.supervisor import Disengagement, Ending, EngageRequest
from tests.readiness import run

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
CONFIG = CONFIGS / "sitl-ardupilot.yaml"
FAKE_CORE_THRUST = load_config(CONFIG).thrust_model(autopilot_tilt_compensation=True)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class FakeAdapter:
    """An autopilot adapter with a settable mode, arming and heartbeat; it records what it is asked."""

    def __init__(
        self,
        clock: Clock,
        *,
        control_mode: str = "GUIDED_NOGPS",
        hold_mode: str = "ALT_HOLD",
        prestream: bool = False,
    ) -> None:
        self.clock = clock
        self.control_mode, self.hold_mode = control_mode, hold_mode
        self.mode = hold_mode
        self.armed = True
        self.heartbeat_s: float | None = clock.t
        self.engaged = False
        self.prestream = prestream
        self.refusal = ""
        self.sent: list[AttitudeSetpoint] = []
        self.engages: list[tuple[AttitudeSetpoint, bool]] = []
        self.releases: list[HoldMode] = []

    @property
    def mode_needs_setpoints_first(self) -> bool:
        return self.prestream

    async def connect(self, timeout_s: float) -> None:
        pass

    async def engage(self, first: AttitudeSetpoint, timeout_s: float, *, request_mode: bool = True) -> None:
        self.engages.append((first, request_mode))
        if self.refusal:
            raise AutopilotError(self.refusal)
        if request_mode:
            self.mode = self.control_mode
        elif self.mode != self.control_mode:
            raise AutopilotError(f"cannot take over: in {self.mode}")
        self.engaged = True
        self.sent.append(first)

    async def send_setpoint(self, setpoint: AttitudeSetpoint) -> None:
        self.sent.append(setpoint)

    async def release(self, hold: HoldMode, timeout_s: float) -> None:
        self.releases.append(hold)
        self.mode, self.engaged = self.hold_mode, False

    def state(self) -> AutopilotState:
        hb = self.heartbeat_s
        connected = hb is not None and self.clock.t - hb < 3.0
        in_control = connected and self.mode == self.control_mode
        return AutopilotState(
            self.clock.t,
            connected,
            self.armed,
            self.mode,
            self.engaged and in_control and self.armed,
            hb,
            in_control,
        )

    async def close(self) -> None:
        pass

    def pilot_selects(self, mode: str) -> None:
        """The pilot or a GCS changes the mode (a later companion mode is not the daemon's)."""
        self.mode = mode
        if mode != self.control_mode:
            self.engaged = False


class FakeLink:
    """What the daemon sends on its own link: STATUSTEXT (chunks joined as a GCS does) and COMMAND_ACK."""

    def __init__(self) -> None:
        self.chunks: list[tuple[bytes, int, int]] = []
        self.acks: list[tuple[int, int]] = []
        self.mav = SimpleNamespace(statustext_send=self._statustext)

    def _statustext(self, severity: int, text: bytes, id: int = 0, chunk_seq: int = 0) -> None:
        assert len(text) <= 50 and 0 <= id <= 0xFFFF
        self.chunks.append((text, id, chunk_seq))

    @property
    def texts(self) -> list[str]:
        out: list[str] = []
        for text, text_id, seq in self.chunks:
            if text_id and seq > 0:
                out[-1] += text.decode()
            else:
                out.append(text.decode())
        return out

    def ack_command(self, msg: Any, result: int, progress: int = 0, result_param2: int = 0) -> None:
        self.acks.append((msg.command, result))


class FakePipeline:
    """Stands in for the core: the daemon reads its heading, hands its estimator over, and steps it
    (a rebuilt core at once): each step gives a tilted setpoint at its heading, as ``core_setpoint``."""

    def __init__(self, yaw_rad: float) -> None:
        self.config = SimpleNamespace(yaw_rad=yaw_rad)
        self.ekf = None
        self.steps = 0

    def step(self, inputs: PipelineInputs, at_rest: bool = False) -> PipelineOutput:
        self.steps += 1
        sp = thrust_vector_to_setpoint([5.0, 0.0, 29.0], self.config.yaw_rad, FAKE_CORE_THRUST)
        q, v = (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        return PipelineOutput(sp, Telemetry(inputs.t_s, GuardState.OK, "", (), None, 1.5, q, v, -1.5))


def config(path: Path = CONFIG, engage: dict[str, Any] | None = None, **guard: object) -> CompanionConfig:
    cfg = load_config(path)
    if guard:
        cfg = cfg.model_copy(update={"guard": cfg.guard.model_copy(update=guard)})
    if engage:
        cfg = cfg.model_copy(
            update={"engage": cfg.engage.model_validate({**cfg.engage.model_dump(), **engage})}
        )
    return cfg


def daemon(cfg: CompanionConfig | None = None, **adapter: Any) -> tuple[Daemon, Clock, FakeAdapter, FakeLink]:
    """A connected daemon (fake adapter and link, a fake core factory), not yet engaged."""
    cfg = cfg or config()
    clock = Clock()
    d = Daemon(cfg, "", clock=clock)
    d.supervisor.thrust_model = cfg.thrust_model(autopilot_tilt_compensation=True)
    d.adapter = fake = FakeAdapter(clock, **adapter)
    d.link = link = FakeLink()
    d.pipeline_factory = FakePipeline  # type: ignore[assignment]
    return d, clock, fake, link


def poll(d: Daemon) -> EngageRequest | None:
    """The trigger checked once while not engaged, the daemon carrying out the answers (acks, events)."""
    assert d.adapter is not None
    request, actions = d.supervisor.poll_trigger(d.clock(), d.adapter.state())
    run(d.carry_out(actions))
    return request


def engage(d: Daemon, request: EngageRequest) -> bool:
    """Engage on ``request`` if healthy (the daemon rebuilds the core, the adapter takes control)."""
    assert d.adapter is not None
    run(d.carry_out(d.supervisor.engage(request, d.clock(), d.adapter.state())))
    return d.state.engaged


def prestream(d: Daemon) -> None:
    """One period of the hold streamed while waiting, where the autopilot needs one before its mode."""
    assert d.adapter is not None
    needs_stream = d.adapter.mode_needs_setpoints_first
    run(d.carry_out(d.supervisor.prestream(d.clock(), d.adapter.state(), needs_stream)))


def disengage(d: Daemon, ended: Ending) -> None:
    """After control ended: log it, hand back where the trigger or the guard asked."""
    run(d.carry_out(d.supervisor.disengage(ended, d.clock(), d.autopilot_state())))


def ready(d: Daemon) -> tuple[bool, str]:
    """Whether engaging now is safe, and if not, why."""
    assert d.adapter is not None
    return d.supervisor.ready_to_engage(d.clock(), d.adapter.state())


def core_setpoint(d: Daemon, yaw_rad: float = 0.0) -> AttitudeSetpoint:
    """A tilted setpoint, as the core gives while following terrain (differs from the hold)."""
    assert d.supervisor.thrust_model is not None
    return thrust_vector_to_setpoint([5.0, 0.0, 29.0], yaw_rad, d.supervisor.thrust_model)


def same(a: AttitudeSetpoint | None, b: AttitudeSetpoint | None) -> bool:
    """The same attitude and thrust."""
    assert a is not None and b is not None
    return bool(np.allclose(a.q_body_to_ned, b.q_body_to_ned, atol=1e-12)) and a.thrust_norm == b.thrust_norm


def fresh(d: Daemon, clock: Clock, yaw_deg: float = 0.0) -> None:
    """Fresh IMU, camera, attitude, heartbeat and a fresh setpoint from the core."""
    d.on_sample(ImuSample(clock.t, np.zeros(3), np.array([0.0, 0.0, -GRAVITY_M_S2])))
    d.on_sample(SimpleNamespace(t_s=clock.t, q_body_to_ned=euler_to_quat(0.0, 0.0, math.radians(yaw_deg))))
    d.state.last_frame_s = clock.t
    d.state.setpoint, d.state.setpoint_t_s = core_setpoint(d, math.radians(yaw_deg)), clock.t
    d.state.pseudo_distance_m = 1.5
    d.state.estimate_finite = True
    if d.state.rc_us is not None:  # the RC switch stays where it is, freshly reported
        d.state.rc_t_s = clock.t
    assert isinstance(d.adapter, FakeAdapter)
    d.adapter.heartbeat_s = clock.t


def engaged(
    cfg: CompanionConfig | None = None, rc_us: int | None = None
) -> tuple[Daemon, Clock, FakeAdapter, FakeLink]:
    """A daemon flying on its core's setpoints in GUIDED_NOGPS (with the RC switch at ``rc_us``)."""
    d, clock, adapter, link = daemon(cfg)
    d.state.rc_us = rc_us
    fresh(d, clock)
    d.start_pipeline_when_healthy()
    assert engage(d, EngageRequest("test", True))
    assert adapter.mode == "GUIDED_NOGPS" and d.state.engaged
    clock.t += 1.0
    fresh(d, clock)
    assert run(d.control_step()) is None and adapter.sent[-1] is d.state.setpoint
    return d, clock, adapter, link


def tilt_deg(sp: AttitudeSetpoint) -> float:
    R = quat_to_rotation(sp.q_body_to_ned)
    return math.degrees(math.acos(min(R[2, 2], 1.0)))


def yaw_deg(sp: AttitudeSetpoint) -> float:
    return math.degrees(rotation_to_euler(quat_to_rotation(sp.q_body_to_ned))[2])


# every cause: the guard field of its reaction, and how to bring it about on fresh inputs
NAN_SETPOINT = AttitudeSetpoint(np.array([math.nan, 0.0, 0.0, 0.0]), 0.4, False, False)


def make_stale_imu(d: Daemon, clock: Clock) -> None:
    d.state.last_imu_s = clock.t - 0.2  # guard.stale_imu_s = 0.1 s


def make_stale_camera(d: Daemon, clock: Clock) -> None:
    d.state.last_frame_s = clock.t - 0.5  # guard.stale_camera_s = 0.3 s


def make_no_flow(d: Daemon, clock: Clock) -> None:
    d.state.setpoint_t_s = clock.t - 1.0  # the core has had no setpoint for a second
    d.state.pipeline_reason = "no fresh flow in any aperture"


def make_low_clearance(d: Daemon, clock: Clock) -> None:
    d.state.pseudo_distance_m = 0.2  # guard.min_clearance_m = 0.3 m


def make_non_finite(d: Daemon, clock: Clock) -> None:
    d.state.setpoint = NAN_SETPOINT


def make_link_loss(d: Daemon, clock: Clock) -> None:
    assert isinstance(d.adapter, FakeAdapter)
    d.adapter.heartbeat_s = clock.t - 2.5  # guard.link_loss_s = 2 s


CAUSES: dict[GuardCause, tuple[str, Callable[[Daemon, Clock], None]]] = {
    GuardCause.STALE_IMU: ("stale_input", make_stale_imu),
    GuardCause.STALE_CAMERA: ("stale_input", make_stale_camera),
    GuardCause.NO_FLOW: ("no_flow", make_no_flow),
    GuardCause.LOW_CLEARANCE: ("low_clearance", make_low_clearance),
    GuardCause.NON_FINITE: ("non_finite", make_non_finite),
    GuardCause.LINK_LOSS: ("link_loss", make_link_loss),
}


def test_that_fresh_inputs_fly_the_cores_setpoint() -> None:
    d, _clock, adapter, _ = engaged()
    assert adapter.sent[-1] is d.state.setpoint and d.supervisor.guard.since_s is None


@pytest.mark.parametrize("reaction", list(GuardReaction))
@pytest.mark.parametrize("cause", list(CAUSES))
def test_that_each_cause_gets_its_configured_reaction(cause: GuardCause, reaction: GuardReaction) -> None:
    field, make = CAUSES[cause]
    d, clock, adapter, link = engaged(config(**{field: reaction}))
    hold, model, sent_before = d.supervisor.hold, d.supervisor.thrust_model, len(adapter.sent)
    assert hold is not None and model is not None
    clock.t += 0.02
    fresh(d, clock)
    make(d, clock)
    ended = run(d.control_step())
    assert d.supervisor.guard.cause is cause
    assert any(t.startswith(f"companion guard: {reaction.value} on {cause.value}") for t in link.texts)
    if reaction is GuardReaction.HAND_BACK:
        assert len(adapter.sent) == sent_before  # nothing more is sent
        kind = Disengagement.LINK_LOSS if cause is GuardCause.LINK_LOSS else Disengagement.GUARD
        assert ended is not None and ended[0] is kind
    else:
        assert ended is None and len(adapter.sent) == sent_before + 1
        sp = adapter.sent[-1]
        assert sp is not d.state.setpoint and tilt_deg(sp) < 1e-6  # level, never the core's setpoint
        assert abs(yaw_deg(sp) - yaw_deg(hold)) < 1e-6  # at the heading of engagement
        if reaction is GuardReaction.HOLD:
            assert same(sp, hold) and sp.thrust_norm == pytest.approx(model.hover_throttle)
        else:
            assert sp.thrust_norm > hold.thrust_norm  # level with more thrust: climbing
        # a hold or a climb that lasts longer than guard.hand_back_after_s (2 s) hands back
        clock.t += 2.1
        fresh(d, clock)
        make(d, clock)
        ended = run(d.control_step())
        kind = Disengagement.LINK_LOSS if cause is GuardCause.LINK_LOSS else Disengagement.GUARD
        assert ended is not None and ended[0] is kind and "for 2.1 s" in ended[1]
    disengage(d, ended)
    assert not d.state.engaged
    assert any(t.startswith("companion disengaged") for t in link.texts)
    if cause is GuardCause.LINK_LOSS:  # no mode request over a dead link: the autopilot's failsafe acts
        assert adapter.releases == [] and any(t.startswith("companion link_lost") for t in link.texts)
    else:
        assert adapter.releases == [HoldMode.ALTITUDE_HOLD] and adapter.mode == "ALT_HOLD"


def test_that_the_climb_thrust_gives_the_configured_climb_rate_against_the_vertical_drag() -> None:
    """From rest: 0.4 s at the brake's 2 m/s² up to 0.8 m/s, then the thrust of that rate's drag."""
    d, clock, adapter, _ = engaged(config(low_clearance=GuardReaction.CLIMB, climb_rate_m_s=0.8))
    assert d.supervisor.thrust_model is not None
    m, k = d.supervisor.thrust_model.mass_kg, d.cfg.vehicle.vertical_drag_1_s
    for dt, up in ((0.02, BRAKE_DECEL_M_S2 + k * 0.8), (0.5, k * 0.8)):
        clock.t += dt
        fresh(d, clock)
        make_low_clearance(d, clock)
        run(d.control_step())
        expected = thrust_vector_to_setpoint(m * (GRAVITY_M_S2 + up) * E3, 0.0, d.supervisor.thrust_model)
        assert adapter.sent[-1].thrust_norm == pytest.approx(expected.thrust_norm), dt


@pytest.mark.parametrize("trigger", ["at_start", "mode", "rc", "command"])
def test_that_the_pilot_or_a_gcs_taking_the_mode_back_stops_the_setpoints_at_once(trigger: str) -> None:
    d, clock, adapter, link = engaged(config(engage={"trigger": trigger, "rc_channel": 7}), rc_us=1900)
    n = len(adapter.sent)
    clock.t += 0.02
    fresh(d, clock)
    adapter.pilot_selects("LOITER")
    ended = run(d.control_step())
    assert ended is not None and ended[0] is Disengagement.MODE_TAKEN and "LOITER" in ended[1]
    assert len(adapter.sent) == n  # not one more setpoint
    disengage(d, ended)
    assert adapter.releases == []  # the pilot has it: not fought
    assert any(t.startswith("companion disengaged: mode_taken") for t in link.texts)
    if trigger == "at_start":
        assert d.state.exit_reason.startswith("mode_taken") and not d.state.failed  # exits 0
        return
    for _ in range(5):  # nothing is sent while waiting for the trigger again
        clock.t += 0.02
        fresh(d, clock)
        assert poll(d) is None
        prestream(d)
    assert len(adapter.sent) == n and not adapter.engages[1:]


def test_that_disarming_ends_control_too() -> None:
    d, clock, adapter, _ = engaged()
    clock.t += 0.02
    fresh(d, clock)
    adapter.armed = False
    ended = run(d.control_step())
    assert ended is not None and ended[0] is Disengagement.MODE_TAKEN and "disarmed" in ended[1]


def test_that_the_guard_clears_when_inputs_return() -> None:
    d, clock, adapter, link = engaged(config(stale_input=GuardReaction.HOLD))
    clock.t += 0.02
    fresh(d, clock)
    make_stale_imu(d, clock)
    run(d.control_step())
    assert same(adapter.sent[-1], d.supervisor.hold)
    clock.t += 0.02
    fresh(d, clock)
    run(d.control_step())
    assert adapter.sent[-1] is d.state.setpoint and d.supervisor.guard.since_s is None
    assert any(t.startswith("companion guard_cleared") for t in link.texts)


def test_that_a_non_finite_estimate_is_caught_even_with_a_finite_setpoint() -> None:
    d, clock, adapter, _ = engaged(config(non_finite=GuardReaction.HOLD))
    clock.t += 0.02
    fresh(d, clock)
    d.state.estimate_finite = False
    d.state.pipeline_reason = "law refused: velocity is not finite"
    run(d.control_step())
    assert d.supervisor.guard.cause is GuardCause.NON_FINITE and same(adapter.sent[-1], d.supervisor.hold)


def test_that_a_lost_link_that_returns_does_not_resume_and_the_mode_is_handed_back() -> None:
    cfg = config(engage={"trigger": "mode"})
    d, clock, adapter, link = daemon(cfg)
    fresh(d, clock)
    d.start_pipeline_when_healthy()
    assert poll(d) is None  # seen out of GUIDED_NOGPS
    adapter.pilot_selects("GUIDED_NOGPS")
    request = poll(d)
    assert request is not None and engage(d, request)
    clock.t += 3.0  # silence: no HEARTBEAT, no IMU, no frames
    ended = run(d.control_step())
    assert ended is not None and ended[0] is Disengagement.LINK_LOSS
    disengage(d, ended)
    n = len(adapter.sent)
    clock.t += 1.0
    fresh(d, clock)  # everything back, the autopilot still in GUIDED_NOGPS (GUID_TIMEOUT level hold)
    run(d.carry_out(d.supervisor.release_when_link_returns(clock.t, adapter.state())))
    assert adapter.releases == [HoldMode.ALTITUDE_HOLD]  # handed back, not resumed
    assert any(t.startswith("companion link_back") for t in link.texts)
    assert poll(d) is None and not d.state.engaged and len(adapter.sent) == n


def test_that_no_texture_in_the_real_core_gives_no_setpoint_and_the_no_flow_reaction() -> None:
    """The real pipeline on blank images: no setpoint, its reason kept, the guard holds as configured."""
    d, clock, adapter, link = engaged(config(no_flow=GuardReaction.HOLD))
    assert d.supervisor.thrust_model is not None
    d.pipeline = build_pipeline(d.cfg, d.supervisor.thrust_model, 0.0)
    d.state.setpoint, d.state.setpoint_t_s = None, -math.inf
    d.supervisor.engaged_at_s = clock.t - 10.0
    blank = np.full((120, 160), 128, dtype=np.uint8)
    for k in range(30):  # 1.2 s of IMU at 200 Hz and blank frames at 25 Hz
        for j in range(8):
            t = clock.t + (8 * k + j) * 0.005
            d.state.imu.append(ImuSample(t, np.zeros(3), np.array([0.0, 0.0, -GRAVITY_M_S2])))
        d.state.frames += [Frame(i, clock.t + 0.04 * k, blank, k) for i in range(2)]
        clock.t += 0.04
        d.pipeline_step()
        d.state.last_imu_s = d.state.last_frame_s = clock.t
        assert isinstance(d.adapter, FakeAdapter)
        d.adapter.heartbeat_s = clock.t
    assert d.state.setpoint is None and "no fresh flow" in d.state.pipeline_reason
    run(d.control_step())
    assert d.supervisor.guard.cause is GuardCause.NO_FLOW and same(adapter.sent[-1], d.supervisor.hold)
    assert any("no_flow" in t for t in link.texts)
    inputs = PipelineInputs(clock.t, [Frame(0, clock.t, blank, 99)])
    assert d.pipeline.step(inputs).telemetry.apertures[0].status is ApertureStatus.BLANK_FRAME
