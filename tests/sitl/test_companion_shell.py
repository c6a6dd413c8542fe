"""The lockstep shell: the daemon's supervisor flown through the emulated autopilot, two fault rows.

A guard hand-back asks for the altitude hold mode until a HEARTBEAT shows it and then sends
nothing; a link loss stops the setpoints and, ``at_start`` having ended the run as the daemon
exits, no mode is asked for when the link returns (the autopilot keeps its own failsafe).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from sitl.companion_shell import fly_guarded
from sitl.fault_matrix import RowSpec, row_scenario
from sitl.lockstep import FlightResult
from sitl.scenario import AutopilotFlavour


def flown(fault: str) -> FlightResult:
    return fly_guarded(row_scenario(RowSpec(fault, "exp-flat-floor", AutopilotFlavour.ARDUPILOT)))


def events(report: dict[str, Any], kind: str) -> list[dict[str, Any]]:
    return [e for e in report["events"] if e.get("event") == kind]


def sent_after(result: FlightResult, t_s: float) -> int:
    t = result.log.columns("t_s")
    thrust = result.log.columns("thrust_norm")
    return int(np.count_nonzero(np.isfinite(thrust[t > t_s + 1e-9])))


@pytest.mark.slow
def test_that_a_guard_hand_back_asks_for_the_hold_until_a_heartbeat_shows_it_then_sends_nothing() -> None:
    result = flown("camera dropout permanent")
    report = result.report
    ended = report["companion"]["ended"]
    assert ended is not None and ended["why"] == "guard" and "stale_camera" in ended["detail"]
    (released,) = events(report, "released")
    assert released["t_s"] > ended["t_s"] and "altitude_hold" in released["detail"]
    assert released["t_s"] - ended["t_s"] <= 1.0 + 1e-6  # the next HEARTBEAT (1 Hz) shows ALT_HOLD
    assert report["autopilot_mode"] == "ALT_HOLD"
    assert sent_after(result, ended["t_s"]) == 0
    assert report["companion"]["timeline"][-1][1] == "stopped"


@pytest.mark.slow
def test_that_a_link_loss_stops_the_setpoints_and_asks_for_no_mode_when_it_returns() -> None:
    result = flown("link loss 3 s")
    report = result.report
    ended = report["companion"]["ended"]
    assert ended is not None and ended["why"] == "link_loss"
    assert len(events(report, "link_lost")) == 1
    assert events(report, "released") == [] and events(report, "link_back") == []
    assert sent_after(result, ended["t_s"]) == 0
    assert report["autopilot_mode"] == "GUIDED_NOGPS"  # ArduCopter's GUID_TIMEOUT level hold
    assert math.isfinite(report["min_clearance_m"]) and not report["collided"]
