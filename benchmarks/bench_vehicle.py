"""Cost of one 400 Hz step of the SITL vehicle and the emulated autopilot's inner loop (µs, median).

Run ``python -m benchmarks.bench_vehicle`` (or this file). Not a test: it prints figures only.
Each figure is the median (and 90th percentile) over batches of 400 steps of a vehicle flying a
tilted, climbing, yawed demand in gusty wind.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable

import numpy as np

from companion.geometry import euler_to_quat
from sitl.flight_controller import FlightController, FlightControllerParams
from sitl.interfaces import ControlDemand, DemandKind
from sitl.vehicle import Float3, Vehicle, VehicleParams, VehicleState
from sitl.wind import Wind, WindParams

_STEPS_PER_BATCH = 400
_BATCHES = 100


def _cost_us(step: Callable[[], object], batches: int = _BATCHES) -> tuple[float, float, float]:
    """Median, minimum and 90th-percentile cost in µs per call of ``step()``, batches of 400 calls."""
    per_batch = []
    for _ in range(batches):
        t0 = time.perf_counter()
        for _ in range(_STEPS_PER_BATCH):
            step()
        per_batch.append((time.perf_counter() - t0) / _STEPS_PER_BATCH * 1e6)
    per_batch.sort()
    return statistics.median(per_batch), per_batch[0], per_batch[int(0.9 * (len(per_batch) - 1))]


def _setup(params: FlightControllerParams) -> tuple[Vehicle, FlightController, Wind]:
    """A hovering vehicle, its inner loop flying a tilted climb-rate demand, and gusty wind."""
    vp = VehicleParams()
    vehicle = Vehicle(vp, VehicleState.hovering(vp, (0.0, 0.0, -10.0)))
    fc = FlightController(params, vp, np.random.default_rng(0))
    q = euler_to_quat(math.radians(3.0), math.radians(-8.0), math.radians(20.0))
    fc.reset(ControlDemand(DemandKind.ATTITUDE_CLIMB_RATE, q_body_to_ned=q, climb_rate_m_s=0.3), vehicle)
    wind = Wind(WindParams.isotropic((2.0, 1.0, 0.0), 0.8, 3.0), np.random.default_rng(1))
    return vehicle, fc, wind


def main() -> None:
    """Print µs per step of vehicle, inner loop, wind and all three together, for both flavours."""
    for name, params in (
        ("ardupilot", FlightControllerParams.ardupilot()),
        ("px4", FlightControllerParams.px4()),
    ):
        vehicle, fc, wind = _setup(params)
        vp = VehicleParams()
        spinning = Vehicle(vp, VehicleState(omega_frd_rad_s=(0.1, 0.2, 0.3), thrust_n=vp.weight_n))
        still: Float3 = (2.0, 1.0, 0.0)

        def vehicle_only(v: Vehicle = spinning, th: float = vp.weight_n, w: Float3 = still) -> None:
            v.step(th, (0.0, 0.0, 0.0), w)

        def fc_only(f: FlightController = fc, v: Vehicle = vehicle) -> None:
            f.step(v)

        def together(v: Vehicle = vehicle, f: FlightController = fc, w: Wind = wind) -> None:
            th, tq = f.step(v)
            v.step(th, tq, w.step())

        figures = {}
        for label, fn in (
            ("vehicle", vehicle_only),
            ("inner loop", fc_only),
            ("wind", wind.step),
            ("all", together),
        ):
            figures[label] = _cost_us(fn)
            med, low, p90 = figures[label]
            print(f"{name:10s} {label:11s} median {med:6.2f}  min {low:6.2f}  p90 {p90:6.2f} µs/step")
        real_time = 1e6 / (figures["all"][0] * 400.0)
        print(f"{name:10s} => {real_time:.0f}× real time at 400 Hz (vehicle + inner loop + wind only)")


if __name__ == "__main__":
    main()
