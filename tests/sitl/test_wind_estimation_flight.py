"""Wind estimation without GPS flown: exp-flat-floor in a steady head wind, rendered, in lockstep.

Without the wind state the law flies on the air velocity: in 1 m/s from ahead it settles at
3.49 m for d* = 1.5 m (issue 16). With ``wind: {estimate: true}`` and the height excitation
(± 10 % of d* over 6 s) the companion flies on the ground velocity. 2 m/s from ahead, 30 s.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.pipeline import PipelineOutput
from sitl.lockstep import Observation, fly
from sitl.perception import PRE_ROLL_S, PipelineController
from sitl.scenario import load_scenario

pytestmark = pytest.mark.slow

SCENARIOS = Path(__file__).resolve().parents[2] / "sitl" / "configs" / "scenarios"
WIND_NED_M_S = (-2.0, 0.0, 0.0)


class RecordingController(PipelineController):
    """The product's pipeline, its wind telemetry and the true height kept at every step."""

    rows: list[tuple[float, ...]]

    def step(self, obs: Observation) -> PipelineOutput:
        out = super().step(obs)
        if not hasattr(self, "rows"):
            self.rows = []
        tel = out.telemetry
        self.rows.append((obs.t_s, -float(obs.truth.p_ned_m[2]), *tel.wind_ned_m_s, *tel.wind_std_ned_m_s))
        return out


@pytest.fixture(scope="module")
def flight() -> tuple[dict[str, Any], np.ndarray]:
    scenario = load_scenario(SCENARIOS / "exp-flat-floor.yaml")
    wind = scenario.wind.model_copy(update={"mean_ned_m_s": WIND_NED_M_S})
    told = {"wind": {"estimate": True, "excitation_amplitude": 0.1, "excitation_period_s": 6.0}}
    scenario = scenario.model_copy(update={"duration_s": 30.0, "wind": wind, "companion": told})
    made: list[RecordingController] = []

    def make(*args: Any) -> RecordingController:
        made.append(RecordingController(*args))
        return made[-1]

    result = fly(
        scenario, make, measurement="rendered", controller_name="pipeline", render=True, sensors=True,
        pre_roll_s=PRE_ROLL_S,
    )  # fmt: skip
    return result.report, np.array(made[0].rows)


def test_that_in_a_2_m_s_head_wind_the_distance_settles_within_20_percent_of_d_star(
    flight: tuple[dict[str, Any], np.ndarray],
) -> None:
    report, rows = flight
    assert not report["collided"]
    late = rows[:, 0] > 20.0
    mean_d = float(rows[late, 1].mean())
    assert abs(mean_d - report["d_star_m"]) <= 0.2 * report["d_star_m"], mean_d


def test_that_the_wind_estimate_and_its_sigma_are_in_the_telemetry_and_right(
    flight: tuple[dict[str, Any], np.ndarray],
) -> None:
    _, rows = flight
    late = rows[:, 0] > 20.0
    wind, sd = rows[late, 2:4], rows[late, 4:6]
    assert np.all(np.abs(wind - np.array(WIND_NED_M_S[:2])) < 0.3), wind[-1]
    assert np.all(sd < 0.3) and np.all(sd > 0.0)
