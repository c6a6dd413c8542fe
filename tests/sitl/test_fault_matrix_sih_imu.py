"""The fault matrix's rows with the IMU stream of PX4's SIH (issue 19's figure: no collision)."""

from __future__ import annotations

import pytest

from sitl.fault_matrix import SCENARIOS, RowSpec, fly_row, row_scenario
from sitl.scenario import AutopilotFlavour, imu_params
from sitl.sensors import ImuPreset, imu_preset


def test_that_a_row_flown_with_an_imu_preset_carries_it_and_nothing_else_changes() -> None:
    plain = row_scenario(RowSpec("none", "exp-flat-floor", AutopilotFlavour.PX4))
    sih = row_scenario(RowSpec("none", "exp-flat-floor", AutopilotFlavour.PX4, ImuPreset.PX4_SIH))
    assert imu_params(sih) == imu_preset(ImuPreset.PX4_SIH)
    assert sih.model_dump(exclude={"imu"}) == plain.model_dump(exclude={"imu"})


@pytest.mark.slow
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_that_no_row_without_a_fault_collides_with_sih_vibration(scenario: str) -> None:
    """The product's pipeline on rendered frames, its EKF fed SIH's vibrating IMU: no collision."""
    row = fly_row(RowSpec("none", scenario, AutopilotFlavour.PX4, ImuPreset.PX4_SIH))
    assert row["collided"] is False
    assert row["min_clearance_m"] > 0.25  # the vehicle's radius is 0.2-0.25 m
