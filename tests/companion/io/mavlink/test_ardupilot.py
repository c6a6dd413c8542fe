"""ArduCopter's codec: its mode numbers against pymavlink's ``mode_mapping_acm``, and what it sends."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.control.setpoint import AttitudeSetpoint
from companion.io.autopilot import AutopilotError, HoldMode
from companion.io.mavlink import ArduCopterMode, ArduPilotCodec


@pytest.mark.parametrize("mode", list(ArduCopterMode), ids=lambda m: m.name)
def test_that_each_arducopter_mode_has_pymavlinks_number_and_name(mode: ArduCopterMode) -> None:
    assert mavutil.mode_mapping_acm[int(mode)] == mode.name
    assert ArduPilotCodec.mode_name(int(mode)) == mode.name


def test_that_a_mode_number_arducopter_lacks_is_named_by_its_number() -> None:
    assert 12 not in mavutil.mode_mapping_acm
    assert ArduPilotCodec.mode_name(12) == "MODE_12"


def test_that_guided_and_guided_nogps_are_the_arducopter_control_modes() -> None:
    obeying = {m for m in ArduCopterMode if ArduPilotCodec.in_control_mode(int(m))}
    assert obeying == {ArduCopterMode.GUIDED, ArduCopterMode.GUIDED_NOGPS}
    assert ArduPilotCodec.control_mode is ArduCopterMode.GUIDED_NOGPS


@pytest.mark.parametrize(
    ("hold", "mode"),
    [(HoldMode.ALTITUDE_HOLD, ArduCopterMode.ALT_HOLD), (HoldMode.LAND, ArduCopterMode.LAND)],
)
def test_that_arducopter_set_mode_is_do_set_mode_with_the_mode_number(
    hold: HoldMode, mode: ArduCopterMode
) -> None:
    codec = ArduPilotCodec(1, 1)
    assert codec.hold_mode(hold) is mode
    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=191)
    command = codec.set_mode(mode, confirmation=2)
    parsed = mav2.MAVLink(None).parse_char(bytes(command.encode(mav).pack(mav)))
    assert (parsed.command, parsed.confirmation) == (mav2.MAV_CMD_DO_SET_MODE, 2)
    assert (parsed.param1, parsed.param2, parsed.param3) == (1.0, float(mode), 0.0)
    assert codec.set_custom_mode(codec.hold_custom_mode(hold)) == codec.set_mode(mode)


def test_that_an_arducopter_setpoint_is_normalized_within_its_tolerance() -> None:
    message = ArduPilotCodec(1, 1).setpoint(
        AttitudeSetpoint(np.array([1.005, 0.0, 0.0, 0.0]), 0.5, False, False), 0.0
    )
    assert message.q == (1.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize(
    ("q", "thrust", "what"),
    [
        ([1.1, 0.0, 0.0, 0.0], 0.5, "unit quaternion"),
        ([math.nan, 0.0, 0.0, 0.0], 0.5, "unit quaternion"),
        ([1.0, 0.0, 0.0, 0.0], math.nan, "thrust"),
        ([1.0, 0.0, 0.0, 0.0], 1.2, "thrust"),
        ([1.0, 0.0, 0.0, 0.0], -0.01, "thrust"),
    ],
)
def test_that_arducopter_refuses_a_setpoint_it_would_drop(q: list[float], thrust: float, what: str) -> None:
    with pytest.raises(AutopilotError, match=what):
        ArduPilotCodec(1, 1).setpoint(AttitudeSetpoint(np.array(q), thrust, False, False), 0.0)
