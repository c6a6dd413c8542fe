"""The core: frames, IMU and barometer samples in; an attitude + thrust setpoint and its explanation out.

``Pipeline.step`` is synchronous, deterministic and does no I/O: time comes in with the samples.
Per step, in time order:
1. the IMU and barometer samples go to the EKF (``companion.estimation``), then the autopilot's
   velocity samples that the configured source passes (``companion.estimation.velocity_source``:
   none for ``drag``; while aided for ``autopilot`` and ``auto``), each compared with the EKF's
   history at its own instant; with ``autopilot`` and no aided sample there is no setpoint;
2. each camera's new frame is tracked against that camera's frame ``baseline_frames`` periods
   back, for every aperture it hosts (``companion.optics.tracker``), with the attitudes at the
   two exposure instants taken from the EKF's state history (latency compensated by the stamps);
3. each aperture's bearing pairs give its derotated average flow ``ŵi`` (eq 10–12);
4. the configured law turns the apertures' latest flows and the EKF's velocity into a thrust
   vector and a setpoint (``companion.control.law``).
When a flow cannot be measured (no previous frame, no texture, out of view) that aperture is
reported and left out; when no aperture has a fresh flow, or the estimate is not ready, there is
no setpoint and the guard state says why — the shell holds or hands back, never flies on stale data.
An estimate the airframe cannot have (``companion.estimation.ekf.implausibility``: faster than it
flies, or its velocity or tilt sigma blown up) is never given to the law: no setpoint, and the
telemetry flags it (``estimate_implausible``) so that the guard reacts as to a non-finite estimate —
finite values alone do not make an estimate true (a forced re-fusion once sent v_D to −133 m/s).
A camera whose latest frame is not usable (not of its size or type, blank, frozen, stamped outside
the estimator's history), or that sends none usable for ``max_flow_age_s``, is *blind*, and then
there is no setpoint either: a multi-aperture law flown on the other cameras' apertures takes the
blind ones' terrain as far away, and older flows flown with the velocity of now no longer match it
while the vehicle accelerates (the fault matrix's corner rows with black frames in a climb).
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.control.hover_throttle import HoverEstimate, HoverEstimatorConfig, HoverThrottleEstimator
from companion.control.law import LawConfig, LawKind, LawOutput, TerrainFollower
from companion.control.setpoint import AttitudeSetpoint, ThrustModel
from companion.control.slope_schedule import SlopeSettings
from companion.control.slope_watch import SlopeTelemetry, SlopeWatch
from companion.errors import EstimationError
from companion.estimation import Ekf, EkfConfig, EkfState, attitude_from_gravity
from companion.estimation.ekf import Implausible, Outcome, implausibility
from companion.estimation.velocity_source import (
    VelocityInUse,
    VelocitySelector,
    VelocitySource,
    VelocitySourceConfig,
    VelocitySwitch,
)
from companion.geometry import Vec3, quat_to_rotation
from companion.measurements import AutopilotVelocitySample, BaroSample, Frame, ImuSample
from companion.optics.aperture import Aperture
from companion.optics.average_flow import AverageFlow, FlowPoints, average_flows
from companion.optics.camera import CameraModel
from companion.optics.tracker import (
    ApertureTracks,
    CoarseImages,
    FrameError,
    TrackerConfig,
    TrackStatus,
    checked_image,
    coarse_image,
    track_pair,
)

LAW_REFUSED = "law refused"  # the reason's start when a non-finite estimate reached the law
IMPLAUSIBLE = "implausible estimate"  # the reason's start when the estimate cannot be the vehicle's
# a frame whose grey levels (every 8th pixel each way) vary less than this is blank: a sensor's
# noise alone is ~1-2 levels, a lit scene, even a hazy sky, varies by more
BLANK_STD_GREY = 2.0


class ApertureStatus(enum.Enum):
    """What an aperture's latest frame gave: a flow to fly on, or why not."""

    OK = "ok"
    PARTIAL = "partial"  # flown on with the others, its cap seen in part (multi-aperture laws only)
    # the tracker's verdicts (``TrackStatus``)
    NO_PREVIOUS_FRAME = "no_previous_frame"
    OUT_OF_VIEW = "out_of_view"
    LOW_TEXTURE = "low_texture"
    LOST = "lost"
    INCONSISTENT = "inconsistent"
    # the average flow's
    TOO_FEW_POINTS = "too_few_points"  # the fit had too few points to solve
    PARTIAL_VIEW = "partial_view"  # too few inliers over the cap's directions: not flown
    # the camera's frame, refused before tracking (the camera is blind)
    FROZEN_FRAME = "frozen_frame"  # it repeated its last image exactly
    BLANK_FRAME = "blank_frame"  # no contrast at all (black, saturated, a lens cap)
    BAD_FRAME = "bad_frame"  # not an image the camera takes (size, type)

    @classmethod
    def of_tracks(cls, status: TrackStatus) -> ApertureStatus:
        """The tracker's verdict as an aperture's status."""
        return cls(status.value)


