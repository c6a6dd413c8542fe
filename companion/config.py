"""The companion's configuration: one YAML file, typed and validated, with one clear error per bad field.

Sections: ``vehicle`` (what the companion believes of the airframe), ``cameras`` (calibration,
mount, where frames come from), ``apertures`` (which camera, which direction, half-angle),
``law`` (which of the paper's laws, its set points and gains), ``autopilot`` (flavour, link,
ids, what the adapter may change), ``engage`` (what starts terrain following), ``guard``
(reactions to bad inputs), ``imu`` (the IMU's noise and biases as the estimator takes them),
``record`` (the MCAP log), ``velocity`` (the drag's or the autopilot's), ``hover_estimation`` (the
hover throttle learnt in flight). Unknown fields are refused.
"""

from __future__ import annotations

import enum
import math
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from companion.control.guard_settings import GuardReaction
from companion.control.law import LawKind
from companion.control.setpoint import ThrustCurve, ThrustModel
from companion.errors import ConfigError
from companion.estimation.ekf import EkfConfig, ImuNoiseMode
from companion.estimation.velocity_source import VelocitySource, VelocitySourceConfig
from companion.io.autopilot import DEFAULT_MAX_SETPOINT_TIMEOUT_S, AutopilotFlavour
from companion.io.signing import AllowedSender, allowed_senders
from companion.optics.camera import Mount

# the estimator's defaults, where the config states a default of its own (the plausibility limits)
_EKF = EkfConfig()

