"""The aperture tracker on frames rendered by the SITL: ŵ against the true v/d, checks, and bad input."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pytest
from numpy.typing import NDArray

from companion.errors import EstimationError
from companion.geometry import frame_with_z_axis, rotation_to_quat, rotvec_to_rotation, unit
from companion.measurements import Frame
from companion.optics.aperture import Aperture
from companion.optics.camera import CameraModel
from companion.optics.tracker import (
    ApertureTracks,
    CameraTracker,
    CoarseImages,
    FbCheck,
    FrameError,
    TrackerConfig,
    TrackStatus,
    coarse_image,
    track_pair,
)
from sitl.camera import CameraModel as SitlCamera
from sitl.render import Renderer
from sitl.world import Facet, World, steps
from tests.companion.optics.test_average_flow import fit_alone

THETA0 = math.radians(20.0)
HFOV = math.radians(70.0)
DT_S = 1.0 / 25.0
N_CASES = 200
TOLERANCE = 0.05


def plane_world(eta_ned: NDArray[np.float64], seed: int) -> World:
    """One large textured plane through the origin, normal ``eta_ned`` pointing into it (free side −η)."""
    R = frame_with_z_axis(eta_ned)
    h = 300.0
    corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]]) @ R[:, :2].T
    return World((Facet.with_normal(corners, -eta_ned, texture_seed=seed),))


@dataclass(frozen=True)
class Case:
    """Two exposures of a plane ``DT_S`` apart."""

    eta_ned: NDArray[np.float64]
    d0_m: float
    p0_ned: NDArray[np.float64]
    v_ned: NDArray[np.float64]
    R0: NDArray[np.float64]
    R1: NDArray[np.float64]
    seed: int

    @property
    def p1_ned(self) -> NDArray[np.float64]:
        return self.p0_ned + self.v_ned * DT_S

    @property
    def true_w(self) -> NDArray[np.float64]:
        """``v/d`` at the midpoint of the exposures, what the average flow estimates."""
        return self.v_ned / (self.d0_m - float(self.eta_ned @ self.v_ned) * DT_S / 2.0)


def random_case(rng: np.random.Generator, tilted: bool) -> Case:
    """A random pose, rotation and velocity over a flat (or tilted) plane.

    Distance 1–10 m; plane tilt 15–40° (tilted); camera axis within 10° of the normal, any yaw;
    body rate up to 1.5 rad/s about any axis; ``|v|/d`` 0.2–1 1/s in any direction.
    """
    if tilted:
        tilt, az = math.radians(rng.uniform(15.0, 40.0)), rng.uniform(0.0, 2.0 * math.pi)
        eta = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)])
    else:
        eta = np.array([0.0, 0.0, 1.0])
    d0 = rng.uniform(1.0, 10.0)
    p0 = -eta * d0 + (np.eye(3) - np.outer(eta, eta)) @ rng.uniform(-50.0, 50.0, 3)
    off_axis = unit(np.cross(eta, rng.normal(size=3))) * math.radians(rng.uniform(0.0, 10.0))
    yaw = rotvec_to_rotation([0.0, 0.0, rng.uniform(0.0, 2.0 * math.pi)])
    R0 = rotvec_to_rotation(off_axis) @ frame_with_z_axis(eta) @ yaw  # body z (the camera) near η
    R1 = R0 @ rotvec_to_rotation(unit(rng.normal(size=3)) * rng.uniform(0.0, 1.5) * DT_S)
    v = unit(rng.normal(size=3)) * rng.uniform(0.2, 1.0) * d0
    return Case(eta, d0, p0, v, R0, R1, int(rng.integers(0, 2**31)))


def render_pair(cam: SitlCamera, case: Case) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    r = Renderer(plane_world(case.eta_ned, case.seed), cam, rng=np.random.default_rng(case.seed))
    return r.render(case.p0_ned, rotation_to_quat(case.R0)), r.render(case.p1_ned, rotation_to_quat(case.R1))


def true_pixels1(cam: CameraModel, case: Case, tracks: ApertureTracks) -> NDArray[np.float64]:
    """Where each tracked point's plane point projects at the second exposure (exact geometry)."""
    q0 = tracks.bearings0_body @ case.R0.T
    P = case.p0_ned + q0 * ((-float(case.eta_ned @ case.p0_ned)) / (q0 @ case.eta_ned))[:, None]
    return cam.bearings_body_to_pixels(unit(P - case.p1_ned) @ case.R1)


