"""``companion run``: the asyncio shell that flies the core on the vehicle (or against the SITL).

Tasks, in one ``TaskGroup``: one per camera (frames in), the MAVLink link's samples (IMU, baro,
the autopilot's attitude; the link runs its own reader), the pipeline (a step per frame period),
the setpoint sender (at the configured rate, only fresh setpoints), engagement, and health
(systemd ``READY=1``, ``WATCHDOG=1`` only while every input is fresh, ``STATUS=``). Every wait
has a timeout. SIGTERM/SIGINT hand control back to the autopilot (altitude hold, else land),
close the log, and exit 0. Nothing is armed; engagement needs healthy inputs, and a setpoint
computed from stale data is never sent: the guard sends a level hold instead, and hands back if
that lasts.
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
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from companion.config import AutopilotFlavour, CompanionConfig, EngageTrigger, GuardReaction
from companion.control.setpoint import AttitudeSetpoint, ThrustModel, thrust_vector_to_setpoint
from companion.errors import CompanionError
from companion.estimation import EkfConfig
from companion.geometry import E3, GRAVITY_M_S2, quat_to_rotation, rotation_to_euler
from companion.io.autopilot import AutopilotAdapter, AutopilotError, HoldMode
from companion.measurements import BaroSample, Frame, ImuSample
from companion.optics.aperture import Aperture
from companion.optics.camera import CameraModel, mount_rotation
from companion.pipeline import ApertureConfig, Pipeline, PipelineConfig, PipelineInputs, axis_from_heading
from companion.record import Recorder, Severity

log = logging.getLogger("companion")


class CameraSource(Protocol):
    """Frames of one or more cameras, stamped at exposure on the companion's clock."""

    def frames(self) -> AsyncIterator[Frame]:
        """Frames as they arrive (raises on a source that cannot be opened)."""
        ...

    async def close(self) -> None:
        """Release the device or connection."""
        ...


class SitlCameraSource:
    """The SITL's loopback frame stream (``sitl://HOST:PORT``), camera ids in config order."""

    def __init__(self, host: str, port: int, camera_ids: dict[int, int]) -> None:
        from companion.io.frame_stream import FrameStreamClient

        self._client = FrameStreamClient(host, port, read_timeout_s=2.0)
        self._ids = camera_ids  # stream camera id → config camera index

    async def frames(self) -> AsyncIterator[Frame]:
        """The stream's frames, re-numbered to the config's cameras; others are dropped."""
        async for frame in self._client:
            index = self._ids.get(frame.camera_id)
            if index is not None:
                yield Frame(index, frame.t_exposure_s, frame.image, frame.seq)

    async def close(self) -> None:
        """Close the connection."""
        await self._client.aclose()


class V4l2CameraSource:
    """A V4L2 camera through OpenCV; each read runs off the event loop with a timeout."""

    def __init__(
        self, device: str, index: int, width: int, height: int, rate_hz: float, clock: Callable[[], float]
    ) -> None:
        import cv2

        self._cap = cv2.VideoCapture(device, cv2.CAP_V4L2)
        if not self._cap.isOpened():
            raise CompanionError(
                f"camera {device}: cannot open it (is it connected, and readable by this user?)"
            )
        self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        self._cap.set(cv2.CAP_PROP_FPS, rate_hz)
        self._index, self._clock, self._period = index, clock, 1.0 / rate_hz
        self._seq = 0

    def _read(self) -> tuple[float, Any] | None:
        import cv2

        ok, image = self._cap.read()
        t = self._clock()  # the capture instant; the config's latency maps it to the exposure
        if not ok or image is None:
            return None
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        return t, grey

    async def frames(self) -> AsyncIterator[Frame]:
        """Frames until the device fails; a read slower than 5 periods is an error."""
        while True:
            got = await asyncio.wait_for(asyncio.to_thread(self._read), timeout=5 * self._period + 0.5)
            if got is None:
                raise CompanionError("camera read failed")
            self._seq += 1
            yield Frame(self._index, got[0], np.ascontiguousarray(got[1], dtype=np.uint8), self._seq)

    async def close(self) -> None:
        """Release the device."""
        self._cap.release()


