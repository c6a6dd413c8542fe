"""The core pipeline: guard states, flows from rendered frames, determinism.

Frames come from the SITL's renderer and samples from its sensor models; the pipeline sees only
those (no truth).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from companion.control.law import LawConfig, LawKind
from companion.control.setpoint import ThrustModel
from companion.geometry import GRAVITY_M_S2
from companion.measurements import BaroSample, Frame, ImuSample
from companion.optics.aperture import Aperture
from companion.pipeline import (
    ApertureConfig,
    ApertureStatus,
    GuardState,
    Pipeline,
    PipelineConfig,
    PipelineInputs,
    image_is_blank,
    images_identical,
)
from sitl.camera import CameraModel as SitlCamera
from sitl.render import Renderer
from sitl.world import flat_ground

D_STAR, V = 1.5, 0.3
LAW = LawConfig(LawKind.KNOWN_NORMAL, V, D_STAR, k_p=22.5, k_d=7.2, k_v=10.0)
MODEL = ThrustModel(mass_kg=3.0, hover_throttle=0.365)
SITL_CAM = SitlCamera.from_hfov(160, 120, math.radians(70.0), mount="down", name="down")
CAMERA = SITL_CAM.lens
RENDERER = Renderer(flat_ground(seed=4), SITL_CAM, rng=np.random.default_rng(0))


def config() -> PipelineConfig:
    aperture = Aperture.around([0.0, 0.0, 1.0], math.radians(20.0))
    return PipelineConfig((CAMERA,), (ApertureConfig(0, aperture),), LAW, MODEL, yaw_rad=0.0)


def imu_at(t: float) -> ImuSample:
    return ImuSample(t, np.zeros(3), np.array([0.0, 0.0, -GRAVITY_M_S2]))


def flight_inputs(
    n_frames: int, black: bool = False, black_columns: tuple[int, ...] = ()
) -> list[PipelineInputs]:
    """Level flight at 0.3 m/s, 1.5 m over the floor: 5 s at rest, then 25 Hz frames, 200 Hz IMU.

    ``black_columns``: one frame per camera per instant, camera ``k`` with its image columns left
    of ``black_columns[k]`` black (a surface with no texture over part of its view).
    """
    out = []
    t = -5.0
    while t < 0.0:  # at rest
        out.append(
            PipelineInputs(
                t,
                imu=[imu_at(t + k / 200) for k in range(8)],
                baro=[BaroSample(t, 101325.0 - 12.0 * 1.5, 15.0)],
            )
        )
        t += 0.04
    for k in range(n_frames):
        t = k * 0.04
        p = np.array([V * t, 0.0, -1.5])
        image = np.zeros((120, 160), np.uint8) if black else RENDERER.render(p, np.array([1.0, 0, 0, 0]))
        frames = [Frame(0, t, image, k)]
        if black_columns:
            frames = []
            for camera, columns in enumerate(black_columns):
                masked = image.copy()
                masked[:, :columns] = 0
                frames.append(Frame(camera, t, masked, k))
        out.append(
            PipelineInputs(
                t,
                frames=frames,
                imu=[imu_at(t + j / 200) for j in range(8)],
                baro=[BaroSample(t, 101325.0 - 12.0 * 1.5, 15.0)],
            )
        )
    return out


def run(inputs: list[PipelineInputs]) -> list:
    p = Pipeline(config(), [1.0, 0.0, 0.0])
    return [p.step(i, at_rest=i.t_s < 0.0) for i in inputs]


def test_that_without_samples_it_is_initialising_and_sends_nothing() -> None:
    out = Pipeline(config(), [1.0, 0.0, 0.0]).step(PipelineInputs(0.0))
    assert out.setpoint is None and out.telemetry.guard is GuardState.INITIALISING


def test_that_at_rest_it_sends_nothing() -> None:
    outs = run(flight_inputs(0))
    assert all(o.setpoint is None and o.telemetry.guard is GuardState.INITIALISING for o in outs)


def test_that_rendered_frames_give_the_flow_and_a_setpoint() -> None:
    outs = run(flight_inputs(12))
    last = outs[-1]
    assert last.telemetry.guard is GuardState.OK and last.setpoint is not None
    w = np.array(last.telemetry.apertures[0].w_ned_1_s)
    # the flow of eq 10 is v/d: 0.2 1/s forward, nothing else (the estimator sees the true motion)
    np.testing.assert_allclose(w, [V / 1.5, 0.0, 0.0], atol=0.01)
    assert last.telemetry.apertures[0].inliers > 150


def test_that_the_telemetry_carries_the_imu_noise_and_the_accel_bias_the_estimator_uses() -> None:
    p = Pipeline(config(), [1.0, 0.0, 0.0])
    assert all(math.isnan(x) for x in p.step(PipelineInputs(0.0)).telemetry.accel_bias_std_frd_m_s2)
    outs = [p.step(i, at_rest=i.t_s < 0.0) for i in flight_inputs(2)]
    assert p.ekf is not None
    s = p.ekf.state()
    tel = outs[-1].telemetry
    assert tel.accel_noise_std_frd_m_s2 == tuple(s.accel_noise_std_frd_m_s2.tolist())
    assert tel.gyro_noise_std_frd_rad_s == tuple(s.gyro_noise_std_frd_rad_s.tolist())
    assert tel.accel_bias_frd_m_s2 == tuple(s.accel_bias_frd_m_s2.tolist())
    assert tel.accel_bias_std_frd_m_s2 == tuple(s.accel_bias_std_frd_m_s2.tolist())
    # these samples are exact: the noise is the configured floor, the datasheet's
    floor = p.config.ekf.accel_noise_density_m_s2_rt_hz * math.sqrt(p.config.ekf.imu_rate_hz)
    assert tel.accel_noise_std_frd_m_s2 == pytest.approx((floor,) * 3, rel=1e-12)


def test_that_black_frames_give_no_flow_and_no_setpoint() -> None:
    last = run(flight_inputs(8, black=True))[-1]
    assert last.setpoint is None and last.telemetry.guard is GuardState.NO_FLOW
    assert last.telemetry.apertures[0].status is ApertureStatus.BLANK_FRAME


def test_that_a_blank_image_is_one_without_contrast_even_with_a_sensors_noise() -> None:
    rng = np.random.default_rng(2)
    lens_cap = np.clip(rng.normal(3.0, 1.0, (120, 160)), 0, 255).astype(np.uint8)  # dark noise only
    assert image_is_blank(lens_cap) and image_is_blank(np.full((120, 160), 255, np.uint8))
    scene = RENDERER.render(np.array([0.0, 0.0, -1.5]), np.array([1.0, 0, 0, 0]))
    hazy = (120 + np.linspace(0.0, 12.0, 160)[None, :] + rng.normal(0.0, 1.0, (120, 160))).astype(np.uint8)
    assert not image_is_blank(scene) and not image_is_blank(hazy)  # a gradient of 12 levels is a view


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 40), st.integers(1, 40), st.integers(0, 2**32 - 1), st.floats(0.0, 4.0))
def test_that_blank_is_a_standard_deviation_under_two_grey_levels(
    h: int, w: int, seed: int, std: float
) -> None:
    rng = np.random.default_rng(seed)
    image = np.clip(rng.normal(128.0, std, (8 * h, 8 * w)), 0, 255).astype(np.uint8)
    sigma = float(np.std(image[::8, ::8]))
    assume(abs(sigma - 2.0) > 1e-9)  # two samples 4 levels apart are 2.0 exactly, to rounding
    assert image_is_blank(image) == (sigma < 2.0)


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 30), st.integers(1, 30), st.integers(0, 2**32 - 1), st.integers(0, 3))
def test_that_identical_images_are_those_equal_in_every_pixel(
    h: int, w: int, seed: int, changed: int
) -> None:
    """The middle row is compared first: a change anywhere else is still seen."""
    rng = np.random.default_rng(seed)
    a = rng.integers(0, 256, (h, w)).astype(np.uint8)
    b = a.copy()
    for _ in range(changed):  # pixels off the middle row where there are any
        rows = [r for r in range(h) if r != h // 2] or [h // 2]
        r, c = int(rng.choice(rows)), int(rng.integers(0, w))
        b[r, c] ^= np.uint8(1 + rng.integers(0, 255))
    assert images_identical(a, b) == bool(np.array_equal(a, b))


def test_that_a_frame_of_the_wrong_size_or_type_blinds_its_camera_and_is_counted() -> None:
    """A source's bug or a corrupt stream: no setpoint on that step, and the next good frame flies on."""
    inputs = flight_inputs(16)
    flying = [i for i in inputs if i.frames]
    for k, bad in ((10, np.zeros((119, 160), np.uint8)), (12, np.zeros((120, 160), np.float32)), (14, "x")):
        f = flying[k].frames[0]
        flying[k].frames[0] = Frame(f.camera_id, f.t_stamp_s, bad, f.seq)  # type: ignore[arg-type]
    p = Pipeline(config(), [1.0, 0.0, 0.0])
    outs = [
        o for i, o in zip(inputs, (p.step(i, at_rest=i.t_s < 0.0) for i in inputs), strict=True) if i.frames
    ]
    for k in (10, 12, 14):
        assert outs[k].setpoint is None and outs[k].telemetry.guard is GuardState.NO_FLOW, k
        assert outs[k].telemetry.apertures[0].status is ApertureStatus.BAD_FRAME
        assert "camera down blind" in outs[k].telemetry.reason
        assert outs[k + 1].setpoint is not None and outs[k + 1].telemetry.guard is GuardState.OK, k
    assert p.frames_rejected == 3