def w_error(case: Case, tracks: ApertureTracks) -> float:
    """``|ŵ − v/d| / |v/d|`` with the true attitudes and rotation between the exposures."""
    ap = Aperture.around(case.eta_ned, THETA0)
    est = fit_alone(
        ap,
        tracks.bearings0_body,
        tracks.bearings1_body,
        case.R0.T @ case.R1,
        DT_S,
        case.R1,
        tracks.weights_sr,
    )
    return float(np.linalg.norm(est.w_ned_1_s - case.true_w) / np.linalg.norm(case.true_w))


def cameras(w: int, h: int, noise: float = 1.0) -> tuple[SitlCamera, CameraModel]:
    sitl_cam = SitlCamera.from_hfov(w, h, HFOV, "down", pixel_noise_std_grey=noise)
    return sitl_cam, sitl_cam.lens


def track_case(
    sitl_cam: SitlCamera, cam: CameraModel, case: Case, config: TrackerConfig | None = None
) -> ApertureTracks:
    a, b = render_pair(sitl_cam, case)
    (tracks,) = track_pair(
        cam,
        [Aperture.around(case.eta_ned, THETA0)],
        a,
        case.R0,
        b,
        case.R1,
        t0_s=0.0,
        t1_s=DT_S,
        config=config,
    )
    return tracks


# ---------------------------------------------------------------------------------------------
# ŵ on rendered frames
# ---------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("tilted", [False, True], ids=["flat", "tilted"])
@pytest.mark.parametrize("size", [(160, 120), (640, 480)], ids=["160x120", "640x480"])
def test_that_tracked_flow_gives_v_over_d_within_5_percent_on_rendered_planes(
    size: tuple[int, int], tilted: bool
) -> None:
    sitl_cam, cam = cameras(*size)
    rng = np.random.default_rng(20240 + size[0] + int(tilted))
    errors = []
    for _ in range(N_CASES):
        case = random_case(rng, tilted)
        tracks = track_case(sitl_cam, cam, case)
        assert tracks.status is TrackStatus.OK
        assert (
            tracks.n_sampled
            >= tracks.n_in_view
            >= tracks.n_textured
            >= tracks.n_tracked
            >= tracks.n_consistent
        )
        errors.append(w_error(case, tracks))
    e = np.array(errors)
    median, p95, worst = 100 * np.median(e), 100 * np.percentile(e, 95), 100 * e.max()
    plane = "tilted" if tilted else "flat"
    where = f"{size[0]}x{size[1]} {plane}, {N_CASES} cases"
    print(f"\nŵ error, {where}: median {median:.2f} %, p95 {p95:.2f} %, max {worst:.2f} %")
    assert float(e.max()) < TOLERANCE


@pytest.mark.slow
def test_that_a_distorted_wide_angle_lens_is_tracked_as_accurately() -> None:
    lens = (-0.28, 0.09, 0.0012, -0.0008, -0.012)
    sitl_cam = SitlCamera.from_hfov(
        320, 240, math.radians(80.0), "down", pixel_noise_std_grey=1.0, distortion=lens
    )
    cam = sitl_cam.lens
    rng = np.random.default_rng(9)
    errors = [
        w_error(case, track_case(sitl_cam, cam, case))
        for case in (random_case(rng, False) for _ in range(40))
    ]
    assert max(errors) < TOLERANCE


