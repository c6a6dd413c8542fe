"""``companion run``: the asyncio shell that flies the core on the vehicle (or against the SITL).

Tasks, in one ``TaskGroup``: one per camera (frames in), the MAVLink link's samples and messages
(IMU, baro, the autopilot's attitude, RC_CHANNELS, commands addressed to the companion; the link
runs its own reader), the pipeline (a step as soon as a frame from every camera has arrived),
engagement (the trigger, then while engaged a setpoint right after each step of the core, and at
least at the configured rate) and health (systemd ``READY=1``, ``WATCHDOG=1``
only while every input is fresh, ``STATUS=``). Every wait has a timeout. SIGTERM/SIGINT hand
control back to the autopilot (altitude hold, else land), close the log, and exit 0.

The decisions (engagement, the guard's reactions, the hand-back) are
``companion.supervisor.Supervisor``'s, the same object the SITL's lockstep shell feeds: the tasks
here translate arrivals into its inputs, and carry out its actions (awaiting the adapter's
``engage`` and ``release`` and feeding their outcome back).

The log holds every input as it arrives and, for ``companion replay``, exactly what the core
consumed: the autopilot attitude samples fed to the EKF, each (re)build of the core (heading,
thrust model, estimator kept) and each step (its time, ``at_rest``, its inputs by position on
their channels with their exact times, its output): ``companion.record.schemas``.

Engagement (``engage.trigger``): the companion arms nothing and engages nothing by surprise.

- ``at_start``: as soon as the inputs are healthy and the core gives setpoints (SITL, tests); the
  daemon exits when control ends (0, or 3 after a failure or a link loss).
- ``mode``: the pilot or a GCS selects the autopilot's companion mode (PX4 OFFBOARD, ArduCopter
  GUIDED_NOGPS or GUIDED) and the daemon takes over, with no mode request of its own. PX4 accepts
  OFFBOARD only while setpoints already stream (> 2 Hz for about 1 s), so while the daemon waits,
  healthy, it streams a level hold at the current heading and hover thrust, as companions do
  before MAVSDK's ``offboard.start()``; it never asks for OFFBOARD itself, and the stream stops
  while the inputs are unhealthy, so that PX4 refuses the switch.
- ``rc``: RC channel ``engage.rc_channel`` of RC_CHANNELS (requested at 10 Hz) rising above
  ``engage.rc_threshold_us``: the daemon switches the mode itself, as ``at_start`` does; falling
  below it (or no RC_CHANNELS for 1 s) hands back.
- ``command``: MAV_CMD_NAV_GUIDED_ENABLE (92, "hand control over to an external controller") in a
  COMMAND_LONG or COMMAND_INT addressed to the companion's component: param1 = 1 engages
  (COMMAND_ACK IN_PROGRESS, then ACCEPTED or FAILED), 0 hands back (ACCEPTED; under every
  trigger); refused with DENIED and a STATUSTEXT saying why when the inputs are not healthy.

``mode`` and ``rc`` fire on an edge: after a disengagement, or at a start with the switch already
up or the mode already selected, the trigger must go off and on again. Engaging needs healthy
inputs (fresh IMU and camera, a fresh finite setpoint from the core, the autopilot's HEARTBEAT,
the vehicle armed, the estimated clearance above the floor); a refusal is an event and a
STATUSTEXT, and under ``mode`` the daemon hands the mode it cannot fly back to the autopilot's
hold mode. The forward direction is the heading at the moment of engagement (or the config's
fixed yaw): the core runs from the moment the inputs are healthy, and is rebuilt at every
engagement at that heading with a fresh law (keeping its estimator, the cameras' last frames and
the unchanged apertures' flows), stepped at once; the first setpoint is a level hover. Started in
the air (armed, and EXTENDED_SYS_STATE not saying landed), the estimator starts from the
autopilot's attitude and velocity (LOCAL_POSITION_NED or GLOBAL_POSITION_INT, when it sends one),
and ``engage.rest_s`` is skipped while that velocity says the vehicle moves.

Control ends the moment the autopilot leaves its companion mode (the pilot, a GCS, a failsafe)
or disarms: setpoints stop at once, without grace, except that the ArduPilot adapter trusts its
own accepted mode request for ``ENGAGE_CONFIRM_S`` (2.5 s) while the 1 Hz HEARTBEAT may still
show the mode before it (PX4's ``engage`` returns only once a HEARTBEAT shows OFFBOARD). Every
end is a ``disengaged`` event; then the daemon waits for the trigger again (``at_start``: exits).

The guard, every period while engaged, in this order, each cause with its configured reaction
(``guard.*``): link loss (no autopilot HEARTBEAT for ``link_loss_s``), stale IMU, stale camera,
non-finite values (estimate or setpoint), estimated clearance below ``min_clearance_m``, no fresh
setpoint from the core (no texture, too few inliers, out of view). ``hold`` sends a level hover
setpoint at the heading of engagement, ``climb`` a level one with the thrust of a steady climb at
``climb_rate_m_s``, ``hand_back`` releases to the autopilot's hold mode at once (on link loss it
stops sending, so that the autopilot's own failsafe acts); a hold or climb lasting
``hand_back_after_s`` hands back. Each is logged and sent as STATUSTEXT, and a setpoint computed
from stale or non-finite data is never sent. After a link loss the daemon stays disengaged when
the HEARTBEAT returns (and hands a companion mode still selected back to the hold mode).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import signal
import socket
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.assemble import build_pipeline, reengaged_pipeline, step_core
from companion.config import AutopilotFlavour, CompanionConfig, EngageTrigger
from companion.control.hover_throttle import hover_seed
from companion.control.setpoint import AttitudeSetpoint, ThrustModel
from companion.control.slope_watch import SlopeTelemetry
from companion.errors import CompanionError
from companion.estimation.velocity_source import VelocitySource
from companion.heap import freeze_startup_heap
from companion.io.autopilot import AutopilotAdapter, AutopilotError, AutopilotState
from companion.io.camera_source import CameraSource, open_camera_source
from companion.journal import SEVERITY_LEVEL
from companion.measurements import AutopilotVelocitySample, BaroSample, Frame, ImuSample
from companion.pipeline import (
    InFlightStart,
    Pipeline,
    PipelineInputs,
    PipelineOutput,
    Telemetry,
)
from companion.record import (
    AttitudeRecord,
    CoreBuildReason,
    CoreBuildRecord,
    CoreStepRecord,
    FrameRef,
    Recorder,
    SampleRefs,
    Severity,
)
from companion.record.schemas import NO_SAMPLES
from companion.supervisor import (
    ENGAGE_COMMAND,
    RC_NOT_RECEIVED,
    Ack,
    Action,
    Disengagement,
    Ending,
    Engage,
    EngageCommand,
    EventKind,
    LogEvent,
    RebuildCore,
    Release,
    SendSetpoint,
    StartCore,
    Stop,
    Supervisor,
    SupervisorState,
)

__all__ = ["Daemon", "DaemonState"]

log = logging.getLogger("companion")


@dataclass(frozen=True)
class StepRefs:
    """Where the inputs of one step sit on the log's channels."""

    imu: SampleRefs
    baro: SampleRefs
    attitude: SampleRefs
    frames: tuple[FrameRef, ...]
    velocity: SampleRefs = NO_SAMPLES


