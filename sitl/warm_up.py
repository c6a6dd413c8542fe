"""Compile the SITL's numba kernels into numba's cache ahead of the first flight.

The kernels (``sitl.plant_kernels``, ``sitl.world_kernels``) are compiled with ``cache=True``: the
first process that calls one compiles it and writes the machine code to ``__pycache__`` beside its
source; every later process loads that. Without a warm-up a fresh install pays every compilation
in its first flight. ``companion-sitl warm-up`` (``make setup`` runs it; after
``pip install '.[sitl]'`` run it once) flies one short lockstep flight and steps the real-time
plant once, so that every kernel a flight calls is compiled for the argument types flights use.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from types import ModuleType

from numba.core.registry import CPUDispatcher

from sitl import plant_kernels, world_kernels
from sitl.lockstep import PHYSICS_RATE_HZ, fly, vehicle_params
from sitl.scenario import Scenario, load_scenario, scenario_from_dict
from sitl.serve import warm_up_kernels
from sitl.shipped import scenario_path
from sitl.world import World

WARM_UP_SCENARIO = "exp-flat-floor"
WARM_UP_FLIGHT_S = 1.0
KERNEL_MODULES: tuple[ModuleType, ...] = (plant_kernels, world_kernels)


@dataclass(frozen=True)
class WarmUp:
    """What the warm-up compiled (or found in the cache), and how long it took."""

    compiled: tuple[str, ...]  # "module.kernel", each called at least once
    # not compiled on their own: helpers compiled into the kernels that call them, or kernels no
    # flight step calls
    not_compiled: tuple[str, ...]
    elapsed_s: float


def kernels() -> dict[str, CPUDispatcher]:
    """Every numba kernel of the SITL, by ``module.name``."""
    return {
        f"{module.__name__}.{name}": obj
        for module in KERNEL_MODULES
        for name, obj in vars(module).items()
        if isinstance(obj, CPUDispatcher)
    }


def warm_up_scenario() -> Scenario:
    """A shipped scenario, shortened to ``WARM_UP_FLIGHT_S`` (wind and all, as it ships)."""
    data = load_scenario(scenario_path(WARM_UP_SCENARIO)).model_dump(mode="json")
    data["duration_s"] = WARM_UP_FLIGHT_S
    data["settle_after_s"] = 0.0
    return scenario_from_dict(data, f"{WARM_UP_SCENARIO} (warm-up)")


def warm_up() -> WarmUp:
    """Fly the warm-up and step the real-time plant once: every kernel a flight calls is then cached."""
    start = time.perf_counter()
    scenario = warm_up_scenario()
    fly(scenario)
    warm_up_kernels(
        scenario, vehicle_params(scenario), World.from_dict(scenario.world), 1.0 / PHYSICS_RATE_HZ
    )
    found = kernels()
    return WarmUp(
        compiled=tuple(sorted(name for name, k in found.items() if k.signatures)),
        not_compiled=tuple(sorted(name for name, k in found.items() if not k.signatures)),
        elapsed_s=time.perf_counter() - start,
    )