def test_that_a_fast_turn_is_tracked_thanks_to_the_rotation_seed() -> None:
    sitl_cam, cam = cameras(160, 120)
    base = random_case(np.random.default_rng(7), tilted=False)
    # 5 rad/s of roll: the image moves by ~23 px between the frames, beyond a one-level pyramid
    case = dataclasses.replace(base, R1=base.R0 @ rotvec_to_rotation([5.0 * DT_S, 0.0, 0.0]))
    tracks = track_case(sitl_cam, cam, case)
    assert tracks.status is TrackStatus.OK and tracks.n_consistent > 150
    assert w_error(case, tracks) < TOLERANCE
    # the check can fail: searched over a pyramid of the configured depth without the seed, most
    # points are lost (the probes, searched deeper on the half-resolution images, may still find
    # such a turn: the seed is what makes it safe)
    unseeded = track_case(sitl_cam, cam, case, TrackerConfig(predict_rotation=False, probe_points=0))
    assert unseeded.n_consistent < 0.5 * tracks.n_consistent


# ---------------------------------------------------------------------------------------------
# The checks
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", [FbCheck.SEEDED, FbCheck.FULL])
def test_that_points_whose_patch_changed_are_rejected_by_the_forward_backward_check(mode: FbCheck) -> None:
    sitl_cam, cam = cameras(320, 240)
    case = random_case(np.random.default_rng(11), tilted=False)
    a, b = render_pair(sitl_cam, case)
    other = dataclasses.replace(case, seed=case.seed + 1)
    _, b_other = render_pair(sitl_cam, other)
    b = b.copy()
    b[:, 160:] = b_other[:, 160:]  # the right half of the second frame shows another texture
    ap = [Aperture.around(case.eta_ned, THETA0)]

    def run(fb: FbCheck) -> tuple[ApertureTracks, NDArray[np.float64]]:
        (tracks,) = track_pair(cam, ap, a, case.R0, b, case.R1, config=TrackerConfig(fb_check=fb))
        return tracks, np.linalg.norm(tracks.pixels1 - true_pixels1(cam, case, tracks), axis=1)

    tracks, err = run(mode)
    # a few tracks that lock onto the seam between the textures can come back consistently
    assert np.count_nonzero(err > 1.0) <= 0.05 * tracks.n_consistent
    assert np.count_nonzero(tracks.pixels1[:, 0] < 150) > 60  # and the unchanged half is still tracked
    # the check can fail: without it, wrong tracks on the changed half are kept
    off, err_off = run(FbCheck.OFF)
    assert np.count_nonzero(err_off > 1.0) > 0.3 * off.n_consistent


def test_that_tracking_apertures_together_gives_the_tracks_of_each_alone() -> None:
    sitl_cam, cam = cameras(320, 240)
    case = random_case(np.random.default_rng(3), tilted=False)
    a, b = render_pair(sitl_cam, case)
    aps = [Aperture.around(case.eta_ned, THETA0), Aperture.around(case.R0 @ unit([0.0, 0.2, 1.0]), THETA0)]
    together = track_pair(cam, aps, a, case.R0, b, case.R1)
    for ap, t in zip(aps, together, strict=True):
        (alone,) = track_pair(cam, [ap], a, case.R0, b, case.R1)
        assert t.status is TrackStatus.OK
        assert t.n_consistent == alone.n_consistent
        # equal up to where LK stops (each call crops the images to its own points and probes, so
        # its seeds differ in the last digits and LK ends within its epsilon of the same point)
        np.testing.assert_allclose(t.pixels1, alone.pixels1, atol=TrackerConfig().epsilon_px)


def _searched_both_ways(
    sitl_cam: SitlCamera, cam: CameraModel, case: Case, world: World | None = None, dt_s: float = DT_S
) -> tuple[ApertureTracks, ApertureTracks]:
    """The tracks seeded by probes (the default) and searched over the whole pyramid, ``dt_s`` apart."""
    world = plane_world(case.eta_ned, case.seed) if world is None else world
    r = Renderer(world, sitl_cam, rng=np.random.default_rng(case.seed))
    a = r.render(case.p0_ned, rotation_to_quat(case.R0))
    b = r.render(case.p0_ned + case.v_ned * dt_s, rotation_to_quat(case.R1))
    ap = [Aperture.around(case.eta_ned, THETA0)]
    out = []
    for probes in (TrackerConfig().probe_points, 0):
        config = TrackerConfig(max_flow_rad=dt_s, probe_points=probes)  # 1 rad/s, as the pipeline
        (tracks,) = track_pair(cam, ap, a, case.R0, b, case.R1, t0_s=0.0, t1_s=dt_s, config=config)
        out.append(tracks)
    return out[0], out[1]