def camera_models(cfg: CompanionConfig) -> list[CameraModel]:
    """The companion's calibrated cameras."""
    out = []
    for c in cfg.cameras:
        if c.hfov_deg is not None:
            out.append(
                CameraModel.from_hfov(
                    c.width_px,
                    c.height_px,
                    math.radians(c.hfov_deg),
                    mount=c.mount,
                    distortion=c.distortion,
                    latency_s=c.latency_s,
                    name=c.name,
                )
            )
        else:
            assert c.fx_px is not None
            out.append(
                CameraModel(
                    c.width_px,
                    c.height_px,
                    c.fx_px,
                    c.fy_px or c.fx_px,
                    c.cx_px if c.cx_px is not None else 0.5 * (c.width_px - 1),
                    c.cy_px if c.cy_px is not None else 0.5 * (c.height_px - 1),
                    c.distortion,
                    mount_rotation(c.mount),
                    c.latency_s,
                    c.name,
                )
            )
    return out


def build_pipeline(cfg: CompanionConfig, thrust_model: ThrustModel, yaw_rad: float) -> Pipeline:
    """The core for this engagement: apertures fixed in NED at the heading of engagement."""
    cameras = camera_models(cfg)
    names = [c.name for c in cfg.cameras]
    apertures = []
    for a in cfg.apertures:
        axis = axis_from_heading(a.direction, yaw_rad)
        apertures.append(
            ApertureConfig(names.index(a.camera), Aperture.around(axis, math.radians(a.theta0_deg)))
        )
    v = cfg.vehicle
    ekf = EkfConfig(
        rotor_drag_1_s=v.rotor_drag_1_s, vertical_drag_1_s=v.vertical_drag_1_s, fuse_autopilot_attitude=True
    )
    pc = PipelineConfig(tuple(cameras), tuple(apertures), cfg.law_config(), thrust_model, yaw_rad, ekf=ekf)
    return Pipeline(pc, np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0]))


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


@dataclass
class DaemonState:
    """What the tasks share (one event loop: no locks needed)."""

    imu: list[ImuSample] = field(default_factory=list)
    baro: list[BaroSample] = field(default_factory=list)
    attitude: list[tuple[float, np.ndarray]] = field(default_factory=list)
    frames: list[Frame] = field(default_factory=list)
    last_imu_s: float = -math.inf
    last_frame_s: float = -math.inf
    last_attitude_q: np.ndarray | None = None
    setpoint: AttitudeSetpoint | None = None
    setpoint_t_s: float = -math.inf
    engaged: bool = False
    guard_since_s: float | None = None
    guard_reason: str = ""
    setpoints_sent: int = 0
    exit_reason: str = ""
    failed: bool = False  # stopped by a failure (not a signal or a deliberate hand-back): exit 3
    pseudo_distance_m: float = math.nan


