"""A 60° hill under the shipped gains (issue 16, item 3): no collision, and the companion says what it did.

configs/sitl-ardupilot.yaml's law (kD/kP = 0.32, d* = 1.5 m) keeps (25) up to 67.9°, but at 60°
it settles at χ d* = 0.19 m, inside the vehicle's 0.25 m radius: without the slope schedule the
flight touches the hill.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from sitl.lockstep import fly
from sitl.perception import fly_rendered
from sitl.scenario import Scenario, load_scenario

SCENARIO = Path(__file__).resolve().parents[2] / "configs" / "scenarios" / "slope-60-default-gains.yaml"
# the slope starts 3 m ahead (10 s at 0.3 m/s); the closest approach is on entering it, the
# climb's steady state a few seconds later
RENDERED_S = 25.0


def without_schedule(scenario: Scenario) -> Scenario:
    """The same flight with the companion told not to schedule its gains (slope.schedule false)."""
    companion = dict(scenario.companion) if isinstance(scenario.companion, dict) else {}
    companion["slope"] = {**companion.get("slope", {}), "schedule": False}
    return scenario.model_copy(update={"companion": companion})


@pytest.fixture(scope="module")
def rendered() -> dict[str, Any]:
    scenario = load_scenario(SCENARIO)
    return fly_rendered(scenario.model_copy(update={"duration_s": RENDERED_S})).report


@pytest.mark.slow
def test_that_the_law_on_exact_flows_touches_the_hill_without_the_schedule_and_clears_it_with() -> None:
    scenario = load_scenario(SCENARIO).model_copy(update={"duration_s": RENDERED_S})
    bare = fly(without_schedule(scenario)).report
    assert bare["collided"]
    assert not [e for e in bare["events"] if e["event"].startswith("slope")]
    scheduled = fly(scenario).report
    assert not scheduled["collided"]
    radius = scheduled["vehicle_radius_m"]
    assert scheduled["min_clearance_m"] - radius > 0.15  # of air, the guard's floor being 0.3 m
    beyond = [e for e in scheduled["events"] if e["event"] == "slope_beyond_gains"]
    assert beyond and "(climb)" in beyond[-1]["message"]


@pytest.mark.slow
def test_that_the_product_climbs_the_60_degree_hill_without_touching(rendered: dict[str, Any]) -> None:
    """Rendered images, LK, EKF on drag and baro: the estimate reaches the slope within a second or
    two of entering it, and the schedule lowers kD/kP, then climbs."""
    assert not rendered["collided"], rendered["events"]
    air_m = rendered["min_clearance_m"] - rendered["vehicle_radius_m"]
    assert air_m > 0.1
    beyond = [e for e in rendered["events"] if e["event"] == "slope_beyond_gains"]
    assert beyond, rendered["events"]
    assert 10.0 < beyond[0]["t_s"] < 13.0  # the foot of the slope is reached at 10 s
    assert "the gains cover (kD/kP 0.320, d* 1.50 m)" in beyond[0]["message"]
    assert any("(climb)" in e["message"] for e in beyond)
    assert rendered["final_d_m"] > 0.66  # the schedule's floor: (radius + 0.3 m) × 1.2