def _same_tracks(probed: ApertureTracks, searched: ApertureTracks) -> None:
    """As many points kept (or more) and those kept by both at the same places (within LK's epsilon)."""
    assert probed.status is TrackStatus.OK and searched.status is TrackStatus.OK
    assert probed.n_consistent >= searched.n_consistent - 0.03 * searched.n_in_view
    _, i, j = np.intersect1d(
        probed.pixels0 @ [1.0, 1e4], searched.pixels0 @ [1.0, 1e4], return_indices=True
    )  # the same sampled directions: the same starting pixels
    assert i.size >= 0.95 * min(probed.n_consistent, searched.n_consistent)
    moved = np.linalg.norm(probed.pixels1[i] - searched.pixels1[j], axis=1)
    assert np.percentile(moved, 95) < 0.02 and moved.max() < 0.25


@pytest.mark.parametrize("size", [(160, 120), (640, 480)], ids=["160x120", "640x480"])
def test_that_probes_seed_the_tracks_a_search_over_the_whole_pyramid_finds(size: tuple[int, int]) -> None:
    sitl_cam, cam = cameras(*size)
    rng = np.random.default_rng(77)
    for k in range(6):  # four periods apart, as the pipeline tracks: up to 0.16 rad of flow
        case = random_case(rng, tilted=bool(k % 2))
        probed, searched = _searched_both_ways(sitl_cam, cam, case, dt_s=4 * DT_S)
        _same_tracks(probed, searched)
        # and no point seeded into a wrong match (LK is within 0.8 px of the exact geometry here)
        moved = dataclasses.replace(case, v_ned=case.v_ned * 4.0)  # p1 = p0 + v · 4 DT_S
        assert np.linalg.norm(probed.pixels1 - true_pixels1(cam, moved, probed), axis=1).max() < 1.5
        assert _w_error_over(case, probed, 4 * DT_S) < TOLERANCE


def test_that_probes_seed_the_tracks_across_a_step_in_depth() -> None:
    # over the edge of a 0.6 m step under the camera: two flows in one cap, 0.33 and 0.55 rad/s
    sitl_cam, cam = cameras(320, 240)
    world = steps(x0_m=0.0, n_steps=1, rise_m=0.6, run_m=1.0, seed=5)
    R0 = rotvec_to_rotation([0.02, -0.05, 0.1])
    R1 = rotvec_to_rotation([0.03, -0.02, 0.14])
    down, forward = np.array([0.0, 0.0, 1.0]), np.array([0.5, 0.0, 0.0])
    for x in (-0.3, 0.0, 0.2):
        case = Case(down, 1.5, np.array([x, 0.0, -1.5]), forward, R0, R1, seed=5)
        probed, searched = _searched_both_ways(sitl_cam, cam, case, world, dt_s=4 * DT_S)
        _same_tracks(probed, searched)


def test_that_the_rough_stop_of_the_probes_and_the_check_keeps_the_same_tracks() -> None:
    # the probes and the forward–backward check stop at 0.05 px, the measured tracks at 0.01 px:
    # the same points kept, at the same places, as with every LK call stopping at 0.01 px (tracks
    # stopped at the rough step would be some 0.05 px off at the 95th percentile)
    sitl_cam, cam = cameras(640, 480)
    rng = np.random.default_rng(31)
    for k in range(2):
        case = random_case(rng, tilted=bool(k % 2))
        r = Renderer(plane_world(case.eta_ned, case.seed), sitl_cam, rng=np.random.default_rng(case.seed))
        a = r.render(case.p0_ned, rotation_to_quat(case.R0))
        b = r.render(case.p0_ned + case.v_ned * 4 * DT_S, rotation_to_quat(case.R1))
        ap = [Aperture.around(case.eta_ned, THETA0)]
        out = []
        for rough in (TrackerConfig().rough_epsilon_px, TrackerConfig().epsilon_px):
            config = TrackerConfig(max_flow_rad=4 * DT_S, rough_epsilon_px=rough)
            out += track_pair(cam, ap, a, case.R0, b, case.R1, t0_s=0.0, t1_s=4 * DT_S, config=config)
        _same_tracks(out[0], out[1])
        assert _w_error_over(case, out[0], 4 * DT_S) < TOLERANCE