@dataclass
class InputCursor:
    """How many messages of each input channel have been drained for the core so far.

    Every input is recorded as it arrives and queued, and every step drains the queues (also
    before the core starts, dropping them): the inputs a step takes are the next on their channels.
    """

    imu: int = 0
    baro: int = 0
    attitude: int = 0
    frames: dict[int, int] = field(default_factory=dict)
    velocity: int = 0

    def take(
        self,
        imu: Sequence[ImuSample],
        baro: Sequence[BaroSample],
        attitude: Sequence[tuple[float, np.ndarray]],
        frames: Sequence[Frame],
        velocity: Sequence[AutopilotVelocitySample] = (),
    ) -> StepRefs:
        """The references of one drain, and the cursor moved past them."""
        refs_imu = SampleRefs(self.imu, tuple(float(x.t_s) for x in imu))
        refs_baro = SampleRefs(self.baro, tuple(float(x.t_s) for x in baro))
        refs_att = SampleRefs(self.attitude, tuple(float(t) for t, _ in attitude))
        self.imu += len(imu)
        self.baro += len(baro)
        self.attitude += len(attitude)
        refs_frames = []
        for f in frames:
            index = self.frames.get(f.camera_id, 0)
            self.frames[f.camera_id] = index + 1
            refs_frames.append(FrameRef(f.camera_id, index, float(f.t_stamp_s)))
        refs_vel = SampleRefs(self.velocity, tuple(float(x.t_s) for x in velocity))
        self.velocity += len(velocity)
        return StepRefs(refs_imu, refs_baro, refs_att, tuple(refs_frames), refs_vel)


def core_step_record(
    inputs: PipelineInputs, at_rest: bool, refs: StepRefs, out: PipelineOutput
) -> CoreStepRecord:
    """What the log keeps of one step: its exact inputs by reference and the core's output."""
    u = None if out.law is None else tuple(float(c) for c in out.law.u_ned_n)
    return CoreStepRecord(
        t_s=inputs.t_s,
        at_rest=at_rest,
        imu=refs.imu,
        baro=refs.baro,
        attitude=refs.attitude,
        frames=refs.frames,
        setpoint=out.setpoint,
        u_ned_n=u,  # type: ignore[arg-type]
        telemetry=out.telemetry,
        velocity=refs.velocity,
        setpoint_flown=inputs.setpoint_flown,
    )


