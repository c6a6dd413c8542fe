"""PX4's codec: its mode table against pymavlink's PX4 mode decoding, and what it sends."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.control.setpoint import AttitudeSetpoint
from companion.io.autopilot import AutopilotError, HoldMode
from companion.io.mavlink import Px4Codec, Px4Mode

# our name → pymavlink's (interpret_px4_mode / px4_map); DESCEND and TERMINATION show as LAND, MANUAL
PYMAVLINK_NAMES = {
    Px4Mode.MANUAL: "MANUAL",
    Px4Mode.ALTCTL: "ALTCTL",
    Px4Mode.POSCTL: "POSCTL",
    Px4Mode.AUTO_TAKEOFF: "TAKEOFF",
    Px4Mode.AUTO_LOITER: "LOITER",
    Px4Mode.AUTO_MISSION: "MISSION",
    Px4Mode.AUTO_RTL: "RTL",
    Px4Mode.AUTO_LAND: "LAND",
    Px4Mode.AUTO_RTGS: "RTGS",
    Px4Mode.AUTO_FOLLOW_TARGET: "FOLLOWME",
    Px4Mode.ACRO: "ACRO",
    Px4Mode.OFFBOARD: "OFFBOARD",
    Px4Mode.STABILIZED: "STABILIZED",
    Px4Mode.DESCEND: "LAND",
    Px4Mode.TERMINATION: "MANUAL",
}
# PX4 has these sub modes (px4_custom_mode.h); pymavlink decodes neither to a name
UNNAMED_IN_PYMAVLINK = {Px4Mode.AUTO_READY: mavutil.PX4_CUSTOM_SUB_MODE_AUTO_READY, Px4Mode.AUTO_PRECLAND: 9}


def test_that_every_px4_mode_we_name_is_checked_against_pymavlink() -> None:
    assert set(PYMAVLINK_NAMES) | set(UNNAMED_IN_PYMAVLINK) | {Px4Mode.UNKNOWN} == set(Px4Mode)


@pytest.mark.parametrize("mode", list(PYMAVLINK_NAMES), ids=lambda m: m.name)
def test_that_pymavlink_decodes_each_px4_custom_mode_to_the_same_mode(mode: Px4Mode) -> None:
    name = PYMAVLINK_NAMES[mode]
    assert mavutil.interpret_px4_mode(0, mode.custom_mode) == name
    _, main, sub = mavutil.px4_map[name]
    assert (mode.main_mode, mode.sub_mode) == (main, sub)


@pytest.mark.parametrize("mode", list(UNNAMED_IN_PYMAVLINK), ids=lambda m: m.name)
def test_that_the_px4_sub_modes_pymavlink_cannot_name_are_px4s_numbers(mode: Px4Mode) -> None:
    assert (mode.main_mode, mode.sub_mode) == (mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, UNNAMED_IN_PYMAVLINK[mode])
    assert mavutil.interpret_px4_mode(0, mode.custom_mode) == "UNKNOWN"  # add its name when pymavlink has one


@pytest.mark.parametrize("name", sorted(mavutil.px4_map))
def test_that_each_mode_in_pymavlinks_px4_map_decodes_to_ours(name: str) -> None:
    _, main, sub = mavutil.px4_map[name]
    decoded = Px4Mode.from_custom_mode((main << 16) | (sub << 24))
    shown = {
        m for m, n in PYMAVLINK_NAMES.items() if n == name and m not in (Px4Mode.DESCEND, Px4Mode.TERMINATION)
    }
    assert {decoded} == (shown or {Px4Mode.UNKNOWN})  # RATTITUDE: PX4 removed it, we do not name it


def test_that_a_custom_mode_outside_the_table_decodes_to_unknown_and_has_none() -> None:
    assert Px4Mode.from_custom_mode(4 << 16) is Px4Mode.UNKNOWN  # AUTO without a sub mode
    assert Px4Mode.from_custom_mode(8 << 16) is Px4Mode.UNKNOWN
    with pytest.raises(ValueError, match="UNKNOWN"):
        _ = Px4Mode.UNKNOWN.custom_mode


@pytest.mark.parametrize(
    ("hold", "mode"), [(HoldMode.ALTITUDE_HOLD, Px4Mode.ALTCTL), (HoldMode.LAND, Px4Mode.AUTO_LAND)]
)
def test_that_px4_set_mode_is_do_set_mode_with_the_main_and_sub_mode(hold: HoldMode, mode: Px4Mode) -> None:
    codec = Px4Codec(7)
    assert codec.hold_mode(hold) is mode
    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=191)
    command = codec.set_mode(mode)
    parsed = mav2.MAVLink(None).parse_char(bytes(command.encode(mav).pack(mav)))
    assert (parsed.target_system, parsed.target_component, parsed.command) == (7, 1, mav2.MAV_CMD_DO_SET_MODE)
    assert (parsed.param1, parsed.param2, parsed.param3) == (1.0, mode.main_mode, mode.sub_mode)
    assert codec.set_custom_mode(codec.hold_custom_mode(hold)) == command


def test_that_only_offboard_is_the_px4_control_mode() -> None:
    assert [m for m in Px4Mode if m is not Px4Mode.UNKNOWN and Px4Codec.in_control_mode(m.custom_mode)] == [
        Px4Mode.OFFBOARD
    ]
    assert Px4Codec.mode_name((4 << 16) | (6 << 24)) == "AUTO_LAND"


def test_that_a_px4_setpoint_carries_the_normalized_quaternion() -> None:
    message = Px4Codec(1).setpoint(AttitudeSetpoint(np.array([0.0, 0.0, 0.0, 2.0]), 0.3, False, False), 1.0)
    assert message.q == (0.0, 0.0, 0.0, 1.0) and message.thrust == 0.3 and message.time_boot_ms == 1000


@pytest.mark.parametrize(
    ("q", "thrust", "what"),
    [
        ([math.nan, 0.0, 0.0, 0.0], 0.5, "quaternion"),
        ([0.0, 0.0, 0.0, 0.0], 0.5, "quaternion"),
        ([1.0, 0.0, 0.0, 0.0], 1.5, "thrust"),
        ([1.0, 0.0, 0.0, 0.0], -0.1, "thrust"),
        ([1.0, 0.0, 0.0, 0.0], math.inf, "thrust"),
    ],
)
def test_that_px4_refuses_a_setpoint_it_could_not_use(q: list[float], thrust: float, what: str) -> None:
    with pytest.raises(AutopilotError, match=what):
        Px4Codec(1).setpoint(AttitudeSetpoint(np.array(q), thrust, False, False), 0.0)