def test_that_too_few_probes_in_view_fall_back_to_the_whole_pyramid() -> None:
    sitl_cam, cam = cameras(320, 240)
    case = random_case(np.random.default_rng(8), tilted=False)
    a, b = render_pair(sitl_cam, case)
    ap = [Aperture.around(case.eta_ned, THETA0)]
    (few,) = track_pair(cam, ap, a, case.R0, b, case.R1, config=TrackerConfig(probe_points=2))
    (none,) = track_pair(cam, ap, a, case.R0, b, case.R1, config=TrackerConfig(probe_points=0))
    np.testing.assert_array_equal(few.pixels1, none.pixels1)


def _w_error_over(case: Case, tracks: ApertureTracks, dt_s: float) -> float:
    """``w_error`` for exposures ``dt_s`` apart."""
    ap = Aperture.around(case.eta_ned, THETA0)
    b0, b1 = tracks.bearings0_body, tracks.bearings1_body
    est = fit_alone(ap, b0, b1, case.R0.T @ case.R1, dt_s, case.R1, tracks.weights_sr)
    true_w = case.v_ned / (case.d0_m - float(case.eta_ned @ case.v_ned) * dt_s / 2.0)
    return float(np.linalg.norm(est.w_ned_1_s - true_w) / np.linalg.norm(true_w))


def test_that_an_aperture_outside_the_image_is_reported_out_of_view() -> None:
    sitl_cam, cam = cameras(160, 120)
    case = random_case(np.random.default_rng(4), tilted=False)
    a, b = render_pair(sitl_cam, case)
    sideways = Aperture.around(case.R0 @ np.array([0.0, 1.0, 0.0]), THETA0)  # 90° off the optical axis
    (tracks,) = track_pair(cam, [sideways], a, case.R0, b, case.R1)
    assert tracks.status is TrackStatus.OUT_OF_VIEW and tracks.n_in_view == 0 and not tracks.usable


# ---------------------------------------------------------------------------------------------
# Bad frames and bad input
# ---------------------------------------------------------------------------------------------


def _noise_frame(rng: np.random.Generator, mean: float, std: float) -> NDArray[np.uint8]:
    return np.clip(np.round(rng.normal(mean, std, (120, 160))), 0, 255).astype(np.uint8)


@pytest.mark.parametrize(
    ("name", "grey", "std"), [("black", 0.0, 0.0), ("saturated", 255.0, 0.0), ("uniform grey", 128.0, 1.0)]
)
def test_that_untextured_frames_give_no_points_and_say_why(name: str, grey: float, std: float) -> None:
    _, cam = cameras(160, 120)
    rng = np.random.default_rng(1)
    ap = [Aperture.around([0.0, 0.0, 1.0], THETA0)]
    (tracks,) = track_pair(
        cam, ap, _noise_frame(rng, grey, std), np.eye(3), _noise_frame(rng, grey, std), np.eye(3)
    )
    assert tracks.status is TrackStatus.LOW_TEXTURE, name
    assert tracks.n_in_view > 150 and tracks.n_consistent == 0 and tracks.bearings1_body.shape == (0, 3)
    assert tracks.median_min_eigenvalue < TrackerConfig().min_eigenvalue


@pytest.mark.parametrize("grey", [0, 255])
def test_that_a_textured_frame_followed_by_a_blank_one_loses_its_tracks(grey: int) -> None:
    sitl_cam, cam = cameras(160, 120)
    case = random_case(np.random.default_rng(2), tilted=False)
    a, _ = render_pair(sitl_cam, case)
    (tracks,) = track_pair(
        cam, [Aperture.around(case.eta_ned, THETA0)], a, case.R0, np.full_like(a, grey), case.R1
    )
    assert tracks.status in (TrackStatus.LOST, TrackStatus.INCONSISTENT)
    assert tracks.n_textured > 150 and tracks.n_consistent < TrackerConfig().min_points


