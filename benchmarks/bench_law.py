"""Cost of one law update, ``TerrainFollower.step`` and ``LinearBaseline.step`` (µs, median).

Run ``python -m benchmarks.bench_law`` (or this file). Not a test: it prints figures only. Each
law flies 2000 updates at 25 Hz of a seeded synthetic cruise over rolling terrain (flows as
numpy arrays, as the oracle and the pipeline hand them over), with integral action, drag
feed-forward and eq 27's damping on so that every branch of the update runs. The SITL's oracle
flights need the update at ≤ ~40 µs to reach 200× real time.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from companion.control.baseline import LinearBaseline
from companion.control.law import LawConfig, LawKind, TerrainFollower
from companion.control.setpoint import ThrustModel
from companion.geometry import E1, E3, unit

_UPDATES = 2000
_REPEATS = 15
_DT_S = 0.04

MODEL = ThrustModel(mass_kg=1.5, hover_throttle=0.4)
MULTI = LawConfig(
    LawKind.MULTI_APERTURE, 0.4, 0.8, k_p=3.0, k_d=4.0, k_v=6.0, k_d2=0.5, k_vi=1.0, drag_1_s=0.3
)
SINGLE = LawConfig(
    LawKind.UNKNOWN_NORMAL, 0.3, 1.5, k_p=22.5, k_d=7.2, k_v=10.0, k_d2=0.5, k_vi=1.0, drag_1_s=0.3
)

Inputs = list[tuple[float, list[NDArray[np.float64]], list[NDArray[np.float64]], NDArray[np.float64]]]


def synthetic_cruise(axes: list[NDArray[np.float64]], seed: int = 0) -> Inputs:
    """``(t, flows, axes, v)`` per update: ``ŵi = v/ρi`` with ranges and velocity that wander."""
    rng = np.random.default_rng(seed)
    out: Inputs = []
    for k in range(_UPDATES):
        t = k * _DT_S
        v = np.array([0.4 + 0.1 * math.sin(0.3 * t), 0.05 * math.cos(0.2 * t), 0.1 * math.sin(0.5 * t)])
        rho = [1.0 + 0.3 * math.sin(0.1 * t + i) for i in range(len(axes))]
        flows = [v / r + rng.normal(scale=0.01, size=3) for r in rho]
        out.append((t, flows, axes, v))
    return out


def _cost_us(run: Callable[[], object]) -> tuple[float, float]:
    """Median and minimum over repeats of µs per update of ``run()`` (which makes 2000 updates)."""
    per_update = []
    for _ in range(_REPEATS):
        t0 = time.perf_counter()
        run()
        per_update.append((time.perf_counter() - t0) / _UPDATES * 1e6)
    return statistics.median(per_update), min(per_update)


def _flight(engaged: TerrainFollower | LinearBaseline, inputs: Inputs) -> Callable[[], object]:
    """A callable flying ``engaged`` through every update of ``inputs``."""

    def fly() -> object:
        law = engaged
        out = None
        for t, flows, axes, v in inputs:
            law, out = law.step(t, flows, axes, v, 0.1)
        return out

    return fly


def main() -> None:
    """Print µs per update of each law on its cruise."""
    two = [E3, unit(E1 + 0.2 * E3)]
    cases: list[tuple[str, TerrainFollower | LinearBaseline, Inputs]] = [
        ("multi-aperture, 2 apertures", TerrainFollower.engage(MULTI, MODEL, E1), synthetic_cruise(two)),
        ("unknown normal, 1 aperture", TerrainFollower.engage(SINGLE, MODEL, E1), synthetic_cruise([E3])),
        ("linear baseline, 1 aperture", LinearBaseline.engage(SINGLE, MODEL, E1), synthetic_cruise([E3])),
    ]
    for name, law, inputs in cases:
        median, low = _cost_us(_flight(law, inputs))
        print(f"{name:30s} median {median:7.2f}  min {low:7.2f} µs/update")


if __name__ == "__main__":
    main()
