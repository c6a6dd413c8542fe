"""The codec's messages: one time_boot_ms convention, and the same fields whichever way they are sent."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.control.setpoint import AttitudeSetpoint
from companion.geometry import euler_to_quat
from companion.io.autopilot import HoldMode
from companion.io.mavlink import (
    COMPANION_HEARTBEAT,
    ArduPilotCodec,
    AutopilotCodec,
    Px4Codec,
    SetpointError,
    time_boot_ms,
)

CODECS: list[AutopilotCodec] = [Px4Codec(1, 1), ArduPilotCodec(1, 1)]


def encoder() -> mav2.MAVLink:
    return mav2.MAVLink(None, srcSystem=1, srcComponent=191)


def parse(data: bytes) -> Any:
    messages = mav2.MAVLink(None).parse_buffer(data)
    assert messages is not None and len(messages) == 1
    return messages[0]


@pytest.mark.parametrize(
    ("t_s", "ms"),
    [(0.0, 0), (1.0004, 1000), (1.0006, 1001), (-1.2, 0), (2**32 / 1000.0 + 0.0042, 4)],
)
def test_that_time_boot_ms_is_the_companion_clock_rounded_to_the_millisecond(t_s: float, ms: int) -> None:
    assert time_boot_ms(t_s) == ms


@pytest.mark.parametrize("codec", CODECS, ids=["px4", "ardupilot"])
def test_that_a_setpoint_round_trips_through_pymavlink(codec: AutopilotCodec) -> None:
    q = euler_to_quat(0.1, -0.2, 0.3)
    message = codec.setpoint(AttitudeSetpoint(q, 0.42, False, False), 12.3456)
    mav = encoder()
    parsed = parse(bytes(message.encode(mav).pack(mav)))
    assert parsed.get_type() == "SET_ATTITUDE_TARGET"
    assert (parsed.time_boot_ms, parsed.target_system, parsed.target_component) == (12346, 1, 1)
    assert parsed.type_mask == 0b111  # body rates ignored: attitude and thrust used
    np.testing.assert_allclose(parsed.q, q, atol=1e-7)
    assert parsed.thrust == pytest.approx(0.42, abs=1e-7)
    assert (parsed.body_roll_rate, parsed.body_pitch_rate, parsed.body_yaw_rate) == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("codec", CODECS, ids=["px4", "ardupilot"])
def test_that_the_mavsdk_fields_and_the_pymavlink_message_are_the_same_bytes(codec: AutopilotCodec) -> None:
    """PX4's adapter sends ``fields()`` (MAVSDK), the others ``encode()``: the autopilot sees one message."""
    setpoint = codec.setpoint(AttitudeSetpoint(euler_to_quat(0.05, 0.02, 1.0), 0.61, False, False), 3.2)
    command = codec.set_custom_mode(codec.hold_custom_mode(HoldMode.LAND))
    for message, cls in (
        (setpoint, mav2.MAVLink_set_attitude_target_message),
        (command, mav2.MAVLink_command_long_message),
    ):
        fields = message.fields()
        # MAVSDK's dialect has SET_ATTITUDE_TARGET's thrust_body extension; zero, MAVLink 2 trims it
        extensions = {k: fields.pop(k) for k in list(fields) if k not in cls.fieldnames}
        assert extensions in ({}, {"thrust_body": [0.0, 0.0, 0.0]})
        a, b = encoder(), encoder()
        assert bytes(message.encode(a).pack(a)) == bytes(cls(**fields).pack(b))


def test_that_the_companion_heartbeat_says_onboard_controller_and_no_autopilot() -> None:
    mav = encoder()
    beat = parse(bytes(COMPANION_HEARTBEAT.encode(mav).pack(mav)))
    assert beat.get_type() == "HEARTBEAT"
    assert (beat.type, beat.autopilot) == (mav2.MAV_TYPE_ONBOARD_CONTROLLER, mav2.MAV_AUTOPILOT_INVALID)
    assert (beat.base_mode, beat.custom_mode, beat.system_status) == (0, 0, mav2.MAV_STATE_ACTIVE)


@pytest.mark.parametrize("codec", CODECS, ids=["px4", "ardupilot"])
@pytest.mark.parametrize("thrust", [-0.2, 1.0000001, 1.7, math.inf, math.nan])
def test_that_every_flavour_refuses_a_thrust_outside_0_to_1_rather_than_clip_it(
    codec: AutopilotCodec, thrust: float
) -> None:
    with pytest.raises(SetpointError, match="thrust"):
        codec.setpoint(AttitudeSetpoint(euler_to_quat(0.0, 0.0, 0.0), thrust, False, False), 0.0)


@pytest.mark.parametrize("codec", CODECS, ids=["px4", "ardupilot"])
@pytest.mark.parametrize("thrust", [0.0, 0.5, 1.0])
def test_that_every_flavour_sends_a_thrust_in_0_to_1_unchanged(codec: AutopilotCodec, thrust: float) -> None:
    assert (
        codec.setpoint(AttitudeSetpoint(euler_to_quat(0.0, 0.0, 0.0), thrust, False, False), 0.0).thrust
        == thrust
    )
