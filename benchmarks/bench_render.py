"""Benchmark of the SITL renderer: milliseconds per mono8 frame at 160×120, 320×240 and 640×480 (one core).

Run ``python -m benchmarks.bench_render`` (``--json`` for machine-readable output). Each scene is
rendered from a pose that moves a little every frame, as in a flight; the figure is the median (and
99th percentile) over many renders, pixel noise included. Also times the world's one-point queries
that a lockstep step makes (clearance and a single ray cast).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import cv2
import numpy as np

from benchmarks.timing import bench_parser, show
from companion.geometry import euler_to_quat
from sitl.camera import CameraModel
from sitl.render import Renderer
from sitl.texture import tile_bank
from sitl.world import World, corridor, flat_ground, ramp, room_corner, steps

SIZES = ((160, 120), (320, 240), (640, 480))
HFOV_RAD = math.radians(70.0)


def _scenes() -> list[tuple[str, World, str, tuple[float, float, float], tuple[float, float, float]]]:
    """(name, world, mount, start position NED, roll/pitch/yaw) of the benchmark scenes."""
    return [
        ("ground, camera down, 1.5 m", flat_ground(), "down", (0.0, 0.0, -1.5), (0.02, 0.05, 0.3)),
        (
            "25 % ramp, camera down, 5 m",
            ramp(x0_m=2.0, percent=25.0),
            "down",
            (0.0, 0.0, -5.0),
            (0.0, 0.05, 0.0),
        ),
        (
            "25 % ramp, camera forward",
            ramp(x0_m=2.0, percent=25.0),
            "forward",
            (0.0, 0.0, -1.0),
            (0.0, -0.2, 0.0),
        ),
        (
            "room corner, camera forward",
            room_corner(front_x_m=6.0, side_y_m=3.0),
            "forward",
            (0.0, 0.0, -1.0),
            (0.0, -0.1, 0.4),
        ),
        ("corridor, camera forward", corridor(width_m=4.0), "forward", (0.0, 0.5, -1.0), (0.0, -0.1, 0.1)),
        (
            "4 steps, camera forward",
            steps(x0_m=3.0, n_steps=4, rise_m=0.3, run_m=0.6),
            "forward",
            (0.0, 0.0, -1.5),
            (0.05, -0.3, 0.1),
        ),
    ]


def _time_ms(fn: Callable[[int], object], n: int) -> tuple[float, float]:
    """Median and 99th percentile of ``fn(i)`` over ``n`` calls, in milliseconds."""
    for i in range(20):
        fn(i)
    samples = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        samples[i] = time.perf_counter() - t0
    return float(np.median(samples) * 1e3), float(np.percentile(samples, 99) * 1e3)


def run(n_renders: int = 200) -> dict[str, object]:
    """All the timings, as a dict (ms per render per scene and size; µs per world query)."""
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    tile_bank()
    results: dict[str, object] = {"texture_bank_s": time.perf_counter() - t0, "renders": []}
    renders: list[dict[str, object]] = []
    for name, world, mount, p0, rpy in _scenes():
        for w, h in SIZES:
            cam = CameraModel.from_hfov(w, h, HFOV_RAD, mount, pixel_noise_std_grey=2.0)
            r = Renderer(world, cam, background_grey=200.0)
            p = np.array(p0)

            def one(
                i: int, r: Renderer = r, p: np.ndarray = p, rpy: tuple[float, float, float] = rpy
            ) -> object:
                k = i % 50  # 2 s at 25 Hz: forward at 0.5 m/s, swaying and yawing a little
                phase = 2.0 * math.pi * k / 50.0
                pos = p + np.array([0.02 * k, 0.05 * math.sin(phase), 0.0])
                q = euler_to_quat(rpy[0] + 0.03 * math.sin(phase), rpy[1], rpy[2] + 0.1 * math.sin(phase))
                return r.render(pos, q)

            med, p99 = _time_ms(one, n_renders)
            renders.append({"scene": name, "size": f"{w}x{h}", "median_ms": med, "p99_ms": p99})
    results["renders"] = renders
    world = steps(x0_m=3.0, n_steps=5, rise_m=0.2, run_m=0.5) + corridor(width_m=6.0)
    p = np.array([1.0, 0.5, -1.0])
    d = np.array([0.3, 0.0, 1.0])
    clear_ms, _ = _time_ms(lambda i: world.clearance(p), 2000)
    ray_ms, _ = _time_ms(lambda i: world.raycast(p, d), 2000)
    results["world_queries"] = {
        "facets": len(world),
        "clearance_us": clear_ms * 1e3,
        "raycast_one_us": ray_ms * 1e3,
    }
    return results


def main() -> None:
    """Print the renderer's timings (a table, or JSON with ``--json``)."""
    args = bench_parser(__doc__, 200, "renders per scene and size").parse_args()
    show(run(args.n), args.json, print_table)


def print_table(res: dict[str, object]) -> None:
    """The timings as a table, one row per scene and size, then the world's queries."""
    print(f"texture bank generated in {res['texture_bank_s']:.2f} s")
    print(f"{'scene':32s} {'size':>8s} {'median ms':>10s} {'p99 ms':>8s}")
    for row in res["renders"]:  # type: ignore[attr-defined]
        print(f"{row['scene']:32s} {row['size']:>8s} {row['median_ms']:10.2f} {row['p99_ms']:8.2f}")
    q = res["world_queries"]
    print(
        f"world with {q['facets']} facets: clearance {q['clearance_us']:.1f} µs, "  # type: ignore[index]
        f"one ray {q['raycast_one_us']:.1f} µs"  # type: ignore[index]
    )


if __name__ == "__main__":
    main()
