"""The lockstep shell feeds the scenario's IMU the motors' thrust: vibration in flight, none at rest."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from companion.geometry import GRAVITY_M_S2
from companion.measurements import ImuSample
from sitl.lockstep import OracleController, fly
from sitl.scenario import imu_params, scenario_from_dict
from sitl.sensors import ImuPreset
from tests.sitl.test_scenario_imu import flat_floor


class Recording(OracleController):
    """The oracle law, keeping every IMU sample it was handed."""

    samples: ClassVar[list[ImuSample]] = []

    def update(self, obs: Any) -> Any:
        Recording.samples.extend(obs.imu)
        return super().update(obs)


def test_that_the_imu_vibrates_in_flight_and_not_in_the_pre_roll_at_rest() -> None:
    scenario = scenario_from_dict(flat_floor(imu={"preset": ImuPreset.PX4_SIH.value}) | {"duration_s": 4.0})
    Recording.samples = []
    fly(scenario, Recording, sensors=True, pre_roll_s=4.0)
    params = imu_params(scenario)
    t = np.array([s.t_s for s in Recording.samples])
    accel = np.array([s.accel_frd_m_s2 for s in Recording.samples])
    rest, flight = accel[t < -0.5], accel[t > 0.5]
    _, rest_std = params.std_per_sample(0.0)
    _, hover_std = params.std_per_sample(1.0)

    # about 700 samples each: a std to 3-4 % (one standard error); first differences / √2 are blind to
    # the climb's slow accelerations (its thrust stays near one weight)
    def spread(x: np.ndarray) -> np.ndarray:
        return np.diff(x, axis=0).std(axis=0) / np.sqrt(2.0)

    assert np.all(np.abs(spread(rest) / rest_std - 1.0) < 0.15)
    assert np.all(np.abs(spread(flight) / hover_std - 1.0) < 0.15)
    assert abs(rest[:, 2].mean() + GRAVITY_M_S2 - params.accel_offset_frd_m_s2[2]) < 0.02
