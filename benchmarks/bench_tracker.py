"""Benchmark of aperture tracking against bare ``cv2.calcOpticalFlowPyrLK`` on the same points (one core).

Run ``python -m benchmarks.bench_tracker`` (``--json`` for machine-readable output); the tracker
with its defaults (one period apart), where ``bench_pipeline`` times it as the pipeline runs it
(four periods apart, inside ``Pipeline.step``). Frames are
rendered by the SITL beforehand (a flight forward at 0.5 m/s, 1.5 m over the ground, toward a wall
6 m ahead, swaying and yawing), for two cameras: "down" hosting two apertures (down, and 8° toward
the front) and "forward" hosting one (forward); 210 points per aperture.

Figures (median and p99 over many frame pairs, ours and the baselines timed in the same loop so
that their ratio holds on a noisy machine), at 160×120, 320×240 and 640×480:

* per aperture: ``track_pair`` for one aperture (sampling, projection, the probes searched over
  the pyramid, the forward track seeded by them and the rotation, forward–backward check,
  bearings; and without the check) against one bare
  ``calcOpticalFlowPyrLK`` call on the same points with the same window, once with our pyramid
  depth and once with 3 levels (what LK needs without a rotation prediction);
* frame pair: ``CameraTracker.step`` for both cameras (all three apertures) against three bare
  calls, one per aperture, on the same points.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import cv2
import numpy as np
from numpy.typing import NDArray

from benchmarks.timing import bench_parser, show
from companion.geometry import euler_to_rotation, rotation_to_quat, unit
from companion.measurements import Frame
from companion.optics.aperture import Aperture
from companion.optics.camera import CameraModel
from companion.optics.tracker import CameraTracker, CameraTracks, FbCheck, TrackerConfig, track_pair
from sitl.camera import CameraModel as SitlCamera
from sitl.render import Renderer
from sitl.world import World, flat_ground, wall_ahead

SIZES = ((160, 120), (320, 240), (640, 480))
HFOV_RAD = math.radians(70.0)
THETA0_RAD = math.radians(20.0)
RATE_HZ = 25.0
N_FRAMES = 26
BARE_LEVELS = 3


def _poses(n: int) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """(position NED, R_body_to_ned) of ``n`` frames of the flight."""
    out = []
    for k in range(n):
        t = k / RATE_HZ
        phase = 2.0 * math.pi * t / 2.0
        p = np.array([0.5 * t, 0.05 * math.sin(phase), -1.5 + 0.02 * math.sin(0.5 * phase)])
        R = euler_to_rotation(0.05 * math.sin(phase), -0.1 + 0.03 * math.cos(phase), 0.2 * math.sin(phase))
        out.append((p, R))
    return out


def _time_calls(fns: list[Callable[[int], object]], runs: int) -> list[tuple[float, float]]:
    """Median and p99 (ms) of each ``fn(i)``, all called in turn in one loop."""
    for i in range(5):
        for fn in fns:
            fn(i)
    samples = np.empty((len(fns), runs))
    for i in range(runs):
        for j, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn(i)
            samples[j, i] = time.perf_counter() - t0
    return [(float(np.median(s) * 1e3), float(np.percentile(s, 99) * 1e3)) for s in samples]


_APERTURES = {
    "down": (
        Aperture.around([0.0, 0.0, 1.0], THETA0_RAD),
        Aperture.around(unit([0.14, 0.0, 1.0]), THETA0_RAD),
    ),
    "forward": (Aperture.around([1.0, 0.0, 0.0], THETA0_RAD),),
}


def _bench_size(
    w: int, h: int, world: World, poses: list[tuple[NDArray[np.float64], NDArray[np.float64]]], runs: int
) -> dict[str, object]:
    """The timings at one resolution."""
    cams: dict[str, CameraModel] = {}
    frames: dict[str, list[NDArray[np.uint8]]] = {}
    for mount in _APERTURES:
        sitl_cam = SitlCamera.from_hfov(w, h, HFOV_RAD, mount, pixel_noise_std_grey=1.0, name=mount)
        renderer = Renderer(world, sitl_cam, background_grey=200.0)
        cams[mount] = sitl_cam.lens
        frames[mount] = [renderer.render(p, rotation_to_quat(R)) for p, R in poses]
    config = TrackerConfig()
    win_px, levels, margin_px = config.lk_parameters(cams["down"])
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, config.max_iterations, config.epsilon_px)
    win = (win_px, win_px)
    n = config.n_points
    dirs = {m: [ap.sample_directions_ned(n) for ap in aps] for m, aps in _APERTURES.items()}
    n_pairs = len(poses) - 1
    # the same points for the bare calls: each aperture's cap in the previous frame
    pts = {
        m: [
            [
                cams[m].aperture_points(ap, poses[k][1], n, margin_px, dirs[m][a]).pixels.astype(np.float32)
                for a, ap in enumerate(aps)
            ]
            for k in range(n_pairs)
        ]
        for m, aps in _APERTURES.items()
    }

    def bare(m: str, a: int, k: int, max_level: int) -> object:
        f = frames[m]
        p = pts[m][k][a].reshape(-1, 1, 2)
        return cv2.calcOpticalFlowPyrLK(
            f[k], f[k + 1], p, None, winSize=win, maxLevel=max_level, criteria=crit
        )

    def ours_one(i: int, config: TrackerConfig) -> object:
        k = i % n_pairs
        f = frames["down"]
        return track_pair(
            cams["down"],
            _APERTURES["down"][:1],
            f[k],
            poses[k][1],
            f[k + 1],
            poses[k + 1][1],
            config=config,
            directions_ned=dirs["down"][:1],
        )

    no_fb = dataclasses.replace(config, fb_check=FbCheck.OFF)
    trackers = {m: CameraTracker(cams[m], aps, config) for m, aps in _APERTURES.items()}
    frame_objs = {m: [Frame(0, k / RATE_HZ, img, k) for k, img in enumerate(frames[m])] for m in frames}
    state = {"k": 0}

    def ours_pair(i: int) -> list[CameraTracks]:
        # consecutive frames of the flight; at the end, a reset and the first frame again
        k = state["k"]
        if k == 0:
            for m, tr in trackers.items():
                tr.reset()
                tr.step(frame_objs[m][0], poses[0][1])
            k = 1
        out = [tr.step(frame_objs[m][k], poses[k][1]) for m, tr in trackers.items()]
        state["k"] = (k + 1) % len(poses)
        return out

    def bare_pair(i: int, max_level: int) -> object:
        k = i % n_pairs
        return [bare(m, a, k, max_level) for m, aps in _APERTURES.items() for a in range(len(aps))]

    (o1, o1n, b1, b13) = _time_calls(
        [
            lambda i: ours_one(i, config),
            lambda i: ours_one(i, no_fb),
            lambda i: bare("down", 0, i % n_pairs, levels),
            lambda i: bare("down", 0, i % n_pairs, BARE_LEVELS),
        ],
        runs,
    )
    (op, bp, bpl) = _time_calls(
        [ours_pair, lambda i: bare_pair(i, BARE_LEVELS), lambda i: bare_pair(i, levels)], runs
    )
    kept = [t.n_consistent for tracks in ours_pair(0) for t in tracks.apertures]
    return {
        "size": f"{w}x{h}",
        "window_px": win_px,
        "levels": levels,
        "aperture_ms": o1[0],
        "aperture_ms_p99": o1[1],
        "aperture_no_fb_check_ms": o1n[0],
        "bare_lk_same_levels_ms": b1[0],
        "bare_lk_3_levels_ms": b13[0],
        "aperture_over_bare_3_levels": o1[0] / b13[0],
        "aperture_over_bare_same_levels": o1[0] / b1[0],
        "frame_pair_ms": op[0],
        "frame_pair_ms_p99": op[1],
        "bare_lk_frame_pair_3_levels_ms": bp[0],
        "bare_lk_frame_pair_same_levels_ms": bpl[0],
        "frame_pair_over_bare_3_levels": op[0] / bp[0],
        "frame_pair_over_bare_same_levels": op[0] / bpl[0],
        "points_kept_per_aperture": kept,
    }


def run(runs: int = 300) -> dict[str, object]:
    """All the timings, as a dict (ms; ratios of ours over bare)."""
    cv2.setNumThreads(1)
    world = flat_ground(seed=11) + wall_ahead(x_m=6.0, height_m=10.0, with_ground=False, seed=12)
    poses = _poses(N_FRAMES)
    return {"runs": runs, "sizes": [_bench_size(w, h, world, poses, runs) for w, h in SIZES]}


def main() -> None:
    """Print the tracker's timings against bare LK (a table, or JSON with ``--json``)."""
    args = bench_parser(__doc__, 300, "timed runs per figure").parse_args()
    show(run(args.n), args.json, print_table)


