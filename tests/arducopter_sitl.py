"""What the real ArduCopter SITL (master of July 2025, ``+`` frame) does, written down as data for
the ArduPilot flavour's fidelity tests (issue 19, findings 5 and 6).

Flown 2026-12-25 on instance ``-I 3`` with ``copter.parm`` defaults, ``--home
-35.363262,149.165237,584,0``, no wind: GUIDED_NOGPS, SET_ATTITUDE_TARGET at a fixed pitch with
thrust 0.5 (climb rate 0: altitude held by ArduCopter), then ALT_HOLD with centred sticks (RC
override 1500 on channels 1–4). Speeds and attitudes are SIM_STATE's (the
simulator's truth).
"""

from __future__ import annotations

from typing import NamedTuple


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

# SIM_STATE on the ground before arming: the ``lat``/``lon`` floats carry degE7 (float32), the
# ``lat_int``/``lon_int`` extension the same in integers; the body origin 9 cm above --home's 584 m.
SIM_STATE_AT_REST = {
    "lat": -353632608.0,
    "lon": 1491652352.0,
    "alt": 584.0900268554688,
    "lat_int": -353632620,
    "lon_int": 1491652370,
}

# HOME_POSITION after arming there: the arming position (the body origin), its NED offset from
# the EKF origin (0: the EKF origin was set at the same place), no quaternion (NaN).
HOME_POSITION_AT_ARMING = {
    "latitude": -353632620,
    "longitude": 1491652370,
    "altitude": 584090,
    "x": 0.0,
    "y": 0.0,
    "z": 0.0,
}