def telemetry_values(tel: Telemetry) -> Mapping[str, object]:
    """The ``/telemetry`` message of one step (for plots: the core's exact record is ``/core/step``)."""
    return {
        "guard": tel.guard.value,
        "reason": tel.reason,
        "pseudo_distance_m": tel.pseudo_distance_m,
        "v_ned_m_s": list(tel.v_ned_m_s),
        "down_m": tel.down_m,
        "apertures": [a.__dict__ for a in tel.apertures],
        # the IMU's noise as the estimator uses it, its accelerometer bias and the bias's sigma
        "accel_noise_std_frd_m_s2": list(tel.accel_noise_std_frd_m_s2),
        "gyro_noise_std_frd_rad_s": list(tel.gyro_noise_std_frd_rad_s),
        "accel_bias_frd_m_s2": list(tel.accel_bias_frd_m_s2),
        "accel_bias_std_frd_m_s2": list(tel.accel_bias_std_frd_m_s2),
        # what the estimator's velocity comes from, and its horizontal sigma (how much it is trusted)
        "velocity_source": tel.velocity_source.value,
        "velocity_std_m_s": tel.velocity_std_m_s,
        # the hover throttle the law flies (learnt in flight) and the estimator's sigma
        "hover_throttle": tel.hover_throttle,
        "hover_throttle_std": tel.hover_throttle_std,
        "hover_learning": tel.hover_learning,
        # the wind the estimator holds (NED x, y) and its sigma (nan without its wind state)
        "wind_ned_m_s": list(tel.wind_ned_m_s),
        "wind_std_ned_m_s": list(tel.wind_std_ned_m_s),
        "slope": None if tel.slope is None else slope_values(tel.slope),
    }


def slope_values(slope: SlopeTelemetry) -> Mapping[str, object]:
    """The slope part of ``/telemetry`` (degrees; None where unknown): estimate, cover, schedule."""

    def deg(x: float) -> float | None:
        return round(math.degrees(x), 3) if math.isfinite(x) else None

    return {
        "alpha_deg": [deg(a) for a in slope.alpha_rad],
        "sigma_deg": [deg(a) for a in slope.sigma_rad],
        "covered_deg": deg(slope.covered_rad),
        "action": slope.action.value,
        "k_d": slope.k_d,
        "d_star_m": slope.d_star_m,
        "clearance_m": slope.clearance_m if math.isfinite(slope.clearance_m) else None,
    }


def sd_notify(message: str) -> None:
    """Send ``message`` to systemd when run as a Type=notify service (a no-op otherwise)."""
    address = os.environ.get("NOTIFY_SOCKET")
    if not address:
        return
    if address.startswith("@"):
        address = "\0" + address[1:]
    with contextlib.suppress(OSError), socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.connect(address)
        s.sendall(message.encode())


RC_STREAM_HZ = 10.0
# the autopilot's velocity estimate (NED; the factor to m/s): the estimator starts from it in the air
AUTOPILOT_VELOCITY_MESSAGES = {"LOCAL_POSITION_NED": 1.0, "GLOBAL_POSITION_INT": 0.01}
# EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE) as on the ground (None: undefined)
LANDED_STATES: dict[int, bool | None] = {
    mav2.MAV_LANDED_STATE_ON_GROUND: True,
    mav2.MAV_LANDED_STATE_IN_AIR: False,
    mav2.MAV_LANDED_STATE_TAKEOFF: False,
    mav2.MAV_LANDED_STATE_LANDING: False,
}
STEP_TIMEOUT_PERIODS = 1.5  # without a full frame set the core steps this many frame periods apart
STATUSTEXT_CHUNK = 50  # bytes of text in one STATUSTEXT


@dataclass
class DaemonState(SupervisorState):
    """The supervisor's state, and the inputs queued for the core's next step (one event loop: no locks).

    The supervisor never reads the queues: they sit here so that one object says all the daemon
    knows.
    """

    imu: list[ImuSample] = field(default_factory=list)
    baro: list[BaroSample] = field(default_factory=list)
    attitude: list[tuple[float, np.ndarray]] = field(default_factory=list)
    frames: list[Frame] = field(default_factory=list)
    setpoints_sent: int = 0
    velocity: list[AutopilotVelocitySample] = field(default_factory=list)  # the autopilot's estimate


