"""The fault matrix on the flat floor, both flavours, every fault: no collision, each outcome as declared.

The full matrix (three scenarios) runs with ``make fault-matrix``; its table is in the README.
"""

from __future__ import annotations

import math
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import pytest

from sitl.fault_matrix import (
    CONDITIONS,
    EXPECTED_ALL,
    FAULTS,
    FLAVOURS,
    Outcome,
    RowSpec,
    classify,
    fly_row,
    row_scenario,
    rows,
    summary,
    table,
    with_air_gaps,
)
from sitl.scenario import AutopilotFlavour, companion_config, flight_controller_params

FLAT = rows(list(FAULTS), scenarios=["exp-flat-floor"])  # the conditions' rows: make fault-matrix


def test_that_every_fault_has_a_declared_outcome_and_a_row_per_flavour() -> None:
    assert set(EXPECTED_ALL) == set(FAULTS) | set(CONDITIONS)
    assert not set(FAULTS) & set(CONDITIONS)
    kinds = {f.kind for f in FAULTS.values() if f is not None}
    assert len(kinds) == 19  # every kind of sitl.faults is in the matrix
    for fault in FAULTS:
        flavours = {r.flavour for r in FLAT if r.fault == fault}
        assert flavours == set(FLAVOURS) or fault.startswith("spoofed"), fault
    assert {r.flavour for r in FLAT if r.fault.startswith("spoofed")} == {AutopilotFlavour.ARDUPILOT}


def test_that_a_row_scenario_carries_its_fault_and_flavour() -> None:
    s = row_scenario(RowSpec("link loss 3 s", "exp-corner-climb", AutopilotFlavour.PX4))
    assert s.autopilot.flavour is AutopilotFlavour.PX4
    assert [f.kind for f in s.faults] == ["link_loss"]
    assert s.world["shapes"][0]["front_x_m"] == 2.5


def test_that_the_condition_rows_state_truth_and_belief_from_the_start() -> None:
    assert set(CONDITIONS) == {
        "steady wind 3 m/s from ahead",
        "steady wind 3 m/s from behind",
        "steady wind 3 m/s from 90°",
        "battery sag 15 %",
        "drag believed +40 %",
        "drag believed −40 %",
        "hover throttle believed +20 %",
        "hover throttle believed −20 %",
        "slope 10° beyond the gains",
    }
    nominal = row_scenario(RowSpec("none", "exp-ramp-25", AutopilotFlavour.PX4))

    def row(name: str, scenario: str = "exp-ramp-25") -> Any:
        return row_scenario(RowSpec(name, scenario, AutopilotFlavour.PX4))

    behind = row("steady wind 3 m/s from behind")
    assert behind.wind.mean_ned_m_s == pytest.approx((3.0, 0.0, 0.0))
    assert (behind.duration_s, behind.faults, behind.world) == (9.0, [], nominal.world)
    assert row("steady wind 3 m/s from 90°").wind.mean_ned_m_s == pytest.approx((0.0, -3.0, 0.0), abs=1e-9)
    told = companion_config(row("drag believed −40 %"))
    assert told.vehicle.rotor_drag_1_s == pytest.approx(0.6 * 0.39)
    hover = row("hover throttle believed +20 %")
    truth = flight_controller_params(hover).thrust_curve.true_hover_throttle
    assert companion_config(hover).vehicle.hover_throttle == pytest.approx(1.2 * truth)
    assert truth == flight_controller_params(nominal).thrust_curve.true_hover_throttle
    # the corner's gains cover 52.8°: a 62.8° slope from 1 m ahead, in the 9 s the row lasts
    (slope,) = row("slope 10° beyond the gains", "exp-corner-climb").world["shapes"]
    assert (slope["kind"], slope["x0_m"]) == ("ramp", 1.0)
    assert math.degrees(slope["angle_rad"]) == pytest.approx(62.75, abs=0.01)


def _row(fault: str, clearance: float, flavour: str = "px4", collided: bool = False) -> dict[str, Any]:
    return {
        "fault": fault,
        "scenario": "exp-corner-climb",
        "flavour": flavour,
        "expected": "degraded",
        "outcome": "degraded",
        "min_clearance_m": clearance,
        "vehicle_radius_m": 0.2,
        "collided": collided,
        "handed_back_at_s": None,
    }


