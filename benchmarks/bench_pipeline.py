"""The core's cost per stage and as a whole (``Pipeline.step``), against bare LK and its stages' sum.

Run ``python -m benchmarks.bench_pipeline`` (``--json`` for JSON, ``-n`` timed runs per figure,
``--size 640x480`` for one size, ``--profile`` for a cProfile of ``Pipeline.step`` at the last
size); ``python -m benchmarks`` runs it too.

The scene: two cameras, "down" hosting two apertures (down, and 8° toward the front) and "forward"
hosting one (a wall 6 m ahead), θ0 = 20°, 210 points per aperture, 70° of field of view, at
160×120, 320×240 and 640×480. The flight sways back and forth 1.5 m over textured ground (up to
0.5 m/s, pitching by up to 14° as a multirotor with rotor drag does for that motion, yawing over
0.2 rad) with a period of 50 frames at 25 Hz, so its frames are rendered once (by the SITL) and
played for as long as the timing needs; IMU samples (200 Hz) and the barometer (25 Hz) are exact
and noise-free, so the EKF's attitudes are the flight's (within 0.03°). Each step of the pipeline
gets one period: 8 IMU samples, a barometer sample and a frame per camera; it tracks each frame
against the one ``baseline_frames`` periods back (the pipeline's default, 4).

Figures, median and p99 (ms) over many runs, all in one process; each group below is timed in
one loop (its calls in turn), so ratios within it hold on a noisy machine:

* ``Pipeline.step`` and the bare baseline: one ``cv2.calcOpticalFlowPyrLK`` call per aperture on
  the same frames and the same points (the pipeline's cap directions projected under the attitude
  of the previous exposure, with its border), the same window and termination criteria, no initial
  flow, no checks — once with the pipeline's pyramid depth (what its search range needs without a
  rotation seed) and once with OpenCV's default 3 levels. ``pipeline_over_bare_lk`` is over the
  faster of the two (the bare calls between the steps slow the next one by some 3 %: the caches);
* per stage: tracking one aperture (``track_pair`` with the pipeline's tracker config) against its
  bare call, tracking a frame pair (both cameras), average flow of one aperture (on tracks from
  those frames) and of all three as a step fits them (one batch), the EKF (one IMU step,
  and one period: 8 IMU steps and a barometer update), the multi-aperture law, the setpoint, and
  recording one frame (``Recorder.write_frame``, ZSTD chunks);
  ``pipeline_over_stage_sum`` is the pipeline's median over the sum of its stages' medians
  (tracking the frame pair, the three average flows of a step, the EKF period, the law; the law
  includes the setpoint, recording is the shell's).
"""

from __future__ import annotations

import cProfile
import dataclasses
import math
import pstats
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from benchmarks.timing import Timing, bench_parser, show
from companion.atmosphere import isa_pressure_pa
from companion.control.law import LawConfig, LawKind, TerrainFollower
from companion.control.setpoint import ThrustModel, thrust_vector_to_setpoint
from companion.estimation import Ekf, EkfConfig
from companion.geometry import GRAVITY_M_S2, rotation_to_quat, rotation_to_rotvec, unit
from companion.measurements import BaroSample, Frame, ImuSample
from companion.optics.aperture import Aperture
from companion.optics.average_flow import FlowPoints, average_flows
from companion.optics.camera import CameraModel
from companion.optics.tracker import ApertureTracks, track_pair
from companion.pipeline import ApertureConfig, Pipeline, PipelineConfig, PipelineInputs
from companion.record import Recorder
from sitl.camera import CameraModel as SitlCamera
from sitl.render import Renderer
from sitl.world import World, flat_ground, wall_ahead

