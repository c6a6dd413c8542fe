"""``companion.assemble``: the core as the config describes it, and nothing else."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from companion.assemble import build_pipeline, camera_models, law_config
from companion.config import CompanionConfig, config_from_dict
from companion.errors import ConfigError
from companion.estimation import EkfConfig, ImuNoiseMode

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "sitl-ardupilot.yaml"


def told(**sections: Any) -> CompanionConfig:
    """The shipped SITL config with ``sections``' fields laid over its own."""
    data = yaml.safe_load(CONFIG.read_text())
    for name, fields in sections.items():
        data[name] = fields if isinstance(fields, list) else data.get(name, {}) | fields
    return config_from_dict(data, "told")


def test_that_each_aperture_is_fixed_at_the_heading_and_hosted_by_the_camera_it_names() -> None:
    cfg = told(
        law={"kind": "multi_aperture"},
        apertures=[
            {"camera": "forward", "direction": "forward", "theta0_deg": 25},
            {"camera": "down", "direction": "down", "theta0_deg": 15},
        ],
    )
    yaw = math.radians(90.0)
    pipeline = build_pipeline(cfg, cfg.thrust_model(autopilot_tilt_compensation=False), yaw)
    first, second = pipeline.config.apertures
    assert (first.camera, second.camera) == (1, 0)
    np.testing.assert_allclose(first.aperture.axis_ned, [0.0, 1.0, 0.0], atol=1e-15)  # forward is east
    assert math.degrees(first.aperture.theta0_rad) == pytest.approx(25.0)
    assert math.degrees(second.aperture.theta0_rad) == pytest.approx(15.0)


def test_that_a_camera_told_a_latency_takes_its_frames_as_exposed_that_much_before_their_stamps() -> None:
    cameras = yaml.safe_load(CONFIG.read_text())["cameras"]
    cameras[1] |= {"latency_s": 0.03, "hfov_deg": None, "fx_px": 100.0, "cy_px": 50.0}
    down, forward = camera_models(told(cameras=cameras))
    assert down.exposure_time_s(10.0) == 10.0 and forward.exposure_time_s(10.0) == pytest.approx(9.97)
    assert (forward.fx_px, forward.fy_px, forward.cx_px, forward.cy_px) == (100.0, 100.0, 79.5, 50.0)
    assert down.fx_px == pytest.approx(80.0 / math.tan(math.radians(35.0)))


@pytest.mark.parametrize(
    ("law", "vehicle", "drag_1_s"),
    [
        ({}, {"rotor_drag_1_s": 0.42}, 0.42),  # the estimator's drag, fed forward
        ({"drag_1_s": 0.3}, {"rotor_drag_1_s": 0.42}, 0.3),  # a drag of the law's own
        ({"drag_feedforward": False}, {}, 0.0),
    ],
)
def test_that_the_law_feeds_forward_the_drag_it_is_told(law: dict, vehicle: dict, drag_1_s: float) -> None:
    cfg = told(law=law, vehicle=vehicle)
    built = law_config(cfg.law, cfg.vehicle)
    assert built.drag_1_s == drag_1_s
    assert (built.kind.value, built.k_p, built.k_d, built.k_vi) == ("unknown_normal", 22.5, 7.2, 5.0)


def test_that_a_drag_fed_forward_with_the_feed_forward_off_is_refused() -> None:
    with pytest.raises(ConfigError) as exc:
        told(law={"drag_feedforward": False, "drag_1_s": 0.3})
    assert exc.value.field == "law" and "drag_feedforward" in exc.value.problem


def test_that_the_estimator_models_the_drag_the_vehicle_is_told() -> None:
    cfg = told(vehicle={"rotor_drag_1_s": 0.5, "vertical_drag_1_s": 0.2})
    ekf = build_pipeline(cfg, cfg.thrust_model(autopilot_tilt_compensation=True), 0.0).config.ekf
    assert ekf is not None
    assert (ekf.rotor_drag_1_s, ekf.vertical_drag_1_s, ekf.fuse_autopilot_attitude) == (0.5, 0.2, True)
    assert ekf.drag_ballistic_coef_kg_m2 == 0.0  # no quadratic drag unless told