# an aperture's direction at the heading of engagement, or a fixed NED vector
Direction = Literal["down", "forward", "up", "left", "right"] | tuple[float, float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class VehicleConfig(_Strict):
    """What the companion believes of the vehicle (used by the thrust model and the EKF)."""

    mass_kg: float = Field(gt=0.0, le=100.0)
    hover_throttle: float = Field(gt=0.0, lt=1.0)
    thrust_curve: ThrustCurve = ThrustCurve.LINEAR
    throttle_min: float = Field(default=0.05, ge=0.0, lt=1.0)
    throttle_max: float = Field(default=0.9, gt=0.0, le=1.0)
    tilt_max_deg: float = Field(default=35.0, gt=0.0, lt=90.0)
    rotor_drag_1_s: float = Field(default=0.39, ge=0.0, le=5.0)
    vertical_drag_1_s: float = Field(default=0.36, ge=0.0, le=5.0)
    # the body's quadratic drag on x and y, −(ρ/2B) V|V| (ρ from the barometer): the ballistic
    # coefficient B = mass/(C_d A) in kg/m², ArduPilot's EK3_DRAG_BCOEF_X/Y (ArduCopter SITL prints the
    # one it flies); 0: none, the linear rotor_drag_1_s alone. rotor_drag_1_s is then the rotors'
    # momentum drag (EK3_DRAG_MCOEF)
    drag_ballistic_coef_kg_m2: float = Field(default=0.0, ge=0.0, le=1000.0)
    # faster than this the airframe cannot fly: an estimate beyond it is implausible and never flown
    # (the guard's non_finite reaction). 20 m/s by default: above the law's largest v* and above what
    # the shipped airframe sustains at its tilt limit (g tan 35° / 0.39 1/s ≈ 17.6 m/s), far below a
    # diverged filter's (companion.estimation.ekf.EkfConfig.max_speed_m_s says why)
    max_speed_m_s: float = Field(default=_EKF.max_speed_m_s, gt=0.0, le=100.0)


class CameraConfig(_Strict):
    """One camera: calibration, mount, latency, and the source of its frames."""

    name: str
    source: str  # v4l2:///dev/video0, gst://PIPELINE, sitl://127.0.0.1:PORT, mcap://LOG.mcap
    width_px: int = Field(ge=16, le=4096)
    height_px: int = Field(ge=16, le=4096)
    hfov_deg: float | None = Field(default=None, gt=1.0, lt=170.0)
    fx_px: float | None = Field(default=None, gt=0.0)
    fy_px: float | None = Field(default=None, gt=0.0)
    cx_px: float | None = None
    cy_px: float | None = None
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    mount: Mount = "down"
    latency_s: float = Field(default=0.0, ge=0.0, le=1.0)  # stamp minus exposure
    rate_hz: float = Field(default=25.0, gt=0.0, le=500.0)
    # the reprojection error (RMS, px) of the calibration that gave fx..cy and distortion, as
    # `companion calibrate` writes it: what the intrinsics are worth, for the record
    calibration_rms_px: float | None = Field(default=None, ge=0.0)

    @model_validator(mode="after")
    def _focal_length_given_once(self) -> CameraConfig:
        if (self.hfov_deg is None) == (self.fx_px is None):
            raise ValueError("give either hfov_deg or fx_px (and fy_px, cx_px, cy_px)")
        return self


class ApertureSpec(_Strict):
    """One observation cap: its direction and half-angle θ0 (the one schema of θ0, the SITL's too)."""

    direction: Direction
    theta0_deg: float = Field(default=20.0, gt=0.0, lt=90.0)


class ApertureConfigSpec(ApertureSpec):
    """One observation cap, hosted by a named camera."""

    camera: str


class LawGains(_Strict):
    """The law's set points and gains (kP, kD in N·s; kv in N·s/m): the SITL's scenarios use them too."""

    v_star_m_s: float = Field(gt=0.0, le=20.0)
    d_star_m: float = Field(gt=0.0, le=100.0)
    k_p: float = Field(gt=0.0)
    k_d: float = Field(gt=0.0)
    k_v: float = Field(gt=0.0)
    k_vi: float = Field(default=0.0, ge=0.0)
    vi_max_n: float = Field(default=5.0, ge=0.0)
    k_d2: float = Field(default=0.0, ge=0.0)
    k_z_1_s: float = Field(default=1.0, gt=0.0)


class LawSection(LawGains):
    """The law flown: which one, its set points and gains."""

    kind: LawKind
    drag_feedforward: bool = True  # feed forward the vehicle's rotor drag (vehicle.rotor_drag_1_s)
    # the drag fed forward when it is not the estimator's (vehicle.rotor_drag_1_s): None, that one
    drag_1_s: float | None = Field(default=None, ge=0.0, le=5.0)

    @model_validator(mode="after")
    def _drag_given_once(self) -> LawSection:
        if self.drag_1_s is not None and not self.drag_feedforward:
            raise ValueError("drag_1_s is the drag fed forward: it needs drag_feedforward true")
        return self

    def drag_feedforward_1_s(self, vehicle: VehicleConfig) -> float:
        """The linear drag the law feeds forward (1/s), 0 when it feeds none forward."""
        if not self.drag_feedforward:
            return 0.0
        return vehicle.rotor_drag_1_s if self.drag_1_s is None else self.drag_1_s


class AttitudeReference(enum.Enum):
    """What the estimator takes from the autopilot's attitude estimate (ATTITUDE_QUATERNION).

    An estimator without a drag model reads the rotor drag's specific force as tilt or bias: PX4's
    EKF2 over SIH was 2.2° (roll) and 1.8° (pitch) off the truth in a drifting flight. Fused to its
    0.5°, such a tilt error ε biases the drag velocity by g·sin ε / k (0.3-0.4 m/s at SIH's k = 1 1/s),
    since a tilt error and an accelerometer bias look alike in straight flight. ``heading`` keeps the
    autopilot's heading (the companion has none of its own) and leaves the tilt to the estimator.
    """

    TILT_AND_HEADING = "tilt_and_heading"
    HEADING = "heading"


class AutopilotSection(_Strict):
    """The autopilot and the MAVLink link to it."""

    flavour: AutopilotFlavour
    url: str  # udpin://0.0.0.0:14540, udpout://…, tcp://…, serial:///dev/ttyAMA0:921600
    mavsdk_url: str | None = None  # PX4: MAVSDK's own connection, when it differs from the sensor link
    system_id: int = Field(default=1, ge=1, le=255)
    component_id: int = Field(default=1, ge=0, le=255)
    own_component_id: int = Field(default=191, ge=1, le=255)
    allow_set_guid_options: bool = False  # ArduPilot: may the adapter set GUID_OPTIONS bit 3
    # the longest the autopilot may fly the companion's last setpoint alone once setpoints stop
    # (PX4 COM_OF_LOSS_T, ArduCopter GUID_TIMEOUT; companion.io.params): checked at connection
    max_setpoint_timeout_s: float = Field(default=DEFAULT_MAX_SETPOINT_TIMEOUT_S, ge=0.1, le=1.0)
    allow_set_setpoint_timeout: bool = False  # may the companion lower it to max_setpoint_timeout_s
    # MAVLink 2 signing key: 32 bytes raw or 64 hex digits, mode 0600, owned by the companion's user,
    # or $CREDENTIALS_DIRECTORY/NAME for systemd's LoadCredential=NAME:… (companion.io.signing)
    signing_key_file: Path | None = None
    setpoint_rate_hz: float = Field(default=50.0, ge=5.0, le=200.0)
    # what the estimator fuses of the autopilot's attitude (AttitudeReference says why not its tilt)
    attitude_reference: AttitudeReference = AttitudeReference.TILT_AND_HEADING
    # who the link hears ("SYSTEM/COMPONENT" or "SYSTEM/*"); None: system_id/* and the GCS's 255/*
    allowed_senders: tuple[str, ...] | None = Field(default=None, min_length=1)

    @field_validator("allowed_senders")
    @classmethod
    def _senders_parse(cls, value: tuple[str, ...] | None) -> tuple[str, ...] | None:
        for i, text in enumerate(value or ()):
            try:
                AllowedSender.parse(text)
            except ValueError as exc:
                raise ValueError(f"allowed_senders[{i}]: {exc}") from None
        return value

    @model_validator(mode="after")
    def _timeout_spans_setpoints(self) -> AutopilotSection:
        if self.max_setpoint_timeout_s * self.setpoint_rate_hz < 3.0:
            raise ValueError(
                f"max_setpoint_timeout_s ({self.max_setpoint_timeout_s:g} s) must span at least three "
                f"setpoints at setpoint_rate_hz ({self.setpoint_rate_hz:g} Hz), or one late setpoint "
                "would trip the autopilot's failsafe"
            )
        return self

    @model_validator(mode="after")
    def _senders_include_the_autopilot(self) -> AutopilotSection:
        senders = allowed_senders(self.allowed_senders, self.system_id)
        if not any(s.matches(self.system_id, self.component_id) for s in senders):
            raise ValueError(
                f"allowed_senders must include the autopilot, {self.system_id}/{self.component_id} "
                f"(e.g. {self.system_id}/*), got {list(self.allowed_senders or ())}"
            )
        return self


class EngageTrigger(enum.Enum):
    """What starts terrain following (the companion never arms, and never engages by surprise)."""

    AT_START = "at_start"  # once healthy, then exit when control ends (SITL and tests only)
    MODE = "mode"  # the pilot or a GCS selects the autopilot's companion mode (OFFBOARD, GUIDED_NOGPS)
    RC = "rc"  # an RC channel above engage.rc_threshold_us: the companion switches the mode itself
    COMMAND = "command"  # MAV_CMD_NAV_GUIDED_ENABLE (92) from the GCS to the companion: 1 on, 0 off


class EngageSection(_Strict):
    """Engagement: trigger, the RC switch (trigger ``rc``), and where "forward" points."""

    trigger: EngageTrigger = EngageTrigger.MODE
    forward: Literal["heading"] | float = "heading"  # heading at engagement, or a fixed yaw in degrees
    rest_s: float = Field(default=0.0, ge=0.0, le=60.0)  # estimator at rest first: only if truly still
    rc_channel: int | None = Field(default=None, ge=1, le=18)  # RC_CHANNELS chanN_raw, trigger rc only
    rc_threshold_us: int = Field(default=1700, ge=1000, le=2000)  # above: engage; below: hand back

    @model_validator(mode="after")
    def _rc_needs_a_channel(self) -> EngageSection:
        if self.trigger is EngageTrigger.RC and self.rc_channel is None:
            raise ValueError("trigger rc needs rc_channel: the RC channel (1-18) of the engage switch")
        if isinstance(self.forward, float) and not math.isfinite(self.forward):
            raise ValueError(f"forward must be 'heading' or a finite yaw in degrees, got {self.forward}")
        return self


class GuardSection(_Strict):
    """Limits, and the reaction to each cause (hold and climb hand back once they last hand_back_after_s).

    The pilot or a GCS changing the mode always ends control at once: setpoints stop (no reaction
    to configure: holding or climbing would fight them). On link loss (no autopilot HEARTBEAT for
    ``link_loss_s``) ``hand_back`` stops sending so that the autopilot's own failsafe acts (PX4
    COM_OF_LOSS_T / COM_OBL_RC_ACT, ArduCopter GUID_TIMEOUT); ``hold`` and ``climb`` keep sending
    blind (for a link that only lost its receive side) until ``hand_back_after_s``.
    """

    stale_camera_s: float = Field(default=0.3, gt=0.0, le=5.0)
    stale_imu_s: float = Field(default=0.1, gt=0.0, le=5.0)
    min_clearance_m: float = Field(default=0.3, ge=0.0)
    # no HEARTBEAT from the autopilot this long; both send it at 1 Hz, so less would fire on jitter
    link_loss_s: float = Field(default=2.0, ge=1.5, le=10.0)
    no_flow: GuardReaction = GuardReaction.HOLD  # no fresh flow: no texture, too few inliers, out of view
    # IMU or camera older than its limit: hold level (the hold uses no estimate) and resume when they
    # are fresh again, hand back if it lasts hand_back_after_s; a scheduling hiccup must not end a flight
    stale_input: GuardReaction = GuardReaction.HOLD
    low_clearance: GuardReaction = GuardReaction.CLIMB  # estimated distance below min_clearance_m
    # near a surface the estimate is noisy (a corner's edge half in a cap): a low-clearance episode
    # ends only once the estimate has stayed clearance_margin_m above the floor for
    # clearance_confirm_s, not on the first reading above it
    clearance_margin_m: float = Field(default=0.15, ge=0.0, le=5.0)
    clearance_confirm_s: float = Field(default=0.25, ge=0.0, le=2.0)
    # the pseudo-distance ‖π_β v‖/‖w∥β‖ is a distance only while the vehicle moves along the terrain:
    # slower than this (at hover, at engagement) the low-clearance rule does not read it (0: always)
    clearance_min_speed_m_s: float = Field(default=0.1, ge=0.0, le=5.0)
    non_finite: GuardReaction = GuardReaction.HAND_BACK  # NaN/inf in the estimate or the setpoint
    # an estimate whose velocity or tilt sigma exceeds these has blown up: implausible, it is treated
    # as non-finite (so is one faster than vehicle.max_speed_m_s). The defaults sit above the most a
    # healthy filter carries, its re-anchoring after an IMU gap (2 m/s, ≈ 6° over a 2° start)
    max_velocity_std_m_s: float = Field(default=_EKF.max_velocity_std_m_s, gt=0.0, le=100.0)
    max_tilt_std_deg: float = Field(default=round(math.degrees(_EKF.max_tilt_std_rad), 6), gt=0.0, le=90.0)
    link_loss: GuardReaction = GuardReaction.HAND_BACK
    climb_rate_m_s: float = Field(default=0.5, gt=0.0, le=5.0)
    hand_back_after_s: float = Field(default=2.0, gt=0.0)  # a hold or climb lasting longer hands back


class SlopeSection(_Strict):
    """The terrain's tilt under each aperture, estimated in flight, and what is done when the law's
    gains do not cover it (Lemma 1, ``companion.control.slope_schedule``): ``kD/kP`` lowered inside
    (25), then ``d*`` raised, so that ``χ d*`` stays above the vehicle's radius plus the guard's floor.
    ``vehicle_radius_m`` is also what the low-clearance guard subtracts from the estimated orthogonal
    distance (0: it reads the distance of the centre, as before)."""

    schedule: bool = True  # false: estimate and report, never change the gains
    vehicle_radius_m: float = Field(default=0.0, ge=0.0, le=5.0)
    flow_noise_1_s: float = Field(default=0.02, gt=0.0, le=1.0)  # per component of an aperture's flow
    velocity_noise_m_s: float = Field(default=0.05, gt=0.0, le=2.0)  # per component of the estimate
    time_constant_s: float = Field(default=1.0, gt=0.0, le=30.0)
    sigmas: float = Field(default=1.0, ge=0.0, le=5.0)  # the worst plausible slope: estimate + this σ
    max_sigma_deg: float = Field(default=10.0, gt=0.0, le=45.0)  # a vaguer estimate is not acted on
    floor_margin: float = Field(default=0.2, ge=0.0, le=2.0)
    damping_margin: float = Field(default=0.75, ge=0.0, lt=1.0)
    max_d_star_factor: float = Field(default=3.0, ge=1.0, le=10.0)


class ImuSection(_Strict):
    """The IMU's noise and biases as the estimator takes them.

    ``noise: estimated`` (the default) measures each axis's white noise from the samples, at rest and
    in flight (an airframe's vibration is on no datasheet), and the filter's measurement and process
    noise follow it, never below the densities given here (a quiet IMU flies as it did before) nor
    above the ceilings; ``fixed`` takes the densities as given. The accelerometer's bias: its
    uncertainty when the estimator starts (an autopilot's bias-corrected stream, PX4's HIGHRES_IMU,
    keeps residual offsets of 0.1–0.3 m/s²) and how fast it may move (raise it for a stream whose
    correction changes in flight: the bias is then followed faster, the velocity less sure).
    """

    noise: ImuNoiseMode = _EKF.imu_noise
    gyro_noise_density_rad_s_rt_hz: float = Field(default=_EKF.gyro_noise_density_rad_s_rt_hz, gt=0.0, le=1.0)
    accel_noise_density_m_s2_rt_hz: float = Field(
        default=_EKF.accel_noise_density_m_s2_rt_hz, gt=0.0, le=10.0
    )
    noise_time_constant_s: float = Field(default=_EKF.imu_noise_time_constant_s, gt=0.0, le=60.0)
    max_gyro_noise_std_rad_s: float = Field(default=_EKF.max_gyro_noise_std_rad_s, gt=0.0, le=10.0)
    max_accel_noise_std_m_s2: float = Field(default=_EKF.max_accel_noise_std_m_s2, gt=0.0, le=100.0)
    accel_bias_random_walk_m_s3_rt_hz: float = Field(
        default=_EKF.accel_bias_random_walk_m_s3_rt_hz, ge=0.0, le=1.0
    )  # z
    # None: by what makes the x/y bias observable in flight (companion.assemble.ekf_config): learnt
    # (a wide start, a fast walk) while the autopilot's tilt is fused, held (narrow, z's slow walk)
    # under autopilot.attitude_reference heading, where tilt, bias and velocity trade off unseen
    initial_accel_bias_std_m_s2: float | None = Field(default=None, gt=0.0, le=5.0)
    accel_bias_xy_random_walk_m_s3_rt_hz: float | None = Field(default=None, ge=0.0, le=1.0)

    @model_validator(mode="after")
    def _ceilings_above_the_floors(self) -> ImuSection:
        rate = _EKF.imu_rate_hz
        for name, density, ceiling in (
            ("gyro", self.gyro_noise_density_rad_s_rt_hz, self.max_gyro_noise_std_rad_s),
            ("accel", self.accel_noise_density_m_s2_rt_hz, self.max_accel_noise_std_m_s2),
        ):
            if density * math.sqrt(rate) > ceiling:
                raise ValueError(
                    f"max_{name}_noise_std is below the {name} noise density's per-sample figure at "
                    f"{rate:g} Hz ({density * math.sqrt(rate):.3g})"
                )
        return self


class VelocitySection(_Strict):
    """Where the estimator's horizontal velocity comes from (``companion.estimation.velocity_source``).

    ``drag`` (the default): the rotor drag, air-relative (wrong by the wind). ``autopilot``: the
    autopilot's own estimate, fused only while its estimator reports it GPS- or vision-aided, and
    no setpoint without it. ``auto``: the autopilot's while aided, else the drag's, each switch logged.
    """

    source: VelocitySource = VelocitySource.DRAG
    max_age_s: float = Field(default=VelocitySourceConfig.max_age_s, gt=0.0, le=2.0)
    std_m_s: float = Field(default=VelocitySourceConfig.std_m_s, gt=0.0, le=5.0)  # when none is reported
    min_std_m_s: float = Field(default=VelocitySourceConfig.min_std_m_s, gt=0.0, le=5.0)

    def selector_config(self) -> VelocitySourceConfig:
        """The core's configuration of the velocity source."""
        return VelocitySourceConfig(self.source, self.max_age_s, self.std_m_s, self.min_std_m_s)


class WindSection(_Strict):
    """Wind estimation without GPS (``companion.estimation.ekf``, "Observability: wind").

    ``estimate`` adds the horizontal wind to the estimator's state: the rotor drag then reads the
    air velocity, the law is flown on the ground velocity, and each aperture's average flow, whose
    direction is the ground velocity's, observes it. Off (the default): the 14-state filter of
    today to the bit, the law flown on the air velocity (in a wind the distance is off by
    ``(v* − w_along)/v*``). The wind along the track is seen only while the vehicle moves
    vertically: ``excitation_amplitude`` > 0 flies the law's set-point distance at
    ``d* (1 + a sin 2πt/T)`` for that (the distance never below ``(1 − a) d*`` in the quasi-static
    limit; ``a`` at most 0.3).
    """

    estimate: bool = False
    initial_std_m_s: float = Field(default=_EKF.initial_wind_std_m_s, gt=0.0, le=30.0)
    random_walk_m_s2_rt_hz: float = Field(default=_EKF.wind_random_walk_m_s2_rt_hz, ge=0.0, le=10.0)
    flow_noise_std_1_s: float = Field(default=_EKF.flow_noise_std_1_s, gt=0.0, le=5.0)
    excitation_amplitude: float = Field(default=0.0, ge=0.0, le=0.3)
    excitation_period_s: float = Field(default=6.0, gt=0.0, le=120.0)


class RecordSection(_Strict):
    """The flight log."""

    directory: Path = Path("logs")
    max_bytes: int = Field(default=2_000_000_000, ge=1_000_000)
    chunk_duration_s: float = Field(default=0.5, gt=0.0, le=5.0)


class HoverEstimationSection(_Strict):
    """The hover throttle learnt in flight (``companion.control.hover_throttle``), and its seed.

    Seeded at connection from the autopilot's own value (PX4 ``MPC_THR_HOVER``, ArduCopter
    ``MOT_THST_HOVER``) when ``seed_from_autopilot``, else from ``vehicle.hover_throttle``; a seed
    that differs from ``vehicle.hover_throttle`` by more than ``warn_fraction`` is a warning event.
    """

    enabled: bool = True
    seed_from_autopilot: bool = True
    warn_fraction: float = Field(default=0.10, gt=0.0, lt=1.0)
    initial_std: float = Field(default=0.1, gt=0.0, le=0.5)  # throttle
    process_std_per_rt_s: float = Field(default=3.0e-4, gt=0.0, le=0.1)  # throttle/√s
    # per IMU sample: the start, then learnt from the residuals, never below the floor
    accel_noise_std_m_s2: float = Field(default=0.5, gt=0.0, le=20.0)
    min_accel_noise_std_m_s2: float = Field(default=0.05, gt=0.0, le=20.0)
    gate_sd: float = Field(default=3.0, ge=1.0, le=10.0)
    max_rate_per_s: float = Field(default=0.03, gt=0.0, le=1.0)  # throttle/s
    range_fraction: float = Field(default=0.5, gt=0.0, lt=1.0)  # around the seed
    latency_s: float = Field(default=0.02, ge=0.0, le=1.0)  # setpoint → thrust


class CompanionConfig(_Strict):
    """The whole configuration."""

    vehicle: VehicleConfig
    cameras: list[CameraConfig] = Field(min_length=1)
    apertures: list[ApertureConfigSpec] = Field(min_length=1)
    law: LawSection
    autopilot: AutopilotSection
    engage: EngageSection = EngageSection()
    guard: GuardSection = GuardSection()
    imu: ImuSection = ImuSection()
    record: RecordSection = RecordSection()
    slope: SlopeSection = SlopeSection()
    velocity: VelocitySection = VelocitySection()
    hover_estimation: HoverEstimationSection = HoverEstimationSection()
    wind: WindSection = WindSection()

    @model_validator(mode="after")
    def _cross_checks(self) -> CompanionConfig:
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique, got {names}")
        for i, a in enumerate(self.apertures):
            if a.camera not in names:
                raise ValueError(f"apertures[{i}] names camera {a.camera!r}; the cameras are {names}")
        if self.law.kind is not LawKind.MULTI_APERTURE and len(self.apertures) != 1:
            raise ValueError(
                f"law {self.law.kind.value} takes exactly one aperture, got {len(self.apertures)}"
            )
        if not self.vehicle.throttle_min < self.vehicle.hover_throttle < self.vehicle.throttle_max:
            raise ValueError("vehicle: need throttle_min < hover_throttle < throttle_max")
        if 0.0 < self.vehicle.drag_ballistic_coef_kg_m2 < 1.0:
            raise ValueError(
                "vehicle.drag_ballistic_coef_kg_m2 must be 0 (no quadratic drag) or at least 1 kg/m², "
                f"got {self.vehicle.drag_ballistic_coef_kg_m2:g}"
            )
        if self.vehicle.max_speed_m_s <= self.law.v_star_m_s:
            raise ValueError(
                f"vehicle.max_speed_m_s ({self.vehicle.max_speed_m_s:g} m/s) must be above law.v_star_m_s "
                f"({self.law.v_star_m_s:g} m/s), or the cruise itself would read as implausible"
            )
        return self

    def thrust_model(self, autopilot_tilt_compensation: bool) -> ThrustModel:
        """The thrust model from the vehicle section."""
        v = self.vehicle
        return ThrustModel(
            mass_kg=v.mass_kg,
            hover_throttle=v.hover_throttle,
            curve=v.thrust_curve,
            throttle_min=v.throttle_min,
            throttle_max=v.throttle_max,
            tilt_max_rad=math.radians(v.tilt_max_deg),
            autopilot_tilt_compensation=autopilot_tilt_compensation,
        )


def field_path(loc: tuple[int | str, ...]) -> str:
    """A pydantic error location as a dotted path: ``("cameras", 0, "fx_px")`` → ``cameras[0].fx_px``."""
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def read_yaml(path: str | Path, what: str) -> Any:
    """The YAML document in ``path``; a missing file or bad YAML is a ``ConfigError`` naming the line."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(str(p), "", f"cannot read the {what}: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(str(p), f"byte {exc.start}", f"the {what} is not UTF-8 text") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise ConfigError(str(p), where, f"not valid YAML: {getattr(exc, 'problem', exc)}") from None
    except RecursionError:  # PyYAML composes nested nodes recursively
        raise ConfigError(str(p), "", f"the {what} is nested too deeply to be read") from None


def config_from_dict(data: Any, source: str = "<config>") -> CompanionConfig:
    """Validate ``data``; the first bad field is named in the ``ConfigError``."""
    if not isinstance(data, dict):
        raise ConfigError(source, "", f"a configuration must be a mapping, got {type(data).__name__}")
    try:
        return CompanionConfig.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        msg = str(first["msg"]).removeprefix("Value error, ")
        return_field = field_path(tuple(first["loc"]))
        raise ConfigError(source, return_field, msg) from None


def load_config(path: str | Path) -> CompanionConfig:
    """Read and validate a configuration file."""
    return config_from_dict(read_yaml(path, "configuration"), str(path))