SIZES = ((160, 120), (320, 240), (640, 480))
HFOV_RAD = math.radians(70.0)
THETA0_RAD = math.radians(20.0)
RATE_HZ = 25.0
IMU_PER_FRAME = 8  # 200 Hz
PERIOD_FRAMES = 50  # the flight repeats every 2 s
OPENCV_DEFAULT_LEVELS = 3
MOUNTS = ("down", "forward")
APERTURES = (
    ApertureConfig(0, Aperture.around([0.0, 0.0, 1.0], THETA0_RAD)),
    ApertureConfig(0, Aperture.around(unit([0.14, 0.0, 1.0]), THETA0_RAD)),
    ApertureConfig(1, Aperture.around([1.0, 0.0, 0.0], THETA0_RAD)),
)
LAW = LawConfig(LawKind.MULTI_APERTURE, 0.5, 1.5, k_p=26.5, k_d=10.1, k_v=10.0, k_vi=5.0)
MODEL = ThrustModel(mass_kg=3.0, hover_throttle=0.365)
_OMEGA = 2.0 * math.pi * RATE_HZ / PERIOD_FRAMES
_SWAY_X_M = 0.5 / (2.6 * _OMEGA)  # up to 0.5 m/s forward and back (max of 2 (1 − cos) sin is 2.6)
_SWAY_Y_M = 0.0125
_HEAVE_M = 0.005
_YAW_RAD = 0.1  # the yaw swings over 0.2 rad


def _flight(t_s: float) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Position, velocity and acceleration (NED) of the swaying flight, a level hover at t = 0.

    Each axis moves as ``A (1 − cos θ)²`` (θ = ωt, 2ωt for the heave): periodic, and with no
    velocity or acceleration at t = 0, where the EKF starts from gravity alone.
    """
    p, v, a = np.array([0.0, 0.0, -1.5]), np.zeros(3), np.zeros(3)
    for axis, amp, rate in ((0, _SWAY_X_M, _OMEGA), (1, _SWAY_Y_M, _OMEGA), (2, -_HEAVE_M, 2.0 * _OMEGA)):
        s, c = math.sin(rate * t_s), math.cos(rate * t_s)
        p[axis] += amp * (1.0 - c) ** 2
        v[axis] = amp * rate * 2.0 * (1.0 - c) * s
        a[axis] = amp * rate * rate * 2.0 * (s * s + (1.0 - c) * c)
    return p, v, a


def pose(t_s: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Position (NED, m) and ``R_body_to_ned`` of the flight at ``t_s``.

    The attitude is the one a multirotor with rotor drag (the EKF's model) flies that motion
    with: thrust along body −z and drag −k V in the body's x-y plane give the specific force
    ``a − g e3 = f_z z_b − k (v − (z_b·v) z_b)``, so ``z_b`` is along ``−(a − g e3 + k v)``; the
    yaw swings over 0.2 rad.
    """
    p, v, a = _flight(t_s)
    c = a - np.array([0.0, 0.0, GRAVITY_M_S2]) + EkfConfig().rotor_drag_1_s * v
    z_b = -c / np.linalg.norm(c)
    yaw = _YAW_RAD * (1.0 - math.cos(_OMEGA * t_s))  # level and still at t = 0, as the EKF starts
    y_b = unit(np.cross(z_b, [math.cos(yaw), math.sin(yaw), 0.0]))
    return p, np.column_stack([np.cross(y_b, z_b), y_b, z_b])


def imu_sample(t_s: float) -> ImuSample:
    """The exact IMU sample of the flight at ``t_s`` (rates from central differences of the attitude)."""
    h = 1e-4
    R_m, R_0, R_p = pose(t_s - h)[1], pose(t_s)[1], pose(t_s + h)[1]
    gyro = rotation_to_rotvec(R_m.T @ R_p) / (2.0 * h)
    accel = R_0.T @ (_flight(t_s)[2] - np.array([0.0, 0.0, GRAVITY_M_S2]))
    return ImuSample(t_s, np.asarray(gyro), np.asarray(accel))


def baro_sample(t_s: float) -> BaroSample:
    """The exact barometer sample of the flight at ``t_s``."""
    return BaroSample(t_s, isa_pressure_pa(-float(pose(t_s)[0][2])), 15.0)


def interleaved(names: Sequence[str], fns: Sequence[Callable[[int], object]], runs: int) -> list[Timing]:
    """Median and p99 of each ``fn(i)``, i = 0 … runs − 1, the calls made in turn in one loop."""
    for i in range(5):
        for fn in fns:
            fn(i)
    samples = np.empty((len(fns), runs))
    clock = time.perf_counter
    for i in range(runs):
        for j, fn in enumerate(fns):
            t0 = clock()
            fn(i)
            samples[j, i] = clock() - t0
    return [
        Timing(name, runs, float(np.median(s) * 1e3), float(np.percentile(s, 99) * 1e3))
        for name, s in zip(names, samples, strict=True)
    ]


