"""Engagement from hover does not startle (issue 16, item 4): no guard reaction as the law takes over.

The demo's case (``make demo``: exp-ramp-25 with the vehicle hovering still when the companion
engages, ArduPilot), flown by the product's core and supervisor through the emulated autopilot
for the first seconds after engagement: at rest the pseudo-distance ‖π_β v‖/‖ŵ∥‖ is the ratio of
two noises (0.17–0.3 m was read at 1.5 m), which the low-clearance rule must not read
(``guard.clearance_min_speed_m_s``, ``companion.control.guard.measuring_speed_m_s``).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.io.autopilot import AutopilotFlavour
from sitl.companion_shell import fly_guarded
from sitl.scenario import AutopilotSpec, load_scenario

SCENARIO = Path(__file__).resolve().parents[2] / "configs" / "scenarios" / "exp-ramp-25.yaml"


@pytest.mark.slow
def test_that_an_engagement_from_hover_draws_no_guard_reaction() -> None:
    scenario = load_scenario(SCENARIO).model_copy(
        update={
            "duration_s": 4.0,
            "initial": load_scenario(SCENARIO).initial.model_copy(update={"v_ned_m_s": (0.0, 0.0, 0.0)}),
            "autopilot": AutopilotSpec(flavour=AutopilotFlavour.ARDUPILOT),
        }
    )
    report = fly_guarded(scenario).report
    kinds = [e["event"] for e in report["events"]]
    assert "engaged" in kinds, kinds
    assert report["companion"]["guard_updates"] == 0, report["events"]
    assert not any(k.startswith("guard") for k in kinds), report["events"]
    assert not report["collided"]