class GuardState(enum.Enum):
    """Whether the pipeline's setpoint can be flown, and if not, why."""

    INITIALISING = "initialising"  # the EKF has not started, or is resting before flight
    NO_FLOW = "no_flow"  # no aperture has a fresh flow: no setpoint
    DEGRADED = "degraded"  # some apertures have no fresh flow, or are seen in part: flown on the others
    OK = "ok"


@dataclass(frozen=True)
class ApertureConfig:
    """An aperture hosted by one camera: its inertial axis and half-angle."""

    camera: int
    aperture: Aperture


@dataclass(frozen=True)
class HeightExcitation:
    """The law flown at a set-point distance ``d* s(t)``, ``s = 1 + a sin(2π t / T)``: vertical motion
    for the wind's observation (``companion.estimation.ekf``, "Observability: wind").

    Done by scaling the flows the law reads by ``1/s`` (so the pseudo-distance it regulates is
    ``d/s``): for a frozen ``s`` this is Proposition 1's law with ``d*`` → ``s d*`` and ``kP, kD`` →
    ``kP/s, kD/s``, so the guarantee (``d > 0``, ``d → s d*``) holds for each; slow against the
    loop (``T`` several times ``2π/ωn``) the distance follows ``s d* ≥ (1 − a) d*``.
    """

    amplitude: float
    period_s: float

    def __post_init__(self) -> None:
        if not (0.0 <= self.amplitude <= 0.3 and self.period_s > 0.0):
            raise ValueError(f"need 0 <= amplitude <= 0.3 and period_s > 0, got {self}")

    def scale(self, t_s: float) -> float:
        """``s(t)``: the set-point distance over ``d*``."""
        return 1.0 + self.amplitude * math.sin(2.0 * math.pi * t_s / self.period_s)


@dataclass(frozen=True)
class PipelineConfig:
    """Everything the core needs, fixed at engagement (axes are inertial: set from the heading then)."""

    cameras: tuple[CameraModel, ...]
    apertures: tuple[ApertureConfig, ...]
    law: LawConfig
    thrust_model: ThrustModel
    yaw_rad: float
    ekf: EkfConfig = field(default_factory=EkfConfig)
    # the tracker searches the motion of baseline_frames periods (0.04 rad per period, as its default)
    tracker: TrackerConfig = field(default_factory=lambda: TrackerConfig(max_flow_rad=0.16))
    max_flow_age_s: float = 0.25  # a flow older than this is not flown on
    # inliers over the cap's sampled directions below which a flow is not used; in a multi-aperture
    # law a cap whose inliers and in-view textureless directions reach it is used as a partial view
    min_coverage: float = 0.5
    # track against the frame this many periods back (0.16 s at 25 Hz): at d* = 5 m on 160×120 images a
    # frame moves ~0.5 px, so LK's ~0.05 px error is 10 % a point; four periods make it a few %
    baseline_frames: int = 4
    slope: SlopeSettings | None = None  # the terrain's tilt estimated, and the gains scheduled on it
    # the estimator's velocity: the drag's, or the autopilot's while aided (``velocity_source``)
    velocity: VelocitySourceConfig = field(default_factory=VelocitySourceConfig)
    # the hover throttle learnt in flight, seeded from ``thrust_model`` (off unless the config says)
    hover: HoverEstimatorConfig = field(default_factory=lambda: HoverEstimatorConfig(enabled=False))
    height_excitation: HeightExcitation | None = None  # for the wind's observation (None: none)

    def __post_init__(self) -> None:
        for a in self.apertures:
            if not 0 <= a.camera < len(self.cameras):
                raise ValueError(f"an aperture names camera {a.camera}, but there are {len(self.cameras)}")
        if not self.apertures:
            raise ValueError("the pipeline needs at least one aperture")
        fuses = self.velocity.source is not VelocitySource.DRAG
        if fuses != self.ekf.fuse_autopilot_velocity:
            raise ValueError(
                f"velocity source {self.velocity.source.value} needs ekf.fuse_autopilot_velocity {fuses}"
            )


@dataclass(frozen=True)
class InFlightStart:
    """What the autopilot said of the vehicle when the core started in the air: the EKF starts from it.

    ``v_ned_m_s`` None: the autopilot sent no velocity (the EKF starts at zero, its sigma that of a
    velocity it does not know, ``EkfConfig.recovery_velocity_std_m_s``)."""

    q_body_to_ned: tuple[float, float, float, float]
    v_ned_m_s: tuple[float, float, float] | None


@dataclass(frozen=True)
class ApertureTelemetry:
    """One aperture's latest measurement."""

    status: ApertureStatus
    t_s: float  # the flow's instant (midpoint of the exposures), nan if none
    w_ned_1_s: tuple[float, float, float]
    points: int
    inliers: int