def test_that_a_row_keeps_its_share_of_the_no_fault_air_gap() -> None:
    rows_ = [
        _row("none", 0.32),
        _row("wind gust 3 m/s", 0.26),  # 0.06 of 0.12 m: exactly half
        _row("slope 10° beyond the gains", 0.2047),  # the 4.7 mm
        _row("link loss 3 s", 0.5, "ardupilot"),  # no no-fault row of its flavour
    ]
    got = with_air_gaps(rows_)
    assert [r["air_gap_m"] for r in got] == pytest.approx([0.12, 0.06, 0.0047, 0.3])
    assert [r["air_gap_kept"] for r in got[:3]] == pytest.approx([1.0, 0.5, 0.0047 / 0.12])
    assert [r["keeps_half_air_gap"] for r in got] == [True, True, False, None]
    assert (
        with_air_gaps([_row("none", 0.32), _row("x", 0.4, collided=True)])[1]["keeps_half_air_gap"] is False
    )
    text = table(rows_)
    assert "| exp-corner-climb | slope 10° beyond the gains | degraded | 0.20 | **4 %** |" in text
    assert "| 0.26 | 50 % |" in text
    assert summary(rows_).endswith(
        "2 of 3 keep half their no-fault air gap "
        "(worst: exp-corner-climb / px4 / slope 10° beyond the gains, 4.7 mm, 4 %)"
    )


def test_that_one_held_update_is_continued_and_two_are_degraded() -> None:
    fly_ok = [(2.0 + 0.04 * k, "fly", None, "ok") for k in range(10)]
    one = [*fly_ok, (2.4, "hold", "no_flow", "no_flow"), (2.44, "fly", None, "ok")]
    two = [*one[:-1], (2.44, "hold", "no_flow", "no_flow")]
    early = [(0.1, "climb", "low_clearance", "ok"), (0.14, "climb", "low_clearance", "ok"), *fly_ok]
    assert classify(one, False, 2.0, 0.04)[0] is Outcome.CONTINUED
    assert classify(two, False, 2.0, 0.04) == (Outcome.DEGRADED, pytest.approx(0.08))
    assert classify(early, False, 2.0, 0.04)[0] is Outcome.CONTINUED  # before the fault
    partial = [*fly_ok, (2.4, "fly", None, "degraded"), (2.44, "fly", None, "degraded")]
    assert classify(partial, False, 2.0, 0.04)[0] is Outcome.DEGRADED
    assert classify(fly_ok, True, 2.0, 0.04)[0] is Outcome.HANDED_BACK


@pytest.fixture(scope="module")
def flat_rows() -> dict[RowSpec, dict[str, Any]]:
    """Every flat-floor row flown, two at a time (the rows are independent, CPU-bound flights)."""
    with ProcessPoolExecutor(max_workers=2) as pool:
        return dict(zip(FLAT, pool.map(fly_row, FLAT), strict=True))


@pytest.mark.slow
@pytest.mark.timeout(600)  # the first row's setup flies all 48, beside another test under make test's xdist
@pytest.mark.parametrize("spec", FLAT, ids=[f"{r.fault}-{r.flavour.value}" for r in FLAT])
def test_that_the_flat_floor_row_is_as_expected_without_collision(
    spec: RowSpec, flat_rows: dict[RowSpec, dict[str, Any]]
) -> None:
    row = flat_rows[spec]
    assert set(row) >= {
        "fault",
        "scenario",
        "flavour",
        "expected",
        "outcome",
        "min_clearance_m",
        "collided",
        "events",
    }
    assert row["collided"] is False, row["events"]
    assert row["outcome"] == row["expected"], (row["guard_s"], row["handed_back_at_s"], row["events"])
    if row["outcome"] == "handed back":
        # the autopilot flies its own hold mode after, and the flight went on
        assert row["duration_s"] == pytest.approx(9.0, abs=0.01)
        assert row["autopilot_mode"] in ("ALTCTL", "ALT_HOLD", "GUIDED_NOGPS", "OFFBOARD")
    assert "|" in table([row])
