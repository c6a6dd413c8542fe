"""The autopilot's own velocity estimate and whether its estimator aids it, read from MAVLink.

Sans-I/O, as the rest of the codec: ``VelocityDecoder`` is fed the messages a link received and
turns each velocity message into an ``AutopilotVelocitySample`` carrying the aiding the estimator
reported last; it opens and sends nothing (the link requests the streams, ``VELOCITY_STREAMS``).

The velocity:
- ``LOCAL_POSITION_NED`` (both flavours): ``vx, vy, vz`` in NED, stamped ``time_boot_ms``; no sigma.
- ``ODOMETRY`` (PX4's EKF2 sends it, ``mavlink/streams/ODOMETRY.hpp``): ``time_usec`` (the sample's
  instant), the velocity in ``child_frame_id`` (EKF2: MAV_FRAME_LOCAL_NED; a body-frame one is
  rotated by the message's own quaternion), its variances on the diagonal of ``velocity_covariance``
  (entries 0, 6, 11; NaN in the first: unknown), and ``quality`` (−1: the odometry failed; EKF2 sends 0,
  "unknown", always, so it says nothing else).

The aiding, from the estimator's status, kept from its last message (neither carries a usable stamp;
it is taken as standing for ``status_timeout_s`` after its arrival, then unknown):
- ArduPilot, ``EKF_STATUS_REPORT.flags`` (``AP_NavEKF3_Control.cpp`` ``updateFilterStatus``):
  VELOCITY_HORIZ is set for *any* horizontal reference, the drag's and the airspeed's included (air-
  relative), so it alone does not mean aided; POS_HORIZ_ABS is ``doingNormalGpsNav`` — a GPS or external
  navigation position fused, not timed out. Aided: VELOCITY_HORIZ and POS_HORIZ_ABS, without
  CONST_POS_MODE, UNINITIALIZED or GPS_GLITCHING (bit 15). Optical-flow aiding cannot be told from
  drag dead-reckoning in these flags and reads as not aided.
- PX4, ``ESTIMATOR_STATUS.flags`` (EKF2 ``get_ekf_soln_status``): VELOCITY_HORIZ stays set while EKF2
  dead-reckons (until EKF2_NOAID_TOUT), so it alone does not mean aided either; PRED_POS_HORIZ_REL is
  ``isHorizontalAidingActive()`` — a GNSS, vision, flow or airspeed source being fused now. Aided:
  VELOCITY_HORIZ and PRED_POS_HORIZ_REL, without GPS_GLITCH or ACCEL_ERROR (CONST_POS_MODE is also set
  while EKF2 detects rest on the ground, and is not read).

Both estimators go on saying aided for their GPS timeout after the GPS is gone, seconds of a
velocity that dead-reckons meanwhile (``tests/companion/io/test_recorded_velocity.py``): ``GPS_RAW_INT``
is read too, and once a GPS that had a 3D fix reports less, the velocity is
GPS_LOST (not aided) until the fix is back, whatever the flags say. A vehicle aided by vision with a
GPS that loses its fix falls back too (the flags do not say which source aids); one whose GPS never
had a fix (none fitted, indoors) is judged by its flags alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.geometry import quat_to_rotation
from companion.measurements import AutopilotVelocitySample, VelocityAiding

Msg = object  # a pymavlink message (the dialect is untyped)

# EKF_STATUS_REPORT.flags (ArduPilot's EKF_STATUS_FLAGS)
EKF_VELOCITY_HORIZ = mav2.EKF_VELOCITY_HORIZ
EKF_POS_HORIZ_ABS = mav2.EKF_POS_HORIZ_ABS
EKF_CONST_POS_MODE = mav2.EKF_CONST_POS_MODE
EKF_UNINITIALIZED = mav2.EKF_UNINITIALIZED
EKF_GPS_GLITCHING = 1 << 15
# ESTIMATOR_STATUS.flags (ESTIMATOR_STATUS_FLAGS)
ESTIMATOR_VELOCITY_HORIZ = mav2.ESTIMATOR_VELOCITY_HORIZ
ESTIMATOR_PRED_POS_HORIZ_REL = mav2.ESTIMATOR_PRED_POS_HORIZ_REL
ESTIMATOR_GPS_GLITCH = mav2.ESTIMATOR_GPS_GLITCH
ESTIMATOR_ACCEL_ERROR = mav2.ESTIMATOR_ACCEL_ERROR

# the status is taken as standing this long after it arrived (ArduPilot streams it at a few Hz,
# PX4's onboard link at 1 Hz by default: the link asks for it faster, ``VELOCITY_STREAMS``)
STATUS_TIMEOUT_S = 1.5
_BODY_FRAMES = frozenset({mav2.MAV_FRAME_BODY_FRD, mav2.MAV_FRAME_BODY_NED})
_NED_FRAMES = frozenset({mav2.MAV_FRAME_LOCAL_NED, mav2.MAV_FRAME_LOCAL_FRD, 0})
MAX_SPEED_M_S = 100.0  # an estimate beyond this is no multicopter's


def ardupilot_aiding(flags: int) -> VelocityAiding:
    """ArduPilot's EKF_STATUS_REPORT flags as the aiding of its horizontal velocity."""
    if flags & (EKF_UNINITIALIZED | EKF_GPS_GLITCHING):
        return VelocityAiding.GLITCH
    if flags & EKF_CONST_POS_MODE or not (flags & EKF_VELOCITY_HORIZ and flags & EKF_POS_HORIZ_ABS):
        return VelocityAiding.NOT_AIDED
    return VelocityAiding.AIDED