@dataclass(frozen=True)
class Telemetry:
    """What explains a setpoint: per-aperture flows, β, pseudo-distance, EKF state, guard state."""

    t_s: float
    guard: GuardState
    reason: str
    apertures: tuple[ApertureTelemetry, ...]
    beta_ned: tuple[float, float, float] | None
    pseudo_distance_m: float
    q_body_to_ned: tuple[float, float, float, float]
    v_ned_m_s: tuple[float, float, float]
    down_m: float
    law_refused: bool = False  # a non-finite estimate reached the law, which refused it
    estimate_implausible: bool = False  # the estimate cannot be the vehicle's: not given to the law
    # the IMU's white noise per sample as the estimator uses it (measured and bounded, or as
    # configured), and its accelerometer bias with the bias's sigma (nan without an estimator)
    accel_noise_std_frd_m_s2: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    gyro_noise_std_frd_rad_s: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    accel_bias_frd_m_s2: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    accel_bias_std_frd_m_s2: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    slope: SlopeTelemetry | None = None  # None: no slope settings, or no setpoint this step
    # what the estimator's velocity came from at this step, and how sure it is of it: the larger of
    # its north and east sigmas (nan without an estimator)
    velocity_source: VelocityInUse = VelocityInUse.DRAG
    velocity_std_m_s: float = math.nan
    # the hover throttle the law flies, the estimator's sigma, and whether it learnt this step (nan
    # and False with the estimation off)
    hover_throttle: float = math.nan
    hover_throttle_std: float = math.nan
    hover_learning: bool = False
    # the horizontal wind (NED x, y) the estimator holds and its sigma (nan without the wind state)
    wind_ned_m_s: tuple[float, float] = (math.nan, math.nan)
    wind_std_ned_m_s: tuple[float, float] = (math.nan, math.nan)


@dataclass(frozen=True)
class PipelineInputs:
    """What arrived since the last step, on the companion's time base."""

    t_s: float
    frames: Sequence[Frame] = ()
    imu: Sequence[ImuSample] = ()
    baro: Sequence[BaroSample] = ()
    known_normal_ned: Vec3 | None = None  # the terrain's normal, for the known-normal law (eq 15)
    velocity: Sequence[AutopilotVelocitySample] = ()  # the autopilot's velocity estimates
    # the shell flew the core's last setpoint for the whole period since it (not a guard's hold,
    # climb or hand-back, nor before engagement): only then does the hover throttle estimator learn
    setpoint_flown: bool = False


@dataclass(frozen=True)
class PipelineOutput:
    """The setpoint to send now (None: nothing safe to send) and its telemetry."""

    setpoint: AttitudeSetpoint | None
    telemetry: Telemetry
    law: LawOutput | None = None
    velocity_switches: tuple[VelocitySwitch, ...] = ()  # the velocity source changed in this step: log them


# one aperture's tracks of a step: (aperture, tracks, rotation between the exposures, attitude at the later)
_Tracked = tuple[int, ApertureTracks, NDArray[np.float64], NDArray[np.float64]]


@dataclass
class _CameraMemory:
    image: NDArray[np.uint8]
    t_stamp_s: float
    R_body_to_ned: NDArray[np.float64]
    coarse: NDArray[np.uint8] | None  # the image's coarse_image, when the tracker's probes need it


