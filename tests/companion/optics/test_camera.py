"""The companion's camera model: hand-computed projections, round trips with distortion, aperture sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.errors import ConfigError
from companion.geometry import rotvec_to_rotation, unit
from companion.optics.aperture import Aperture
from companion.optics.camera import CameraModel, mount_rotation
from sitl.camera import CameraModel as SitlCamera

THETA0 = math.radians(20.0)
DISTORTION = (-0.28, 0.09, 0.0012, -0.0008, -0.012)  # a typical wide-angle lens


def _cam(mount: str = "down", distortion: tuple[float, ...] = (0.0,) * 5, **kw: object) -> CameraModel:
    return CameraModel(160, 120, 200.0, 180.0, 79.5, 59.5, distortion, mount_rotation(mount), **kw)  # type: ignore[arg-type]


def _distort(x: float, y: float, d: tuple[float, ...]) -> tuple[float, float]:
    """OpenCV's distortion model, written out by hand."""
    k1, k2, p1, p2, k3 = d
    r2 = x * x + y * y
    radial = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
    return (
        x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
        y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
    )


# ---------------------------------------------------------------------------------------------
# Projections
# ---------------------------------------------------------------------------------------------


def test_that_the_principal_point_is_the_optical_axis_of_each_mount() -> None:
    for mount, axis in (("down", [0.0, 0.0, 1.0]), ("forward", [1.0, 0.0, 0.0])):
        b = _cam(mount).pixels_to_bearings_body([[79.5, 59.5]])
        np.testing.assert_allclose(b[0], axis, atol=1e-12)


def test_that_body_bearings_project_where_hand_computation_puts_them() -> None:
    # down: image right = body right (y), image down = body backward (−x)
    px = _cam("down").bearings_body_to_pixels([[0.1, 0.2, 1.0], [-0.3, 0.0, 2.0]])
    np.testing.assert_allclose(
        px, [[79.5 + 200 * 0.2, 59.5 - 180 * 0.1], [79.5, 59.5 + 180 * 0.15]], atol=1e-9
    )
    # forward: image right = body right, image down = body down
    px = _cam("forward").bearings_body_to_pixels([[1.0, 0.2, 0.1]])
    np.testing.assert_allclose(px, [[79.5 + 200 * 0.2, 59.5 + 180 * 0.1]], atol=1e-9)


def test_that_distorted_projections_follow_the_opencv_model_written_by_hand() -> None:
    cam = _cam("forward", DISTORTION)
    for x, y in ((0.3, -0.2), (-0.25, 0.1), (0.05, 0.28)):
        xd, yd = _distort(x, y, DISTORTION)
        px = cam.bearings_body_to_pixels([[1.0, x, y]])  # forward mount: cam (x, y, 1) = body (1, x, y)
        np.testing.assert_allclose(px[0], [79.5 + 200 * xd, 59.5 + 180 * yd], atol=1e-9)


@pytest.mark.parametrize("distortion", [(0.0,) * 5, DISTORTION], ids=["pinhole", "distorted"])
@pytest.mark.parametrize("mount", ["down", "forward"])
def test_that_pixels_and_bearings_round_trip(distortion: tuple[float, ...], mount: str) -> None:
    cam = _cam(mount, distortion)
    rng = np.random.default_rng(3)
    px = rng.uniform([-0.5, -0.5], [159.5, 119.5], size=(500, 2))
    b = cam.pixels_to_bearings_body(px)
    np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(cam.bearings_body_to_pixels(b), px, atol=1e-4)
    # and the other way, from directions inside the field of view
    b2 = cam.pixels_to_bearings_body(rng.uniform([0, 0], [159, 119], size=(500, 2)))
    back = cam.pixels_to_bearings_body(cam.bearings_body_to_pixels(b2))
    assert float(np.max(np.linalg.norm(back - b2, axis=1))) < 1e-6