def world() -> World:
    """Textured ground and a wall 6 m ahead."""
    return flat_ground(seed=11) + wall_ahead(x_m=6.0, height_m=10.0, with_ground=False, seed=12)


@dataclasses.dataclass
class Scene:
    """One resolution: the cameras, the flight's frames and the pipeline's config."""

    cameras: tuple[CameraModel, ...]
    frames: tuple[list[NDArray[np.uint8]], ...]  # per camera, PERIOD_FRAMES frames
    config: PipelineConfig

    @staticmethod
    def render(width_px: int, height_px: int, scene_world: World) -> Scene:
        """The frames of one period of the flight, for both cameras."""
        cams, frames = [], []
        for mount in MOUNTS:
            sitl_cam = SitlCamera.from_hfov(
                width_px, height_px, HFOV_RAD, mount, pixel_noise_std_grey=1.0, name=mount
            )
            renderer = Renderer(scene_world, sitl_cam, rng=np.random.default_rng(3))
            cams.append(sitl_cam.lens)
            shots = []
            for k in range(PERIOD_FRAMES):
                p, R = pose(k / RATE_HZ)
                shots.append(renderer.render(p, rotation_to_quat(R)))
            frames.append(shots)
        config = PipelineConfig(tuple(cams), APERTURES, LAW, MODEL, yaw_rad=0.0)
        return Scene(tuple(cams), tuple(frames), config)

    def inputs(self, j: int) -> PipelineInputs:
        """What arrives in period ``j``: its IMU and barometer samples and a frame per camera."""
        t = j / RATE_HZ
        imu = [
            imu_sample(t - (IMU_PER_FRAME - 1 - k) / (RATE_HZ * IMU_PER_FRAME)) for k in range(IMU_PER_FRAME)
        ]
        k = j % PERIOD_FRAMES
        frames = [Frame(c, t, self.frames[c][k], j) for c in range(len(self.cameras))]
        return PipelineInputs(t, frames, imu, [baro_sample(t)])

    def points(self, camera: int, k: int) -> list[NDArray[np.float32]]:
        """Each aperture's points on ``camera`` in frame ``k`` (as the pipeline samples them)."""
        cfg = self.config
        _, _, border = cfg.tracker.lk_parameters(self.cameras[camera])
        R = pose(k / RATE_HZ)[1]
        out = []
        for a in APERTURES:
            if a.camera == camera:
                dirs = a.aperture.sample_directions_ned(cfg.tracker.n_points)
                px, _, _ = self.cameras[camera].visible_directions(dirs, R, border)
                out.append(np.ascontiguousarray(px, dtype=np.float32).reshape(-1, 1, 2))
        return out


class BareLk:
    """The baseline: one bare ``cv2.calcOpticalFlowPyrLK`` per aperture on the pipeline's points."""

    def __init__(self, scene: Scene, max_level: int) -> None:
        cfg = scene.config.tracker
        self.scene = scene
        self.back = scene.config.baseline_frames
        self.win = [cfg.lk_parameters(c)[0] for c in scene.cameras]
        self.max_level = max_level
        self.criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, cfg.max_iterations, cfg.epsilon_px)
        self.pts = [[scene.points(c, k) for k in range(PERIOD_FRAMES)] for c in range(len(scene.cameras))]

    def aperture(self, camera: int, a: int, j: int) -> object:
        """Aperture ``a`` of ``camera`` from frame ``j − baseline`` to frame ``j``."""
        k0, k1 = (j - self.back) % PERIOD_FRAMES, j % PERIOD_FRAMES
        f = self.scene.frames[camera]
        w = self.win[camera]
        return cv2.calcOpticalFlowPyrLK(
            f[k0], f[k1], self.pts[camera][k0][a], None, winSize=(w, w), maxLevel=self.max_level,
            criteria=self.criteria,
        )  # fmt: skip

    def frame_pair(self, j: int) -> object:
        """Every aperture of both cameras for period ``j``."""
        return [
            self.aperture(c, a, j) for c in range(len(self.scene.cameras)) for a in range(len(self.pts[c][0]))
        ]


