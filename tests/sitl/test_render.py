"""Cameras and the renderer: plane homographies, LK against true motion, anti-aliasing, noise."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from companion.geometry import euler_to_quat
from companion.optics.camera import mount_rotation
from sitl.camera import CameraModel
from sitl.render import Renderer
from sitl.world import Facet, World, corridor, flat_ground, ramp, room_corner, steps, wall_ahead

HFOV = math.radians(70.0)


def _psnr(a: NDArray[np.generic], b: NDArray[np.generic], mask: NDArray[np.bool_] | None = None) -> float:
    """Peak signal-to-noise ratio (dB, peak 255) of ``a`` against ``b`` over ``mask``."""
    d = a.astype(np.float64) - b.astype(np.float64)
    d = d if mask is None else d[mask]
    return float(10.0 * np.log10(255.0**2 / np.mean(d * d)))


def _plane_homography(
    cam: CameraModel,
    world: World,
    facet: int,
    pose_a: tuple[NDArray[np.float64], NDArray[np.float64]],
    pose_b: tuple[NDArray[np.float64], NDArray[np.float64]],
) -> NDArray[np.float64]:
    """``H = K (R − t nᵀ/d) K⁻¹``: pixels of pose A to pixels of pose B for points on the facet's plane."""
    # X_b = R X_a + t (camera frames); n is the plane's free-side normal in camera A's frame (toward the
    # camera) and d camera A's distance to the plane, so that nᵀ X_a = −d.
    o_a, R_an = cam.pose_cam_to_ned(*pose_a)
    o_b, R_bn = cam.pose_cam_to_ned(*pose_b)
    R = R_bn.T @ R_an
    t = R_bn.T @ (o_a - o_b)
    f = world.facets[facet]
    n = R_an.T @ f.normal_ned
    d = f.signed_distance(o_a)
    return np.asarray(cam.K @ (R - np.outer(t, n) / d) @ np.linalg.inv(cam.K), dtype=np.float64)


