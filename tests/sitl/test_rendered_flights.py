"""The product's pipeline flown on rendered images, a fast subset of the shipped scenarios.

The full set runs with ``make scenarios`` (``companion-sitl table --rendered``).
"""

from __future__ import annotations

import math
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import pytest

from companion.control.terrain import lemma1_chi
from sitl.perception import fly_rendered
from sitl.scenario import load_scenario

pytestmark = pytest.mark.slow

SCENARIOS = Path(__file__).resolve().parents[2] / "configs" / "scenarios"


FLIGHTS = {  # name: duration (None: the scenario's own)
    "exp-flat-floor": None,
    "exp-ramp-25": None,
    # the obstacle's face is at x = 6 m, reached after ~15 s at 0.4 m/s; 20 s is over its edge
    "exp-corner-climb": 20.0,
}


def _fly(name: str) -> dict[str, Any]:
    scenario = load_scenario(SCENARIOS / f"{name}.yaml")
    duration_s = FLIGHTS[name]
    if duration_s is not None:
        scenario = scenario.model_copy(update={"duration_s": duration_s})
    return fly_rendered(scenario).report


@pytest.fixture(scope="module")
def reports() -> dict[str, dict[str, Any]]:
    """The flights' reports, flown two at a time (independent, CPU-bound lockstep flights)."""
    with ProcessPoolExecutor(max_workers=2) as pool:
        return dict(zip(FLIGHTS, pool.map(_fly, FLIGHTS), strict=True))


def test_that_the_flat_floor_settles_within_3_percent_of_d_star(reports: dict[str, dict[str, Any]]) -> None:
    r = reports["exp-flat-floor"]
    assert not r["collided"]
    assert abs(r["final_d_m"] - r["d_star_m"]) <= 0.03 * r["d_star_m"]
    assert r["frames_rendered"] == 2 * 25 * 60  # two cameras at 25 Hz over t in [0, 60)


def test_that_the_unknown_ramp_settles_within_10_percent_of_chi_d_star(
    reports: dict[str, dict[str, Any]],
) -> None:
    scenario = load_scenario(SCENARIOS / "exp-ramp-25.yaml")
    c = scenario.controller
    target = lemma1_chi(math.atan(0.25), math.radians(20.0), c.k_p, c.k_d) * c.d_star_m
    r = reports["exp-ramp-25"]
    assert not r["collided"]
    assert abs(r["final_d_m"] - target) <= 0.10 * target


def test_that_the_corner_is_climbed_with_clearance_over_0_3_d_star(
    reports: dict[str, dict[str, Any]],
) -> None:
    r = reports["exp-corner-climb"]
    assert not r["collided"]
    assert r["min_clearance_m"] > 0.3 * r["d_star_m"], r["min_clearance_m"]
