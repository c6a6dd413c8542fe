"""What the real PX4 SITL (SIH, PX4 main of July 2025) sends, written down as data for the PX4
adapter's and the emulated PX4's tests.

SYS_STATUS, disarmed and ready to arm, with a GPS and no RC, exactly as the real SIH sent it
(``tests/data/autopilots/px4_sih_onboard_connect.tlog``): the present bits 0, 1, 2, 3, 5, 14, 24, 25,
every present one enabled; the AHRS (21) and the pre-arm check (28) healthy but neither present nor
enabled; the RC receiver (16) enabled and not healthy (PX4's manual-control check warns without RC,
arming still passes). The rest of the health word is what PX4's SYS_STATUS stream
(src/modules/mavlink/streams/SYS_STATUS.hpp) fills when no check fails: the health bit of every
component it maps, found or not.
"""

from __future__ import annotations

from typing import NamedTuple


def bits(*indices: int) -> int:
    """The word with these bits set."""
    return sum(1 << i for i in indices)


class SysStatusWords(NamedTuple):
    """onboard_control_sensors_present, _enabled and _health."""

    present: int
    enabled: int
    health: int


AHRS_BIT = 21
ATTITUDE_STABILIZATION_BIT = 11  # PX4 maps its attitude estimate to both 11 and 21
PREARM_BIT = 28

PRESENT = bits(0, 1, 2, 3, 5, 14, 24, 25)  # gyro, accel, mag, baro, GPS, xy position, logging, battery
# the components PX4's stream maps: the present ones, diff. pressure (4), attitude (11, 21), motors (15),
# RC (16)
MAPPED = PRESENT | bits(4, ATTITUDE_STABILIZATION_BIT, 15, 16, AHRS_BIT)

RC_BIT = 16
_RC_MISSING = bits(RC_BIT)  # a failing component is enabled and not healthy
READY = SysStatusWords(PRESENT, PRESENT | _RC_MISSING, (MAPPED & ~_RC_MISSING) | bits(PREARM_BIT))

# the attitude estimate failing, as PX4 fills it: a component failing is enabled ("required, but
# missing") and not healthy; the current mode cannot arm either
_ATTITUDE = bits(ATTITUDE_STABILIZATION_BIT, AHRS_BIT)
ATTITUDE_FAILING = SysStatusWords(
    PRESENT, PRESENT | _ATTITUDE | _RC_MISSING, MAPPED & ~_ATTITUDE & ~_RC_MISSING
)
