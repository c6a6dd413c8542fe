"""Every shipped scenario flown in lockstep on exact flows, against what the paper says it does."""

from __future__ import annotations

import math
from functools import cache
from pathlib import Path

import pytest

from companion.control.terrain import lemma1_chi, lemma1_holds
from sitl.lockstep import FlightResult, baseline_controller, fly
from sitl.scenario import load_scenario

SCENARIOS = sorted((Path(__file__).resolve().parents[2] / "configs" / "scenarios").glob("*.yaml"))
THETA0 = math.radians(20.0)


@cache
def flown(name: str) -> FlightResult:
    return fly(load_scenario(next(p for p in SCENARIOS if p.stem == name)))


def test_that_the_paper_table_is_covered() -> None:
    names = {p.stem for p in SCENARIOS}
    for prefix in (
        "fig7",
        "fig8",
        "fig9",
        "fig10",
        "fig11",
        "exp-flat-floor",
        "exp-ramp-25",
        "exp-corner-climb",
    ):
        assert any(n.startswith(prefix) for n in names), prefix


@pytest.mark.slow
@pytest.mark.parametrize("path", SCENARIOS, ids=[p.stem for p in SCENARIOS])
def test_that_every_scenario_flies_without_collision(path: Path) -> None:
    report = flown(path.stem).report
    assert not report["collided"], report["events"]
    assert report["duration_s"] == pytest.approx(load_scenario(path).duration_s, abs=0.01)
    for key in (
        "scenario",
        "min_clearance_m",
        "d_star_m",
        "final_d_m",
        "final_true_pseudo_d_m",
        "final_pseudo_d_m",
        "rms_d_err_m",
        "gains",
        "setpoints",
        "realtime_factor",
        "faults",
        "events",
    ):
        assert key in report


@pytest.mark.slow
@pytest.mark.parametrize("name", ["exp-flat-floor", "fig7-known-normal-ramp"])
def test_that_the_known_normal_settles_at_d_star(name: str) -> None:
    r = flown(name).report
    assert abs(r["final_d_m"] - r["d_star_m"]) <= 0.03 * r["d_star_m"]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "slope_deg"),
    [
        ("exp-ramp-25", math.degrees(math.atan(0.25))),
        ("fig8-slope-19", 19.0),
        ("fig8-slope-30", 30.0),
        ("fig8-slope-45", 45.0),
        ("fig8-slope-56", 56.0),
        ("fig10-one-aperture-26deg", 26.0),
    ],
)
def test_that_an_unknown_slope_settles_at_lemma_1s_chi_d_star(name: str, slope_deg: float) -> None:
    """Lemma 1 on the full vehicle: the camera-down law settles at χ d* (not d*) on the slope."""
    scenario = load_scenario(next(p for p in SCENARIOS if p.stem == name))
    c = scenario.controller
    slope = math.radians(slope_deg)
    assert lemma1_holds(slope, THETA0, c.k_p, c.k_d)
    target = lemma1_chi(slope, THETA0, c.k_p, c.k_d) * c.d_star_m
    r = flown(name).report
    assert abs(r["final_d_m"] - target) <= 0.02 * target
    assert r["final_d_m"] < c.d_star_m  # closer to the surface as the slope grows (Fig 8)


@pytest.mark.slow
def test_that_steeper_slopes_end_closer_to_the_surface() -> None:
    finals = [flown(f"fig8-slope-{s}").report["final_d_m"] for s in (19, 30, 45, 56)]
    assert finals == sorted(finals, reverse=True)


@pytest.mark.slow
def test_that_two_apertures_beat_one_on_the_26_degree_slope() -> None:
    """Fig 10: closer to d* and more clearance with the forward aperture added."""
    one = flown("fig10-one-aperture-26deg").report
    two = flown("fig10-two-aperture-26deg").report
    assert abs(two["final_d_m"] - two["d_star_m"]) < abs(one["final_d_m"] - one["d_star_m"])
    assert two["min_clearance_m"] > one["min_clearance_m"]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["fig11-corner-a", "fig11-corner-b"])
def test_that_the_corner_is_avoided_along_d_star(name: str) -> None:
    """Fig 11: the pseudo-distance is held near d* while the walls are followed."""
    r = flown(name).report
    assert r["min_clearance_m"] > 0.8 * r["d_star_m"]
    assert abs(r["final_true_pseudo_d_m"] - r["d_star_m"]) < 0.1 * r["d_star_m"]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["exp-corner-climb", "exp-corner-climb-tall"])
def test_that_the_obstacle_is_climbed_with_clearance(name: str) -> None:
    """§7.2.3: over the obstacle, never closer than 0.3 d* to it."""
    r = flown(name).report
    log = flown(name).log
    assert r["min_clearance_m"] > 0.3 * r["d_star_m"]
    assert (
        max(-p[2] for p in log.p_ned_m)
        > load_scenario(next(p for p in SCENARIOS if p.stem == name)).world["shapes"][0]["front_height_m"]
    )
    assert log.p_ned_m[-1][0] > 10.0  # past the obstacle, flying on over its top


@pytest.mark.slow
def test_that_the_noisy_varying_speed_flight_stays_clear() -> None:
    """Fig 9: v* between 0.4 and 0.6 m/s, ω*/b_max = 2: it follows with no collision."""
    r = flown("fig9-speed-and-noise").report
    assert r["min_clearance_m"] > 0.5 * r["d_star_m"]


@pytest.mark.slow
def test_that_the_law_survives_the_dive_that_the_linear_baseline_does_not() -> None:
    """Prop 1: from a 3 m/s dive the law keeps clear; the same small-signal gains, linear, do not."""
    law = flown("dive-flat-floor").report
    scenario = load_scenario(next(p for p in SCENARIOS if p.stem == "dive-flat-floor"))
    baseline = fly(scenario, baseline_controller, controller_name="baseline").report
    assert not law["collided"] and law["min_clearance_m"] > 0.3
    assert abs(law["final_d_m"] - law["d_star_m"]) < 0.01 * law["d_star_m"]
    assert baseline["collided"]


@pytest.mark.slow
@pytest.mark.parametrize(("name", "side"), [("corridor-left", -1.0), ("corridor-right", 1.0)])
def test_that_the_corridor_settles_on_remark_3s_solution(name: str, side: float) -> None:
    """d1 d2/|d1 − d2| = d* = 3 m in a 4 m corridor: 1.394 m from the nearer wall, that side."""
    result = flown(name)
    d1 = (10.0 - math.sqrt(52.0)) / 2.0  # d1 (4 − d1) = 3 (4 − 2 d1)
    y_expected = side * (2.0 - d1)
    assert result.log.p_ned_m[-1][1] == pytest.approx(y_expected, abs=0.02)
    assert result.report["final_true_pseudo_d_m"] == pytest.approx(3.0, rel=0.01)