def _pose(p: list[float], rpy: tuple[float, float, float]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A vehicle pose from a position and roll, pitch, yaw (rad)."""
    return np.array(p, dtype=np.float64), euler_to_quat(*rpy)


def _texture_along_rays(
    renderer: Renderer, pose: tuple[NDArray[np.float64], NDArray[np.float64]]
) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """A reference frame made independently: each pixel's ray cast onto the world, its texture sampled."""
    # The footprint is the long axis of the pixel's footprint on the facet, from the hit points of the
    # rays through the pixel's edges (range · pixel angle / cos(incidence) for an on-axis pixel).
    cam, world = renderer.camera, renderer.world
    o, R_cn = cam.pose_cam_to_ned(*pose)
    ys, xs = np.mgrid[0 : cam.height_px, 0 : cam.width_px].astype(np.float64)
    px = np.column_stack([xs.ravel(), ys.ravel()])

    def rays(p: NDArray[np.float64]) -> NDArray[np.float64]:
        d = np.column_stack([cam.undistort_pixels(p), np.ones(len(p))]) @ R_cn.T
        return np.asarray(d / np.linalg.norm(d, axis=1, keepdims=True), dtype=np.float64)

    d = rays(px)
    idx, rng = world.raycast(o, d)
    out = np.full(len(d), renderer.background_grey)
    for i in np.unique(idx[idx >= 0]):
        sel = idx == i
        f = world.facets[int(i)]

        def hit(p: NDArray[np.float64], f: Facet = f) -> NDArray[np.float64]:
            r = rays(p)
            return o + r * (f.offset_m - f.normal_ned @ o) / (r @ f.normal_ned)[:, None]

        q = px[sel]
        dx, dy = np.array([0.5, 0.0]), np.array([0.0, 0.5])
        jx = hit(q + dx) - hit(q - dx)
        jy = hit(q + dy) - hit(q - dy)
        footprint = np.linalg.svd(np.stack([jx, jy], axis=2), compute_uv=False)[:, 0]
        uv = f.to_uv(o + d[sel] * rng[sel, None])
        out[sel] = renderer.textures[int(i)].sample(uv, footprint, renderer.lod_bias)
    shape = (cam.height_px, cam.width_px)
    return out.reshape(shape), idx.reshape(shape)


def _interior(labels: NDArray[np.intp]) -> NDArray[np.bool_]:
    """Pixels not next to a change of facet (boundaries are rasterised to ±1 pixel)."""
    edges = cv2.Laplacian(labels.astype(np.float32), cv2.CV_32F) != 0
    return np.asarray(~(cv2.dilate(edges.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0))


# ---------------------------------------------------------------------------------------------
# Camera model
# ---------------------------------------------------------------------------------------------


def test_that_a_camera_from_a_field_of_view_has_the_matching_focal_length_and_centre() -> None:
    cam = CameraModel.from_hfov(160, 120, HFOV)
    assert cam.fx_px == pytest.approx(80.0 / math.tan(HFOV / 2)) and cam.fy_px == cam.fx_px
    assert (cam.cx_px, cam.cy_px) == (79.5, 59.5)
    # the outer edges of the first and last pixels are ±hfov/2 off axis
    xy = cam.undistort_pixels([[-0.5, 59.5], [159.5, 59.5]])
    np.testing.assert_allclose(np.arctan(xy[:, 0]), [-HFOV / 2, HFOV / 2], atol=1e-12)


def test_that_the_standard_mounts_point_the_optical_axis_down_and_forward() -> None:
    for name, axis_body in (("down", [0, 0, 1]), ("forward", [1, 0, 0])):
        R = mount_rotation(name)
        np.testing.assert_allclose(R.T @ [0, 0, 1], axis_body, atol=1e-15)  # camera z in body
        np.testing.assert_allclose(R.T @ [1, 0, 0], [0, 1, 0], atol=1e-15)  # image right = body right
        assert np.linalg.det(R) == pytest.approx(1.0)
    cam = CameraModel.from_hfov(160, 120, HFOV, "forward")
    # level vehicle at the origin: a point 10 m north, 1 m east and 0.5 m down projects right and below centre
    px, ok = cam.project_ned([[10.0, 1.0, 0.5]], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(px[0], [79.5 + cam.fx_px * 0.1, 59.5 + cam.fy_px * 0.05], atol=1e-9)
    assert ok[0]


def test_that_distorted_pixels_round_trip_through_their_rays() -> None:
    cam = CameraModel.from_hfov(320, 240, HFOV, distortion=(-0.25, 0.08, 0.001, -0.001, 0.01))
    gen = np.random.default_rng(0)
    px = gen.uniform([0, 0], [319, 239], size=(200, 2))
    np.testing.assert_allclose(cam.distort_normalized(cam.undistort_pixels(px)), px, atol=1e-6)
    rays = cam.pixel_rays_cam()
    assert rays.shape == (240, 320, 3)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=2), 1.0, atol=1e-12)
    # barrel distortion: the corner pixel sees farther off axis than the undistorted pinhole would
    corner = cam.pixel_rays_cam()[0, 0]
    assert math.atan2(math.hypot(corner[0], corner[1]), corner[2]) > math.atan(
        math.hypot(159.5, 119.5) / cam.fx_px
    )


def test_that_frame_timing_has_the_rate_latency_and_stamp_jitter_configured() -> None:
    cam = CameraModel.from_hfov(160, 120, HFOV, rate_hz=25.0, latency_s=0.030, timestamp_jitter_s=0.002)
    gen = np.random.default_rng(1)
    timings = [cam.frame_timing(k, gen, t0_s=1.0) for k in range(4000)]
    assert timings[10].t_exposure_s == pytest.approx(1.4)
    assert all(t.t_delivery_s - t.t_exposure_s == pytest.approx(0.030) for t in timings)
    err = np.array([t.t_stamp_s - t.t_exposure_s for t in timings])
    # 4000 samples: the std's relative standard error is 1/sqrt(2·4000) ≈ 1.1 %
    assert err.std() == pytest.approx(0.002, rel=0.05)
    assert abs(err.mean()) < 4 * 0.002 / math.sqrt(4000)


# ---------------------------------------------------------------------------------------------
# Rendering geometry
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("world", "facet", "mount", "pose_a", "pose_b"),
    [
        (
            flat_ground(seed=3),
            0,
            "down",
            _pose([0.3, 0.2, -2.0], (0.03, -0.02, 0.5)),
            _pose([0.42, 0.12, -1.9], (0.06, 0.01, 0.55)),
        ),
        (
            wall_ahead(x_m=4.0, height_m=30.0, with_ground=False, seed=8),
            0,
            "forward",
            _pose([0.0, 0.0, -3.0], (0.02, 0.05, -0.1)),
            _pose([0.25, -0.15, -3.1], (-0.03, 0.02, -0.05)),
        ),
        (
            ramp(x0_m=-50.0, percent=25.0, seed=9),
            1,
            "down",
            _pose([0.0, 0.0, -14.5], (0.1, 0.0, 0.2)),
            _pose([0.2, 0.1, -14.4], (0.07, 0.04, 0.25)),
        ),
    ],
    ids=["ground-down", "wall-forward", "slope-down"],
)
def test_that_a_frame_at_pose_b_is_the_frame_at_pose_a_warped_by_the_plane_homography(
    world: World,
    facet: int,
    mount: str,
    pose_a: tuple[NDArray[np.float64], NDArray[np.float64]],
    pose_b: tuple[NDArray[np.float64], NDArray[np.float64]],
) -> None:
    cam = CameraModel.from_hfov(320, 240, HFOV, mount)
    r = Renderer(world, cam)
    a = r.render(*pose_a, noise=False)
    b = r.render(*pose_b, noise=False)
    assert np.all(
        world.raycast(
            *cam.pose_cam_to_ned(*pose_b)[:1],
            cam.pixel_rays_cam().reshape(-1, 3) @ cam.pose_cam_to_ned(*pose_b)[1].T,
        )[0]
        == facet
    )
    H = _plane_homography(cam, world, facet, pose_a, pose_b)
    warped = cv2.warpPerspective(a, H, (320, 240), flags=cv2.INTER_CUBIC)
    inside = cv2.warpPerspective(np.full_like(a, 255), H, (320, 240), flags=cv2.INTER_NEAREST)
    valid = cv2.erode(inside, np.ones((5, 5), np.uint8)) > 0  # away from the warp's borders
    assert valid.mean() > 0.6
    # 30 dB: an RMS difference under 8 grey levels for a texture of ~20 grey levels std; the
    # residual comes from the two frames' different footprints (mip levels) and the test's own warp
    assert _psnr(warped, b, valid) >= 30.0
    # the check can fail: without the homography the frames differ by ~20 dB
    assert _psnr(a, b, valid) < 25.0