class Pipeline:
    """The companion's core; one instance per engagement."""

    def __init__(
        self, config: PipelineConfig, forward_ned: ArrayLike, in_flight: InFlightStart | None = None
    ) -> None:
        self.config = config
        self.in_flight = in_flight  # None: started on the ground (levelled from gravity, at rest)
        self.follower = TerrainFollower.engage(config.law, config.thrust_model, forward_ned)
        self._multi_aperture = config.law.kind is LawKind.MULTI_APERTURE and len(config.apertures) > 1
        self.ekf: Ekf | None = None
        self._cameras: dict[int, deque[_CameraMemory]] = {}
        self._flows: list[tuple[float, AverageFlow] | None] = [None] * len(config.apertures)
        self._status: list[ApertureStatus] = [ApertureStatus.NO_PREVIOUS_FRAME] * len(config.apertures)
        self._partial: list[bool] = [False] * len(config.apertures)
        self._by_camera: dict[int, list[int]] = {}
        for i, a in enumerate(config.apertures):
            self._by_camera.setdefault(a.camera, []).append(i)
        self._directions = [
            a.aperture.sample_directions_ned(config.tracker.n_points) for a in config.apertures
        ]
        # the tracker's config with each camera's window and pyramid written in, and its probe_scale
        # (0: no probes), at which its frames' coarse images are kept
        self._tracker = [config.tracker.resolved(c) for c in config.cameras]
        self._probe_scale = [t.probe_scale(c) for t, c in zip(self._tracker, config.cameras, strict=True)]
        self.frames_rejected = 0
        self.frozen_frames = 0  # of those: bit for bit the camera's last image again
        self.blank_frames = 0  # of those: blank (see BLANK_STD_GREY)
        self._usable_t: dict[int, float] = {}  # each camera's last usable exposure
        self._unusable: set[int] = set()  # the cameras whose latest frame was not usable
        self._implausible: Implausible | None = None  # this step's estimate, when it cannot be true
        self.slope: SlopeWatch | None = (
            None
            if config.slope is None
            else SlopeWatch(
                config.slope,
                config.law,
                [a.aperture for a in config.apertures],
                correlated_samples=float(config.baseline_frames),
            )
        )
        self.velocity = VelocitySelector(config.velocity)
        self.hover = (
            HoverThrottleEstimator(config.hover, config.thrust_model) if config.hover.enabled else None
        )
        self._hover_learnt = False  # the hover estimator fused a sample this step

    def reengaged(self, config: PipelineConfig, forward_ned: ArrayLike) -> Pipeline:
        """The core for a new engagement at ``config``'s heading: a fresh law, what is heading-free kept.

        The law starts afresh (its forward integral, reference velocity and eq 28 filter reset): what
        it integrated before engagement, while the autopilot flew, is no error of the companion's, and
        flown at once it tilts the vehicle by up to ``atan(vi_max_n / m g)`` in whatever direction it
        wound up. Kept: the estimator, the cameras' last frames (both heading-free) and the latest
        flow of each aperture the new config leaves unchanged (a flow is the scene's, not the law's),
        so that the rebuilt core gives a setpoint at its first step.
        """
        if len(config.cameras) != len(self.config.cameras):
            raise ValueError(
                f"a re-engaged core keeps the cameras: {len(config.cameras)} given, "
                f"{len(self.config.cameras)} kept"
            )
        new = Pipeline(config, forward_ned)
        new.ekf = self.ekf
        new.velocity = self.velocity
        if new.hover is not None and self.hover is not None:
            new.hover = self.hover  # what it learnt is the airframe's, not the engagement's
        new._cameras = self._cameras
        new._usable_t, new._unusable = self._usable_t, self._unusable
        new.frames_rejected, new.frozen_frames, new.blank_frames = (
            self.frames_rejected,
            self.frozen_frames,
            self.blank_frames,
        )
        for i, a in enumerate(config.apertures):
            for j, old in enumerate(self.config.apertures):
                if same_aperture(a, old):
                    new._flows[i], new._status[i], new._partial[i] = (
                        self._flows[j],
                        self._status[j],
                        self._partial[j],
                    )
                    if new.slope is not None and self.slope is not None:
                        kept = self.slope.estimates[j]
                        new.slope.estimates[i] = replace(kept, config=new.slope.estimates[i].config)
                    break
        unkept = [i for i, a in enumerate(config.apertures) if new._flows[i] is None]
        new._measure(new._retrack(unkept))
        return new

    def _retrack(self, indices: Sequence[int]) -> list[_Tracked]:
        """The tracks of the apertures ``indices`` between their cameras' kept frames (oldest, latest)."""
        tracked: list[_Tracked] = []
        for camera_id, hosted in self._by_camera.items():
            memory = self._cameras.get(camera_id)
            mine = [i for i in hosted if i in indices]
            if memory is None or len(memory) < 2 or not mine or camera_id in self._unusable:
                continue
            tracked += self._track_pair(camera_id, memory[0], memory[-1], mine)
        return tracked

    # -------------------------------------------------------------------------------- estimation
    def _start_ekf(self, first: ImuSample) -> None:
        """The estimator from the first IMU sample: levelled from gravity on the ground; in the air
        (where the accelerometer reads thrust, not gravity) from the autopilot's attitude and velocity."""
        start = self.in_flight
        if start is None:
            q0 = attitude_from_gravity(first.accel_frd_m_s2, self.config.yaw_rad)
            self.ekf = Ekf(self.config.ekf, first.t_s, q0)
            return
        c = self.config.ekf
        v0 = (0.0, 0.0, 0.0) if start.v_ned_m_s is None else start.v_ned_m_s
        sd = c.recovery_velocity_std_m_s if start.v_ned_m_s is None else None
        self.ekf = Ekf.seeded_in_flight(c, first.t_s, start.q_body_to_ned, v0, velocity_std_m_s=sd)

    def _estimate(self, inputs: PipelineInputs, at_rest: bool) -> None:
        hover = self.hover
        if hover is not None and not (inputs.setpoint_flown and not at_rest):
            hover.last_not_flown()
        self._hover_learnt = False
        events: list[tuple[float, int, ImuSample | BaroSample]] = [(s.t_s, 0, s) for s in inputs.imu]
        events += [(b.t_s, 1, b) for b in inputs.baro]
        events.sort(key=lambda e: (e[0], e[1]))
        for _, kind, sample in events:
            if kind == 0:
                assert isinstance(sample, ImuSample)
                if self.ekf is None:
                    if not (np.all(np.isfinite(sample.accel_frd_m_s2)) and np.isfinite(sample.t_s)):
                        continue
                    self._start_ekf(sample)
                    continue
                outcome = self.ekf.step_imu(sample, at_rest=at_rest)
                if hover is not None and outcome is Outcome.ACCEPTED and not at_rest:
                    hover.imu(sample.t_s, *self.ekf.thrust_accel_and_tilt())
                    self._hover_learnt = self._hover_learnt or hover.learning
            elif self.ekf is not None:
                assert isinstance(sample, BaroSample)
                self.ekf.update_baro(sample)
        self._fuse_velocity(inputs.velocity, inputs.t_s)

    def _fuse_velocity(self, samples: Sequence[AutopilotVelocitySample], t: float) -> None:
        """The autopilot's velocity samples the selector passes, fused (compared with the estimator's
        history at their own instants), and the estimator's prediction set to match the velocity in use."""
        fused = self.velocity.select(samples, t)
        ekf = self.ekf
        if ekf is None:
            return
        for f in fused:
            ekf.update_autopilot_velocity(f.sample.t_s, f.sample.v_ned_m_s, f.std_m_s)
        ekf.set_velocity_aided(self.velocity.in_use is VelocityInUse.AUTOPILOT)

    # -------------------------------------------------------------------------------- perception
    def _track(self, frame: Frame) -> list[_Tracked]:
        """Track ``frame`` against its camera's frame ``baseline_frames`` back: its apertures' tracks."""
        cfg = self.config
        if not 0 <= frame.camera_id < len(cfg.cameras) or self.ekf is None:
            self.frames_rejected += 1
            return []
        camera = cfg.cameras[frame.camera_id]
        t_exp = camera.exposure_time_s(frame.t_stamp_s)
        history = self.ekf.history
        if not history.covers(t_exp):
            self.frames_rejected += 1
            self._unusable.add(frame.camera_id)
            return []
        memory = self._cameras.setdefault(frame.camera_id, deque(maxlen=max(1, cfg.baseline_frames)))
        try:
            image = checked_image(camera, frame.image)
        except FrameError:  # a source's bug or a corrupt stream: not the camera's size or type
            unusable: ApertureStatus | None = ApertureStatus.BAD_FRAME
        else:
            unusable = self._unusable_reason(image, memory)
        if unusable is not None:  # dropped: its apertures see nothing, the camera is blind
            self.frames_rejected += 1
            self._unusable.add(frame.camera_id)
            for i in self._by_camera.get(frame.camera_id, []):
                self._status[i] = unusable
            return []
        self._usable_t[frame.camera_id] = t_exp
        self._unusable.discard(frame.camera_id)
        R1 = quat_to_rotation(history.attitude_at(t_exp))
        prev = memory[0] if memory else None  # the oldest kept: baseline_frames periods back
        k = self._probe_scale[frame.camera_id]
        small = coarse_image(image, k) if k else None
        current = _CameraMemory(image, t_exp, R1, small)
        memory.append(current)
        if prev is None:
            return []
        return self._track_pair(frame.camera_id, prev, current, self._by_camera.get(frame.camera_id, []))

    def _track_pair(
        self, camera_id: int, prev: _CameraMemory, current: _CameraMemory, indices: Sequence[int]
    ) -> list[_Tracked]:
        """The tracks of the apertures ``indices`` (hosted by ``camera_id``) from ``prev`` to ``current``."""
        cfg, history = self.config, self.ekf.history if self.ekf is not None else None
        if history is None or not indices or not current.t_stamp_s > prev.t_stamp_s:
            return []
        if not history.covers(prev.t_stamp_s):
            return []
        k = self._probe_scale[camera_id]
        try:
            tracks = track_pair(
                cfg.cameras[camera_id],
                [cfg.apertures[i].aperture for i in indices],
                prev.image,
                prev.R_body_to_ned,
                current.image,
                current.R_body_to_ned,
                t0_s=prev.t_stamp_s,
                t1_s=current.t_stamp_s,
                config=self._tracker[camera_id],
                directions_ned=[self._directions[i] for i in indices],
                coarse=None
                if prev.coarse is None or current.coarse is None
                else CoarseImages(prev.coarse, current.coarse, k),
            )
        except (EstimationError, ValueError):
            self.frames_rejected += 1
            return []
        dR = history.rotation_between(prev.t_stamp_s, current.t_stamp_s)
        return [(i, tr, dR, current.R_body_to_ned) for i, tr in zip(indices, tracks, strict=True)]

    def _unusable_reason(
        self, image: NDArray[np.uint8], memory: deque[_CameraMemory]
    ) -> ApertureStatus | None:
        """Why a camera's new image (of its size and type) cannot be tracked (counted), or None."""
        if image_is_blank(image):
            # tracked into, a blank image gives garbage flow wherever the previous frame had texture
            self.blank_frames += 1
            return ApertureStatus.BLANK_FRAME
        if memory and images_identical(memory[-1].image, image):
            # a real sensor's noise never repeats every pixel of a textured image: a stuck driver
            # or buffer resends the last image with a new stamp, which would read as no motion
            # (zero flow: the law would descend)
            self.frozen_frames += 1
            return ApertureStatus.FROZEN_FRAME
        return None

    def _measure(self, tracked: Sequence[_Tracked]) -> None:
        """The average flows (eq 10–12) of the apertures tracked this step, fitted in one batch."""
        measured: list[tuple[int, ApertureTracks]] = []
        points: list[FlowPoints] = []
        for i, tr, dR, R1 in tracked:
            if not tr.usable:
                self._status[i] = ApertureStatus.of_tracks(tr.status)
                continue
            try:
                points.append(
                    FlowPoints.from_bearings(
                        self.config.apertures[i].aperture,
                        tr.bearings0_body,
                        tr.bearings1_body,
                        dR,
                        tr.dt_s,
                        R1,
                        weights=tr.weights_sr,
                        empty_bearings0_body=tr.empty_bearings0_body,
                        empty_weights_sr=tr.empty_weights_sr,
                    )
                )
            except EstimationError:
                self._status[i] = ApertureStatus.TOO_FEW_POINTS
                continue
            measured.append((i, tr))
        for (i, tr), flow in zip(measured, average_flows(points), strict=True):
            needed = self.config.min_coverage * tr.n_sampled
            partial = flow.inliers < needed
            # A cap mostly empty is taken to see nothing. In a multi-aperture law, dropping a cap takes
            # all of it as empty, so one whose untextured part is what makes it short (an obstacle's top
            # edge against the sky) is kept, that part taken as empty: it adds to the others' view
            # (``step`` never flies on partial views alone). With one aperture, dropping it triggers
            # the guard, which is safer than a flow underestimated over an untextured surface.
            if partial and not (self._multi_aperture and flow.inliers + tr.empty_weights_sr.size >= needed):
                self._status[i] = ApertureStatus.PARTIAL_VIEW
                continue
            self._flows[i] = (0.5 * (tr.t0_s + tr.t1_s), flow)
            self._partial[i] = partial
            self._status[i] = ApertureStatus.PARTIAL if partial else ApertureStatus.OK

    # -------------------------------------------------------------------------------- the core
    def step(self, inputs: PipelineInputs, at_rest: bool = False) -> PipelineOutput:
        """Fold in what arrived, and compute the setpoint for ``inputs.t_s`` if it is safe to."""
        out = self._step(inputs, at_rest)
        switches = self.velocity.drain_switches()
        if switches:
            out = replace(out, velocity_switches=tuple(switches))
        hover = self.hover
        if hover is None:
            return out
        if out.setpoint is None:
            hover.no_setpoint(inputs.t_s)
        else:
            hover.setpoint_sent(inputs.t_s, out.setpoint.thrust_norm)
        est = hover.estimate
        tel = replace(
            out.telemetry,
            hover_throttle=est.hover_throttle,
            hover_throttle_std=est.std,
            hover_learning=self._hover_learnt,
        )
        return replace(out, telemetry=tel)

    @property
    def thrust_model(self) -> ThrustModel:
        """The thrust model the law flies: the configured one with the hover throttle learnt so far."""
        return self.config.thrust_model if self.hover is None else self.hover.thrust_model()

    @property
    def hover_estimate(self) -> HoverEstimate | None:
        """The hover throttle estimator's state (None with the estimation off)."""
        return None if self.hover is None else self.hover.estimate

    def _step(self, inputs: PipelineInputs, at_rest: bool) -> PipelineOutput:
        """``step`` but for the velocity source's switches and the hover throttle's learning."""
        self._estimate(inputs, at_rest)
        tracked: list[_Tracked] = []
        for frame in sorted(inputs.frames, key=lambda f: f.t_stamp_s):
            tracked += self._track(frame)
        before = list(self._flows)
        self._measure(tracked)
        self._fuse_flows(before)
        t = inputs.t_s
        state = None if self.ekf is None else self.ekf.state()
        bad = None if state is None else implausibility(state, self.config.ekf)
        self._implausible = bad
        if state is None or at_rest:
            why = "estimator starting" if bad is None else f"{IMPLAUSIBLE}: {bad.detail}"
            return PipelineOutput(None, self._telemetry(t, GuardState.INITIALISING, why, None, state))
        if bad is not None:  # whatever the flows say, the law is never flown on it
            return PipelineOutput(
                None, self._telemetry(t, GuardState.NO_FLOW, f"{IMPLAUSIBLE}: {bad.detail}", None, state)
            )
        if self.velocity.in_use is VelocityInUse.NONE:  # told to fly on the autopilot's, which it lacks
            why = f"velocity source autopilot: {self.velocity.why_not(t)}"
            return PipelineOutput(None, self._telemetry(t, GuardState.NO_FLOW, why, None, state))
        fresh = [
            (i, f)
            for i, f in enumerate(self._flows)
            if f is not None and t - f[0] <= self.config.max_flow_age_s
        ]
        if not fresh:
            return PipelineOutput(
                None, self._telemetry(t, GuardState.NO_FLOW, "no fresh flow in any aperture", None, state)
            )
        if all(self._partial[i] for i, _ in fresh):
            why = "only partial views: no cap is seen whole"
            return PipelineOutput(None, self._telemetry(t, GuardState.NO_FLOW, why, None, state))
        blind = self._blind_cameras(t)
        if blind:
            return PipelineOutput(None, self._telemetry(t, GuardState.NO_FLOW, "; ".join(blind), None, state))
        w = [f[1].w_ned_1_s for _, f in fresh]
        axes = [self.config.apertures[i].aperture.axis_ned for i, _ in fresh]
        normal = inputs.known_normal_ned
        if self.config.law.kind is LawKind.KNOWN_NORMAL and normal is not None:
            # eq 10 around the known normal, from the flow model fitted on the observed cap
            around = Aperture.around(normal, self.config.apertures[0].aperture.theta0_rad)
            w, axes = [fresh[0][1][1].around(around)], [around.axis_ned]
        if self.hover is not None:
            self.follower = replace(self.follower, thrust_model=self.hover.thrust_model())
        law = self.config.law
        if self.slope is not None:
            for i, (t_f, flow) in fresh:
                self.slope.fold(i, t_f, flow.w_ned_1_s, state.v_ned_m_s)
            flown = replace(self.follower, config=self.slope.law_to_fly())
        else:
            flown = self.follower
        excitation = self.config.height_excitation
        s = 1.0 if excitation is None else excitation.scale(t)
        if excitation is not None:
            w = [np.asarray(x) / s for x in w]
        try:
            follower, out = flown.step(t, w, axes, state.v_ned_m_s, self.config.yaw_rad)
        except ValueError as exc:  # a non-finite estimate reached the law: fly nothing on it
            tel = self._telemetry(t, GuardState.NO_FLOW, f"{LAW_REFUSED}: {exc}", None, state)
            return PipelineOutput(None, replace(tel, law_refused=True))
        self.follower = replace(follower, config=law)
        if excitation is not None:  # the telemetry's pseudo-distance is the vehicle's, not the set-point's
            out = replace(out, pseudo_distance_m=out.pseudo_distance_m * s)
        used = {i for i, _ in fresh}
        missing = [str(i) for i in range(len(self._flows)) if i not in used]
        partial = [str(i) for i in sorted(used) if self._partial[i]]
        reasons = []
        if missing:
            reasons.append("apertures without a fresh flow: " + ", ".join(missing))
        if partial:
            reasons.append("apertures seen in part: " + ", ".join(partial))
        guard = GuardState.DEGRADED if reasons else GuardState.OK
        reason = "; ".join(reasons)
        tel = self._telemetry(t, guard, reason, out, state)
        if self.slope is not None:
            tel = replace(tel, slope=self.slope.telemetry(out.pseudo_distance_m))
        return PipelineOutput(out.setpoint, tel, out)

    def _fuse_flows(self, before: Sequence[tuple[float, AverageFlow] | None]) -> None:
        """Each aperture's new flow seen whole into the estimator's wind observation (the ground
        velocity lies along it), when it has a wind state."""
        ekf = self.ekf
        if ekf is None or not ekf.config.estimate_wind:
            return
        for i, f in enumerate(self._flows):
            if f is not None and f is not before[i] and self._status[i] is ApertureStatus.OK:
                ekf.update_flow(f[0], f[1].w_ned_1_s)

    def _blind_cameras(self, t: float) -> list[str]:
        """Each camera hosting apertures whose latest frame was unusable, or that sent none usable for
        ``max_flow_age_s``, said as a reason.

        At once on an unusable frame: the other apertures' flows, and this camera's older ones, would
        be flown with the velocity of now, which they no longer match while the vehicle accelerates.
        """
        out = []
        for camera, indices in self._by_camera.items():
            age = t - self._usable_t.get(camera, -math.inf)
            if camera in self._unusable or age > self.config.max_flow_age_s:
                seen = "never" if math.isinf(age) else f"{age:.2f} s ago"
                names = ", ".join(str(i) for i in indices)
                out.append(
                    f"camera {self.config.cameras[camera].name} blind (last usable image {seen}): "
                    f"apertures {names} unseen"
                )
        return out

    def _telemetry(
        self, t: float, guard: GuardState, reason: str, out: LawOutput | None, state: EkfState | None = None
    ) -> Telemetry:
        """The step's telemetry; ``state``: the EKF's, if the step took it already (and this step's
        plausibility verdict on it)."""
        apertures = []
        for i, f in enumerate(self._flows):
            if f is None:
                apertures.append(ApertureTelemetry(self._status[i], math.nan, (math.nan,) * 3, 0, 0))
            else:
                t_f, flow = f
                w = flow.w_ned_1_s
                apertures.append(
                    ApertureTelemetry(
                        self._status[i],
                        t_f,
                        (float(w[0]), float(w[1]), float(w[2])),
                        flow.points_used,
                        flow.inliers,
                    )
                )
        if self.ekf is not None:
            s = self.ekf.state() if state is None else state
            q = tuple(float(c) for c in s.q_body_to_ned)
            v = tuple(float(c) for c in s.v_ned_m_s)
            down = float(s.down_m)
            v_std = float(max(s.v_std_ned_m_s[0], s.v_std_ned_m_s[1]))
            wind, wind_sd = s.wind_ned_m_s, s.wind_std_ned_m_s
            imu = tuple(
                _float3(x)
                for x in (
                    s.accel_noise_std_frd_m_s2,
                    s.gyro_noise_std_frd_rad_s,
                    s.accel_bias_frd_m_s2,
                    s.accel_bias_std_frd_m_s2,
                )
            )
        else:
            q, v, down, v_std = (math.nan,) * 4, (math.nan,) * 3, math.nan, math.nan
            imu = ((math.nan, math.nan, math.nan),) * 4
            wind = wind_sd = (math.nan, math.nan)
        beta = None if out is None else tuple(float(c) for c in out.combined.beta_ned)
        return Telemetry(
            t_s=t,
            guard=guard,
            reason=reason,
            apertures=tuple(apertures),
            beta_ned=beta,  # type: ignore[arg-type]
            pseudo_distance_m=math.nan if out is None else out.pseudo_distance_m,
            q_body_to_ned=q,  # type: ignore[arg-type]
            v_ned_m_s=v,  # type: ignore[arg-type]
            down_m=down,
            estimate_implausible=self._implausible is not None,
            accel_noise_std_frd_m_s2=imu[0],
            gyro_noise_std_frd_rad_s=imu[1],
            accel_bias_frd_m_s2=imu[2],
            accel_bias_std_frd_m_s2=imu[3],
            velocity_source=self.velocity.in_use,
            velocity_std_m_s=v_std,
            wind_ned_m_s=wind,
            wind_std_ned_m_s=wind_sd,
        )