def two_cameras() -> PipelineConfig:
    """Two down cameras, one aperture each (a rig where one camera may fail alone)."""
    aperture = Aperture.around([0.0, 0.0, 1.0], math.radians(20.0))
    second = SitlCamera.from_hfov(160, 120, math.radians(70.0), mount="down", name="second").lens
    apertures = (ApertureConfig(0, aperture), ApertureConfig(1, aperture))
    law = LawConfig(LawKind.MULTI_APERTURE, V, D_STAR, k_p=22.5, k_d=7.2, k_v=10.0)
    return PipelineConfig((CAMERA, second), apertures, law, MODEL, yaw_rad=0.0)


@pytest.mark.parametrize("failure", ["dropout", "black"])
def test_that_a_camera_gone_blind_stops_the_setpoint_instead_of_flying_on_the_others(failure: str) -> None:
    """Its apertures' terrain would count as far away: no setpoint, and why (a black image at once,
    a camera silent once it has been for max_flow_age_s)."""
    inputs = flight_inputs(24, black_columns=(0, 0))  # both cameras see the floor whole
    flying = [i for i in inputs if i.frames]
    for k in range(10, 24):  # from frame 10 the second camera sends nothing, or black images
        f = flying[k].frames[1]
        if failure == "dropout":
            del flying[k].frames[1]
        else:
            flying[k].frames[1] = Frame(1, f.t_stamp_s, np.zeros_like(f.image), f.seq)
    p = Pipeline(two_cameras(), [1.0, 0.0, 0.0])
    outs = [
        o for i, o in zip(inputs, (p.step(i, at_rest=i.t_s < 0.0) for i in inputs), strict=True) if i.frames
    ]
    assert outs[9].setpoint is not None and outs[9].telemetry.guard is GuardState.OK
    age = PipelineConfig.max_flow_age_s
    for k in range(10, 24):
        t_blind = flying[k].t_s - flying[9].t_s
        if failure == "dropout" and t_blind <= age - 1e-9:
            assert outs[k].setpoint is not None, k  # a camera's hiccup is flown through
        else:
            assert outs[k].setpoint is None and outs[k].telemetry.guard is GuardState.NO_FLOW, k
            assert "camera second blind (last usable image" in outs[k].telemetry.reason
            assert "apertures 1 unseen" in outs[k].telemetry.reason
    assert p.blank_frames == (14 if failure == "black" else 0)