def test_that_lucas_kanade_on_two_frames_recovers_the_true_image_motion() -> None:
    world = ramp(x0_m=0.5, percent=25.0, seed=21)
    cam = CameraModel.from_hfov(320, 240, HFOV, "down")
    r = Renderer(world, cam)
    pose_a = _pose([0.0, 0.0, -1.5], (0.03, -0.02, 0.4))
    # 25 Hz at ~0.5 m/s with a 0.6 rad/s turn: a few pixels of motion
    pose_b = _pose([0.02, 0.006, -1.505], (0.035, -0.018, 0.424))
    a = r.render(*pose_a, noise=False)
    b = r.render(*pose_b, noise=False)
    pts = cv2.goodFeaturesToTrack(a, 300, 0.01, 7, blockSize=7)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-4)
    nxt, status, _ = cv2.calcOpticalFlowPyrLK(a, b, pts, None, winSize=(21, 21), maxLevel=3, criteria=crit)
    p0 = pts.reshape(-1, 2).astype(np.float64)
    # truth: cast each feature's ray at pose A onto the world, project the 3-D point at pose B
    o_a, R_an = cam.pose_cam_to_ned(*pose_a)
    rays = np.column_stack([cam.undistort_pixels(p0), np.ones(len(p0))]) @ R_an.T
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    _, rng = world.raycast(o_a, rays)
    truth, _ = cam.project_ned(o_a + rays * rng[:, None], *pose_b)
    # LK's 21×21 window must lie inside both frames (points near the border are not trackable)
    half = 11.0
    inside = np.all((p0 >= half) & (p0 <= [319 - half, 239 - half]), axis=1)
    inside &= np.all((truth >= half) & (truth <= [319 - half, 239 - half]), axis=1)
    ok = (status.ravel() == 1) & inside
    assert ok.sum() > 200
    motion = np.linalg.norm(truth - p0, axis=1)
    assert 1.5 < float(np.median(motion)) < 10.0
    err = nxt.reshape(-1, 2)[ok] - truth[ok]
    rms = float(np.sqrt(np.mean(np.sum(err * err, axis=1))))
    assert rms < 0.1


