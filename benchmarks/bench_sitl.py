"""SITL speed: real-time factors of lockstep flights, oracle and with rendered cameras (one core).

``python -m benchmarks.bench_sitl`` also prints where an oracle flight's time goes, in ms of wall
time per simulated second: the plant (inner loop + vehicle + wind, 400 Hz, in chunks), the
controller's updates (the law on exact flows, its ray cast included) and the rest (the runner's
report and clearance checks, its loop); and the µs per call of the world queries and of the
pseudo-distance that an update makes.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import yaml

from companion.control.multi_aperture import pseudo_distance
from companion.control.setpoint import ThrustModel
from companion.geometry import euler_to_quat, float3
from companion.optics.aperture import Aperture
from sitl.flight_controller import FlightController, FlightControllerParams
from sitl.interfaces import ControlDemand, DemandKind
from sitl.lockstep import ControllerOutput, Observation, OracleController, aperture_axes, fly
from sitl.oracle import OracleFlow
from sitl.scenario import Scenario, scenario_from_dict
from sitl.vehicle import Vehicle, VehicleParams, VehicleState
from sitl.wind import Wind, WindParams
from sitl.world import World, room_corner

SCENARIO = Path(__file__).resolve().parent.parent / "configs" / "scenarios" / "exp-flat-floor.yaml"


def _scenario(duration_s: float, size: tuple[int, int] | None) -> dict:
    d = yaml.safe_load(SCENARIO.read_text())
    d = copy.deepcopy(d)
    d["duration_s"] = duration_s
    if size is not None:
        w, h = size
        d["cameras"] = [
            {"name": "down", "mount": "down", "width_px": w, "height_px": h, "rate_hz": 25.0},
            {"name": "forward", "mount": "forward", "width_px": w, "height_px": h, "rate_hz": 25.0},
        ]
    return d


def realtime_factor(duration_s: float, size: tuple[int, int] | None, runs: int) -> float:
    """Median real-time factor of ``runs`` lockstep flights (cameras rendered and sensors run if sized)."""
    rendered = size is not None
    factors = [
        fly(scenario_from_dict(_scenario(duration_s, size)), render=rendered, sensors=rendered).report[
            "realtime_factor"
        ]
        for _ in range(runs)
    ]
    return float(np.median(factors))


def plant_us_per_step(chunk: int, steps: int = 40_000) -> float:
    """Wall µs per 400 Hz plant step (inner loop + vehicle + wind) advanced ``chunk`` steps a call."""
    vp = VehicleParams()
    vehicle = Vehicle(vp, VehicleState.hovering(vp, (0.0, 0.0, -10.0)))
    fc = FlightController(FlightControllerParams.ardupilot(), vp, np.random.default_rng(0))
    q = euler_to_quat(math.radians(3.0), math.radians(-8.0), math.radians(20.0))
    fc.reset(ControlDemand(DemandKind.ATTITUDE_CLIMB_RATE, q_body_to_ned=q, climb_rate_m_s=0.3), vehicle)
    wind = Wind(WindParams.isotropic((2.0, 1.0, 0.0), 0.8, 3.0), np.random.default_rng(1))
    fc.advance(vehicle, wind, chunk)
    t0 = time.perf_counter()
    done = 0
    while done < steps:
        done += fc.advance(vehicle, wind, chunk)
    return (time.perf_counter() - t0) / done * 1e6


class _TimedOracle:
    """The oracle controller, timing its updates."""

    def __init__(self, scenario: Scenario, world: World, thrust_model: ThrustModel) -> None:
        self.inner = OracleController(scenario, world, thrust_model)
        self.spent_s = 0.0

    def update(self, obs: Observation) -> ControllerOutput:
        """The oracle's update, timed."""
        t0 = time.perf_counter()
        out = self.inner.update(obs)
        self.spent_s += time.perf_counter() - t0
        return out