def print_table(res: dict[str, object]) -> None:
    """The timings as a table, one row per size."""
    print(
        f"median ms over {res['runs']} runs (p99 in brackets); bare = cv2.calcOpticalFlowPyrLK, same points"
    )
    print(
        f"{'size':>8s} {'win':>3s} {'lvl':>3s} | {'aperture':>14s} {'no FB':>6s} {'bare':>6s} {'bare L3':>7s}"
        f" {'ratio L3':>8s} | {'frame pair':>14s} {'3×bare':>6s} {'3×bare L3':>9s} {'ratio L3':>8s}"
    )
    for r in res["sizes"]:  # type: ignore[attr-defined]
        print(
            f"{r['size']:>8s} {r['window_px']:3d} {r['levels']:3d} |"
            f" {r['aperture_ms']:6.3f} ({r['aperture_ms_p99']:5.2f}) {r['aperture_no_fb_check_ms']:6.3f}"
            f" {r['bare_lk_same_levels_ms']:6.3f} {r['bare_lk_3_levels_ms']:7.3f}"
            f" {r['aperture_over_bare_3_levels']:8.2f} |"
            f" {r['frame_pair_ms']:6.3f} ({r['frame_pair_ms_p99']:5.2f})"
            f" {r['bare_lk_frame_pair_same_levels_ms']:6.3f} {r['bare_lk_frame_pair_3_levels_ms']:9.3f}"
            f" {r['frame_pair_over_bare_3_levels']:8.2f}"
        )


if __name__ == "__main__":
    main()
