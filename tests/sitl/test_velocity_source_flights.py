"""Rendered lockstep flights in steady wind on the autopilot's velocity (issue 16, item 1, its figure).

The drag reads the air velocity: in 1 m/s of wind from behind the paper's flat-floor flight settles
at 6.50 m for d* = 1.5 m (the issue's table). With ``velocity.source: autopilot`` and a GPS-aided
autopilot (``autopilot.velocity_aided``: its velocity is the truth plus 0.05 m/s of noise) the
estimator flies on the ground velocity and the distance is the set one, whatever the wind; ``auto``
falls back to the drag while the aiding is lost (the ``aiding_loss`` fault) and says so each time.
The whole grid (1–3 m/s from ahead, behind, 90°, with gusts) is in the report of the branch that
added this; here two flights, 3 m/s from behind (the drag's worst case) and ``auto`` through a loss.
"""

from __future__ import annotations

from typing import Any

import pytest

from companion.control.setpoint import ThrustModel
from sitl.lockstep import FlightResult, fly
from sitl.perception import PRE_ROLL_S, PipelineController
from sitl.scenario import Scenario, load_scenario, scenario_from_dict
from sitl.shipped import scenario_path
from sitl.world import World

pytestmark = pytest.mark.slow

LOSS_START_S, LOSS_S = 8.0, 3.0


def windy(wind_ned_m_s: tuple[float, float, float], source: str, duration_s: float, **extra: Any) -> Scenario:
    """The flat floor in a steady wind, its autopilot GPS-aided, the companion told ``source``."""
    data = load_scenario(scenario_path("exp-flat-floor")).model_dump(mode="json")
    data |= {
        "duration_s": duration_s,
        "settle_after_s": duration_s - 10.0,
        "wind": {"mean_ned_m_s": wind_ned_m_s},
    }
    data["autopilot"] |= {"velocity_aided": True}
    data["companion"] = {"velocity": {"source": source}}
    return scenario_from_dict(data | extra)


def flown(scenario: Scenario) -> tuple[FlightResult, PipelineController]:
    """The scenario flown by the product's pipeline on rendered frames (as ``fly_rendered``), and its core."""
    cores: list[PipelineController] = []

    def controller(s: Scenario, world: World, thrust_model: ThrustModel) -> PipelineController:
        cores.append(PipelineController(s, world, thrust_model))
        return cores[-1]

    result = fly(
        scenario,
        controller,
        measurement="rendered",
        controller_name="pipeline",
        render=True,
        sensors=True,
        pre_roll_s=PRE_ROLL_S,
    )
    return result, cores[0]


@pytest.fixture(scope="module")
def tail_wind() -> tuple[FlightResult, PipelineController]:
    return flown(windy((3.0, 0.0, 0.0), "autopilot", 30.0))


@pytest.fixture(scope="module")
def through_a_loss() -> tuple[FlightResult, PipelineController]:
    loss = {"kind": "aiding_loss", "start_s": LOSS_START_S, "duration_s": LOSS_S}
    return flown(windy((-1.0, 0.0, 0.0), "auto", 30.0, faults=[loss]))


def test_that_in_3_m_s_of_tail_wind_the_autopilots_velocity_holds_the_set_distance(
    tail_wind: tuple[FlightResult, PipelineController],
) -> None:
    result, core = tail_wind
    r = result.report
    assert not r["collided"]
    assert r["final_d_m"] == pytest.approx(r["d_star_m"], rel=0.10)  # the drag alone: > 6.5 m at 1 m/s
    tel = core.last_telemetry
    assert tel is not None and tel.velocity_source.value == "autopilot"
    assert tel.velocity_std_m_s < 0.05  # trusted as the aided estimate, not the drag's ~0.1 m/s
    assert core.events == [
        {
            "t_s": pytest.approx(-PRE_ROLL_S, abs=0.05),
            "event": "velocity_source",
            "detail": core.events[0]["detail"],
        }
    ]


def test_that_auto_falls_back_to_the_drag_while_the_aiding_is_lost_and_says_so(
    through_a_loss: tuple[FlightResult, PipelineController],
) -> None:
    result, core = through_a_loss
    r = result.report
    assert not r["collided"]
    assert r["final_d_m"] == pytest.approx(r["d_star_m"], rel=0.10)  # back on the autopilot's after the loss
    switches = [(e["t_s"], e["detail"]) for e in core.events if e["event"] == "velocity_source"]
    assert len(switches) == 3  # drag → autopilot at the start, → drag at the loss, → autopilot after it
    (t0, first), (t1, lost), (t2, back) = switches
    assert t0 < 0.0 and first.startswith("velocity from autopilot (was drag)")
    assert LOSS_START_S <= t1 <= LOSS_START_S + 0.1  # at the first sample flagged not aided
    assert lost.startswith("velocity from drag (was autopilot)") and "not aided" in lost
    assert LOSS_START_S + LOSS_S <= t2 <= LOSS_START_S + LOSS_S + 0.1
    assert back.startswith("velocity from autopilot (was drag)")
