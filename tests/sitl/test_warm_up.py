"""After ``companion-sitl warm-up`` a flight compiles no numba kernel: every one it calls is cached.

Both processes use a cache of their own (``NUMBA_CACHE_DIR``), empty at the start as after a fresh
install, so that what the flight finds there is what the warm-up put there.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

# a different scenario from the warm-up's, flown in a process of its own
FLY_AND_COUNT = """
import json
from sitl.lockstep import fly
from sitl.scenario import load_scenario, scenario_from_dict
from sitl.shipped import scenario_path
from sitl.warm_up import kernels
data = load_scenario(scenario_path("exp-ramp-25")).model_dump(mode="json")
data["duration_s"] = 2.0
fly(scenario_from_dict(data))
called = {name: k for name, k in kernels().items() if k.signatures}
print(json.dumps({
    "called": sorted(called),
    "misses": {name: sum(k.stats.cache_misses.values()) for name, k in called.items()},
    "hits": {name: sum(k.stats.cache_hits.values()) for name, k in called.items()},
}))
"""


@pytest.mark.slow  # compiles every kernel from nothing
def test_that_a_flight_after_the_warm_up_compiles_no_kernel(tmp_path: Path) -> None:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    warm = subprocess.run(
        [sys.executable, "-m", "sitl.cli", "warm-up"],
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
        env=env,
    )
    assert warm.stdout.startswith("warm-up: ")
    done = subprocess.run(
        [sys.executable, "-c", FLY_AND_COUNT],
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
        env=env,
    )
    assert list((tmp_path / "numba").rglob("*.nbi"))  # the warm-up wrote the cache
    counts = json.loads(done.stdout)
    assert "sitl.plant_kernels.advance" in counts["called"]
    assert "sitl.world_kernels.raycast" in counts["called"]
    compiled = {name: n for name, n in counts["misses"].items() if n}
    assert not compiled, f"compiled in the flight after the warm-up: {compiled}"
    assert all(counts["hits"][name] for name in counts["called"] if name.rpartition(".")[2][0] != "_")