@pytest.mark.parametrize(
    ("world", "mount", "pose"),
    [
        (room_corner(front_x_m=6.0, side_y_m=3.0), "forward", _pose([0.0, 0.0, -1.0], (0.0, -0.1, 0.4))),
        (
            steps(x0_m=3.0, n_steps=4, rise_m=0.3, run_m=0.6),
            "forward",
            _pose([0.0, 0.0, -1.5], (0.05, -0.3, 0.1)),
        ),
        (
            flat_ground() + wall_ahead(x_m=5.0, height_m=2.0, with_ground=False, seed=2),
            "forward",
            _pose([0.0, 0.0, -2.5], (0.0, -0.2, 0.2)),
        ),
    ],
    ids=["corner", "steps", "wall-over-ground"],
)
def test_that_each_pixel_shows_the_texture_where_its_ray_first_hits_the_world(
    world: World, mount: str, pose: tuple[NDArray[np.float64], NDArray[np.float64]]
) -> None:
    cam = CameraModel.from_hfov(240, 180, HFOV, mount)
    r = Renderer(world, cam, background_grey=200.0)
    img = r.render_float(*pose)
    ref, labels = _texture_along_rays(r, pose)
    assert len(np.unique(labels)) >= 3  # several facets (and sky) in view, with occlusions
    diff = (img - ref)[_interior(labels)]
    # they differ by the interpolation of the mip level between grid points (largest near a horizon)
    # and fixed-point interpolation; measured RMS 0.04–0.5 grey level
    assert float(np.sqrt(np.mean(diff * diff))) < 1.0
    assert float(np.percentile(np.abs(diff), 99.5)) < 5.0


@pytest.mark.slow
def test_that_random_views_of_several_worlds_match_the_ray_cast_reference() -> None:
    gen = np.random.default_rng(0)
    worlds = [
        room_corner(front_x_m=6.0, side_y_m=3.0, front_height_m=1.0),
        corridor(width_m=3.0),
        steps(x0_m=2.0, n_steps=3, rise_m=0.4, run_m=0.8),
        ramp(x0_m=1.0, percent=40.0, rise_m=2.0),
    ]
    rms = []
    for world in worlds:
        for mount in ("down", "forward"):
            cam = CameraModel.from_hfov(150, 100, math.radians(gen.uniform(40.0, 100.0)), mount)
            r = Renderer(world, cam, background_grey=200.0)
            for _ in range(3):
                p = np.array([gen.uniform(-2.0, 5.0), gen.uniform(-1.0, 1.0), -gen.uniform(0.05, 6.0)])
                if world.clearance(p) < 0.05:
                    continue
                pose = (
                    p,
                    euler_to_quat(gen.uniform(-0.5, 0.5), gen.uniform(-0.6, 0.6), gen.uniform(-3.0, 3.0)),
                )
                ref, labels = _texture_along_rays(r, pose)
                diff = (r.render_float(*pose) - ref)[_interior(labels)]
                rms.append(float(np.sqrt(np.mean(diff * diff))))
    assert len(rms) >= 18
    # measured: median 0.04, worst 0.7 grey level (views whose horizon crosses the frame)
    assert float(np.median(rms)) < 0.2
    assert max(rms) < 1.5


def test_that_a_distorted_camera_shows_the_texture_along_its_distorted_rays() -> None:
    world = ramp(x0_m=0.5, percent=25.0)
    cam = CameraModel.from_hfov(240, 180, HFOV, "down", distortion=(-0.25, 0.08, 0.001, -0.001, 0.0))
    r = Renderer(world, cam)
    pose = _pose([0.0, 0.0, -1.5], (0.05, 0.1, 0.3))
    img = r.render_float(*pose)
    ref, _ = _texture_along_rays(r, pose)
    # the frame is resampled once from an undistorted image (bilinear), which blurs it a little:
    # measured RMS 1.1 grey level
    assert float(np.sqrt(np.mean((img - ref) ** 2))) < 2.0
    assert _psnr(img, ref) > 38.0


def test_that_pixels_whose_rays_miss_the_world_show_the_background() -> None:
    world = flat_ground(half_size_m=50.0)
    cam = CameraModel.from_hfov(160, 120, HFOV, "forward")
    r = Renderer(world, cam, background_grey=210.0)
    img = r.render(*_pose([0.0, 0.0, -1.0], (0.0, 0.0, 0.0)), noise=False)
    assert np.all(img[:50] == 210)  # above the horizon
    assert np.std(img[80:]) > 5.0  # textured ground below it


