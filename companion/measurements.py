"""Timestamped sensor samples: what the core consumes from any shell (daemon, SITL, replay).

Times are seconds on the companion's one time base (``t_s``); the shells convert autopilot and
camera clocks to it.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class ImuSample:
    """One IMU sample: body rates and specific force (what an accelerometer reads), FRD."""

    t_s: float
    gyro_frd_rad_s: NDArray[np.float64]
    accel_frd_m_s2: NDArray[np.float64]


@dataclass(frozen=True)
class BaroSample:
    """One barometer sample: static pressure and temperature."""

    t_s: float
    pressure_pa: float
    temperature_c: float


@dataclass(frozen=True)
class Frame:
    """One camera image with its stamp: when the source says it was exposed, on the companion's clock.

    The stamp is what the camera stack reports (driver, buffer or arrival time, less the configured
    latency where the source applies one), not the true instant of exposure, which nothing on the
    vehicle knows exactly.
    """

    camera_id: int
    t_stamp_s: float
    image: NDArray[np.uint8]  # mono8, shape (height, width)
    seq: int = 0


@dataclass(frozen=True)
class AutopilotState:
    """What the adapter knows of the autopilot now (``t_s`` on the companion's clock)."""

    t_s: float
    connected: bool
    armed: bool
    mode: str  # the autopilot's own name for its mode, e.g. "OFFBOARD", "GUIDED_NOGPS"
    engaged: bool  # the companion's setpoints are being obeyed
    last_heartbeat_s: float | None
    in_control_mode: bool = False  # in its companion mode (OFFBOARD, GUIDED_NOGPS), whoever chose it
    disengage_reason: str = ""  # why the adapter last stopped obeying the companion ("": it has not said)


class VelocityAiding(enum.Enum):
    """Whether the autopilot's horizontal velocity is aided (GPS, vision), and if not, why not."""

    AIDED = "aided"  # a GPS or vision velocity/position reference is being fused by its estimator
    NOT_AIDED = "not_aided"  # its estimator says so: dead reckoning, drag or no horizontal reference
    GLITCH = "glitch"  # aided, but its estimator flags the reference (GPS glitch) or itself as bad
    NO_STATUS = "no_status"  # no estimator status heard lately: aiding unknown, so not trusted
    GPS_LOST = "gps_lost"  # its GPS lost the fix it had: the estimator dead-reckons until its timeout


@dataclass(frozen=True)
class AutopilotVelocitySample:
    """The autopilot's own NED velocity estimate at ``t_s`` (its stamp on the companion's clock).

    ``std_m_s``: the sigma the autopilot reports for it per axis (PX4's ODOMETRY covariance), None
    where it reports none (ArduPilot's LOCAL_POSITION_NED); ``aiding`` from its estimator's flags
    as they stood when the sample arrived.
    """

    t_s: float
    v_ned_m_s: tuple[float, float, float]
    std_m_s: float | None
    aiding: VelocityAiding

    @property
    def aided(self) -> bool:
        """Whether the sample may be fused as a ground-relative velocity."""
        return self.aiding is VelocityAiding.AIDED
