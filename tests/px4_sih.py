"""What the real PX4 SITL (SIH, PX4 main of July 2025) sends, written down as data for the PX4
adapter's and the emulated PX4's tests; below, its IMU stream and attitude error as measured.

SYS_STATUS, disarmed and ready to arm, with a GPS and no RC, exactly as the real SIH sent it
(``tests/data/autopilots/px4_sih_onboard_connect.tlog``): the present bits 0, 1, 2, 3, 5, 14, 24, 25,
every present one enabled; the AHRS (21) and the pre-arm check (28) healthy but neither present nor
enabled; the RC receiver (16) enabled and not healthy (PX4's manual-control check warns without RC,
arming still passes). The rest of the health word is what PX4's SYS_STATUS stream
(src/modules/mavlink/streams/SYS_STATUS.hpp) fills when no check fails: the health bit of every
component it maps, found or not.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray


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


# --------------------------------------------------------------------------- the IMU stream
# Flown on the real SIH (PX4 main of March 2026, px4_sitl_nofft, sihsim_quadx, `px4 -i 4`): 25 s
# disarmed on the ground, then NAV_TAKEOFF + arm, 40 s hovering in AUTO.LOITER at 2.4-2.7 m, twice.
# HIGHRES_IMU asked at 200 Hz (SET_MESSAGE_INTERVAL, after the first packet) on the onboard link
# came at 125 Hz: PX4 averages two samples of SIH's 250 Hz loop into each. The truth is SIH's display
# link (HIL_STATE_QUATERNION, 25 Hz; its time_usec is 0, so matched by arrival).

HIGHRES_IMU_RATE_HZ = 125.0

# std per HIGHRES_IMU sample (of first differences / √2: blind to the slow motion of hovering); both
# flights agree to 2 %, and with sih.cpp's noise (0.1 / 0.01 disarmed; 0.5, 1.7, 1.4 m/s² and
# 0.14, 0.07, 0.03 rad/s armed, per 250 Hz sample) divided by √2. White: the power is spread evenly
# over the four quarters of 0-62.5 Hz (24-29 % each, no line), lag-1 autocorrelation < 0.05.
REST_ACCEL_STD_FRD_M_S2 = (0.071, 0.069, 0.071)
REST_GYRO_STD_FRD_RAD_S = (0.0071, 0.0071, 0.0071)
HOVER_ACCEL_STD_FRD_M_S2 = (0.355, 1.20, 0.99)
HOVER_GYRO_STD_FRD_RAD_S = (0.100, 0.049, 0.021)

# HIGHRES_IMU (bias-corrected by EKF2) minus SIH's true specific force, mean over the hover: the
# residual of PX4's bias estimate. It differs from flight to flight (sign included); at rest it is
# below 0.01 m/s². The gyro's residual is below its standard error of the mean (0.0015 rad/s).
HOVER_ACCEL_RESIDUAL_FRD_M_S2 = (-0.23, 0.12, 0.01)  # the first flight: the preset's
HOVER_ACCEL_RESIDUALS_SEEN_FRD_M_S2 = (
    (-0.23, 0.12, 0.01),
    (-0.11, -0.23, -0.02),
    (-0.27, -0.14, 0.0),
)  # + issue 19's

# ATTITUDE_QUATERNION (EKF2) against the truth: R_est · R_trueᵀ as roll, pitch, yaw (degrees), mean and
# std over the hover. The yaw error grows while hovering (the true heading drifts at 0.25-0.35 °/s
# while the estimate holds); disarmed it is 0.5-1.1°, roll and pitch below 0.1°.
HOVER_ATTITUDE_ERROR_DEG = ((-0.83, -0.94, 12.4), (1.14, -0.86, 15.9))
HOVER_ATTITUDE_ERROR_STD_DEG = ((1.03, 0.84, 4.2), (1.02, 0.36, 4.7))


HIGHRES_IMU_FILE = Path(__file__).parent / "data" / "px4_sih_highres_imu.csv"


def highres_imu(phase: str) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """4 s of the first flight's recorded HIGHRES_IMU in ``phase`` ("rest", "hover"): t_s, gyro, accel."""
    with HIGHRES_IMU_FILE.open() as f:
        rows = [
            r for r in csv.DictReader(line for line in f if not line.startswith("#")) if r["phase"] == phase
        ]
    if not rows:
        raise ValueError(f"{HIGHRES_IMU_FILE}: no rows of phase {phase!r}")
    t_s = np.array([float(r["time_usec"]) * 1e-6 for r in rows])
    gyro = np.array([[float(r[k]) for k in ("xgyro", "ygyro", "zgyro")] for r in rows])
    accel = np.array([[float(r[k]) for k in ("xacc", "yacc", "zacc")] for r in rows])
    return t_s, gyro, accel