class PipelineRun:
    """A pipeline fed the flight period after period (``step`` advances one period)."""

    def __init__(self, scene: Scene, warmup_periods: int = PERIOD_FRAMES) -> None:
        self.scene = scene
        self.pipeline = Pipeline(scene.config, [1.0, 0.0, 0.0])
        self.j = 0
        for _ in range(warmup_periods):
            self.step(self.next_inputs())

    def next_inputs(self) -> PipelineInputs:
        """The inputs of the next period (not timed)."""
        return self.scene.inputs(self.j)

    def step(self, inputs: PipelineInputs) -> object:
        """One period through the core."""
        out = self.pipeline.step(inputs)
        self.j += 1
        return out


def _tracks(scene: Scene) -> list[list[ApertureTracks]]:
    """Per frame pair of the period, every aperture's tracks (for the average-flow stage)."""
    cfg = scene.config
    back = cfg.baseline_frames
    out = []
    for k1 in range(PERIOD_FRAMES):
        k0 = (k1 - back) % PERIOD_FRAMES
        per = []
        for c, cam in enumerate(scene.cameras):
            aps = [a.aperture for a in APERTURES if a.camera == c]
            per += track_pair(
                cam, aps, scene.frames[c][k0], pose(k0 / RATE_HZ)[1], scene.frames[c][k1],
                pose(k1 / RATE_HZ)[1], t0_s=0.0, t1_s=back / RATE_HZ, config=cfg.tracker,
            )  # fmt: skip
        out.append(per)
    return out


