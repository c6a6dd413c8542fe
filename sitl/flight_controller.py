"""The emulated autopilot's inner loop: it tracks a ``ControlDemand`` with thrust and body torque.

The chain is the one PX4 and ArduPilot run: (optional) input shaping of the attitude demand into
a moving attitude target with feed-forward body rates → quaternion attitude P → body-rate setpoint
→ rate PID per axis (normalised actuator −1..1, scaled by the vehicle's torque limits) → torque;
and throttle → thrust through a thrust curve whose true hover throttle is a parameter, distinct
from the hover throttle the autopilot believes (``MOT_THST_HOVER`` / ``MPC_THR_HOVER``), which only
its climb-rate loop uses. Every demand passes an explicit transport/scheduling delay.

Simplifications against the real autopilots, shared by both flavours: the inner loop reads the
true attitude, body rate (through the gyro low-pass) and vertical velocity (plus white noise)
where the real ones read their EKF; the attitude error is one rotation vector (no separate
tilt/heading priority, no PX4 yaw weight); ArduPilot's vertical position/acceleration cascade is
folded into one velocity PI loop with a feed-forward from the believed hover throttle; no hover
throttle learning (``MOT_HOVER_LEARN``), no battery sag, no motor mixing or saturation priority
beyond clipping each axis. The hot path is plain floats and ``math`` (about 4–6 µs a step).
"""

from __future__ import annotations

import collections
import enum
import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from companion.errors import ConfigError
from companion.geometry import GRAVITY_M_S2
from sitl.interfaces import ControlDemand, DemandKind
from sitl.vehicle import DEFAULT_DT_S, ZERO3, Float3, VehicleParams

_NOISE_BLOCK = 1024
_DEG = math.pi / 180.0


class Flavour(enum.Enum):
    """Which autopilot the inner loop emulates."""

    ARDUPILOT = "ardupilot"
    PX4 = "px4"


class BodyState(Protocol):
    """What the inner loop reads of the vehicle each step (``sitl.vehicle.Vehicle`` has these)."""

    t_s: float
    qw: float
    qx: float
    qy: float
    qz: float
    wx: float
    wy: float
    wz: float
    pd: float
    vd: float


@dataclass(frozen=True)
class RatePid:
    """One axis of the body-rate PID, in normalised actuator units per rad/s (as both autopilots).

    Filters in Hz, 0 = off: target (``FLTT``), error (``FLTE``), derivative (``FLTD``). With
    ``d_on_measurement`` the derivative acts on the measured rate only (PX4), else on the error
    (ArduPilot).
    """

    p: float
    i: float
    d: float
    imax: float
    ff: float = 0.0
    target_filter_hz: float = 0.0
    error_filter_hz: float = 0.0
    d_filter_hz: float = 0.0
    d_on_measurement: bool = False


@dataclass(frozen=True)
class ThrustCurve:
    """Normalised throttle → thrust: ``f(t) = (1 − e)·t + e·t²`` scaled so ``f(hover) = weight``.

    ``true_hover_throttle`` is what the vehicle really needs to hover (a scenario parameter);
    the ArduPilot default ``expo = −0.0383`` makes the slope at 0.365 the measured 26.5 m/s² per
    unit throttle (a linear curve would give 26.9). The real chain (ArduPilot's thrust
    linearisation ``MOT_THST_EXPO`` against the SITL's ``propExpo``, battery sag) is folded into it.
    """

    true_hover_throttle: float = 0.365
    expo: float = -0.0383

    def __post_init__(self) -> None:
        """Check the fields."""
        if not 0.0 < self.true_hover_throttle < 1.0:
            raise ConfigError(
                "ThrustCurve", "true_hover_throttle", f"must be in (0, 1), got {self.true_hover_throttle!r}"
            )
        if not -1.0 < self.expo <= 1.0:
            raise ConfigError("ThrustCurve", "expo", f"must be in (−1, 1], got {self.expo!r}")

    def fraction(self, throttle: float) -> float:
        """The thrust as a fraction of full thrust at ``throttle`` (0..1, clipped)."""
        t = min(max(throttle, 0.0), 1.0)
        return (1.0 - self.expo) * t + self.expo * t * t

    def thrust_n(self, throttle: float, weight_n: float) -> float:
        """The thrust in newtons at ``throttle`` for a vehicle of weight ``weight_n``."""
        return weight_n * self.fraction(throttle) / self.fraction(self.true_hover_throttle)

    def accel_per_throttle_m_s2(self, throttle: float) -> float:
        """``d(thrust/m)/d(throttle)`` at ``throttle``, m/s² per unit throttle."""
        slope = (1.0 - self.expo) + 2.0 * self.expo * throttle
        return GRAVITY_M_S2 * slope / self.fraction(self.true_hover_throttle)