def px4_aiding(flags: int) -> VelocityAiding:
    """PX4's ESTIMATOR_STATUS flags as the aiding of its horizontal velocity."""
    if flags & (ESTIMATOR_GPS_GLITCH | ESTIMATOR_ACCEL_ERROR):
        return VelocityAiding.GLITCH
    if not (flags & ESTIMATOR_VELOCITY_HORIZ and flags & ESTIMATOR_PRED_POS_HORIZ_REL):
        return VelocityAiding.NOT_AIDED
    return VelocityAiding.AIDED


@dataclass(frozen=True)
class DecodedVelocity:
    """A velocity message's content, on the autopilot's clock."""

    t_autopilot_s: float
    v_ned_m_s: tuple[float, float, float]
    std_m_s: float | None
    failed: bool = False  # ODOMETRY quality −1


def decode_velocity(msg: object) -> DecodedVelocity | None:
    """LOCAL_POSITION_NED or ODOMETRY as a NED velocity (None: another message, or not usable)."""
    mtype = msg.get_type()  # type: ignore[attr-defined]
    try:
        if mtype == "LOCAL_POSITION_NED":
            v = (float(msg.vx), float(msg.vy), float(msg.vz))  # type: ignore[attr-defined]
            return _checked(msg.time_boot_ms * 1e-3, v, None)  # type: ignore[attr-defined]
        if mtype == "ODOMETRY":
            v = (float(msg.vx), float(msg.vy), float(msg.vz))  # type: ignore[attr-defined]
            frame = int(msg.child_frame_id)  # type: ignore[attr-defined]
            if frame in _BODY_FRAMES:
                R = quat_to_rotation([float(c) for c in msg.q])  # type: ignore[attr-defined]
                vb = R @ v
                v = (float(vb[0]), float(vb[1]), float(vb[2]))
            elif frame not in _NED_FRAMES:
                return None
            cov = list(msg.velocity_covariance)  # type: ignore[attr-defined]
            var = [float(cov[i]) for i in (0, 6)] if len(cov) >= 7 else []
            std = math.sqrt(max(var)) if var and all(math.isfinite(x) and x > 0.0 for x in var) else None
            out = _checked(msg.time_usec * 1e-6, v, std)  # type: ignore[attr-defined]
            if out is not None and int(getattr(msg, "quality", 0)) < 0:
                return DecodedVelocity(out.t_autopilot_s, out.v_ned_m_s, out.std_m_s, failed=True)
            return out
    except (AttributeError, TypeError, ValueError):
        return None
    return None


def _checked(t_s: float, v: tuple[float, float, float], std: float | None) -> DecodedVelocity | None:
    if not (math.isfinite(t_s) and all(math.isfinite(x) for x in v)):
        return None
    if math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]) > MAX_SPEED_M_S:
        return None
    return DecodedVelocity(t_s, v, std)


class VelocityDecoder:
    """The autopilot's velocity samples from its messages: the last estimator status held for each.

    ``status(msg, now_s)`` takes EKF_STATUS_REPORT / ESTIMATOR_STATUS (whichever the autopilot sends),
    ``aiding(now_s)`` says what the last one means now, ``sample(decoded, t_s, now_s)`` builds the
    sample of a decoded velocity stamped ``t_s`` on the companion's clock.
    """

    def __init__(self, status_timeout_s: float = STATUS_TIMEOUT_S) -> None:
        self.status_timeout_s = status_timeout_s
        self._aiding = VelocityAiding.NO_STATUS
        self._status_s = -math.inf
        self.flags: int | None = None  # the last status's flags, as sent
        self._had_fix = False  # a GPS_RAW_INT with a 3D fix (or better) has been heard
        self._fix_lost_s: float | None = None  # when a GPS that had a fix last reported less

    def status(self, msg: object, now_s: float) -> bool:
        """Take an estimator status message; whether it was one."""
        mtype = msg.get_type()  # type: ignore[attr-defined]
        try:
            flags = int(msg.flags)  # type: ignore[attr-defined]
        except (AttributeError, TypeError, ValueError):
            return False
        if mtype == "EKF_STATUS_REPORT":
            self._aiding = ardupilot_aiding(flags)
        elif mtype == "ESTIMATOR_STATUS":
            self._aiding = px4_aiding(flags)
        else:
            return False
        self.flags, self._status_s = flags, now_s
        return True

    def gps(self, msg: object, now_s: float) -> bool:
        """Take a GPS_RAW_INT (its fix type); whether it was one."""
        if msg.get_type() != "GPS_RAW_INT":  # type: ignore[attr-defined]
            return False
        try:
            fix = int(msg.fix_type)  # type: ignore[attr-defined]
        except (AttributeError, TypeError, ValueError):
            return False
        if fix >= mav2.GPS_FIX_TYPE_3D_FIX:
            self._had_fix, self._fix_lost_s = True, None
        elif self._had_fix:
            self._fix_lost_s = now_s
        return True

    def aiding(self, now_s: float) -> VelocityAiding:
        """The aiding the last status reported, or NO_STATUS once it is older than ``status_timeout_s``;
        GPS_LOST while a GPS that had a fix reports less (within ``status_timeout_s`` of its last word)."""
        if now_s - self._status_s > self.status_timeout_s:
            return VelocityAiding.NO_STATUS
        lost = self._fix_lost_s
        if (
            self._aiding is VelocityAiding.AIDED
            and lost is not None
            and now_s - lost <= self.status_timeout_s
        ):
            return VelocityAiding.GPS_LOST
        return self._aiding

    def sample(self, decoded: DecodedVelocity, t_s: float, now_s: float) -> AutopilotVelocitySample:
        """The sample of ``decoded`` at ``t_s`` (companion clock) with the aiding that stands at ``now_s``."""
        aiding = VelocityAiding.GLITCH if decoded.failed else self.aiding(now_s)
        return AutopilotVelocitySample(t_s, decoded.v_ned_m_s, decoded.std_m_s, aiding)