def _float3(x: ArrayLike) -> tuple[float, float, float]:
    """A 3-vector as three floats."""
    a, b, c = np.asarray(x, dtype=np.float64).tolist()
    return (a, b, c)


def image_is_blank(image: NDArray[np.uint8]) -> bool:
    """No contrast at all: every 8th pixel each way within ``BLANK_STD_GREY`` of their mean (their
    standard deviation, as ``np.std``, in a tenth of its time)."""
    return float(cv2.meanStdDev(image[::8, ::8])[1][0, 0]) < BLANK_STD_GREY


def images_identical(a: NDArray[np.uint8], b: NDArray[np.uint8]) -> bool:
    """Every pixel the same (``np.array_equal``); a middle row first, which a sensor's noise
    alone makes differ, so that a new image costs one row's comparison, not the image's."""
    mid = a.shape[0] // 2
    return bool(np.array_equal(a[mid], b[mid]) and np.array_equal(a, b))


def estimate_is_finite(tel: Telemetry, has_ekf: bool) -> bool:
    """Whether a step's estimate may be flown on: the law took it, the EKF's attitude and velocity finite,
    and plausible for the airframe (the guard's ``non_finite`` cause covers all three)."""
    if tel.law_refused or tel.estimate_implausible:
        return False
    return not has_ekf or all(math.isfinite(x) for x in (*tel.q_body_to_ned, *tel.v_ned_m_s))


def axis_from_heading(name: str | Sequence[float], yaw_rad: float) -> Vec3:
    """An aperture's inertial axis: ``down``, ``forward`` … at the heading of engagement, or a vector."""
    named = {
        "down": np.array([0.0, 0.0, 1.0]),
        "up": np.array([0.0, 0.0, -1.0]),
        "forward": np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0]),
        "right": np.array([-math.sin(yaw_rad), math.cos(yaw_rad), 0.0]),
        "left": np.array([math.sin(yaw_rad), -math.cos(yaw_rad), 0.0]),
    }
    if isinstance(name, str):
        if name not in named:
            raise ValueError(f"unknown aperture direction {name!r} (expected one of {', '.join(named)})")
        return named[name]
    v = np.asarray(name, dtype=np.float64)
    return np.asarray(v / np.linalg.norm(v))


def same_aperture(a: ApertureConfig, b: ApertureConfig) -> bool:
    """Whether two apertures are the same cap on the same camera (same axis, azimuth and half-angle)."""
    return (
        a.camera == b.camera
        and a.aperture.theta0_rad == b.aperture.theta0_rad
        and np.array_equal(a.aperture.R_cap_to_ned, b.aperture.R_cap_to_ned)
    )
