"""The emulated autopilots answer their hover throttle parameter as the real ones keep it in flight.

ArduCopter learns ``MOT_THST_HOVER`` (``MOT_HOVER_LEARN``: its real SITL's 0.39 default reads
0.366-0.369 after a minute in the air, where 0.365 holds it), PX4's ``MPC_THR_HOVER`` is the
tuned value its own estimator starts from: both answer the scenario's true hover throttle unless
the scenario says what the autopilot believes or sets the parameter.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from companion.io.mavlink import ArduCopterMode
from sitl.lockstep import emulated_autopilot
from sitl.scenario import scenario_from_dict
from tests.sitl.mavlink_clients import Client, step

SCENARIO = Path(__file__).parents[2] / "configs" / "scenarios" / "exp-flat-floor.yaml"


def _answer(autopilot: dict[str, Any], name: str) -> list[Any]:
    scenario = scenario_from_dict(yaml.safe_load(SCENARIO.read_text()) | {"autopilot": autopilot})
    params = dict(scenario.autopilot.params)  # as the lockstep and serve hand them in
    ap = emulated_autopilot(scenario, -30.0, np.random.default_rng(0), params, ArduCopterMode.GUIDED_NOGPS)
    client = Client()
    ap.receive(client.frame(client.enc.param_request_read_encode(1, 1, name.encode(), -1)), 0.0)
    return [m for m in step(ap, client, 0.0) if m.get_type() == "PARAM_VALUE"]


@pytest.mark.parametrize(
    ("autopilot", "name", "value"),
    [
        ({"flavour": "ardupilot"}, "MOT_THST_HOVER", 0.365),
        ({"flavour": "ardupilot", "true_hover_throttle": 0.3}, "MOT_THST_HOVER", 0.3),
        ({"flavour": "ardupilot", "believed_hover_throttle": 0.45}, "MOT_THST_HOVER", 0.45),
        ({"flavour": "px4"}, "MPC_THR_HOVER", 0.5),
        ({"flavour": "px4", "true_hover_throttle": 0.42}, "MPC_THR_HOVER", 0.42),
        ({"flavour": "px4", "params": {"MPC_THR_HOVER": 0.6}}, "MPC_THR_HOVER", 0.6),
    ],
)
def test_that_param_request_read_of_the_hover_throttle_is_answered_with_the_true_one(
    autopilot: dict[str, Any], name: str, value: float
) -> None:
    (answer,) = _answer(autopilot, name)
    assert answer.param_id == name and answer.param_type == 9  # MAV_PARAM_TYPE_REAL32
    assert answer.param_value == pytest.approx(value, abs=1e-6)  # float32 on the wire