class Daemon:
    """One run of the companion: connect, engage, fly, hand back."""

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
        self.stop = asyncio.Event()
        directory = cfg.record.directory
        self.log_path = log_path or directory / time.strftime("flight-%Y%m%d-%H%M%S.mcap")
        self.recorder: Recorder | None = None
        self.pipeline: Pipeline | None = None
        self.adapter: AutopilotAdapter | None = None
        self.thrust_model: ThrustModel | None = None
        self.hold: AttitudeSetpoint | None = None
        self.engaged_at_s = math.inf
        self.link: Any = None
        self.first_setpoint = asyncio.Event()

    def t_ns(self) -> int:
        """Now on the companion's clock, in ns, for the log."""
        return round(self.clock() * 1e9)

    def event(self, kind: str, message: str, severity: Severity = Severity.INFO) -> None:
        """Log an event to the journal and the flight log, and tell the GCS (STATUSTEXT)."""
        log.log(logging.WARNING if severity >= Severity.WARNING else logging.INFO, "%s: %s", kind, message)
        if self.recorder is not None:
            self.recorder.write_event(kind, message, self.t_ns(), severity)
        if self.link is not None:
            # MAV_SEVERITY: 3 error, 4 warning, 6 info
            level = 3 if severity >= Severity.ERROR else (4 if severity >= Severity.WARNING else 6)
            with contextlib.suppress(Exception):
                self.link.mav.statustext_send(level, f"companion {kind}: {message}"[:50].encode())

    # ------------------------------------------------------------------ inputs
    def on_sample(self, sample: Any) -> None:
        """A decoded MAVLink sample: queue it for the pipeline and record it."""
        if isinstance(sample, ImuSample):
            self.state.imu.append(sample)
            self.state.last_imu_s = self.clock()
            if self.recorder is not None:
                self.recorder.write_imu(sample, self.t_ns())
        elif isinstance(sample, BaroSample):
            self.state.baro.append(sample)
            if self.recorder is not None:
                self.recorder.write_baro(sample, self.t_ns())
        elif hasattr(sample, "q_body_to_ned"):
            q = np.asarray(sample.q_body_to_ned, dtype=np.float64)
            self.state.attitude.append((float(sample.t_s), q))
            self.state.last_attitude_q = q

    async def camera_task(self, source: CameraSource) -> None:
        """Frames in, recorded, queued for the pipeline."""
        try:
            async for frame in source.frames():
                self.state.frames.append(frame)
                self.state.last_frame_s = self.clock()
                if self.recorder is not None:
                    self.recorder.write_frame(frame, self.t_ns())
                if self.stop.is_set():
                    return
        except CompanionError as exc:  # the frames stop: the guard sees a stale camera and reacts
            self.event("camera_lost", str(exc), Severity.ERROR)
        finally:
            await source.close()

    # ------------------------------------------------------------------ core and control
    def inputs_fresh(self) -> tuple[bool, str]:
        """Whether the IMU and the cameras are fresh enough to fly on."""
        now, g = self.clock(), self.cfg.guard
        if now - self.state.last_imu_s > g.stale_imu_s:
            return False, f"IMU stale ({now - self.state.last_imu_s:.2f} s)"
        if now - self.state.last_frame_s > g.stale_camera_s:
            return False, f"camera stale ({now - self.state.last_frame_s:.2f} s)"
        return True, ""

    async def pipeline_task(self, rest_until_s: float) -> None:
        """Step the core once per camera period with what arrived."""
        period = 1.0 / max(c.rate_hz for c in self.cfg.cameras)
        while not self.stop.is_set():
            await asyncio.sleep(period)
            if self.pipeline is None:
                continue
            s = self.state
            imu, baro, frames, att = s.imu, s.baro, s.frames, s.attitude
            s.imu, s.baro, s.frames, s.attitude = [], [], [], []
            at_rest = self.clock() < rest_until_s
            if self.pipeline.ekf is not None:
                for t_att, q in att:
                    self.pipeline.ekf.update_autopilot_attitude(t_att, q)
            out = self.pipeline.step(PipelineInputs(self.clock(), frames, imu, baro), at_rest=at_rest)
            s.pseudo_distance_m = out.telemetry.pseudo_distance_m
            if out.setpoint is not None:
                s.setpoint, s.setpoint_t_s = out.setpoint, self.clock()
                self.first_setpoint.set()
            if self.recorder is not None:
                tel = out.telemetry
                self.recorder.write_telemetry(
                    {
                        "guard": tel.guard.value,
                        "reason": tel.reason,
                        "pseudo_distance_m": tel.pseudo_distance_m,
                        "v_ned_m_s": list(tel.v_ned_m_s),
                        "down_m": tel.down_m,
                        "apertures": [a.__dict__ for a in tel.apertures],
                    },
                    self.t_ns(),
                )

    def choose_setpoint(self) -> AttitudeSetpoint:
        """The fresh setpoint of the core, or the guard's reaction."""
        s, g = self.state, self.cfg.guard
        fresh, why = self.inputs_fresh()
        now = self.clock()
        too_close = s.pseudo_distance_m < g.min_clearance_m  # nan compares False
        if too_close:
            why = f"estimated distance {s.pseudo_distance_m:.2f} m below the floor {g.min_clearance_m} m"
        if fresh and not too_close and s.setpoint is not None and now - s.setpoint_t_s <= g.stale_camera_s:
            if s.guard_since_s is not None:
                self.event("guard_cleared", f"after {now - s.guard_since_s:.2f} s")
            s.guard_since_s = None
            return s.setpoint
        reason = why or "no fresh setpoint from the pipeline"
        if s.guard_since_s is None:
            s.guard_since_s, s.guard_reason = now, reason
            self.event("guard", reason, Severity.WARNING)
        assert self.hold is not None and self.thrust_model is not None
        reaction = g.low_clearance if too_close else (g.stale_input if not fresh else g.no_flow)
        if reaction is GuardReaction.CLIMB:
            # a small upward push above hover: the autopilot's own damping limits the climb rate
            m = self.thrust_model.mass_kg
            return thrust_vector_to_setpoint(
                m * (GRAVITY_M_S2 + 0.5 * g.climb_rate_m_s) * E3, self.cfg_yaw(), self.thrust_model
            )
        return self.hold

    def cfg_yaw(self) -> float:
        """The commanded heading."""
        return self.pipeline.config.yaw_rad if self.pipeline is not None else 0.0

    async def setpoint_task(self) -> None:
        """Send setpoints at the configured rate while engaged; hand back if the guard lasts."""
        period = 1.0 / self.cfg.autopilot.setpoint_rate_hz
        assert self.adapter is not None
        while not self.stop.is_set():
            await asyncio.sleep(period)
            if not self.state.engaged:
                continue
            if not self.adapter.state().engaged and self.clock() - self.engaged_at_s > 3.0:
                self.event(
                    "disengaged",
                    f"the autopilot left control mode ({self.adapter.state().mode})",
                    Severity.WARNING,
                )
                self.state.engaged = False
                continue
            sp = self.choose_setpoint()
            since = self.state.guard_since_s
            if since is not None and self.clock() - since > self.cfg.guard.hand_back_after_s:
                self.event(
                    "hand_back",
                    f"guard for {self.clock() - since:.1f} s: {self.state.guard_reason}",
                    Severity.WARNING,
                )
                self.state.exit_reason = "guard hand-back"
                self.stop.set()
                return
            try:
                await self.adapter.send_setpoint(sp)
            except (AutopilotError, ValueError) as exc:  # one bad send must not end the flight
                self.event("setpoint_refused", str(exc), Severity.WARNING)
                continue
            self.state.setpoints_sent += 1
            if self.recorder is not None:
                self.recorder.write_setpoint(sp, self.t_ns())

    async def health_task(self) -> None:
        """systemd watchdog and status while the inputs are fresh."""
        while not self.stop.is_set():
            await asyncio.sleep(1.0)
            fresh, why = self.inputs_fresh()
            if fresh:
                sd_notify("WATCHDOG=1")
            mode = self.adapter.state().mode if self.adapter else "?"
            sd_notify(
                f"STATUS={'engaged' if self.state.engaged else 'waiting'}, {mode}, "
                f"{self.state.setpoints_sent} setpoints{'' if fresh else ', ' + why}"
            )
            if self.recorder is not None:
                self.recorder.flush()

    # ------------------------------------------------------------------ the run
    async def run(self) -> int:
        """Connect, engage on the trigger, fly until told to stop, hand back. Exit code."""
        from companion.io.ardupilot import ArduPilotAdapter, ArduPilotConfig
        from companion.io.mavlink_link import ARDUPILOT_STREAMS, PX4_STREAMS, MavlinkLink

        cfg = self.cfg
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, self.stop.set)
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self.recorder = Recorder(
            str(self.log_path), chunk_duration_s=cfg.record.chunk_duration_s, max_bytes=cfg.record.max_bytes
        )
        self.recorder.write_config(self.config_text, self.t_ns())
        key = cfg.autopilot.signing_key_file.read_bytes() if cfg.autopilot.signing_key_file else None
        ap = cfg.autopilot
        streams = PX4_STREAMS if ap.flavour is AutopilotFlavour.PX4 else ARDUPILOT_STREAMS
        try:
            async with MavlinkLink(
                ap.url,
                source_component=ap.own_component_id,
                target_system=ap.system_id,
                target_component=ap.component_id,
                streams=streams,
                signing_key=key,
                clock=self.clock,
            ) as link:
                link.on_sample(self.on_sample)
                self.link = link
                if ap.flavour is AutopilotFlavour.ARDUPILOT:
                    self.adapter = ArduPilotAdapter(
                        link,
                        ArduPilotConfig(allow_set_guid_options=ap.allow_set_guid_options),
                        clock=self.clock,
                    )
                else:
                    from companion.io.px4 import Px4Adapter

                    self.adapter = Px4Adapter(ap.mavsdk_url or ap.url, clock=self.clock)
                await self.adapter.connect(timeout_s=15.0)
                boost = bool(getattr(self.adapter, "angle_boost_enabled", False))
                self.thrust_model = cfg.thrust_model(autopilot_tilt_compensation=boost)
                self.event(
                    "connected", f"{ap.flavour.value} on {ap.url}; angle boost {'on' if boost else 'off'}"
                )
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
            self.recorder.close()
        return 3 if self.state.failed else 0

    async def fly(self, link: Any) -> None:
        """Wait for healthy inputs, engage, fly, and hand back when told to stop."""
        cfg = self.cfg
        sources = self.open_sources()
        rest_s = cfg.engage.rest_s
        async with asyncio.TaskGroup() as tg:
            tasks = [tg.create_task(self.camera_task(source)) for source in sources]
            tasks.append(tg.create_task(self.health_task()))
            tasks.append(tg.create_task(self.engage_when_ready(rest_s)))
            await self.stop.wait()
            for task in tasks:
                task.cancel()
        if self.state.engaged and self.adapter is not None:
            await self.hand_back()

    def open_sources(self) -> list[CameraSource]:
        """One source per distinct URL (a SITL stream carries several cameras)."""
        by_url: dict[str, list[int]] = {}
        for i, c in enumerate(self.cfg.cameras):
            by_url.setdefault(c.source, []).append(i)
        sources: list[CameraSource] = []
        for url, indices in by_url.items():
            if url.startswith("sitl://"):
                host, _, port = url.removeprefix("sitl://").rpartition(":")
                sources.append(SitlCameraSource(host, int(port), {k: i for k, i in enumerate(indices)}))
            elif url.startswith("v4l2://"):
                c = self.cfg.cameras[indices[0]]
                sources.append(
                    V4l2CameraSource(
                        url.removeprefix("v4l2://"),
                        indices[0],
                        c.width_px,
                        c.height_px,
                        c.rate_hz,
                        self.clock,
                    )
                )
            else:
                raise CompanionError(
                    f"camera source {url!r}: expected sitl://HOST:PORT or v4l2:///dev/videoN"
                )
        return sources

    async def engage_when_ready(self, rest_s: float) -> None:
        """Engage on the trigger once inputs are healthy, after the estimator's rest."""
        assert self.adapter is not None and self.thrust_model is not None
        deadline = self.clock() + 30.0
        while not self.inputs_fresh()[0] or self.state.last_attitude_q is None:
            if self.clock() > deadline:
                self.event(
                    "not_ready", f"inputs never became healthy: {self.inputs_fresh()[1]}", Severity.ERROR
                )
                self.state.exit_reason = "inputs never healthy"
                self.state.failed = True
                self.stop.set()
                return
            await asyncio.sleep(0.05)
        _, _, yaw = rotation_to_euler(quat_to_rotation(self.state.last_attitude_q))
        if isinstance(self.cfg.engage.forward, float):
            yaw = math.radians(self.cfg.engage.forward)
        self.pipeline = build_pipeline(self.cfg, self.thrust_model, yaw)
        self.hold = thrust_vector_to_setpoint(
            self.thrust_model.mass_kg * GRAVITY_M_S2 * E3, yaw, self.thrust_model
        )
        rest_until = self.clock() + rest_s
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self.pipeline_task(rest_until))
            await asyncio.sleep(rest_s)
            # wait for the core's first setpoint
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.first_setpoint.wait(), timeout=5.0)
            if self.state.setpoint is None:
                self.event("not_ready", "the pipeline gave no setpoint: no flow seen", Severity.ERROR)
                self.state.exit_reason = "no flow seen"
                self.state.failed = True
                self.stop.set()
                return
            if self.cfg.engage.trigger is not EngageTrigger.AT_START:
                self.event(
                    "engage", f"trigger {self.cfg.engage.trigger.value} is not built yet", Severity.ERROR
                )
                self.stop.set()
                return
            try:
                await self.adapter.engage(self.state.setpoint, timeout_s=5.0)
            except AutopilotError as exc:
                self.event("engage_refused", str(exc), Severity.ERROR)
                self.state.exit_reason = f"engage refused: {exc}"
                self.state.failed = True
                self.stop.set()
                return
            self.state.engaged = True
            self.engaged_at_s = self.clock()
            self.event("engaged", f"heading {math.degrees(yaw):.1f}°")
            tg.create_task(self.setpoint_task())
            await self.stop.wait()

    async def hand_back(self) -> None:
        """Release control: altitude hold, else land."""
        assert self.adapter is not None
        for hold in (HoldMode.ALTITUDE_HOLD, HoldMode.LAND):
            try:
                await self.adapter.release(hold, timeout_s=3.0)
                self.event("released", f"control handed back ({hold.value})")
                self.state.engaged = False
                return
            except AutopilotError as exc:
                self.event("release_refused", str(exc), Severity.WARNING)
        self.event(
            "release_failed",
            "the autopilot took neither hold nor land; its failsafe will act",
            Severity.ERROR,
        )