def bench_size(scene: Scene, runs: int) -> dict[str, object]:
    """Every figure at one resolution."""
    cfg = scene.config
    back = cfg.baseline_frames
    cams = scene.cameras
    win, levels, _ = cfg.tracker.lk_parameters(cams[0])
    bare = BareLk(scene, levels)
    bare3 = BareLk(scene, OPENCV_DEFAULT_LEVELS)

    # --- the whole step against the bare calls of the same frames and points, in one loop
    run = PipelineRun(scene)
    names = ("pipeline_step", "bare_lk_same_levels", "bare_lk_3_levels")
    samples = np.empty((3, runs))
    clock = time.perf_counter
    for i in range(-5, runs):
        inputs = run.next_inputs()  # the shell's work: not timed
        j = run.j
        t0 = clock()
        run.step(inputs)
        t1 = clock()
        bare.frame_pair(j)
        t2 = clock()
        bare3.frame_pair(j)
        t3 = clock()
        if i >= 0:
            samples[:, i] = (t1 - t0, t2 - t1, t3 - t2)
    whole = [
        Timing(n, runs, float(np.median(s) * 1e3), float(np.percentile(s, 99) * 1e3))
        for n, s in zip(names, samples, strict=True)
    ]
    guard = run.pipeline.step(run.next_inputs()).telemetry.guard.value

    # --- tracking: one aperture, and the frame pair, against the bare calls (one loop)
    R = [pose(k / RATE_HZ)[1] for k in range(PERIOD_FRAMES)]
    aps_of = [[a.aperture for a in APERTURES if a.camera == c] for c in range(len(cams))]
    dirs_of = [[ap.sample_directions_ned(cfg.tracker.n_points) for ap in aps] for aps in aps_of]

    def track(c: int, i: int, n_ap: int | None = None) -> object:
        k1 = i % PERIOD_FRAMES
        k0 = (k1 - back) % PERIOD_FRAMES
        aps = aps_of[c] if n_ap is None else aps_of[c][:n_ap]
        dirs = dirs_of[c] if n_ap is None else dirs_of[c][:n_ap]
        return track_pair(
            cams[c], aps, scene.frames[c][k0], R[k0], scene.frames[c][k1], R[k1], t0_s=0.0, t1_s=0.16,
            config=cfg.tracker, directions_ned=dirs,
        )  # fmt: skip

    tracking = interleaved(
        ("track_one_aperture", "bare_lk_one_aperture_same_levels", "bare_lk_one_aperture_3_levels",
         "track_frame_pair", "bare_lk_frame_pair_same_levels"),
        (
            lambda i: track(0, i, 1),
            lambda i: bare.aperture(0, 0, i),
            lambda i: bare3.aperture(0, 0, i),
            lambda i: [track(c, i) for c in range(len(cams))],
            bare.frame_pair,
        ),
        runs,
    )  # fmt: skip

    # --- the other stages
    tracks = _tracks(scene)
    dR = [R[(k1 - back) % PERIOD_FRAMES].T @ R[k1] for k1 in range(PERIOD_FRAMES)]

    def flow(i: int) -> object:
        k = i % PERIOD_FRAMES
        tr = tracks[k][0]
        return average_flows([FlowPoints.from_bearings(
            APERTURES[0].aperture, tr.bearings0_body, tr.bearings1_body, dR[k], tr.dt_s, R[k],
            weights=tr.weights_sr, empty_bearings0_body=tr.empty_bearings0_body,
            empty_weights_sr=tr.empty_weights_sr,
        )])[0]  # fmt: skip

    def flows_of_step(i: int) -> object:
        """Every aperture's average flow of one step, in one batch (as ``Pipeline._measure``)."""
        k = i % PERIOD_FRAMES
        points = [
            FlowPoints.from_bearings(
                a.aperture, tr.bearings0_body, tr.bearings1_body, dR[k], tr.dt_s, R[k],
                weights=tr.weights_sr, empty_bearings0_body=tr.empty_bearings0_body,
                empty_weights_sr=tr.empty_weights_sr,
            )
            for a, tr in zip(APERTURES, tracks[k], strict=True)
        ]  # fmt: skip
        return average_flows(points)

    imu = [imu_sample(k / (RATE_HZ * IMU_PER_FRAME)) for k in range(1, IMU_PER_FRAME * (runs + 10) + 1)]
    baro = [baro_sample(j / RATE_HZ) for j in range(runs + 11)]
    ekf_one = Ekf(EkfConfig(), 0.0, rotation_to_quat(pose(0.0)[1]))
    ekf_per = Ekf(EkfConfig(), 0.0, rotation_to_quat(pose(0.0)[1]))
    at = {"imu": 0, "period": 0}

    def ekf_imu(_: int) -> object:
        at["imu"] += 1
        return ekf_one.step_imu(imu[at["imu"] - 1])

    def ekf_period(_: int) -> object:
        j = at["period"] = at["period"] + 1
        for k in range(IMU_PER_FRAME):
            ekf_per.step_imu(imu[(j - 1) * IMU_PER_FRAME + k])
        return ekf_per.update_baro(baro[j])

    flows = [
        average_flows([FlowPoints.from_bearings(
            a.aperture, tr.bearings0_body, tr.bearings1_body, dR[0], tr.dt_s, R[0], weights=tr.weights_sr
        )])[0].w_ned_1_s
        for a, tr in zip(APERTURES, tracks[0], strict=True)
    ]  # fmt: skip
    axes = [a.aperture.axis_ned for a in APERTURES]
    follower = TerrainFollower.engage(LAW, MODEL, [1.0, 0.0, 0.0])
    follower, _ = follower.step(0.0, flows, axes, [0.4, 0.0, 0.0], 0.0)
    law_at = {"t": 0.0}

    def law(_: int) -> object:
        law_at["t"] += 0.04
        return follower.step(law_at["t"], flows, axes, [0.4, 0.0, 0.0], 0.0)

    with tempfile.TemporaryDirectory() as tmp:
        recorder = Recorder(Path(tmp) / "frames.mcap")
        rec_at = {"j": 0}

        def record(_: int) -> object:
            j = rec_at["j"]
            rec_at["j"] = j + 1
            frame = Frame(0, j / RATE_HZ, scene.frames[0][j % PERIOD_FRAMES], j)
            return recorder.write_frame(frame, round(j * 1e9 / RATE_HZ))

        stages = interleaved(
            ("average_flow_one_aperture", "average_flows_of_step", "ekf_step_imu", "ekf_period", "law",
             "setpoint", "record_one_frame"),
            (
                flow,
                flows_of_step,
                ekf_imu,
                ekf_period,
                law,
                lambda i: thrust_vector_to_setpoint([1.0, 0.5, -29.0], 0.2, MODEL),
                record,
            ),
            runs,
        )  # fmt: skip
        recorder.close()

    by_name = {t.name: t for t in (*whole, *tracking, *stages)}
    p = by_name["pipeline_step"].median_ms
    bare_best = min(by_name["bare_lk_same_levels"].median_ms, by_name["bare_lk_3_levels"].median_ms)
    stage_sum = (
        by_name["track_frame_pair"].median_ms
        + by_name["average_flows_of_step"].median_ms
        + by_name["ekf_period"].median_ms
        + by_name["law"].median_ms
    )
    kept = [t.n_consistent for t in tracks[0]]
    return {
        "size": f"{cams[0].width_px}x{cams[0].height_px}",
        "window_px": win,
        "levels": levels,
        "points_in_view": [int(t.n_in_view) for t in tracks[0]],
        "points_kept": kept,
        "guard": guard,
        "timings": {n: {"median_ms": t.median_ms, "p99_ms": t.p99_ms} for n, t in by_name.items()},
        "pipeline_ms": p,
        "pipeline_ms_p99": by_name["pipeline_step"].p99_ms,
        "bare_lk_ms": bare_best,
        "pipeline_over_bare_lk": p / bare_best,
        "stage_sum_ms": stage_sum,
        "pipeline_over_stage_sum": p / stage_sum,
        "track_one_aperture_over_bare": by_name["track_one_aperture"].median_ms
        / min(
            by_name["bare_lk_one_aperture_same_levels"].median_ms,
            by_name["bare_lk_one_aperture_3_levels"].median_ms,
        ),
    }