# ---------------------------------------------------------------------------------------------
# Texture and sampling
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("height_m", [1.0, 4.0, 15.0])
def test_that_sampling_is_anti_aliased_like_a_supersampled_frame(height_m: float) -> None:
    world = flat_ground(seed=5)
    pose = _pose([0.0, 0.0, -height_m], (0.1, 0.0, 0.3))
    small = Renderer(world, CameraModel.from_hfov(160, 120, HFOV)).render_float(*pose)
    big = Renderer(world, CameraModel.from_hfov(640, 480, HFOV)).render_float(*pose)
    supersampled = cv2.resize(big, (160, 120), interpolation=cv2.INTER_AREA)
    point_sampled = Renderer(world, CameraModel.from_hfov(160, 120, HFOV), lod_bias=-30.0).render_float(*pose)
    good = _psnr(small, supersampled)
    # measured ~34–37 dB; a point-sampled (finest level) frame aliases to ~22–25 dB
    assert good >= 30.0
    assert _psnr(point_sampled, supersampled) < good - 6.0


def test_that_the_texture_has_detail_at_every_distance() -> None:
    world = flat_ground(seed=11)
    r = Renderer(world, CameraModel.from_hfov(160, 120, HFOV))
    grads = []
    for h in (0.5, 2.0, 5.0, 20.0):
        img = r.render_float([0.0, 0.0, -h], euler_to_quat(0.0, 0.0, 0.3))
        gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        grads.append(float(np.sqrt(np.mean(gx * gx + gy * gy))))
    # 1/f texture: the same gradient energy per pixel from 0.5 m to 20 m (measured 6–7.3 grey/px)
    assert min(grads) > 4.0
    assert max(grads) / min(grads) < 1.5


# ---------------------------------------------------------------------------------------------
# Noise and determinism
# ---------------------------------------------------------------------------------------------


def test_that_frames_are_deterministic_for_a_seed() -> None:
    world = ramp(x0_m=1.0, percent=20.0, seed=2)
    pose = _pose([0.0, 0.0, -2.0], (0.02, 0.03, 0.1))
    frames = []
    for seed in (4, 4, 5):
        cam = CameraModel.from_hfov(160, 120, HFOV, pixel_noise_std_grey=2.0, seed=seed)
        r = Renderer(world, cam)
        frames.append([r.render(*pose), r.render(*pose)])
    np.testing.assert_array_equal(frames[0][0], frames[1][0])
    np.testing.assert_array_equal(frames[0][1], frames[1][1])
    assert not np.array_equal(frames[0][0], frames[0][1])  # fresh noise every frame
    assert not np.array_equal(frames[0][0], frames[2][0])  # another seed, other noise
    # the same world seeds give the same texture whatever the camera seed
    assert np.abs(frames[0][0].astype(float) - frames[2][0]).mean() < 4.0


def test_that_pixel_noise_has_the_configured_std() -> None:
    world = flat_ground(seed=6)
    sigma = 3.0
    cam = CameraModel.from_hfov(320, 240, HFOV, pixel_noise_std_grey=sigma, seed=9)
    r = Renderer(world, cam, rng=np.random.default_rng(123))
    pose = _pose([0.0, 0.0, -2.0], (0.0, 0.0, 0.0))
    clean = r.render(*pose, noise=False).astype(np.float64)
    noisy = np.stack([r.render(*pose).astype(np.float64) for _ in range(4)])
    keep = (clean > 20) & (clean < 235)  # no saturation
    diff = (noisy - clean)[:, keep]
    # both frames are rounded to integers: the difference has variance σ² + 2/12
    expected = math.sqrt(sigma**2 + 2.0 / 12.0)
    # ~3·10⁵ samples: the std's relative standard error is ~0.13 %, use 2 %
    assert diff.std() == pytest.approx(expected, rel=0.02)
    assert abs(diff.mean()) < 0.02
    # independent between pixels (neighbour correlation ~0)
    d = (noisy[0] - clean)[1:-1, 1:-1]
    rho = np.corrcoef(d[:, :-1].ravel(), d[:, 1:].ravel())[0, 1]
    assert abs(rho) < 0.02