@pytest.mark.parametrize(
    "image",
    [
        np.zeros((119, 160), np.uint8),
        np.zeros((120, 160, 3), np.uint8),
        np.zeros((120, 160), np.uint16),
        np.zeros((120, 160), np.float32),
        [[0] * 160] * 120,
    ],
    ids=["wrong size", "colour", "uint16", "float", "list"],
)
def test_that_a_frame_of_the_wrong_size_or_type_is_refused_with_a_clear_error(image: object) -> None:
    _, cam = cameras(160, 120)
    tracker = CameraTracker(cam, [Aperture.around([0.0, 0.0, 1.0], THETA0)])
    good = Frame(0, 0.0, _noise_frame(np.random.default_rng(0), 128.0, 30.0))
    tracker.step(good, np.eye(3))
    with pytest.raises(
        FrameError, match=r"camera cam0: expected a (160×120 mono8|mono8 \(uint8\)|numpy) image"
    ):
        tracker.step(Frame(0, 0.04, image), np.eye(3))  # type: ignore[arg-type]
    # the bad frame did not replace the good one: the next good frame pairs with it
    out = tracker.step(dataclasses.replace(good, t_stamp_s=0.08), np.eye(3))
    assert out.t0_s == 0.0 and out.apertures[0].status is not TrackStatus.NO_PREVIOUS_FRAME


def test_that_a_non_finite_attitude_or_time_is_refused() -> None:
    _, cam = cameras(160, 120)
    tracker = CameraTracker(cam, [Aperture.around([0.0, 0.0, 1.0], THETA0)])
    img = _noise_frame(np.random.default_rng(0), 128.0, 30.0)
    with pytest.raises(EstimationError, match="rotation"):
        tracker.step(Frame(0, 0.0, img), np.full((3, 3), np.nan))
    with pytest.raises(EstimationError, match="rotation"):
        tracker.step(Frame(0, 0.0, img), 2.0 * np.eye(3))
    with pytest.raises(FrameError, match="exposure time"):
        tracker.step(Frame(0, math.nan, img), np.eye(3))


def test_that_the_first_frame_and_time_going_backwards_start_a_new_track() -> None:
    sitl_cam, cam = cameras(160, 120)
    case = random_case(np.random.default_rng(5), tilted=False)
    a, b = render_pair(sitl_cam, case)
    tracker = CameraTracker(cam, [Aperture.around(case.eta_ned, THETA0)])
    first = tracker.step(Frame(0, 1.0, a), case.R0)
    assert first.apertures[0].status is TrackStatus.NO_PREVIOUS_FRAME
    assert tracker.step(Frame(0, 1.0 + DT_S, b), case.R1).apertures[0].status is TrackStatus.OK
    assert tracker.step(Frame(0, 0.5, a), case.R0).apertures[0].status is TrackStatus.NO_PREVIOUS_FRAME
    tracker.reset()
    assert tracker.step(Frame(0, 2.0, a), case.R0).apertures[0].status is TrackStatus.NO_PREVIOUS_FRAME


def test_that_the_tracker_steps_as_track_pair_and_keeps_its_own_copy_of_the_previous_frame() -> None:
    sitl_cam, cam = cameras(160, 120)
    case = random_case(np.random.default_rng(6), tilted=False)
    a, b = render_pair(sitl_cam, case)
    ap = Aperture.around(case.eta_ned, THETA0)
    (expected,) = track_pair(cam, [ap], a, case.R0, b, case.R1, t0_s=3.0, t1_s=3.0 + DT_S)
    tracker = CameraTracker(cam, [ap])
    buffer = a.copy()
    tracker.step(Frame(0, 3.0, buffer, seq=7), case.R0)
    buffer[:] = 0  # a driver reusing its buffer
    out = tracker.step(Frame(0, 3.0 + DT_S, b, seq=8), case.R1)
    assert (out.seq, out.t0_s, out.t1_s, out.camera_name) == (8, 3.0, 3.0 + DT_S, "cam0")
    np.testing.assert_array_equal(out.apertures[0].pixels1, expected.pixels1)
    assert out.apertures[0].dt_s == pytest.approx(DT_S)


