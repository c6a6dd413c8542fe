"""What the real ArduCopter SITL (master of July 2025, ``+`` frame) does, written down as data for
the ArduPilot flavour's fidelity tests (issue 19, findings 5 and 6).

Flown 2026-12-25 on instance ``-I 3`` with ``copter.parm`` defaults, ``--home
-35.363262,149.165237,584,0``, no wind: GUIDED_NOGPS, SET_ATTITUDE_TARGET at a fixed pitch with
thrust 0.5 (climb rate 0: altitude held by ArduCopter), then ALT_HOLD with centred sticks (RC
override 1500 on channels 1–4). Speeds and attitudes are SIM_STATE's (the
simulator's truth).
"""

from __future__ import annotations

from typing import Any, NamedTuple

from pymavlink.dialects.v20 import ardupilotmega as mav2


class DragPoint(NamedTuple):
    """One steady state at constant pitch and altitude: the mean over the last 8 s of 33 s."""

    pitch_deg: float  # SIM_STATE's true pitch, nose down (the demands were ±0.38°, ±1.43°, ±9.6°)
    speed_m_s: float  # the steady forward speed
    drag_1_s: float  # a/v = g·tan(pitch)/speed


# two flights: forwards (nose down), then backwards (nose up; a/v from the magnitudes)
DRAG = (
    DragPoint(pitch_deg=0.428, speed_m_s=0.305, drag_1_s=0.240),
    DragPoint(pitch_deg=1.466, speed_m_s=0.920, drag_1_s=0.273),
    DragPoint(pitch_deg=9.654, speed_m_s=4.328, drag_1_s=0.385),
    DragPoint(pitch_deg=-0.487, speed_m_s=-0.332, drag_1_s=0.252),
    DragPoint(pitch_deg=-1.528, speed_m_s=-0.956, drag_1_s=0.274),
    DragPoint(pitch_deg=-9.685, speed_m_s=-4.338, drag_1_s=0.386),
)


class HoverDrift(NamedTuple):
    """ALT_HOLD with centred sticks, 30 s after 8 s of settling: speeds of SIM_STATE's position."""

    tilt_deg: float  # how far the true attitude sat off level: its EKF's tilt error
    horizontal_m_s: float
    vertical_m_s: float  # the altitude moved by SIM_STATE's 1 cm resolution only


# one per flight; in each, the drift's direction turned by < 2° over the whole ALT_HOLD (40–70 s)
ALT_HOLD = (
    HoverDrift(tilt_deg=0.103, horizontal_m_s=0.0740, vertical_m_s=0.0003),
    HoverDrift(tilt_deg=0.139, horizontal_m_s=0.0983, vertical_m_s=0.0003),
)

# Frames as received (MAVLink 2, system 1, component 1), decoded by ``decode``.
# SIM_STATE on the ground before arming: the ``lat``/``lon`` floats carry degE7 (float32), the
# ``lat_int``/``lon_int`` extension the same in integers; the body origin 9 cm above --home's 584 m.
SIM_STATE_AT_REST = bytes.fromhex(
    "fd5c00000f01016c00000000803f000000000000000000000000000000000000000000000000000000000000"
    "00000ae81cc10000000000000000000000000ba0a8cd9ed1b14ec3051244000000000000000000000000000000"
    "000000000094feebea12cfe858bf6e"
)
# HOME_POSITION after arming there: the arming position (the body origin), its NED offset from
# the EKF origin (0: SITL's EKF origin is where it first had a position, the same place), no
# quaternion (NaN).
HOME_POSITION_AT_ARMING = bytes.fromhex(
    "fd3800000d0101f2000094feebea12cfe8589ae908000000000000000000000000800000c07f0000c07f0000c0"
    "7f0000c07f000000000000000000000000e48231013068"
)


def decode(frame: bytes) -> Any:
    """The one MAVLink message in ``frame``."""
    (msg,) = mav2.MAVLink(None).parse_buffer(frame) or []
    return msg
