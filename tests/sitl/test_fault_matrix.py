"""The fault matrix on the flat floor, both flavours, every fault: no collision, each outcome as declared.

The full matrix (three scenarios) runs with ``make fault-matrix``; its table is in the README.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from typing import Any

import pytest

from sitl.fault_matrix import (
    EXPECTED_ALL,
    FAULTS,
    FLAVOURS,
    Outcome,
    RowSpec,
    classify,
    fly_row,
    row_scenario,
    rows,
    table,
)
from sitl.scenario import AutopilotFlavour

FLAT = rows(scenarios=["exp-flat-floor"])


def test_that_every_fault_has_a_declared_outcome_and_a_row_per_flavour() -> None:
    assert set(EXPECTED_ALL) == set(FAULTS)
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