def test_that_a_frozen_camera_is_dropped_and_gives_no_flow() -> None:
    """The same image again with a new stamp (a stuck driver): dropped, so no zero flow is flown."""
    inputs = flight_inputs(20)
    flying = [i for i in inputs if i.frames]
    stuck = flying[8].frames[0].image
    for k in range(9, 20):  # from frame 9 on the camera repeats frame 8's pixels, stamps moving on
        f = flying[k].frames[0]
        flying[k].frames[0] = Frame(f.camera_id, f.t_stamp_s, stuck.copy(), f.seq)
    p = Pipeline(config(), [1.0, 0.0, 0.0])
    outs = [p.step(i, at_rest=i.t_s < 0.0) for i in inputs]
    moving = outs[len(inputs) - 20 + 8]
    assert moving.telemetry.guard is GuardState.OK and moving.setpoint is not None
    assert p.frozen_frames == 11 and p.frames_rejected == 11
    last = outs[-1]
    assert last.setpoint is None and last.telemetry.guard is GuardState.NO_FLOW
    assert last.telemetry.apertures[0].status is ApertureStatus.FROZEN_FRAME


def test_that_a_frame_from_an_unknown_camera_is_dropped_and_counted() -> None:
    p = Pipeline(config(), [1.0, 0.0, 0.0])
    p.step(PipelineInputs(0.0, imu=[imu_at(0.0), imu_at(0.005)]))
    p.step(PipelineInputs(0.01, frames=[Frame(3, 0.0, np.zeros((120, 160), np.uint8))]))
    assert p.frames_rejected == 1