def run(runs: int = 300, sizes: Sequence[tuple[int, int]] = SIZES) -> dict[str, object]:
    """Every figure at every size; the headline keys are those at 640×480 (the last size)."""
    cv2.setNumThreads(1)
    scene_world = world()
    by_size = {}
    for w, h in sizes:
        res = bench_size(Scene.render(w, h, scene_world), runs)
        by_size[str(res["size"])] = res
    last = by_size[list(by_size)[-1]]
    return {
        "pipeline_ms": last["pipeline_ms"],
        "pipeline_ms_p99": last["pipeline_ms_p99"],
        "pipeline_over_bare_lk": last["pipeline_over_bare_lk"],
        "pipeline_over_stage_sum": last["pipeline_over_stage_sum"],
        "pipeline_runs": runs,
        "stages_by_resolution": by_size,
    }


def profile(width_px: int = 640, height_px: int = 480, steps: int = 200, sort: str = "tottime") -> None:
    """Print a cProfile of ``Pipeline.step`` at one resolution."""
    cv2.setNumThreads(1)
    scene = Scene.render(width_px, height_px, world())
    pipe = PipelineRun(scene)
    inputs = [pipe.next_inputs()]
    for j in range(steps):
        inputs.append(scene.inputs(pipe.j + j + 1))
    prof = cProfile.Profile()
    prof.enable()
    for x in inputs:
        pipe.step(x)
    prof.disable()
    pstats.Stats(prof).sort_stats(sort).print_stats(25)


def main() -> None:
    """Print the figures (a table, or JSON with ``--json``)."""
    parser = bench_parser(__doc__, 300, "timed runs per figure")
    parser.add_argument("--size", help="one size only, e.g. 640x480")
    parser.add_argument("--profile", action="store_true", help="cProfile Pipeline.step instead")
    args = parser.parse_args()
    sizes = SIZES if args.size is None else (tuple(int(v) for v in args.size.split("x")),)
    if args.profile:
        w, h = sizes[-1]
        profile(w, h)
        return
    show(run(args.n, sizes), args.json, print_table)  # type: ignore[arg-type]


def print_table(res: dict[str, object]) -> None:
    """The figures as a table: one row per stage, one column per size (median ms, p99 in brackets)."""
    by_size: dict[str, dict[str, object]] = res["stages_by_resolution"]  # type: ignore[assignment]
    first = next(iter(by_size.values()))
    names = list(first["timings"])  # type: ignore[arg-type]
    print(f"{'median ms (p99)':34s}" + "".join(f"{s:>18s}" for s in by_size))
    for n in names:
        cells = []
        for r in by_size.values():
            t = r["timings"][n]  # type: ignore[index]
            cells.append(f"{t['median_ms']:8.3f} ({t['p99_ms']:6.3f})")
        print(f"{n:34s}" + "".join(f"{c:>18s}" for c in cells))
    for key in ("pipeline_over_bare_lk", "pipeline_over_stage_sum", "track_one_aperture_over_bare"):
        print(f"{key:34s}" + "".join(f"{r[key]:18.3f}" for r in by_size.values()))  # type: ignore[index]
    for key in ("levels", "points_kept", "guard"):
        print(f"{key:34s}" + "".join(f"{r[key]!s:>18s}" for r in by_size.values()))


if __name__ == "__main__":
    main()
