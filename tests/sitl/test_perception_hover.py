"""A rendered flight told a hover throttle 20 % below the truth: the core learns it and holds d*.

Without the estimate a throttle error is a flow error ``Δu/kP`` (issue 16: 15 % low settles at
≈ 0.5 d*). The flight here is exp-flat-floor cut to 12 s, the companion told 0.8 × the true hover
throttle (0.365): 10 s after engagement d is within 5 % of d*, and the estimate the telemetry
carries has moved to the truth no faster than its rate bound, having learnt nothing at rest.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from companion.control.setpoint import ThrustModel
from sitl.lockstep import FlightResult, Observation, fly
from sitl.perception import PRE_ROLL_S, PipelineController
from sitl.scenario import Scenario, scenario_from_dict
from sitl.world import World

FLAT = Path(__file__).resolve().parents[2] / "configs" / "scenarios" / "exp-flat-floor.yaml"
TRUE_HOVER = 0.365  # the emulated ArduCopter's
RATE_HZ = 25.0


class Recording(PipelineController):
    """The product's core, its hover telemetry kept at each update."""

    trace: list[tuple[float, bool, float, float, bool]]

    def __init__(self, scenario: Scenario, world: World, thrust_model: ThrustModel) -> None:
        super().__init__(scenario, world, thrust_model)
        self.trace = []
        FLOWN.append(self)

    def step(self, obs: Observation, setpoint_flown: bool | None = None) -> Any:
        out = super().step(obs, setpoint_flown)
        tel = out.telemetry
        self.trace.append(
            (obs.t_s, obs.at_rest, tel.hover_throttle, tel.hover_throttle_std, tel.hover_learning)
        )
        return out


FLOWN: list[Recording] = []


@pytest.fixture(scope="module")
def told_low() -> tuple[FlightResult, Recording]:
    d = yaml.safe_load(FLAT.read_text()) | {"duration_s": 12.0}
    d["controller"] = d["controller"] | {"hover_throttle": 0.8 * TRUE_HOVER}
    result = fly(
        scenario_from_dict(d),
        Recording,
        measurement="rendered",
        render=True,
        sensors=True,
        pre_roll_s=PRE_ROLL_S,
    )
    return result, FLOWN[-1]


@pytest.mark.slow
def test_that_a_hover_throttle_told_20_percent_low_still_holds_d_star_10_s_in(
    told_low: tuple[FlightResult, Recording],
) -> None:
    result, _ = told_low
    t, d = np.array(result.log.t_s), np.array(result.log.d_m)
    assert not result.report["collided"]
    d_10 = d[int(np.searchsorted(t, 10.0))]
    assert d_10 == pytest.approx(1.5, rel=0.05)


@pytest.mark.slow
def test_that_the_telemetry_s_hover_estimate_reaches_the_truth_at_its_bounded_rate(
    told_low: tuple[FlightResult, Recording],
) -> None:
    _, core = told_low
    rest = [row for row in core.trace if row[1]]
    flight = [row for row in core.trace if not row[1]]
    # at rest nothing is learnt: the seed, the configured value
    assert rest and all(
        h == pytest.approx(0.8 * TRUE_HOVER) and not learning for _, _, h, _, learning in rest
    )
    assert sum(row[4] for row in flight) > 0.9 * len(flight)  # the core's setpoints flown: it learns
    h = np.array([row[2] for row in flight])
    assert np.max(np.abs(np.diff(h))) <= 0.03 / RATE_HZ + 1e-9
    assert h[-1] == pytest.approx(TRUE_HOVER, rel=0.015)
    assert flight[-1][3] < 0.005  # its sigma, throttle