def breakdown_ms_per_sim_s(duration_s: float = 60.0) -> dict[str, float]:
    """Wall ms per simulated second of an oracle flight: total, plant, controller, the rest."""
    timed: list[_TimedOracle] = []

    def make(scenario: Scenario, world: World, thrust_model: ThrustModel) -> _TimedOracle:
        timed.append(_TimedOracle(scenario, world, thrust_model))
        return timed[-1]

    scenario = scenario_from_dict(_scenario(duration_s, None))
    fly(scenario, make)  # warm-up (compiled kernels loaded)
    t0 = time.perf_counter()
    report = fly(scenario, make).report
    wall = time.perf_counter() - t0
    flown = report["duration_s"]
    plant = plant_us_per_step(400) * 400.0 / 1e3
    total = wall / flown * 1e3
    controller = timed[-1].spent_s / flown * 1e3
    return {
        "total": total,
        "plant": plant,
        "controller": controller,
        "rest": total - plant - controller,
    }


def _best_us(fn: Callable[[], object], n: int = 2000, repeats: int = 5) -> float:
    """The best of ``repeats`` mean wall µs per call of ``fn`` over ``n`` calls."""
    for _ in range(50):
        fn()
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n * 1e6)
    return best


def world_queries_us() -> dict[str, float]:
    """µs per call of an oracle update's queries: its ray cast (aperture rays and probe), clearance, ρ → d."""
    scenario = scenario_from_dict(_scenario(60.0, None))
    flat = World.from_dict(scenario.world)
    corner = room_corner(front_x_m=6.0, side_y_m=3.0, front_height_m=1.5)
    axis = aperture_axes(scenario)[0]
    theta0 = math.radians(scenario.controller.apertures[0].theta0_deg)
    # the rays an update casts: the aperture's quadrature and the probe along its axis
    dirs = OracleFlow(flat, [Aperture.around(axis, theta0)], probes_ned=[axis])._all_dirs
    p, q = np.array([0.3, 0.1, -1.5]), np.array([4.0, 1.0, -1.0])
    axes = [float3(a) for a in (np.eye(3)[2], np.eye(3)[0], np.eye(3)[1])]
    return {
        f"raycast, {len(dirs)} rays, flat floor": _best_us(lambda: flat.raycast(p, dirs)),
        f"raycast, {len(dirs)} rays, corner ({len(corner)} facets)": _best_us(
            lambda: corner.raycast(q, dirs)
        ),
        "clearance, flat floor": _best_us(lambda: flat.clearance((0.3, 0.1, -1.5))),
        f"clearance, corner ({len(corner)} facets)": _best_us(lambda: corner.clearance((4.0, 1.0, -1.0))),
        "pseudo_distance, 1 aperture": _best_us(lambda: pseudo_distance([1.5], axes[:1])),
        "pseudo_distance, 3 apertures": _best_us(lambda: pseudo_distance([1.5, 2.0, 3.0], axes)),
    }


def run() -> dict[str, float]:
    """The SITL's real-time factors: oracle flight, and two cameras at 160×120 and 640×480, 25 Hz."""
    cv2.setNumThreads(1)
    return {
        "sitl_rtf_oracle": realtime_factor(60.0, None, runs=5),
        "sitl_rtf_160": realtime_factor(20.0, (160, 120), runs=2),
        "sitl_rtf_640": realtime_factor(10.0, (640, 480), runs=2),
    }


def main() -> None:
    """Print the factors, the plant's cost per step and the oracle flight's breakdown."""
    cv2.setNumThreads(1)
    for chunk in (1, 16, 400):
        print(f"plant, {chunk:3d} steps a call  {plant_us_per_step(chunk):8.2f} µs/step")
    for key, value in breakdown_ms_per_sim_s().items():
        print(f"oracle flight {key:10s} {value:8.2f} ms per simulated s")
    for key, value in world_queries_us().items():
        print(f"{key:40s} {value:8.2f} µs/call")
    for key, value in run().items():
        print(f"{key:20s} {value:8.1f}×")


if __name__ == "__main__":
    main()