def test_that_window_and_pyramid_follow_the_resolution_and_the_config_is_checked() -> None:
    params = [
        TrackerConfig().lk_parameters(cameras(w, h)[1]) for w, h in ((160, 120), (320, 240), (640, 480))
    ]
    assert params == [(11, 1, 6.0), (15, 2, 8.0), (17, 3, 9.0)]  # 17: 8k + 1 from 17 px up
    resolved = TrackerConfig(max_level=3, margin_px=4.0).resolved(cameras(160, 120)[1])
    assert (resolved.win_size_px, resolved.max_level, resolved.margin_px) == (11, 3, 4.0)
    for bad in (
        {"win_size_px": 20},
        {"n_points": 0},
        {"fb_threshold_px": 0.0},
        {"rough_epsilon_px": math.inf},
        {"min_eigenvalue": math.nan},
        {"max_level": -1},
        {"max_flow_rad": 0.0},
        {"probe_points": -1},
        {"fine_levels": 9},
    ):
        with pytest.raises(ValueError, match=next(iter(bad))):
            TrackerConfig(**bad)


@pytest.mark.parametrize("scale", [2, 4])
@pytest.mark.parametrize("shape", [(120, 160), (121, 163), (7, 4)], ids=["even", "odd", "small"])
def test_that_a_coarse_image_is_the_mean_of_each_block(shape: tuple[int, int], scale: int) -> None:
    image = np.random.default_rng(4).integers(0, 256, shape).astype(np.uint8)
    h, w = shape
    padded = np.pad(image.astype(np.float64), ((0, -h % scale), (0, -w % scale)), mode="edge")  # replicated
    hs, ws = padded.shape[0] // scale, padded.shape[1] // scale
    blocks = padded.reshape(hs, scale, ws, scale).mean(axis=(1, 3))
    small = coarse_image(image, scale)
    assert small.shape == (hs, ws) and small.dtype == np.uint8
    assert np.abs(small - blocks).max() <= 0.5 * scale.bit_length() - 0.5  # rounded at each halving


@pytest.mark.parametrize("size", [(320, 240), (640, 480)], ids=["320x240", "640x480"])
def test_that_coarse_images_made_once_give_the_tracks_made_afresh_and_bad_ones_are_refused(
    size: tuple[int, int],
) -> None:
    """The pipeline keeps each frame's coarse image (a quarter of 640×480, half of smaller) for when
    it is the previous frame."""
    sitl_cam, cam = cameras(*size)
    case = random_case(np.random.default_rng(8), tilted=True)
    a, b = render_pair(sitl_cam, case)
    ap = [Aperture.around(case.eta_ned, THETA0)]
    config = TrackerConfig()
    k = config.probe_scale(cam)
    assert config.uses_probes(cam) and k == (4 if size == (640, 480) else 2)
    (afresh,) = track_pair(cam, ap, a, case.R0, b, case.R1)
    (kept,) = track_pair(
        cam, ap, a, case.R0, b, case.R1, coarse=CoarseImages(coarse_image(a, k), coarse_image(b, k), k)
    )
    assert afresh.status is TrackStatus.OK
    np.testing.assert_array_equal(kept.pixels1, afresh.pixels1)
    h, w = size[1] // k, size[0] // k
    with pytest.raises(
        FrameError, match=rf"camera cam0: a coarse image at 1/{k} must be mono8 of shape \({h}, {w}\)"
    ):
        track_pair(cam, ap, a, case.R0, b, case.R1, coarse=CoarseImages(coarse_image(a, k), a, k))
    other = 6 - k
    with pytest.raises(FrameError, match=rf"coarse images at 1/{other}, the probes need 1/{k}"):
        wrong = CoarseImages(coarse_image(a, other), coarse_image(b, other), other)
        track_pair(cam, ap, a, case.R0, b, case.R1, coarse=wrong)
