"""The one route from a ``CompanionConfig`` to the core, and the one way the core is stepped.

Every shell builds its ``Pipeline`` here — the daemon, replay, latency calibration and the SITL's
rendered flights — so that what a shell flies is what the config says and nothing else: the
camera models (calibration, mount, and the stamp latency that turns a frame's timestamp into its
exposure instant), the apertures (each fixed in NED at the heading of engagement and hosted by
the camera the config names), the estimator (the vehicle's drag as configured, fusing the
autopilot's attitude), the law (its set points, gains and drag feed-forward) and the thrust
model the shell hands in (its tilt compensation is the autopilot's, known only once connected).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from companion.config import (
    AttitudeReference,
    CompanionConfig,
    GuardSection,
    HoverEstimationSection,
    ImuSection,
    LawSection,
    SlopeSection,
    VehicleConfig,
    VelocitySection,
    WindSection,
)
from companion.control.hover_throttle import HoverEstimatorConfig
from companion.control.law import LawConfig
from companion.control.setpoint import ThrustModel
from companion.control.slope_schedule import SlopeLimits, SlopeSettings
from companion.estimation import EkfConfig
from companion.estimation.slope import SlopeEstimatorConfig
from companion.estimation.velocity_source import VelocitySource
from companion.optics.aperture import Aperture
from companion.optics.camera import CameraModel, mount_rotation
from companion.pipeline import (
    ApertureConfig,
    HeightExcitation,
    InFlightStart,
    Pipeline,
    PipelineConfig,
    PipelineInputs,
    PipelineOutput,
    axis_from_heading,
)


def camera_models(cfg: CompanionConfig) -> list[CameraModel]:
    """The companion's calibrated cameras, in the config's order (a frame's ``camera_id`` indexes it)."""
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


def aperture_configs(cfg: CompanionConfig, yaw_rad: float) -> list[ApertureConfig]:
    """The apertures fixed in NED at the heading ``yaw_rad``, each with the index of its host camera."""
    names = [c.name for c in cfg.cameras]
    return [
        ApertureConfig(
            names.index(a.camera),
            Aperture.around(axis_from_heading(a.direction, yaw_rad), math.radians(a.theta0_deg)),
        )
        for a in cfg.apertures
    ]


# the autopilot's tilt "fused" this loosely is its heading alone: the estimator's own tilt sigma is
# a degree or two, so a 90° one moves it by a few ten-thousandths of what it says
HEADING_ONLY_TILT_STD_RAD = math.radians(90.0)
# under the heading alone, tilt, x/y accelerometer bias and velocity trade off unseen in flight: the
# bias starts as sure as after a rest and is held there instead of wandering with the velocity
HEADING_ONLY_ACCEL_BIAS_STD_M_S2 = 0.05


def ekf_config(
    vehicle: VehicleConfig,
    guard: GuardSection,
    imu: ImuSection | None = None,
    attitude_reference: AttitudeReference = AttitudeReference.TILT_AND_HEADING,
    velocity: VelocitySection | None = None,
) -> EkfConfig:
    """The estimator: the vehicle's drag as believed, the IMU's noise (measured or fixed) and biases,
    the autopilot's attitude fused too (its tilt as well unless ``attitude_reference`` is HEADING),
    and the limits beyond which its estimate is implausible (the vehicle's speed, the guard's sigmas)."""
    imu = ImuSection() if imu is None else imu
    tilt_std_rad = (
        EkfConfig.autopilot_tilt_std_rad
        if attitude_reference is AttitudeReference.TILT_AND_HEADING
        else HEADING_ONLY_TILT_STD_RAD
    )
    # the x/y accelerometer bias is observable in flight only against a tilt reference (the
    # estimation package's docstring): with the autopilot's heading alone it is held, not learnt
    tilt_fused = attitude_reference is AttitudeReference.TILT_AND_HEADING
    bias_std = imu.initial_accel_bias_std_m_s2
    if bias_std is None:
        bias_std = EkfConfig.initial_accel_bias_std_m_s2 if tilt_fused else HEADING_ONLY_ACCEL_BIAS_STD_M_S2
    bias_xy_walk = imu.accel_bias_xy_random_walk_m_s3_rt_hz
    if bias_xy_walk is None:
        walk_z = imu.accel_bias_random_walk_m_s3_rt_hz
        bias_xy_walk = EkfConfig.accel_bias_xy_random_walk_m_s3_rt_hz if tilt_fused else walk_z
    return EkfConfig(
        imu_noise=imu.noise,
        gyro_noise_density_rad_s_rt_hz=imu.gyro_noise_density_rad_s_rt_hz,
        accel_noise_density_m_s2_rt_hz=imu.accel_noise_density_m_s2_rt_hz,
        imu_noise_time_constant_s=imu.noise_time_constant_s,
        max_gyro_noise_std_rad_s=imu.max_gyro_noise_std_rad_s,
        max_accel_noise_std_m_s2=imu.max_accel_noise_std_m_s2,
        initial_accel_bias_std_m_s2=bias_std,
        accel_bias_random_walk_m_s3_rt_hz=imu.accel_bias_random_walk_m_s3_rt_hz,
        accel_bias_xy_random_walk_m_s3_rt_hz=bias_xy_walk,
        rotor_drag_1_s=vehicle.rotor_drag_1_s,
        vertical_drag_1_s=vehicle.vertical_drag_1_s,
        drag_ballistic_coef_kg_m2=vehicle.drag_ballistic_coef_kg_m2,
        fuse_autopilot_attitude=True,
        autopilot_tilt_std_rad=tilt_std_rad,
        # fused only where the config names the autopilot's velocity (the selector decides when)
        fuse_autopilot_velocity=velocity is not None and velocity.source is not VelocitySource.DRAG,
        max_speed_m_s=vehicle.max_speed_m_s,
        max_velocity_std_m_s=guard.max_velocity_std_m_s,
        max_tilt_std_rad=math.radians(guard.max_tilt_std_deg),
    )


def law_config(law: LawSection, vehicle: VehicleConfig) -> LawConfig:
    """The law's configuration: the one place a ``LawConfig`` is built from a config's sections."""
    return LawConfig(
        kind=law.kind,
        v_star_m_s=law.v_star_m_s,
        d_star_m=law.d_star_m,
        k_p=law.k_p,
        k_d=law.k_d,
        k_v=law.k_v,
        k_d2=law.k_d2,
        k_z_1_s=law.k_z_1_s,
        k_vi=law.k_vi,
        vi_max_n=law.vi_max_n,
        drag_1_s=law.drag_feedforward_1_s(vehicle),
    )


def slope_settings(slope: SlopeSection, guard: GuardSection) -> SlopeSettings:
    """The slope's estimator and schedule: the floor it keeps is the radius plus the guard's own."""
    return SlopeSettings(
        estimator=SlopeEstimatorConfig(
            flow_noise_1_s=slope.flow_noise_1_s,
            velocity_noise_m_s=slope.velocity_noise_m_s,
            time_constant_s=slope.time_constant_s,
        ),
        limits=SlopeLimits(
            floor_m=slope.vehicle_radius_m + guard.min_clearance_m,
            floor_margin=slope.floor_margin,
            damping_margin=slope.damping_margin,
            sigmas=slope.sigmas,
            max_sigma_rad=math.radians(slope.max_sigma_deg),
            max_d_star_factor=slope.max_d_star_factor,
        ),
        schedule=slope.schedule,
        vehicle_radius_m=slope.vehicle_radius_m,
    )


def pipeline_config(cfg: CompanionConfig, thrust_model: ThrustModel, yaw_rad: float) -> PipelineConfig:
    """The core's configuration for an engagement at the heading ``yaw_rad``."""
    return PipelineConfig(
        tuple(camera_models(cfg)),
        tuple(aperture_configs(cfg, yaw_rad)),
        law_config(cfg.law, cfg.vehicle),
        thrust_model,
        yaw_rad,
        ekf=with_wind(
            ekf_config(cfg.vehicle, cfg.guard, cfg.imu, cfg.autopilot.attitude_reference, cfg.velocity),
            cfg.wind,
        ),
        velocity=cfg.velocity.selector_config(),
        hover=hover_estimator_config(cfg.hover_estimation),
        slope=slope_settings(cfg.slope, cfg.guard),
        height_excitation=height_excitation(cfg.wind),
    )


def hover_estimator_config(section: HoverEstimationSection) -> HoverEstimatorConfig:
    """The hover throttle estimator's tuning from its config section."""
    return HoverEstimatorConfig(
        enabled=section.enabled,
        initial_std=section.initial_std,
        process_std_per_rt_s=section.process_std_per_rt_s,
        accel_noise_std_m_s2=max(section.accel_noise_std_m_s2, section.min_accel_noise_std_m_s2),
        min_accel_noise_std_m_s2=section.min_accel_noise_std_m_s2,
        gate_sd=section.gate_sd,
        max_rate_per_s=section.max_rate_per_s,
        range_fraction=section.range_fraction,
        latency_s=section.latency_s,
    )


def with_wind(ekf: EkfConfig, wind: WindSection) -> EkfConfig:
    """The estimator with the ``wind`` section's state (as it is when the section is off)."""
    if not wind.estimate:
        return ekf
    return replace(
        ekf,
        estimate_wind=True,
        initial_wind_std_m_s=wind.initial_std_m_s,
        wind_random_walk_m_s2_rt_hz=wind.random_walk_m_s2_rt_hz,
        flow_noise_std_1_s=wind.flow_noise_std_1_s,
    )


def height_excitation(wind: WindSection) -> HeightExcitation | None:
    """The set-point's excitation the ``wind`` section asks for (None: none)."""
    if not (wind.estimate and wind.excitation_amplitude > 0.0):
        return None
    return HeightExcitation(wind.excitation_amplitude, wind.excitation_period_s)


def build_pipeline(
    cfg: CompanionConfig, thrust_model: ThrustModel, yaw_rad: float, in_flight: InFlightStart | None = None
) -> Pipeline:
    """The core for this engagement: apertures fixed in NED at the heading of engagement; its
    estimator started from the autopilot's attitude and velocity when it starts in the air."""
    pc = pipeline_config(cfg, thrust_model, yaw_rad)
    return Pipeline(pc, np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0]), in_flight)


def reengaged_pipeline(
    cfg: CompanionConfig, thrust_model: ThrustModel, yaw_rad: float, previous: Pipeline
) -> Pipeline:
    """The core for an engagement at the heading ``yaw_rad``, rebuilt from ``previous``: a fresh law,
    the estimator, the cameras' last frames and the unchanged apertures' flows kept (``Pipeline.reengaged``).

    Every shell rebuilds here at every engagement, and replay too, so a log replays as it flew."""
    pc = pipeline_config(cfg, thrust_model, yaw_rad)
    return previous.reengaged(pc, np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0]))


def step_core(
    pipeline: Pipeline,
    attitude: Sequence[tuple[float, np.ndarray]],
    inputs: PipelineInputs,
    at_rest: bool,
) -> PipelineOutput:
    """One step of the core as every shell takes it: the autopilot's attitude, then ``Pipeline.step``
    (which fuses the autopilot's velocity, ``inputs.velocity``, where the config says)."""
    if pipeline.ekf is not None:
        for t_att, q in attitude:
            pipeline.ekf.update_autopilot_attitude(t_att, q)
    return pipeline.step(inputs, at_rest=at_rest)
