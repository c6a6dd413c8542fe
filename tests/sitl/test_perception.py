"""The rendered flights' controller: the product's core, built from what the companion is told."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import yaml

from sitl.lockstep import (
    ControllerOutput,
    Observation,
    companion_thrust_model,
    flight_controller_params,
    fly,
)
from sitl.perception import PipelineController
from sitl.scenario import Scenario, scenario_from_dict
from sitl.world import World

FLAT = Path(__file__).resolve().parents[2] / "configs" / "scenarios" / "exp-flat-floor.yaml"
LATENCY_S = 0.05


def flat(**companion: object) -> Scenario:
    d = yaml.safe_load(FLAT.read_text()) | {"duration_s": 1.0}
    return scenario_from_dict(d | ({"companion": companion} if companion else {}))


def observations(scenario: Scenario) -> list[Observation]:
    """What the pipeline was given, update by update, in a short rendered flight of ``scenario``."""
    seen: list[Observation] = []

    class Recording(PipelineController):
        def update(self, obs: Observation) -> ControllerOutput:
            seen.append(obs)
            return super().update(obs)

    fly(scenario, Recording, measurement="rendered", render=True, sensors=True, pre_roll_s=0.5)
    return seen


def flow_instants(scenario: Scenario, seen: list[Observation]) -> list[float]:
    """The instant of every flow the core measures from ``seen``, when told ``scenario``."""
    world = World.from_dict(scenario.world)
    controller = PipelineController(
        scenario, world, companion_thrust_model(scenario, flight_controller_params(scenario))
    )
    return [a.t_s for obs in seen for a in controller.step(obs).telemetry.apertures]


@pytest.mark.slow
def test_that_the_camera_latency_the_companion_is_told_reaches_the_core() -> None:
    truth = flat()
    seen = observations(truth)
    told_truth = flow_instants(truth, seen)
    assert told_truth == flow_instants(truth, seen)  # the core is deterministic: same inputs, same flows
    told_late = flow_instants(flat(cameras=[{"latency_s": LATENCY_S}, {}]), seen)
    pairs = [(a, b) for a, b in zip(told_truth, told_late, strict=True) if math.isfinite(a)]
    assert len(pairs) > 10
    # the same frames, taken as exposed LATENCY_S before their stamps: every flow that much earlier
    assert all(b == pytest.approx(a - LATENCY_S, abs=1e-9) for a, b in pairs)