def test_that_the_model_of_a_sitl_camera_projects_as_the_sitl_does() -> None:
    sitl_cam = SitlCamera.from_hfov(
        320, 240, math.radians(80.0), "forward", distortion=DISTORTION, latency_s=0.04
    )
    cam = sitl_cam.lens
    assert cam.latency_s == 0.0  # the SITL stamps frames at exposure
    rng = np.random.default_rng(5)
    b_body = unit(np.column_stack([np.ones(300), rng.uniform(-0.6, 0.6, (300, 2))]))
    theirs, inside = sitl_cam.project_cam(b_body @ sitl_cam.R_body_to_cam.T)
    ours = cam.bearings_body_to_pixels(b_body)
    np.testing.assert_allclose(ours[inside], theirs[inside], atol=1e-9)


def test_that_directions_behind_or_beyond_the_lens_and_nan_pixels_give_nan() -> None:
    cam = _cam("down", DISTORTION)
    px = cam.bearings_body_to_pixels([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [0.0, 5.0, 1.0], [np.nan, 0.0, 1.0]])
    assert np.all(np.isnan(px))
    assert np.all(np.isnan(cam.pixels_to_bearings_body([[np.nan, 3.0], [np.inf, 1.0]])))
    # a distortion polynomial folds back beyond the image: 68° off axis, the lens model would put
    # this direction near the image centre; it must not be projected at all
    xd, yd = _distort(2.45, 0.0, DISTORTION)
    assert cam.in_image([[79.5 + 200 * xd, 59.5 + 180 * yd]])[0]
    assert np.all(np.isnan(cam.bearings_body_to_pixels([[0.0, 2.45, 1.0]])))


def test_that_a_distortion_that_folds_inside_the_image_is_refused() -> None:
    with pytest.raises(ValueError, match="folds back"):
        _cam("down", (-0.9, 0.0, 0.0, 0.0, 0.0))


def test_that_the_exposure_instant_is_the_stamp_minus_the_latency() -> None:
    assert _cam(latency_s=0.04).exposure_time_s(10.0) == pytest.approx(9.96)


# ---------------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------------


def test_that_a_camera_round_trips_through_a_plain_dict() -> None:
    mount = rotvec_to_rotation([0.1, -0.2, 0.05]) @ mount_rotation("forward")  # a slightly crooked mount
    cam = CameraModel(640, 480, 500.0, 498.0, 321.0, 238.5, DISTORTION, mount, 0.03, "front")
    again = CameraModel.from_dict(cam.to_dict())
    assert again.to_dict() == cam.to_dict()


def test_that_a_dict_with_a_field_of_view_and_a_mount_gives_a_centred_camera() -> None:
    cam = CameraModel.from_dict({"width_px": 640, "height_px": 480, "hfov_deg": 90.0, "mount": "forward"})
    assert cam.fx_px == pytest.approx(320.0) and cam.fy_px == cam.fx_px
    assert (cam.cx_px, cam.cy_px) == (319.5, 239.5)
    np.testing.assert_array_equal(cam.R_body_to_cam, mount_rotation("forward"))


@pytest.mark.parametrize(
    ("patch", "field"),
    [
        ({"width_px": 1.5}, "width_px"),
        ({"fx_px": -3.0}, "fx_px"),
        ({"hfov_deg": 70.0}, "fx_px"),  # both a field of view and focal lengths
        ({"distortion": [0.1, 0.2]}, "distortion"),
        ({"distortion": [0.1, 0.0, 0.0, "x", 0.0]}, "distortion[3]"),
        ({"distortion": [-0.9, 0.0, 0.0, 0.0, 0.0]}, "distortion"),
        ({"mount": "sideways"}, "mount"),
        ({"R_body_to_cam": [[1, 0, 0], [0, 1, 0], [0, 0, 2]]}, "R_body_to_cam"),
        ({"latency_s": -0.01}, "latency_s"),
        ({"exposure_s": 0.01}, "exposure_s"),
    ],
)
def test_that_a_bad_field_is_named_in_the_error(patch: dict[str, object], field: str) -> None:
    d: dict[str, object] = {"width_px": 160, "height_px": 120, "fx_px": 100.0, "fy_px": 100.0, **patch}
    with pytest.raises(ConfigError) as e:
        CameraModel.from_dict(d, source="cams.yaml")
    assert e.value.field == field and str(e.value).startswith(f"cams.yaml: {field}:")