def climb_rate_from_thrust(thrust: float, speed_up_m_s: float, speed_dn_m_s: float) -> float:
    """ArduCopter's SET_ATTITUDE_TARGET thrust → climb rate (m/s, up): 0.5 holds, ±0.5 is full speed."""
    t = min(max(thrust, 0.0), 1.0)
    if t >= 0.5:
        return (t - 0.5) * 2.0 * speed_up_m_s
    return (t - 0.5) * 2.0 * abs(speed_dn_m_s)


def _rate_pid_default() -> RatePid:
    """ArduCopter's roll/pitch rate PID defaults."""
    return RatePid(p=0.135, i=0.135, d=0.0036, imax=0.5, target_filter_hz=20.0, d_filter_hz=20.0)


@dataclass(frozen=True)
class FlightControllerParams:
    """Everything the inner loop needs; build one with ``ardupilot()`` or ``px4()`` and ``replace``.

    Angles in rad, rates in rad/s; a 0 in ``shaping_accel_max_rad_s2`` or ``rate_max_rad_s``
    means no limit, ``input_tc_s = 0`` means no input shaping (the demand is the target).
    The vertical loop (climb-rate demands, ``LEVEL_HOLD``, ``LAND``) shapes the climb-rate demand
    with ``climb_accel_max_m_s2``, holds an altitude target moving with it (``climb_pos_p_1_s``,
    within ``climb_pos_error_max_m``) and runs a climb-rate PI (``climb_p_1_s``,
    ``climb_i_1_s2``) on the true vertical velocity plus white noise of
    ``climb_rate_noise_std_m_s`` and the true altitude — the real autopilots use their EKF.
    ``speed_up_m_s``/``speed_dn_m_s`` are the climb-rate mapping's full scale
    (``climb_rate_from_thrust``); ``flavour`` is informational (for the MAVLink side).
    """

    flavour: Flavour = Flavour.ARDUPILOT
    demand_delay_s: float = 0.0025
    thrust_curve: ThrustCurve = field(default_factory=ThrustCurve)
    believed_hover_throttle: float = 0.39
    angle_boost: bool = True
    climb_tilt_compensation: bool = True
    input_tc_s: float = 0.15
    shaping_accel_max_rad_s2: Float3 = (1100.0 * _DEG, 1100.0 * _DEG, 125.0 * _DEG)
    angle_p: Float3 = (4.5, 4.5, 4.5)
    angle_p_sqrt_limited: bool = True
    rate_max_rad_s: Float3 = ZERO3
    gyro_filter_hz: float = 20.0
    rate_roll: RatePid = field(default_factory=_rate_pid_default)
    rate_pitch: RatePid = field(default_factory=_rate_pid_default)
    rate_yaw: RatePid = field(
        default_factory=lambda: RatePid(
            p=0.18, i=0.018, d=0.0, imax=0.5, target_filter_hz=20.0, error_filter_hz=2.5
        )
    )
    climb_pos_p_1_s: float = 1.0
    climb_pos_error_max_m: float = 1.0
    climb_p_1_s: float = 5.0
    climb_i_1_s2: float = 5.0
    climb_accel_max_m_s2: float = 2.5
    climb_rate_noise_std_m_s: float = 0.02
    speed_up_m_s: float = 2.5
    speed_dn_m_s: float = 1.5
    land_speed_m_s: float = 0.5
    land_detect_s: float = 1.0

    def __post_init__(self) -> None:
        """Check the fields that would make the loop meaningless."""
        owner = type(self).__name__
        for name in (
            "demand_delay_s",
            "input_tc_s",
            "gyro_filter_hz",
            "climb_rate_noise_std_m_s",
            "land_detect_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError(owner, name, f"must be finite and ≥ 0, got {v!r}")
        if not 0.0 < self.believed_hover_throttle < 1.0:
            raise ConfigError(
                owner, "believed_hover_throttle", f"must be in (0, 1), got {self.believed_hover_throttle!r}"
            )
        positive = (
            "climb_pos_error_max_m",
            "climb_p_1_s",
            "climb_accel_max_m_s2",
            "speed_up_m_s",
            "speed_dn_m_s",
            "land_speed_m_s",
        )
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ConfigError(owner, name, f"must be finite and > 0, got {v!r}")

    @staticmethod
    def ardupilot() -> FlightControllerParams:
        """ArduCopter (master, July 2025) as measured in its SITL ``+`` frame.

        ArduCopter defaults: ``ATC_INPUT_TC`` 0.15 s, ``ATC_ACCEL_R/P_MAX`` 1100 °/s²,
        ``ATC_ANG_*_P`` 4.5 (sqrt-controller limited), rate PIDs ``ATC_RAT_RLL/PIT`` P 0.135
        I 0.135 D 0.0036 (``FLTT``/``FLTD`` 20 Hz), ``ATC_RAT_YAW`` P 0.18 I 0.018 (``FLTE``
        2.5 Hz), ``INS_GYRO_FILTER`` 20 Hz, ``ATC_ANGLE_BOOST`` on, ``MOT_THST_HOVER`` read 0.39
        while the true hover is 0.365, ``PSC_POSZ_P`` 1, ``PSC_VELZ_P`` 5 (its acceleration PID's
        integrator folded into ``climb_i_1_s2``), ``PILOT_ACCEL_Z`` 2.5 m/s² (GUIDED's climb-rate
        shaping), ``WPNAV_SPEED_UP/DN`` 2.5/1.5 m/s, ``LAND_SPEED`` 0.5 m/s.

        Fitted to the SITL measurements (issue 3), with the default ``VehicleParams`` torque
        scale: the yaw shaping acceleration is 125 °/s² (``ATC_ACCEL_Y_MAX`` defaults to
        270 °/s², which here gives a yaw rise of 0.30 s instead of the measured 0.41 s), and the
        demand delay is 2.5 ms (one loop), which with the motors' 5 ms gives the measured thrust
        delay (7.5 ms). (The PX4 flavour was not fitted to any measurement.)

        Measured → this emulation (0.05° "visible", see the tests): roll or pitch 10°: first
        change 21–26 → 24.8 ms, rise 0.30 → 0.29 s, overshoot < 1.1 → 0.0 %, 2 % settling 0.52 →
        0.52 s; yaw 30°: 105–110 → 113 ms, 0.41 → 0.39 s, 12 → 12.0 %, 1.45 → 1.41 s; thrust:
        delay 7–10 → 7.6 ms, τ 5 → 4.8 ms, 26.5 → 26.1–26.2 m/s² per unit throttle (secant of
        ±0.05 at 30 ms), vertical damping 0.36 → 0.36 1/s; 10° pitch at constant altitude 4.45 →
        4.43 m/s.
        """
        return FlightControllerParams()

    @staticmethod
    def px4() -> FlightControllerParams:
        """PX4 (v1.15 defaults) in offboard attitude control.

        ``MC_ROLL_P``/``MC_PITCH_P`` 6.5, ``MC_YAW_P`` 2.8, ``MC_ROLLRATE_P`` 0.15 I 0.2 D 0.003 (D on
        the measured rate), ``MC_YAWRATE_P`` 0.2 I 0.1, rate limits 220/220/200 °/s,
        ``IMU_GYRO_CUTOFF`` 40 Hz, ``IMU_DGYRO_CUTOFF`` 30 Hz, no input shaping of offboard
        attitude setpoints, no angle boost (offboard thrust is used as given), ``MPC_THR_HOVER`` 0.5
        with a linear thrust curve (``THR_MDL_FAC`` 0) whose true hover is 0.5, vertical velocity
        loop ``MPC_Z_VEL_P_ACC`` 4 / ``I`` 2, ``MPC_Z_VEL_MAX_UP/DN`` 3/1.5 m/s, ``MPC_LAND_SPEED``
        0.7 m/s. Figures of this emulation on the default vehicle (measured as for ArduPilot,
        ``tests/sitl/test_flight_controller.py::test_that_px4_step_figures_are_documented``):
        roll or pitch 10°: first change 15.0 ms, rise 0.26 s, overshoot 0 %, 2 % settling 0.49 s;
        yaw 30°: 22.5 ms, 0.53 s, 0 %, 0.93 s. Not compared with a real PX4 SITL here.
        """
        rp = RatePid(p=0.15, i=0.2, d=0.003, imax=0.3, d_filter_hz=30.0, d_on_measurement=True)
        return FlightControllerParams(
            flavour=Flavour.PX4,
            demand_delay_s=0.0025,
            thrust_curve=ThrustCurve(true_hover_throttle=0.5, expo=0.0),
            believed_hover_throttle=0.5,
            angle_boost=False,
            climb_tilt_compensation=True,
            input_tc_s=0.0,
            shaping_accel_max_rad_s2=ZERO3,
            angle_p=(6.5, 6.5, 2.8),
            angle_p_sqrt_limited=False,
            rate_max_rad_s=(220.0 * _DEG, 220.0 * _DEG, 200.0 * _DEG),
            gyro_filter_hz=40.0,
            rate_roll=rp,
            rate_pitch=rp,
            rate_yaw=RatePid(p=0.2, i=0.1, d=0.0, imax=0.3),
            climb_pos_p_1_s=1.0,
            climb_p_1_s=4.0,
            climb_i_1_s2=2.0,
            climb_accel_max_m_s2=3.0,
            speed_up_m_s=3.0,
            speed_dn_m_s=1.5,
            land_speed_m_s=0.7,
        )


def _alpha(cutoff_hz: float, dt_s: float) -> float:
    """The one-pole low-pass coefficient of ``cutoff_hz`` at step ``dt_s`` (1 = filter off)."""
    if cutoff_hz <= 0.0:
        return 1.0
    rc = 1.0 / (2.0 * math.pi * cutoff_hz)
    return dt_s / (dt_s + rc)


def _sqrt_controller(error: float, p: float, accel_max: float, dt: float) -> float:
    """ArduPilot's ``sqrt_controller``: linear ``p·error`` near zero, constant deceleration beyond."""
    if accel_max <= 0.0:
        rate = p * error
    else:
        linear = accel_max / (p * p)
        if error > linear:
            rate = math.sqrt(2.0 * accel_max * (error - 0.5 * linear))
        elif error < -linear:
            rate = -math.sqrt(2.0 * accel_max * (-error - 0.5 * linear))
        else:
            rate = p * error
    lim = abs(error) / dt
    return -lim if rate < -lim else (lim if rate > lim else rate)


class _Axis:
    """The mutable state and constants of one rate-PID axis."""

    __slots__ = ("a_d", "a_e", "a_t", "d", "d_f", "dm", "err", "ff", "i", "imax", "integ", "p", "prev", "tgt")

    def __init__(self, pid: RatePid, dt_s: float) -> None:
        self.p, self.i, self.d, self.ff, self.imax = pid.p, pid.i, pid.d, pid.ff, pid.imax
        self.a_t = _alpha(pid.target_filter_hz, dt_s)
        self.a_e = _alpha(pid.error_filter_hz, dt_s)
        self.a_d = _alpha(pid.d_filter_hz, dt_s)
        self.dm = pid.d_on_measurement
        self.reset()

    def reset(self) -> None:
        """Zero the filters and the integrator."""
        self.tgt = self.err = self.d_f = self.prev = self.integ = 0.0

    def update(self, target: float, measured: float, dt: float) -> float:
        """One PID step; the normalised actuator demand (unclipped)."""
        tgt = self.tgt + self.a_t * (target - self.tgt)
        self.tgt = tgt
        err = self.err + self.a_e * ((tgt - measured) - self.err)
        self.err = err
        src = -measured if self.dm else err
        self.d_f += self.a_d * ((src - self.prev) / dt - self.d_f)
        self.prev = src
        integ = self.integ + self.i * err * dt
        imax = self.imax
        self.integ = -imax if integ < -imax else (imax if integ > imax else integ)
        return self.p * err + self.integ + self.d * self.d_f + self.ff * tgt


class FlightController:
    """The inner loop at a fixed step: ``command`` queues a demand, ``step`` returns thrust and torque.

    A demand commanded at ``t_s`` takes effect at the first step at or after
    ``t_s + demand_delay_s``. ``step(body)`` reads the vehicle state at its ``t_s`` and returns
    ``(thrust_n, (tx, ty, tz))`` to hold over the next step. In ``LAND`` the loop disarms
    (``landed`` becomes true, motors off) once the vehicle has not descended for
    ``land_detect_s`` despite being asked to — a simplification of the autopilots' land detectors.

    It starts with the motors off; with ``initial_throttle`` it starts armed instead (a start in
    the air), holding the attitude it finds at its first step at that throttle until a demand
    acts. ``reset`` starts it flying a given demand at once.
    """

    def __init__(
        self,
        params: FlightControllerParams,
        vehicle: VehicleParams,
        rng: np.random.Generator,
        dt_s: float = DEFAULT_DT_S,
        initial_throttle: float | None = None,
    ) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ConfigError("FlightController", "dt_s", f"must be finite and > 0, got {dt_s!r}")
        self.params = params
        self._rng = rng
        self._dt = dt_s
        self._weight = vehicle.weight_n
        self._max_tq = tuple(float(v) for v in vehicle.max_torque_frd_nm)
        curve = params.thrust_curve
        self._e = curve.expo
        self._thr_scale = vehicle.weight_n / curve.fraction(curve.true_hover_throttle)
        self._hb = params.believed_hover_throttle
        self._tc = params.input_tc_s
        self._acc = tuple(float(v) for v in params.shaping_accel_max_rad_s2)
        self._kp = tuple(float(v) for v in params.angle_p)
        self._sqrt_p = params.angle_p_sqrt_limited
        self._rmax = tuple(float(v) for v in params.rate_max_rad_s)
        self._a_g = _alpha(params.gyro_filter_hz, dt_s)
        self._axes = (
            _Axis(params.rate_roll, dt_s),
            _Axis(params.rate_pitch, dt_s),
            _Axis(params.rate_yaw, dt_s),
        )
        self._boost = params.angle_boost
        self._climb_boost = params.climb_tilt_compensation
        self._noise_std = params.climb_rate_noise_std_m_s
        self._climb_acc = params.climb_accel_max_m_s2
        self._leash = params.climb_pos_error_max_m
        self._climb_kpos = params.climb_pos_p_1_s
        self._climb_kp = params.climb_p_1_s
        self._climb_ki = params.climb_i_1_s2
        self._noise: list[float] = []
        self._noise_i = _NOISE_BLOCK
        self._pending: collections.deque[tuple[float, ControlDemand]] = collections.deque()
        # current demand
        self.kind = DemandKind.MOTORS_OFF
        self._qd = (1.0, 0.0, 0.0, 0.0)
        self._throttle = 0.0
        self._climb_cmd = 0.0
        # shaped attitude target and its body rates
        self._qt = (1.0, 0.0, 0.0, 0.0)
        self._wt = [0.0, 0.0, 0.0]
        self._gyro = [0.0, 0.0, 0.0]
        # vertical loop
        self._v_tgt = 0.0
        self._z_tgt = 0.0  # NED down of the altitude target
        self._climb_i = 0.0
        self._throttle_out = 0.0
        self._no_descent_s = 0.0
        self._start_throttle = initial_throttle
        self.landed = False

    @property
    def dt_s(self) -> float:
        """The fixed step in seconds."""
        return self._dt

    @property
    def throttle_out(self) -> float:
        """The normalised throttle sent to the motors at the last step (after boost, clipped)."""
        return self._throttle_out

    @property
    def attitude_target(self) -> tuple[float, float, float, float]:
        """The shaped attitude target (w, x, y, z) the attitude P loop tracks."""
        return self._qt

    def command(self, demand: ControlDemand, t_s: float) -> None:
        """Queue ``demand``, received at ``t_s``; it acts after ``demand_delay_s``."""
        self._pending.append((t_s + self.params.demand_delay_s, demand))

    def reset(self, demand: ControlDemand, body: BodyState, throttle: float | None = None) -> None:
        """Start already flying ``demand`` (no delay) from the state ``body``, loops at rest.

        ``throttle`` is the throttle the motors hold now (default: the true hover throttle), from
        which the climb-rate loop starts.
        """
        self._pending.clear()
        self._start(demand, body, throttle)

    def _start(self, demand: ControlDemand, body: BodyState, throttle: float | None) -> None:
        """Arm straight into ``demand`` with the motors at ``throttle`` (default the true hover)."""
        self._start_throttle = None
        self.kind = DemandKind.MOTORS_OFF
        self._throttle_out = self.params.thrust_curve.true_hover_throttle if throttle is None else throttle
        self._apply(demand, body)

    def _apply(self, demand: ControlDemand, body: BodyState) -> None:
        """Make ``demand`` the current one (bumpless where the autopilots are)."""
        kind = demand.kind
        was_off = self.kind is DemandKind.MOTORS_OFF
        was_climb = self.kind in (DemandKind.ATTITUDE_CLIMB_RATE, DemandKind.LEVEL_HOLD, DemandKind.LAND)
        if kind in (DemandKind.LEVEL_HOLD, DemandKind.LAND):
            h = 0.5 * demand.yaw_rad
            self._qd = (math.cos(h), 0.0, 0.0, math.sin(h))
        elif kind is not DemandKind.MOTORS_OFF:
            w, x, y, z = (float(v) for v in demand.q_body_to_ned)
            n = math.sqrt(w * w + x * x + y * y + z * z)
            if n > 0.0 and math.isfinite(n):
                self._qd = (w / n, x / n, y / n, z / n)
        self._throttle = float(demand.throttle)
        if kind is DemandKind.LEVEL_HOLD:
            self._climb_cmd = 0.0
        elif kind is DemandKind.LAND:
            rate = float(demand.climb_rate_m_s)
            self._climb_cmd = rate if rate < 0.0 else -self.params.land_speed_m_s
        else:
            self._climb_cmd = float(demand.climb_rate_m_s)
        is_climb = kind in (DemandKind.ATTITUDE_CLIMB_RATE, DemandKind.LEVEL_HOLD, DemandKind.LAND)
        if is_climb and not was_climb:
            # as ArduPilot's init_z_controller: start from the present throttle and climb rate
            self._climb_i = self._throttle_out - self._hb
            self._v_tgt = -body.vd
            self._z_tgt = body.pd
            self._no_descent_s = 0.0
        if was_off and kind is not DemandKind.MOTORS_OFF:
            # arming: the target starts at the present attitude, the loops from rest
            self._qt = (body.qw, body.qx, body.qy, body.qz)
            self._wt = [0.0, 0.0, 0.0]
            for ax in self._axes:
                ax.reset()
            self.landed = False
        self.kind = kind

    def _noise_sample(self) -> float:
        """One standard normal from the pre-drawn block."""
        if self._noise_i >= _NOISE_BLOCK:
            self._noise = self._rng.standard_normal(_NOISE_BLOCK).tolist()
            self._noise_i = 0
        n = self._noise[self._noise_i]
        self._noise_i += 1
        return n

    def step(self, body: BodyState) -> tuple[float, Float3]:
        """One inner-loop step on the state ``body``: the thrust (N) and body torque (N·m) to hold."""
        dt = self._dt
        if self._start_throttle is not None:
            hold = ControlDemand(
                DemandKind.ATTITUDE_THROTTLE,
                q_body_to_ned=np.array([body.qw, body.qx, body.qy, body.qz]),
                throttle=self._start_throttle,
            )
            self._start(hold, body, self._start_throttle)
        pending = self._pending
        while pending and pending[0][0] <= body.t_s + 1e-9:
            self._apply(pending.popleft()[1], body)
        qw, qx, qy, qz = body.qw, body.qx, body.qy, body.qz
        g = self._gyro
        a_g = self._a_g
        g[0] += a_g * (body.wx - g[0])
        g[1] += a_g * (body.wy - g[1])
        g[2] += a_g * (body.wz - g[2])
        kind = self.kind
        if kind is DemandKind.MOTORS_OFF:
            self._qt = (qw, qx, qy, qz)
            self._wt = [0.0, 0.0, 0.0]
            for ax in self._axes:
                ax.reset()
            self._throttle_out = 0.0
            return 0.0, ZERO3

        # --- input shaping: move the target toward the demand (ArduPilot input_quaternion)
        dw, dx, dy, dz = self._qd
        tw, tx, ty, tz = self._qt
        wt = self._wt
        tc = self._tc
        if tc > 0.0:
            # error rotation conj(target) ⊗ demand, as a rotation vector in the target frame
            ew = tw * dw + tx * dx + ty * dy + tz * dz
            ex = tw * dx - tx * dw - ty * dz + tz * dy
            ey = tw * dy + tx * dz - ty * dw - tz * dx
            ez = tw * dz - tx * dy + ty * dx - tz * dw
            if ew < 0.0:
                ew, ex, ey, ez = -ew, -ex, -ey, -ez
            s = math.sqrt(ex * ex + ey * ey + ez * ez)
            k = 2.0 * math.atan2(s, ew) / s if s > 1e-12 else 2.0
            p_tc = 1.0 / tc
            acc = self._acc
            errors = (ex * k, ey * k, ez * k)
            for i in (0, 1, 2):
                a = acc[i]
                desired = _sqrt_controller(errors[i], p_tc, a, dt)
                if a > 0.0:
                    lo = wt[i] - a * dt
                    hi = wt[i] + a * dt
                    desired = lo if desired < lo else (hi if desired > hi else desired)
                wt[i] = desired
            # integrate the target by its body rates (exact exponential)
            ox, oy, oz = wt
            rate = math.sqrt(ox * ox + oy * oy + oz * oz)
            half = 0.5 * rate * dt
            if half > 1e-12:
                cw = math.cos(half)
                sn = math.sin(half) / rate
                rx, ry, rz = ox * sn, oy * sn, oz * sn
                tw, tx, ty, tz = (
                    tw * cw - tx * rx - ty * ry - tz * rz,
                    tw * rx + tx * cw + ty * rz - tz * ry,
                    tw * ry - tx * rz + ty * cw + tz * rx,
                    tw * rz + tx * ry - ty * rx + tz * cw,
                )
                inv = 1.0 / math.sqrt(tw * tw + tx * tx + ty * ty + tz * tz)
                tw, tx, ty, tz = tw * inv, tx * inv, ty * inv, tz * inv
        else:
            tw, tx, ty, tz = dw, dx, dy, dz
        self._qt = (tw, tx, ty, tz)

        # --- attitude P: error conj(q) ⊗ target as a body rotation vector, plus feed-forward
        ew = qw * tw + qx * tx + qy * ty + qz * tz
        ex = qw * tx - qx * tw - qy * tz + qz * ty
        ey = qw * ty + qx * tz - qy * tw - qz * tx
        ez = qw * tz - qx * ty + qy * tx - qz * tw
        if ew < 0.0:
            ew, ex, ey, ez = -ew, -ex, -ey, -ez
        s = math.sqrt(ex * ex + ey * ey + ez * ez)
        k = 2.0 * math.atan2(s, ew) / s if s > 1e-12 else 2.0
        kp = self._kp
        rmax = self._rmax
        axes = self._axes
        max_tq = self._max_tq
        torque = [0.0, 0.0, 0.0]
        acc = self._acc
        errors = (ex * k, ey * k, ez * k)
        if self._sqrt_p and tc > 0.0:
            # ArduPilot limits the correction's deceleration to half the shaping acceleration
            rate_sp = [_sqrt_controller(errors[i], kp[i], 0.5 * acc[i], dt) + wt[i] for i in (0, 1, 2)]
        else:
            rate_sp = [kp[i] * errors[i] + wt[i] for i in (0, 1, 2)]
        for i in (0, 1, 2):
            r_sp = rate_sp[i]
            lim = rmax[i]
            if lim > 0.0:
                r_sp = -lim if r_sp < -lim else (lim if r_sp > lim else r_sp)
            u = axes[i].update(r_sp, g[i], dt)
            u = -1.0 if u < -1.0 else (1.0 if u > 1.0 else u)
            torque[i] = u * max_tq[i]

        # --- collective: throttle directly, or the vertical velocity loop
        cos_tgt = 1.0 - 2.0 * (tx * tx + ty * ty)
        cos_tgt = 0.1 if cos_tgt < 0.1 else cos_tgt
        if kind is DemandKind.ATTITUDE_THROTTLE:
            thr = self._throttle
            if self._boost:
                cos_act = 1.0 - 2.0 * (qx * qx + qy * qy)
                inverted = min(max(10.0 * cos_act, 0.0), 1.0)
                thr = thr * inverted / cos_tgt
        else:
            thr = self._climb_loop(body.pd, body.vd, cos_tgt, dt)
        thr = 0.0 if thr < 0.0 else (1.0 if thr > 1.0 else thr)
        self._throttle_out = thr
        e_x = self._e
        thrust = self._thr_scale * ((1.0 - e_x) * thr + e_x * thr * thr)
        return thrust, (torque[0], torque[1], torque[2])

    def _climb_loop(self, pd: float, vd: float, cos_tgt: float, dt: float) -> float:
        """Altitude P → climb-rate PI with believed-hover feed-forward; also runs the land detector."""
        v_meas = -vd
        if self._noise_std > 0.0:
            v_meas += self._noise_std * self._noise_sample()
        cmd = self._climb_cmd
        step = self._climb_acc * dt
        dv = cmd - self._v_tgt
        dv = -step if dv < -step else (step if dv > step else dv)
        v_tgt = self._v_tgt + dv
        self._v_tgt = v_tgt
        # the altitude target moves with the shaped climb rate, kept within a leash of the vehicle
        z_tgt = self._z_tgt - v_tgt * dt
        leash = self._leash
        z_tgt = pd - leash if z_tgt < pd - leash else (pd + leash if z_tgt > pd + leash else z_tgt)
        self._z_tgt = z_tgt
        err = v_tgt + self._climb_kpos * (pd - z_tgt) - v_meas
        hb = self._hb
        scale = hb / GRAVITY_M_S2  # throttle per m/s² as the autopilot believes
        thr = hb + scale * (self._climb_kp * err + dv / dt) + self._climb_i
        if self._climb_boost:
            thr /= cos_tgt
        # integrate unless saturated in the same direction (anti-windup)
        if not ((thr >= 1.0 and err > 0.0) or (thr <= 0.0 and err < 0.0)):
            self._climb_i += scale * self._climb_ki * err * dt
        if self.kind is DemandKind.LAND:
            if v_meas > 0.5 * cmd:  # not descending at half the asked rate
                self._no_descent_s += dt
                if self._no_descent_s >= self.params.land_detect_s:
                    self.landed = True
                    self.kind = DemandKind.MOTORS_OFF
            else:
                self._no_descent_s = 0.0
        return thr
