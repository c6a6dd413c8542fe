"""The lockstep's uplink: the codec's frames, and what the emulated autopilot does with them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.control.setpoint import AttitudeSetpoint
from companion.geometry import euler_to_quat
from companion.io.mavlink import ArduCopterMode, Px4Mode
from sitl.lockstep import CompanionUplink, engage_autopilot, hold_custom_mode, hold_mode, lockstep_autopilot
from sitl.scenario import AutopilotFlavour, Scenario, scenario_from_dict

FLAT = Path(__file__).resolve().parents[2] / "configs" / "scenarios" / "exp-flat-floor.yaml"
HOVER = AttitudeSetpoint(euler_to_quat(0.0, 0.0, 0.0), 0.5, False, False)


def scenario(flavour: AutopilotFlavour) -> Scenario:
    d = yaml.safe_load(FLAT.read_text())
    d["autopilot"] = {"flavour": flavour.value}
    return scenario_from_dict(d)


@pytest.mark.parametrize(
    ("flavour", "flying", "held", "held_custom_mode"),
    [
        (AutopilotFlavour.PX4, Px4Mode.OFFBOARD, Px4Mode.ALTCTL, 2 << 16),
        (AutopilotFlavour.ARDUPILOT, ArduCopterMode.GUIDED_NOGPS, ArduCopterMode.ALT_HOLD, 2),
    ],
)
def test_that_the_uplink_engages_and_releases_the_emulated_autopilot(
    flavour: AutopilotFlavour, flying: object, held: object, held_custom_mode: int
) -> None:
    ap = lockstep_autopilot(scenario(flavour), np.random.default_rng(0))
    uplink = CompanionUplink(flavour)
    engage_autopilot(ap, uplink, HOVER)
    assert ap.mode is flying
    ap.receive(uplink.setpoint(HOVER, 0.04), 0.04)
    ap.receive(uplink.release(), 0.08)
    assert ap.mode is held is hold_mode(flavour)
    assert hold_custom_mode(flavour) == held_custom_mode


@pytest.mark.parametrize("flavour", list(AutopilotFlavour), ids=lambda f: f.value)
def test_that_the_uplink_stamps_setpoints_with_the_simulated_clock(flavour: AutopilotFlavour) -> None:
    uplink = CompanionUplink(flavour)
    stamps = []
    for t in (-1.2, 0.0, 1.2346):
        (msg,) = mav2.MAVLink(None).parse_buffer(uplink.setpoint(HOVER, t)) or []
        stamps.append(msg.time_boot_ms)
    assert stamps == [0, 0, 1235]


@pytest.mark.parametrize("flavour", list(AutopilotFlavour), ids=lambda f: f.value)
def test_that_the_uplink_lands_on_the_flavours_land_mode(flavour: AutopilotFlavour) -> None:
    expected = Px4Mode.AUTO_LAND if flavour is AutopilotFlavour.PX4 else ArduCopterMode.LAND
    assert hold_mode(flavour, "land") is expected
