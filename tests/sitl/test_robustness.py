"""The robustness table's builder: each cell states truth and belief apart; one cell really flown.

The whole grid (72 rendered flights of 60-90 s) runs with ``make scenarios`` or
``companion-sitl robustness``; its table is in the README.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from companion.control.terrain import lemma1_chi, lemma1_holds
from sitl.cli import main
from sitl.robustness import (
    BY_LABEL,
    CONDITIONS,
    ROWS,
    Cell,
    cell_scenario,
    cells,
    fly_cell,
    guaranteed_slope_rad,
    summary,
    table,
    target_d_m,
)
from sitl.scenario import (
    Scenario,
    companion_config,
    flight_controller_params,
    load_scenario,
    vehicle_params,
)
from sitl.shipped import scenario_path

FLAT = "exp-flat-floor"


def built(label: str, scenario: str = FLAT) -> tuple[Scenario, Scenario]:
    """The shipped scenario and its cell under the condition ``label``."""
    base = load_scenario(scenario_path(scenario))
    return base, cell_scenario(Cell(scenario, BY_LABEL[label]), base)


def test_that_the_table_has_the_issues_rows_and_columns() -> None:
    assert ROWS == ("exp-flat-floor", "exp-ramp-25", "steps-camera-down", "exp-corner-climb")
    assert list(BY_LABEL) == [
        "calm",
        *(f"wind {s} m/s from {side}" for s in (1, 2, 3) for side in ("ahead", "behind", "90°")),
        "gusts σ 0.5 m/s",
        "hover throttle +20 %",
        "hover throttle -20 %",
        "drag +40 %",
        "drag -40 %",
        "battery sag 15 %",
        "latency +60 ms",
        "slope bound +10°",
    ]
    assert len(cells()) == 4 * len(CONDITIONS)
    with pytest.raises(KeyError, match="unknown condition 'fog'"):
        cells(conditions=["fog"])


def test_that_calm_is_the_shipped_scenario() -> None:
    base, s = built("calm")
    assert s.model_dump(exclude={"name"}) == base.model_dump(exclude={"name"})


@pytest.mark.parametrize(
    ("side", "mean"),
    [("ahead", (-2.0, 0.0, 0.0)), ("behind", (2.0, 0.0, 0.0)), ("90°", (0.0, -2.0, 0.0))],
)
def test_that_a_steady_wind_blows_from_its_side_and_changes_no_belief(
    side: str, mean: tuple[float, float, float]
) -> None:
    base, s = built(f"wind 2 m/s from {side}")
    assert s.wind.mean_ned_m_s == pytest.approx(mean, abs=1e-9)
    assert s.wind.gust_std_m_s == 0.0
    assert companion_config(s) == companion_config(base)


def test_that_a_wind_from_ahead_turns_with_the_heading() -> None:
    base = load_scenario(scenario_path(FLAT))
    east = base.model_copy(update={"initial": base.initial.model_copy(update={"yaw_deg": 90.0})})
    data = BY_LABEL["wind 1 m/s from ahead"].apply(east.model_dump(mode="json"))
    assert data["wind"]["mean_ned_m_s"] == pytest.approx([0.0, -1.0, 0.0], abs=1e-9)


def test_that_gusts_have_their_sigma_and_no_mean() -> None:
    _base, s = built("gusts σ 0.5 m/s")
    assert s.wind.gust_std_m_s == 0.5 and s.wind.mean_ned_m_s == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("error", [0.2, -0.2])
def test_that_a_hover_error_is_in_the_belief_only(error: float) -> None:
    base, s = built(f"hover throttle {100 * error:+g} %")
    truth = flight_controller_params(base).thrust_curve.true_hover_throttle
    assert flight_controller_params(s).thrust_curve.true_hover_throttle == truth
    assert companion_config(s).vehicle.hover_throttle == pytest.approx(truth * (1.0 + error))
    assert companion_config(base).vehicle.hover_throttle == pytest.approx(truth)


@pytest.mark.parametrize("error", [0.4, -0.4])
def test_that_a_drag_error_is_in_the_belief_of_estimator_and_law(error: float) -> None:
    base, s = built(f"drag {100 * error:+g} %")
    truth = vehicle_params(base).rotor_drag_1_s
    assert vehicle_params(s).rotor_drag_1_s == truth == 0.39  # the paper preset's in-plane drag
    told = companion_config(s)
    assert told.vehicle.rotor_drag_1_s == pytest.approx(truth * (1.0 + error))
    assert told.law.drag_feedforward_1_s(told.vehicle) == pytest.approx(truth * (1.0 + error))


def test_that_unmodelled_latency_stamps_frames_late_and_the_companion_believes_them_on_time() -> None:
    base, s = built("latency +60 ms")
    assert [c.latency_s for c in s.camera_specs] == pytest.approx(
        [c.latency_s + 0.06 for c in base.camera_specs]
    )
    (jump,) = s.faults
    assert (jump.kind, jump.sensor.value, jump.jump_s, jump.start_s, jump.duration_s) == (
        "timestamp_jump",
        "camera",
        0.06,
        0.0,
        None,
    )
    assert [c.latency_s for c in companion_config(s).cameras] == [0.0, 0.0]


@pytest.mark.parametrize("row", ROWS)
def test_that_the_slope_is_ten_degrees_past_lemma_1s_bound_for_the_rows_gains(row: str) -> None:
    base, s = built("slope bound +10°", row)
    c = base.controller
    theta0 = math.radians(c.apertures[0].theta0_deg)
    bound = guaranteed_slope_rad(base)
    assert lemma1_holds(bound - 1e-3, theta0, c.k_p, c.k_d)
    assert not lemma1_holds(bound + 1e-3, theta0, c.k_p, c.k_d)
    (shape,) = s.world["shapes"]
    assert shape["kind"] == "ramp"
    assert shape["angle_rad"] == pytest.approx(bound + math.radians(10.0))
    assert shape["x0_m"] == pytest.approx(s.initial.p_ned_m[0] + 3.0)
    assert companion_config(s) == companion_config(base)  # the gains are the shipped ones


def test_that_the_ramps_target_is_lemma_1s_chi_d_star() -> None:
    base = load_scenario(scenario_path("exp-ramp-25"))
    slope = math.atan(0.25)
    # eq 23 at the 25 % ramp with kD/kP = 0.32, θ0 = 20°: the paper's table's oracle settles at 1.284 m
    assert target_d_m(base, slope) == pytest.approx(1.5 * lemma1_chi(slope, math.radians(20.0), 22.5, 7.2))
    assert target_d_m(base, slope) == pytest.approx(1.284, abs=0.002)
    assert target_d_m(load_scenario(scenario_path(FLAT)), 0.3) == 1.5  # known normal: d*


def test_that_battery_sag_is_truth_over_the_whole_flight() -> None:
    base, s = built("battery sag 15 %")
    assert s.vehicle.battery_sag_fraction == 0.15  # type: ignore[attr-defined]
    assert s.vehicle.battery_sag_duration_s == base.duration_s  # type: ignore[attr-defined]
    assert companion_config(s) == companion_config(base)


@pytest.fixture(scope="module")
def calm_short() -> dict[str, Any]:
    """The calm flat-floor cell, really flown rendered but shortened (the table flies 60 s)."""
    return fly_cell(Cell(FLAT, BY_LABEL["calm"]), duration_s=12.0)


@pytest.mark.slow  # a 12 s rendered flight with its 5 s rest: ~6 s of CPU
def test_that_a_flown_cell_reports_its_distance_against_the_target(calm_short: dict[str, Any]) -> None:
    r = calm_short
    assert r["collided"] is False and r["duration_s"] == pytest.approx(12.0)
    assert r["target_d_m"] == 1.5 and r["vehicle_radius_m"] == 0.25
    assert r["final_d_rel_err"] == pytest.approx(r["final_d_m"] / 1.5 - 1.0)
    # it engages at 1.0 m below d* and climbs: 12 s in, within 20 % of d*, never nearer than 0.7 m
    assert abs(r["final_d_rel_err"]) < 0.2
    # at about v* = 0.3 m/s north for 12 s, about d above the floor
    assert 2.0 < r["final_p_ned_m"][0] < 5.0 and -r["final_p_ned_m"][2] == pytest.approx(
        r["final_d_m"], abs=0.05
    )
    assert r["final_v_ned_m_s"][0] == pytest.approx(0.3, abs=0.1)
    assert r["min_clearance_m"] > 0.7
    text = table([r])
    assert f"| exp-flat-floor | 1.500 | {r['final_d_m']:.3f} (" in text
    assert summary([r]).startswith("1 cells flown, 0 collided")


def test_that_the_command_says_what_it_knows(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["robustness", "--help"])
    assert "--jobs" in capsys.readouterr().out
    assert main(["robustness", "--conditions", "fog", "--quiet"]) == 2
    assert "unknown condition 'fog'" in capsys.readouterr().err
    assert main(["robustness", "--scenarios", "nowhere", "--quiet"]) == 2
    assert "no shipped scenario 'nowhere'" in capsys.readouterr().err


@pytest.mark.slow  # two 12 s rendered flights with their rest: ~12 s of CPU
def test_that_the_command_writes_its_table_and_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, report = tmp_path / "r.md", tmp_path / "r.json"
    argv = ["robustness", "--scenarios", FLAT, "--conditions", "calm", "battery sag 15 %", "--duration", "12"]
    assert main([*argv, "--jobs", "1", "--out", str(out), "--report", str(report)]) == 0
    err = capsys.readouterr().err
    assert "[1/2 " in err and "[2/2 " in err  # a progress line per cell
    assert f"{FLAT} / battery sag 15 %: final d" in err
    text = out.read_text()
    assert text.startswith("| scenario | target d (m) | calm | battery sag 15 % |")
    assert "2 cells flown, 0 collided" in text
    rows = json.loads(report.read_text())
    assert [r["condition"] for r in rows] == ["calm", "battery sag 15 %"]
    assert [r["duration_s"] for r in rows] == pytest.approx([12.0, 12.0])  # the flown time, summed in steps
    with pytest.raises(SystemExit):
        main(["robustness", "--duration", "-1", "--quiet"])
    assert "seconds must be positive" in capsys.readouterr().err


def test_that_a_cell_without_a_surface_under_its_aperture_says_so() -> None:
    lost = {
        "scenario": FLAT,
        "condition": "wind 2 m/s from ahead",
        "target_d_m": 1.5,
        "slope_deg": None,
        "final_d_m": None,
        "final_d_rel_err": None,
        "min_clearance_m": 0.851,
        "vehicle_radius_m": 0.25,
        "collided": False,
    }
    assert "| exp-flat-floor | 1.500 | no surface under the aperture / 0.851 |" in table([lost])
    assert summary([lost]) == (
        "1 cells flown, 0 collided, 0 within 10 % of the target d, smallest air gap 0.601 m"
    )