def test_that_the_pipeline_is_deterministic() -> None:
    inputs = flight_inputs(6)
    a, b = run(inputs), run(inputs)
    sa = [o.setpoint for o in a if o.setpoint is not None]
    sb = [o.setpoint for o in b if o.setpoint is not None]
    assert sa and len(sa) == len(sb)
    for x, y in zip(sa, sb, strict=True):
        assert np.array_equal(x.q_body_to_ned, y.q_body_to_ned) and x.thrust_norm == y.thrust_norm


def test_that_a_bad_config_is_refused() -> None:
    aperture = Aperture.around([0.0, 0.0, 1.0], math.radians(20.0))
    with pytest.raises(ValueError, match="camera 2"):
        PipelineConfig((CAMERA,), (ApertureConfig(2, aperture),), LAW, MODEL, yaw_rad=0.0)


def two_aperture_run(black_columns: tuple[int, int], kind: LawKind = LawKind.MULTI_APERTURE) -> list:
    """Two down cameras, one aperture each (the cap is the disc of ~42 px radius at the image centre)."""
    aperture = Aperture.around([0.0, 0.0, 1.0], math.radians(20.0))
    law = LawConfig(kind, V, D_STAR, k_p=22.5, k_d=7.2, k_v=10.0)
    cfg = PipelineConfig(
        (CAMERA, CAMERA), (ApertureConfig(0, aperture), ApertureConfig(1, aperture)), law, MODEL, yaw_rad=0.0
    )
    p = Pipeline(cfg, [1.0, 0.0, 0.0])
    return [p.step(i, at_rest=i.t_s < 0.0) for i in flight_inputs(12, black_columns=black_columns)]


def test_that_a_cap_seen_in_part_adds_to_a_whole_one_in_a_multi_aperture_law() -> None:
    # camera 1 sees texture on only the right ~40 % of its cap: too few inliers for a whole view,
    # but the rest is seen, empty; it is flown on beside camera 0's whole view, the guard says so
    last = two_aperture_run((0, 90))[-1]
    whole, part = last.telemetry.apertures
    assert last.setpoint is not None and last.telemetry.guard is GuardState.DEGRADED
    assert "seen in part: 1" in last.telemetry.reason
    assert whole.status is ApertureStatus.OK and part.status is ApertureStatus.PARTIAL
    assert part.inliers < 0.5 * 210 <= whole.inliers
    # the empty part counts as nothing seen: the flow is a part of the whole cap's, in its direction
    w_whole, w_part = np.array(whole.w_ned_1_s), np.array(part.w_ned_1_s)
    assert 0.25 * w_whole[0] < w_part[0] < 0.6 * w_whole[0]  # about 40 % of the cap is textured


def test_that_partial_views_alone_are_never_flown() -> None:
    last = two_aperture_run((90, 90))[-1]
    assert last.setpoint is None and last.telemetry.guard is GuardState.NO_FLOW
    assert "only partial views" in last.telemetry.reason


def test_that_one_aperture_seen_in_part_is_dropped() -> None:
    last = run(flight_inputs(12, black_columns=(90,)))[-1]
    assert last.setpoint is None and last.telemetry.guard is GuardState.NO_FLOW
    assert last.telemetry.apertures[0].status is ApertureStatus.PARTIAL_VIEW