def test_that_the_estimator_models_the_quadratic_drag_the_vehicle_is_told() -> None:
    cfg = told(vehicle={"rotor_drag_1_s": 0.209, "drag_ballistic_coef_kg_m2": 17.209})
    ekf = build_pipeline(cfg, cfg.thrust_model(autopilot_tilt_compensation=True), 0.0).config.ekf
    assert ekf is not None
    assert (ekf.rotor_drag_1_s, ekf.drag_ballistic_coef_kg_m2) == (0.209, 17.209)


@pytest.mark.parametrize("value", [0.5, -1.0])
def test_that_a_ballistic_coefficient_no_airframe_has_is_refused_naming_the_field(value: float) -> None:
    with pytest.raises(ConfigError, match="drag_ballistic_coef_kg_m2"):
        told(vehicle={"drag_ballistic_coef_kg_m2": value})


def test_that_the_imu_section_reaches_the_estimator_and_defaults_to_measuring_the_noise() -> None:
    ekf = build_pipeline(told(), told().thrust_model(False), 0.0).config.ekf
    assert ekf.imu_noise is ImuNoiseMode.ESTIMATED
    assert ekf.accel_noise_density_m_s2_rt_hz == EkfConfig().accel_noise_density_m_s2_rt_hz
    imu = {
        "noise": "fixed",
        "gyro_noise_density_rad_s_rt_hz": 1e-3,
        "accel_noise_density_m_s2_rt_hz": 0.1,
        "noise_time_constant_s": 2.0,
        "max_gyro_noise_std_rad_s": 0.3,
        "max_accel_noise_std_m_s2": 4.0,
        "initial_accel_bias_std_m_s2": 0.3,
        "accel_bias_random_walk_m_s3_rt_hz": 0.01,
        "accel_bias_xy_random_walk_m_s3_rt_hz": 0.02,
    }
    cfg = told(imu=imu)
    ekf = build_pipeline(cfg, cfg.thrust_model(False), 0.0).config.ekf
    assert ekf.imu_noise is ImuNoiseMode.FIXED
    assert (
        ekf.gyro_noise_density_rad_s_rt_hz,
        ekf.accel_noise_density_m_s2_rt_hz,
        ekf.imu_noise_time_constant_s,
        ekf.max_gyro_noise_std_rad_s,
        ekf.max_accel_noise_std_m_s2,
        ekf.initial_accel_bias_std_m_s2,
        ekf.accel_bias_random_walk_m_s3_rt_hz,
        ekf.accel_bias_xy_random_walk_m_s3_rt_hz,
    ) == (1e-3, 0.1, 2.0, 0.3, 4.0, 0.3, 0.01, 0.02)


def test_that_the_plausibility_limits_reach_the_estimator_and_default_to_its_own() -> None:
    ekf = build_pipeline(told(), told().thrust_model(False), 0.0).config.ekf
    assert (ekf.max_speed_m_s, ekf.max_velocity_std_m_s) == (EkfConfig().max_speed_m_s, 5.0)
    assert ekf.max_tilt_std_rad == EkfConfig().max_tilt_std_rad == math.radians(10.0)
    cfg = told(vehicle={"max_speed_m_s": 8.0}, guard={"max_velocity_std_m_s": 2.0, "max_tilt_std_deg": 7.0})
    ekf = build_pipeline(cfg, cfg.thrust_model(False), 0.0).config.ekf
    assert (ekf.max_speed_m_s, ekf.max_velocity_std_m_s) == (8.0, 2.0)
    assert ekf.max_tilt_std_rad == pytest.approx(math.radians(7.0))


def test_that_the_hover_estimation_section_reaches_the_core() -> None:
    d = yaml.safe_load((Path(__file__).resolve().parents[2] / "configs" / "sitl-ardupilot.yaml").read_text())
    cfg = config_from_dict(d)
    model = cfg.thrust_model(autopilot_tilt_compensation=True)
    core = build_pipeline(cfg, model, 0.0)
    assert core.hover is not None and core.config.hover.max_rate_per_s == 0.03  # on by default
    assert core.hover_estimate is not None and core.hover_estimate.hover_throttle == model.hover_throttle
    d["hover_estimation"] = {"enabled": False, "latency_s": 0.05}
    off = build_pipeline(config_from_dict(d), model, 0.0)
    assert off.hover is None and off.config.hover.latency_s == 0.05 and off.thrust_model is model