class Daemon:
    """One run of the companion: the asyncio shell that feeds the ``Supervisor``, carrying out its actions."""

    def __init__(
        self,
        cfg: CompanionConfig,
        config_text: str,
        clock: Callable[[], float] = time.monotonic,
        log_path: Path | None = None,
    ) -> None:
        self.cfg = cfg
        self.config_text = config_text
        self.clock = clock
        self.state = DaemonState()
        self.supervisor = Supervisor.for_config(cfg, state=self.state)
        self.stop = asyncio.Event()
        directory = cfg.record.directory
        self.log_path = log_path or directory / time.strftime("flight-%Y%m%d-%H%M%S.mcap")
        self.recorder: Recorder | None = None
        self.pipeline: Pipeline | None = None
        # the core at a heading (tests stand a fake in); None: build_pipeline with the thrust model
        self.pipeline_factory: Callable[[float], Pipeline] | None = None
        self.adapter: AutopilotAdapter | None = None
        self.link: Any = None
        self._statustext_id = 0
        self.consumed = InputCursor()  # where the next step's inputs sit on the log's channels
        self.frame_set_ready = asyncio.Event()  # a frame from each camera of the set arrived
        self.awaiting_frames: set[int] = set(self.frame_set_cameras())
        self.core_stepped = asyncio.Event()  # the core stepped: the setpoint loop sends at once
        self.unrecorded_frames: list[tuple[Frame, int]] = []  # arrived, written after the next send
        # the steps whose telemetry and record wait for their setpoint to go out (then record_pending)
        self.unrecorded_steps: list[tuple[PipelineInputs, bool, StepRefs, PipelineOutput, int]] = []

    def t_ns(self) -> int:
        """Now on the companion's clock, in ns, for the log."""
        return round(self.clock() * 1e9)

    def autopilot_state(self) -> AutopilotState | None:
        """What the adapter knows of the autopilot now (None: no adapter yet)."""
        return None if self.adapter is None else self.adapter.state()

    def event(self, kind: str, message: str, severity: Severity = Severity.INFO) -> None:
        """Log an event to the journal and the flight log, and tell the GCS (STATUSTEXT)."""
        log.log(SEVERITY_LEVEL.get(int(severity), logging.WARNING), "%s: %s", kind, message)
        if self.recorder is not None:
            self.recorder.write_event(kind, message, self.t_ns(), severity)
        if self.link is not None:
            # MAV_SEVERITY: 3 error, 4 warning, 6 info
            level = 3 if severity >= Severity.ERROR else (4 if severity >= Severity.WARNING else 6)
            text = f"companion {kind}: {message}".encode("ascii", "replace")[: STATUSTEXT_CHUNK * 4]
            # MAVLink 2 STATUSTEXT takes 50 bytes; longer texts go in chunks sharing an id, the last
            # one shorter than 50 bytes (an empty one when the text fills the chunks exactly)
            self._statustext_id = self._statustext_id % 0xFFFF + 1 if len(text) > STATUSTEXT_CHUNK else 0
            chunks = [text[i : i + STATUSTEXT_CHUNK] for i in range(0, len(text), STATUSTEXT_CHUNK)]
            if len(text) > STATUSTEXT_CHUNK and len(text) % STATUSTEXT_CHUNK == 0:
                chunks.append(b"")
            with contextlib.suppress(Exception):
                for seq, chunk in enumerate(chunks):
                    self.link.mav.statustext_send(level, chunk, self._statustext_id, seq)

    # ------------------------------------------------------------------ inputs
    def on_sample(self, sample: Any) -> None:
        """A decoded MAVLink sample: queue it for the pipeline and record it."""
        if isinstance(sample, ImuSample):
            self.state.imu.append(sample)
            self.supervisor.imu_arrived(self.clock())
            if self.recorder is not None:
                self.recorder.write_imu(sample, self.t_ns())
        elif isinstance(sample, BaroSample):
            self.state.baro.append(sample)
            if self.recorder is not None:
                self.recorder.write_baro(sample, self.t_ns())
        elif isinstance(sample, AutopilotVelocitySample):
            self.state.velocity.append(sample)
            if self.recorder is not None:
                self.recorder.write_velocity(sample, self.t_ns())
        elif hasattr(sample, "q_body_to_ned"):
            q = np.asarray(sample.q_body_to_ned, dtype=np.float64)
            self.state.attitude.append((float(sample.t_s), q))
            self.supervisor.attitude_arrived(q)
            if self.recorder is not None:
                omega = getattr(sample, "omega_frd_rad_s", None)
                omega = np.full(3, math.nan) if omega is None else np.asarray(omega, dtype=np.float64)
                self.recorder.write_attitude(AttitudeRecord(float(sample.t_s), q, omega), self.t_ns())

    def on_frame(self, frame: Frame) -> None:
        """A camera frame: queue it for the pipeline (and the log); a complete frame set wakes the core."""
        self.state.frames.append(frame)
        self.supervisor.frame_arrived(self.clock())
        self.unrecorded_frames.append((frame, self.t_ns()))
        self.awaiting_frames.discard(frame.camera_id)
        if not self.awaiting_frames:
            self.frame_set_ready.set()

    def on_message(self, msg: Any) -> None:
        """A message from the autopilot: its velocity estimate and landed state (the estimator starts
        from them in the air), the engage switch's channel from RC_CHANNELS."""
        mtype = msg.get_type()
        if mtype in AUTOPILOT_VELOCITY_MESSAGES:
            scale = AUTOPILOT_VELOCITY_MESSAGES[mtype]
            v = (float(msg.vx) * scale, float(msg.vy) * scale, float(msg.vz) * scale)
            self.supervisor.velocity_arrived(v, self.clock())
            return
        if mtype == "EXTENDED_SYS_STATE":
            self.supervisor.landed_state_arrived(LANDED_STATES.get(int(msg.landed_state)))
            return
        channel = self.cfg.engage.rc_channel
        if channel is None or mtype != "RC_CHANNELS":
            return
        value = int(getattr(msg, f"chan{channel}_raw"))
        self.supervisor.rc_received(value if channel <= msg.chancount else RC_NOT_RECEIVED[1], self.clock())

    def on_command(self, msg: Any) -> None:
        """A COMMAND_LONG/INT addressed to the companion: the engage command is queued, others refused."""
        if msg.command != ENGAGE_COMMAND:
            self.ack(msg, mav2.MAV_RESULT_UNSUPPORTED)
            return
        source = f"{msg.get_srcSystem()}/{msg.get_srcComponent()}"
        self.supervisor.command_received(EngageCommand(msg.param1, source, msg))

    def ack(self, msg: Any, result: int, progress: int = 0) -> None:
        """Answer a GCS command."""
        if self.link is not None:
            with contextlib.suppress(CompanionError, OSError):
                self.link.ack_command(msg, result, progress)

    async def camera_task(self, source: CameraSource) -> None:
        """Frames in, recorded, queued for the pipeline."""
        try:
            async for frame in source.frames():
                self.on_frame(frame)
                if self.stop.is_set():
                    return
        except CompanionError as exc:  # the frames stop: the guard sees a stale camera and reacts
            self.event("camera_lost", str(exc), Severity.ERROR)
        finally:
            await source.close()

    # ------------------------------------------------------------------ the supervisor's actions
    async def carry_out(self, actions: Sequence[Action]) -> None:
        """Do what the supervisor says, in order; an engagement's or a release's outcome is fed back
        and what the supervisor says then is done next."""
        todo = deque(actions)
        while todo:
            action = todo.popleft()
            more: list[Action] = []
            if isinstance(action, SendSetpoint):
                await self.send(action.setpoint)
            elif isinstance(action, LogEvent):
                self.event(action.kind.value, action.message, action.severity)
            elif isinstance(action, Ack):
                self.ack(action.handle, action.result.value)
            elif isinstance(action, StartCore):
                self.start_core(action)
            elif isinstance(action, RebuildCore):
                self.rebuild_core(action)
            elif isinstance(action, Engage):
                assert self.adapter is not None
                error: str | None = None
                try:
                    await self.adapter.engage(
                        action.first, action.timeout_s, request_mode=action.request_mode
                    )
                except AutopilotError as exc:
                    error = str(exc)
                more = self.supervisor.engage_result(error, self.clock(), self.autopilot_state())
            elif isinstance(action, Release):
                assert self.adapter is not None
                error = None
                try:
                    await self.adapter.release(action.hold, timeout_s=action.timeout_s)
                except AutopilotError as exc:
                    error = str(exc)
                now, ap = self.clock(), self.autopilot_state()
                more = self.supervisor.release_result(action.hold, error, now, ap)
            elif isinstance(action, Stop):
                self.stop.set()
            todo.extendleft(reversed(more))

    async def send(self, sp: AttitudeSetpoint) -> bool:
        """Send one setpoint and record it; a refused one is an event (one bad send ends nothing)."""
        assert self.adapter is not None
        try:
            await self.adapter.send_setpoint(sp)
        except (AutopilotError, ValueError) as exc:
            self.event("setpoint_refused", str(exc), Severity.WARNING)
            return False
        self.state.setpoints_sent += 1
        if self.recorder is not None:
            self.recorder.write_setpoint(sp, self.t_ns())
        return True

    # ------------------------------------------------------------------ core
    def make_pipeline(self, yaw_rad: float, in_flight: InFlightStart | None = None) -> Pipeline:
        """The core with its apertures fixed in NED at ``yaw_rad`` (started in the air: ``in_flight``)."""
        if self.pipeline_factory is not None:
            return self.pipeline_factory(yaw_rad)
        assert self.supervisor.thrust_model is not None
        return build_pipeline(self.cfg, self.supervisor.thrust_model, yaw_rad, in_flight)

    def start_pipeline_when_healthy(self) -> None:
        """Start the core (at the forward heading now) once the inputs are healthy; it runs from then."""
        for action in self.supervisor.start_core_when_healthy(self.clock(), self.autopilot_state()):
            assert isinstance(action, StartCore)
            self.start_core(action)

    def start_core(self, action: StartCore) -> None:
        """Build the core at the supervisor's heading, and log it."""
        self.pipeline = self.make_pipeline(action.yaw_rad, action.in_flight)
        self.record_core_build(CoreBuildReason.START, action.in_flight)
        start = action.in_flight
        where = "on the ground" if start is None else "in the air"
        if start is not None:
            v = start.v_ned_m_s
            where += ", no velocity from the autopilot" if v is None else f", at {math.hypot(*v):.2f} m/s"
        log.info("core started at heading %.1f° (%s)", math.degrees(action.yaw_rad), where)

    def rebuild_core(self, action: RebuildCore) -> None:
        """The core rebuilt for an engagement (a fresh law), logged, and stepped at once."""
        assert self.pipeline is not None
        # the old core's steps go in the log before the build, which replay applies in log order
        self.record_pending()
        if self.pipeline_factory is not None:
            rebuilt = self.pipeline_factory(action.yaw_rad)
            rebuilt.ekf = self.pipeline.ekf
        else:
            assert self.supervisor.thrust_model is not None
            model = self.supervisor.thrust_model
            rebuilt = reengaged_pipeline(self.cfg, model, action.yaw_rad, self.pipeline)
        self.pipeline = rebuilt
        self.record_core_build(CoreBuildReason.ENGAGE)
        log.info("core rebuilt at heading %.1f°", math.degrees(action.yaw_rad))
        self.pipeline_step()

    def record_core_build(self, reason: CoreBuildReason, in_flight: InFlightStart | None = None) -> None:
        """Log that the core was (re)built, for replay: its heading, thrust model and in-flight start."""
        model = self.supervisor.thrust_model
        if self.recorder is None or self.pipeline is None or model is None:
            return
        record = CoreBuildRecord(
            reason, float(self.pipeline.config.yaw_rad), model, reason is CoreBuildReason.ENGAGE, in_flight
        )
        self.recorder.write_core_build(record, self.t_ns())

    def frame_set_cameras(self) -> frozenset[int]:
        """The cameras whose frames complete a step's frame set: those at the highest rate."""
        top = max(c.rate_hz for c in self.cfg.cameras)
        return frozenset(i for i, c in enumerate(self.cfg.cameras) if c.rate_hz == top)

    async def pipeline_task(self) -> None:
        """Step the core as soon as a frame from every camera has arrived, and record it after.

        Stepping on arrival (not on a schedule of its own) takes the waits out of a frame's way to
        its setpoint: the step runs when its last frame lands, then ``core_stepped`` wakes the
        setpoint loop, which sends before this task records the step and its frames (the frames
        are the biggest messages of the log). Without a full frame set (a camera dropped out) the
        core still steps ``STEP_TIMEOUT_PERIODS`` periods after the last step, on the IMU and
        whatever frames did arrive, so the estimator runs on and the guard sees the stale camera.
        """
        period = 1.0 / max(c.rate_hz for c in self.cfg.cameras)
        while not self.stop.is_set():
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(STEP_TIMEOUT_PERIODS * period):
                    await self.frame_set_ready.wait()
            self.frame_set_ready.clear()
            self.awaiting_frames = set(self.frame_set_cameras())
            self.pipeline_step(record_now=False)
            self.core_stepped.set()
            await asyncio.sleep(0)  # the setpoint loop sends first
            self.record_pending()

    def record_pending(self) -> None:
        """Write what waited for a setpoint to go out: each step's telemetry and record (stamped at
        the step), then the frames that arrived (stamped at their arrival)."""
        steps, self.unrecorded_steps = self.unrecorded_steps, []
        frames, self.unrecorded_frames = self.unrecorded_frames, []
        if self.recorder is None:
            return
        for inputs, at_rest, refs, out, t_ns in steps:
            self.recorder.write_telemetry(telemetry_values(out.telemetry), t_ns)
            self.recorder.write_core_step(core_step_record(inputs, at_rest, refs, out), t_ns)
        for frame, t_ns in frames:
            self.recorder.write_frame(frame, t_ns)

    def pipeline_step(self, record_now: bool = True) -> None:
        """One step of the core on what arrived since the last (dropped while the core has not started).

        The step and the frames that arrived are written to the log too, unless ``record_now`` is
        False (then ``record_pending()`` writes them, after the step's setpoint went out).
        """
        s = self.state
        imu, baro, frames, att, vel = s.imu, s.baro, s.frames, s.attitude, s.velocity
        s.imu, s.baro, s.frames, s.attitude, s.velocity = [], [], [], [], []
        refs = self.consumed.take(imu, baro, att, frames, vel)
        pipeline = self.pipeline
        if pipeline is None:
            if record_now:
                self.record_pending()
            return
        at_rest = self.supervisor.at_rest(self.clock())
        flown = self.supervisor.core_setpoints_flown()
        inputs = PipelineInputs(self.clock(), frames, imu, baro, velocity=vel, setpoint_flown=flown)
        out = step_core(pipeline, att, inputs, at_rest)
        for switch in out.velocity_switches:
            self.event("velocity_source", switch.describe())
        self.supervisor.core_stepped(self.clock(), out.telemetry, out.setpoint, pipeline.ekf is not None)
        if self.recorder is not None:
            self.unrecorded_steps.append((inputs, at_rest, refs, out, self.t_ns()))
        if record_now:
            self.record_pending()

    # ------------------------------------------------------------------ engagement
    async def control_step(self) -> Ending | None:
        """One period while engaged: end on a mode change or the trigger, else fly the guard's choice."""
        assert self.adapter is not None
        actions, ended = self.supervisor.control_step(self.clock(), self.adapter.state())
        await self.carry_out(actions)
        return ended

    async def fly_engaged(self) -> Ending:
        """A setpoint after each step of the core, and at least at the configured rate; why control ended."""
        period = 1.0 / self.cfg.autopilot.setpoint_rate_hz
        while not self.stop.is_set():
            ended = await self.control_step()
            if ended is not None:
                return ended
            self.core_stepped.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(period):
                    await self.core_stepped.wait()
        return Ending(Disengagement.STOPPED, "stopped by a signal")

    async def engagement_task(self) -> None:
        """Wait for the trigger, engage, fly, and after each end wait again (``at_start``: stop)."""
        assert self.adapter is not None
        period = 1.0 / self.cfg.autopilot.setpoint_rate_hz
        sup = self.supervisor
        while not self.stop.is_set():
            needs_stream = self.adapter.mode_needs_setpoints_first
            await self.carry_out(sup.waiting_step(self.clock(), self.adapter.state(), needs_stream))
            if self.state.engaged:
                ending = await self.fly_engaged()
                if ending.why is Disengagement.STOPPED:
                    return  # fly() hands back
                # log the end, hand back where the trigger or the guard asked, wait for the trigger again
                await self.carry_out(sup.disengage(ending, self.clock(), self.autopilot_state()))
            if self.stop.is_set():
                return
            await asyncio.sleep(period)

    async def health_task(self) -> None:
        """systemd watchdog and status while the inputs are fresh."""
        while not self.stop.is_set():
            await asyncio.sleep(1.0)
            fresh, why = self.supervisor.inputs_fresh(self.clock())
            if fresh:
                sd_notify("WATCHDOG=1")
            mode = self.adapter.state().mode if self.adapter else "?"
            waiting = f"waiting for {self.cfg.engage.trigger.value}"
            sd_notify(
                f"STATUS={'engaged' if self.state.engaged else waiting}, {mode}, "
                f"{self.state.setpoints_sent} setpoints{'' if fresh else ', ' + why}"
            )
            if self.recorder is not None:
                self.recorder.flush()

    # ------------------------------------------------------------------ the run
    async def run(self) -> int:
        """Connect, engage on the trigger, fly until told to stop, hand back. Exit code."""
        from companion.io.ardupilot import ArduPilotAdapter, ArduPilotConfig
        from companion.io.mavlink_link import (
            ARDUPILOT_STREAMS,
            ARDUPILOT_VELOCITY_STREAMS,
            PX4_STREAMS,
            PX4_VELOCITY_STREAMS,
            MavlinkLink,
            StreamMessage,
            StreamRequest,
        )
        from companion.io.signing import allowed_senders, load_signing_key

        cfg = self.cfg
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, self.stop.set)
        # a key anyone else could read is refused (ConfigError) before the log is opened
        key = load_signing_key(cfg.autopilot.signing_key_file) if cfg.autopilot.signing_key_file else None
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self.recorder = Recorder(
            str(self.log_path),
            chunk_duration_s=cfg.record.chunk_duration_s,
            max_bytes=cfg.record.max_bytes,
            background=True,  # a writer thread compresses and writes: the loop only queues
        )
        self.recorder.write_config(self.config_text, self.t_ns())
        ap = cfg.autopilot
        streams: tuple[StreamRequest, ...] = (
            PX4_STREAMS if ap.flavour is AutopilotFlavour.PX4 else ARDUPILOT_STREAMS
        )
        if cfg.engage.trigger is EngageTrigger.RC:
            streams = (*streams, StreamRequest(StreamMessage.RC_CHANNELS, RC_STREAM_HZ))
        if cfg.velocity.source is not VelocitySource.DRAG:  # its velocity and whether it is aided
            px4 = ap.flavour is AutopilotFlavour.PX4
            streams = (*streams, *(PX4_VELOCITY_STREAMS if px4 else ARDUPILOT_VELOCITY_STREAMS))
        try:
            async with MavlinkLink(
                ap.url,
                source_component=ap.own_component_id,
                target_system=ap.system_id,
                target_component=ap.component_id,
                streams=streams,
                signing_key=key,
                allowed_senders=allowed_senders(ap.allowed_senders, ap.system_id),
                clock=self.clock,
            ) as link:
                link.on_sample(self.on_sample)
                link.subscribe(self.on_message)
                link.on_command(self.on_command)
                link.on_rejection(lambda r: self.event("link_rejected", r.describe(), Severity.WARNING))
                self.link = link
                if ap.flavour is AutopilotFlavour.ARDUPILOT:
                    self.adapter = ArduPilotAdapter(
                        link,
                        ArduPilotConfig(allow_set_guid_options=ap.allow_set_guid_options),
                        clock=self.clock,
                        on_param_set=lambda p: self.event(
                            "autopilot_param_set", f"{p.name} {p.was:g} -> {p.now:g} ({p.allowed_by})"
                        ),
                    )
                else:
                    from companion.io.px4 import Px4Adapter

                    self.adapter = Px4Adapter(ap.mavsdk_url or ap.url, clock=self.clock)
                await self.adapter.connect(timeout_s=15.0)
                await self.check_setpoint_timeout(link)
                boost = bool(getattr(self.adapter, "angle_boost_enabled", False))
                model = cfg.thrust_model(autopilot_tilt_compensation=boost)
                self.supervisor.thrust_model = await self.seeded_thrust_model(link, model)
                self.event(
                    "connected", f"{ap.flavour.value} on {ap.url}; angle boost {'on' if boost else 'off'}"
                )
                # before flying: a full collection then walks only what the flight made, not the start
                frozen = freeze_startup_heap()
                log.info("%d objects of the start frozen out of garbage collection", frozen)
                sd_notify("READY=1")
                await self.fly(link)
        except AutopilotError as exc:
            self.event("autopilot_error", str(exc), Severity.ERROR)
            self.state.exit_reason = str(exc)
            return 3
        finally:
            if self.adapter is not None:
                with contextlib.suppress(Exception):
                    await self.adapter.close()
            self.record_pending()
            self.recorder.close()
        return 3 if self.state.failed else 0

    async def check_setpoint_timeout(self, link: Any) -> None:
        """Refuse to fly (AutopilotError) on an autopilot that would fly a lost link's last setpoint long."""
        from companion.io.params import SETPOINT_TIMEOUT_PARAM, ensure_setpoint_timeout

        ap = self.cfg.autopilot
        name = SETPOINT_TIMEOUT_PARAM[ap.flavour.value]
        now, was = await ensure_setpoint_timeout(
            link, ap.flavour, ap.max_setpoint_timeout_s, ap.allow_set_setpoint_timeout, timeout_s=5.0
        )
        if was is not None:
            self.event("autopilot_param_set", f"{name} {was:g} -> {now:g} s (allow_set_setpoint_timeout)")
        else:
            self.event("autopilot_param", f"{name} is {now:g} s (at most {ap.max_setpoint_timeout_s:g} s)")

    async def seeded_thrust_model(self, link: Any, model: ThrustModel) -> ThrustModel:
        """The thrust model with the autopilot's own hover throttle (PX4 MPC_THR_HOVER, ArduCopter
        MOT_THST_HOVER) as the estimator's seed, said in the log; the configured one when it is not
        read, not answered, or not a hover throttle (``hover_seed``)."""
        from companion.io.params import HOVER_THROTTLE_PARAM, read_hover_throttle

        section = self.cfg.hover_estimation
        if not section.seed_from_autopilot:
            return model
        name = HOVER_THROTTLE_PARAM[self.cfg.autopilot.flavour.value]
        reported: float | None = None
        why = ""
        try:
            reported = await read_hover_throttle(link, self.cfg.autopilot.flavour, timeout_s=1.0)
        except AutopilotError as exc:
            why = str(exc)
        seed = hover_seed(
            model.hover_throttle,
            reported,
            name,
            section.warn_fraction,
            (model.throttle_min, model.throttle_max),
            why_missing=why,
        )
        if not section.enabled:
            self.event("hover_throttle_seed", f"{seed.message}; not used: hover_estimation is off")
            return model
        self.event("hover_throttle_seed", seed.message, Severity.WARNING if seed.warning else Severity.INFO)
        return replace(model, hover_throttle=seed.hover_throttle)

    async def fly(self, link: Any) -> None:
        """Run the tasks until told to stop, and hand back if still engaged."""
        sources = self.open_sources()
        async with asyncio.TaskGroup() as tg:
            tasks = [tg.create_task(self.camera_task(source)) for source in sources]
            tasks.append(tg.create_task(self.health_task()))
            tasks.append(tg.create_task(self.pipeline_task()))
            tasks.append(tg.create_task(self.engagement_task()))
            await self.stop.wait()
            for task in tasks:
                task.cancel()
        self.record_pending()
        await self.hand_back_on_stop()

    async def hand_back_on_stop(self) -> None:
        """Stopped by a signal while engaged: log the end of control as every other end is logged (a
        ``disengaged`` event, before the log closes), then hand back: altitude hold, else land."""
        if not self.state.engaged or self.adapter is None:
            return
        why = f"{Disengagement.STOPPED.value}: stopped by a signal; handing control back"
        ended = LogEvent(EventKind.DISENGAGED, why, Severity.WARNING)
        await self.carry_out([ended, *self.supervisor.hand_back()])

    def open_sources(self) -> list[CameraSource]:
        """One source per distinct URL (a SITL stream or a log carries several cameras)."""
        by_url: dict[str, list[int]] = {}
        for i, c in enumerate(self.cfg.cameras):
            by_url.setdefault(c.source, []).append(i)
        return [
            open_camera_source(url, [(i, self.cfg.cameras[i]) for i in indices], self.clock)
            for url, indices in by_url.items()
        ]