def test_that_a_missing_size_is_named() -> None:
    with pytest.raises(ConfigError, match="height_px: missing"):
        CameraModel.from_dict({"width_px": 160, "hfov_deg": 70.0})


# ---------------------------------------------------------------------------------------------
# Aperture points
# ---------------------------------------------------------------------------------------------


def test_that_aperture_points_cover_the_cap_uniformly_in_solid_angle() -> None:
    cam = CameraModel.from_hfov(640, 480, math.radians(90.0), "down")
    R = rotvec_to_rotation([0.0, 0.0, 0.7])  # level, yawed
    ap = Aperture.around([0.0, 0.0, 1.0], THETA0)
    pts = cam.aperture_points(ap, R, n=400, margin_px=11.0)
    assert pts.n_kept == pts.n_sampled == 400
    np.testing.assert_allclose(pts.weights_sr, ap.area_sr / 400)
    # the pixels are the projections of the bearings, and the bearings are the cap seen from the body
    np.testing.assert_allclose(cam.bearings_body_to_pixels(pts.bearings_body), pts.pixels, atol=1e-9)
    q = pts.bearings_body @ R.T
    cos_t = q @ ap.axis_ned
    assert float(cos_t.min()) >= math.cos(THETA0) - 1e-12
    # equal solid angle: the fraction within θ of the axis is (1 − cos θ)/(1 − cos θ0)
    for theta in np.radians([5.0, 10.0, 15.0]):
        frac = float(np.mean(cos_t >= math.cos(theta)))
        assert frac == pytest.approx((1 - math.cos(theta)) / (1 - math.cos(THETA0)), abs=2.0 / 400)
    # and every azimuth sector holds its share
    x, y = q @ ap.R_cap_to_ned[:, 0], q @ ap.R_cap_to_ned[:, 1]
    counts = np.bincount(((np.arctan2(y, x) + np.pi) / (np.pi / 4)).astype(int) % 8, minlength=8)
    assert counts.min() >= 45 and counts.max() <= 55


def test_that_points_outside_the_image_or_its_margin_are_dropped() -> None:
    cam = CameraModel.from_hfov(160, 120, math.radians(70.0), "down")
    ap = Aperture.around([0.0, 0.0, 1.0], THETA0)
    R = rotvec_to_rotation([0.0, math.radians(12.0), 0.0])  # pitched up: the cap slides toward the bottom
    everything = ap.sample_directions_ned(210) @ R
    px_all = cam.bearings_body_to_pixels(everything)
    for margin in (0.0, 11.0):
        pts = cam.aperture_points(ap, R, 210, margin)
        inside = cam.in_image(px_all, margin)
        np.testing.assert_array_equal(pts.sample_index, np.flatnonzero(inside))
        assert 0 < pts.n_kept < 210
        np.testing.assert_allclose(pts.weights_sr, ap.area_sr / 210)  # each still stands for its own area
    assert cam.aperture_points(ap, R, 210, 11.0).n_kept < cam.aperture_points(ap, R, 210, 0.0).n_kept


def test_that_an_aperture_behind_the_camera_has_no_points() -> None:
    cam = CameraModel.from_hfov(160, 120, math.radians(70.0), "down")
    pts = cam.aperture_points(Aperture.around([0.0, 0.0, -1.0], THETA0), np.eye(3))
    assert pts.n_kept == 0 and pts.pixels.shape == (0, 2) and pts.bearings_body.shape == (0, 3)
