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
throttle learning (``MOT_HOVER_LEARN``), no motor mixing or saturation priority
beyond clipping each axis. The loop's state lives in a float64 array stepped by the numba kernels
of ``sitl.plant_kernels``; ``FlightController.advance`` runs many steps of inner loop, wind and
vehicle in one kernel call between the events that need Python.
"""

from __future__ import annotations

import collections
import enum
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from companion.errors import ConfigError
from companion.geometry import GRAVITY_M_S2
from sitl import plant_kernels as pk
from sitl.interfaces import ControlDemand, DemandKind
from sitl.vehicle import DEFAULT_DT_S, ZERO3, Float3, Vehicle, VehicleParams
from sitl.wind import Wind

_NOISE_BLOCK = 1024
_DEG = math.pi / 180.0
_KIND_CODE = {
    DemandKind.MOTORS_OFF: pk.K_MOTORS_OFF,
    DemandKind.ATTITUDE_THROTTLE: pk.K_ATTITUDE_THROTTLE,
    DemandKind.ATTITUDE_CLIMB_RATE: pk.K_ATTITUDE_CLIMB_RATE,
    DemandKind.LEVEL_HOLD: pk.K_LEVEL_HOLD,
    DemandKind.LAND: pk.K_LAND,
}
_KIND_OF_CODE = {code: kind for kind, code in _KIND_CODE.items()}


class Flavour(enum.Enum):
    """Which autopilot the inner loop emulates."""

    ARDUPILOT = "ardupilot"
    PX4 = "px4"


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
    linearisation ``MOT_THST_EXPO`` against the SITL's ``propExpo``) is folded into it; the battery's
    sag over a flight (``VehicleParams.battery_sag_fraction``) scales it in the inner loop's step.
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
    ``flavour`` is informational (for the MAVLink side, which maps its thrust to a climb rate).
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

        Fitted to step responses recorded on ArduCopter SITL, with the default ``VehicleParams``
        torque scale. Two values differ from ArduCopter's parameters because the emulation's
        simpler plant needs them to give the recorded responses: the yaw shaping acceleration
        (``ATC_ACCEL_Y_MAX``'s default makes the yaw rise too fast here) and a demand delay of one
        loop, which with the motors' lag gives the recorded thrust delay. The recorded figures and
        the emulation's are asserted in ``tests/sitl/test_flight_controller.py`` (``..._matches_the_
        measured_sitl``). The PX4 flavour was not fitted to any recording.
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
        0.7 m/s. The emulation's step figures on the default vehicle are pinned by
        ``tests/sitl/test_flight_controller.py::test_that_px4_step_figures_are_documented``; they
        have not been compared with a real PX4 SITL.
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
            land_speed_m_s=0.7,
        )


def _alpha(cutoff_hz: float, dt_s: float) -> float:
    """The one-pole low-pass coefficient of ``cutoff_hz`` at step ``dt_s`` (1 = filter off)."""
    if cutoff_hz <= 0.0:
        return 1.0
    rc = 1.0 / (2.0 * math.pi * cutoff_hz)
    return dt_s / (dt_s + rc)


def _axis_params(pid: RatePid, dt_s: float) -> list[float]:
    """One rate-PID axis as the kernel's constants (``plant_kernels.AP_*`` order)."""
    return [
        pid.p,
        pid.i,
        pid.d,
        pid.ff,
        pid.imax,
        _alpha(pid.target_filter_hz, dt_s),
        _alpha(pid.error_filter_hz, dt_s),
        _alpha(pid.d_filter_hz, dt_s),
        1.0 if pid.d_on_measurement else 0.0,
    ]


class FlightController:
    """The inner loop at a fixed step: ``command`` queues a demand, ``step`` returns thrust and torque.

    A demand commanded at ``t_s`` takes effect at the first step at or after
    ``t_s + demand_delay_s``. ``step(vehicle)`` reads the vehicle's state at its ``t_s`` and returns
    ``(thrust_n, (tx, ty, tz))`` to hold over the next step. In ``LAND`` the loop disarms
    (``landed`` becomes true, motors off) once the vehicle has not descended for
    ``land_detect_s`` despite being asked to — a simplification of the autopilots' land detectors.

    It starts with the motors off; with ``initial_throttle`` it starts armed instead (a start in
    the air), holding the attitude it finds at its first step at that throttle until a demand
    acts. ``reset`` starts it flying a given demand at once. ``advance`` flies the vehicle in the
    wind for many steps at once, exactly as ``step`` + ``Vehicle.step`` + ``Wind.step`` would.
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
        curve = params.thrust_curve
        c = np.zeros(pk.FP_N)
        c[pk.Q_DT] = dt_s
        c[pk.Q_MAX_TQ : pk.Q_MAX_TQ + 3] = vehicle.max_torque_frd_nm
        c[pk.Q_EXPO] = curve.expo
        c[pk.Q_THR_SCALE] = vehicle.weight_n / curve.fraction(curve.true_hover_throttle)
        c[pk.Q_HB] = params.believed_hover_throttle
        c[pk.Q_TC] = params.input_tc_s
        c[pk.Q_ACC : pk.Q_ACC + 3] = params.shaping_accel_max_rad_s2
        c[pk.Q_KP : pk.Q_KP + 3] = params.angle_p
        c[pk.Q_SQRT_P] = 1.0 if params.angle_p_sqrt_limited else 0.0
        c[pk.Q_RMAX : pk.Q_RMAX + 3] = params.rate_max_rad_s
        c[pk.Q_A_G] = _alpha(params.gyro_filter_hz, dt_s)
        c[pk.Q_BOOST] = 1.0 if params.angle_boost else 0.0
        c[pk.Q_CLIMB_BOOST] = 1.0 if params.climb_tilt_compensation else 0.0
        c[pk.Q_NOISE_STD] = params.climb_rate_noise_std_m_s
        c[pk.Q_CLIMB_ACC] = params.climb_accel_max_m_s2
        c[pk.Q_LEASH] = params.climb_pos_error_max_m
        c[pk.Q_CLIMB_KPOS] = params.climb_pos_p_1_s
        c[pk.Q_CLIMB_KP] = params.climb_p_1_s
        c[pk.Q_CLIMB_KI] = params.climb_i_1_s2
        c[pk.Q_LAND_DETECT] = params.land_detect_s
        c[pk.Q_SAG_RATE] = vehicle.battery_sag_fraction / vehicle.battery_sag_duration_s
        c[pk.Q_SAG_MAX] = vehicle.battery_sag_fraction
        for i, pid in enumerate((params.rate_roll, params.rate_pitch, params.rate_yaw)):
            start = pk.Q_AXIS + i * pk.AXIS_PARAM_N
            c[start : start + pk.AXIS_PARAM_N] = _axis_params(pid, dt_s)
        self._p = c
        s = np.zeros(pk.FS_N)
        s[pk.F_KIND] = pk.K_MOTORS_OFF
        s[pk.F_QD] = 1.0  # the demanded attitude and the target start level
        s[pk.F_QT] = 1.0
        s[pk.F_NOISE_I] = _NOISE_BLOCK  # used up: the first sample draws a block
        self._s = s
        self._noise = np.empty(0)
        # (due time, demand as plant_kernels.D_* floats), in the order commanded
        self._pending: collections.deque[tuple[float, NDArray[np.float64]]] = collections.deque()
        self._no_demand = np.zeros(pk.DEMAND_N)  # the kernel's argument when none is queued
        self._start_throttle = initial_throttle

    @property
    def dt_s(self) -> float:
        """The fixed step in seconds."""
        return self._dt

    @property
    def kind(self) -> DemandKind:
        """The kind of the demand being flown (``MOTORS_OFF`` once disarmed)."""
        return _KIND_OF_CODE[int(self._s[pk.F_KIND])]

    @property
    def landed(self) -> bool:
        """Whether ``LAND`` has detected the touch-down and disarmed."""
        return self._s.item(pk.F_LANDED) != 0.0

    @property
    def throttle_out(self) -> float:
        """The normalised throttle sent to the motors at the last step (after boost, clipped)."""
        return self._s.item(pk.F_THROTTLE_OUT)

    @property
    def attitude_target(self) -> tuple[float, float, float, float]:
        """The shaped attitude target (w, x, y, z) the attitude P loop tracks."""
        w, x, y, z = self._s[pk.F_QT : pk.F_QT + 4].tolist()
        return (w, x, y, z)

    def command(self, demand: ControlDemand, t_s: float) -> None:
        """Queue ``demand``, received at ``t_s``; it acts after ``demand_delay_s``."""
        self._pending.append((t_s + self.params.demand_delay_s, self._demand_row(demand)))

    def reset(self, demand: ControlDemand, vehicle: Vehicle, throttle: float | None = None) -> None:
        """Start already flying ``demand`` (no delay) from ``vehicle``'s state, loops at rest.

        ``throttle`` is the throttle the motors hold now (default: the true hover throttle), from
        which the climb-rate loop starts.
        """
        self._pending.clear()
        self._start(demand, vehicle, throttle)

    def _start(self, demand: ControlDemand, vehicle: Vehicle, throttle: float | None) -> None:
        """Arm straight into ``demand`` with the motors at ``throttle`` (default the true hover)."""
        self._start_throttle = None
        s = self._s
        s[pk.F_KIND] = pk.K_MOTORS_OFF
        s[pk.F_THROTTLE_OUT] = self.params.thrust_curve.true_hover_throttle if throttle is None else throttle
        pk.apply_demand(s, self._p, self._demand_row(demand), vehicle._s)

    def _demand_row(self, demand: ControlDemand) -> NDArray[np.float64]:
        """``demand`` as the kernels queue it (``plant_kernels.D_*``): what it asks of each loop."""
        kind = demand.kind
        q = (1.0, 0.0, 0.0, 0.0)
        has_q = True
        if kind in (DemandKind.LEVEL_HOLD, DemandKind.LAND):
            h = 0.5 * demand.yaw_rad
            q = (math.cos(h), 0.0, 0.0, math.sin(h))
        elif kind is DemandKind.MOTORS_OFF:
            has_q = False
        else:
            w, x, y, z = np.asarray(demand.q_body_to_ned, dtype=np.float64).tolist()
            n = math.sqrt(w * w + x * x + y * y + z * z)
            has_q = n > 0.0 and math.isfinite(n)
            if has_q:
                q = (w / n, x / n, y / n, z / n)
        if kind is DemandKind.LEVEL_HOLD:
            climb = 0.0
        elif kind is DemandKind.LAND:
            rate = float(demand.climb_rate_m_s)
            climb = rate if rate < 0.0 else -self.params.land_speed_m_s
        else:
            climb = float(demand.climb_rate_m_s)
        # in the order of D_KIND, D_Q (4), D_HAS_Q, D_THROTTLE, D_CLIMB_CMD
        row = (_KIND_CODE[kind], *q, 1.0 if has_q else 0.0, float(demand.throttle), climb)
        return np.array(row, dtype=np.float64)

    def _begin_step(self, vehicle: Vehicle) -> None:
        """A step's Python part, before its kernel: arm at the first step, apply due demands, draw noise."""
        if self._start_throttle is not None:
            hold = ControlDemand(
                DemandKind.ATTITUDE_THROTTLE,
                q_body_to_ned=np.array([vehicle.qw, vehicle.qx, vehicle.qy, vehicle.qz]),
                throttle=self._start_throttle,
            )
            self._start(hold, vehicle, self._start_throttle)
        pending = self._pending
        s = self._s
        t = vehicle.t_s
        while pending and pending[0][0] <= t + 1e-9:
            pk.apply_demand(s, self._p, pending.popleft()[1], vehicle._s)
        if s[pk.F_NOISE_I] >= self._noise.shape[0] and pk.needs_noise(s, self._p):
            self._noise = self._rng.standard_normal(_NOISE_BLOCK)
            s[pk.F_NOISE_I] = 0.0

    def step(self, vehicle: Vehicle) -> tuple[float, Float3]:
        """One inner-loop step on ``vehicle``'s state: the thrust (N) and body torque (N·m) to hold."""
        self._begin_step(vehicle)
        thrust, tx, ty, tz = pk.fc_step(self._s, self._p, vehicle._s, self._noise)
        return thrust, (tx, ty, tz)

    def advance(
        self,
        vehicle: Vehicle,
        wind: Wind,
        n_steps: int,
        stop_before_s: float = math.inf,
        stop_after_s: float = math.inf,
        stop_beyond_m: float = math.inf,
        origin_ned_m: Float3 = ZERO3,
    ) -> int:
        """Fly ``vehicle`` in ``wind`` for up to ``n_steps`` steps; the number of steps flown.

        Each step is ``vehicle.step(*self.step(vehicle), wind.step())``, bit for bit, with the same
        draws from the generators. At least one step is flown; it stops before a later step that
        starts at ``t`` with ``t + 1e-9 ≥ stop_before_s`` (a caller's event due at that step), and
        after a step that ends at ``t`` with ``t + 1e-12 ≥ stop_after_s`` or with the vehicle not
        within ``stop_beyond_m`` of ``origin_ned_m`` (``plant_kernels.beyond``; also when the state
        is not finite).
        """
        on, oe, od = (float(x) for x in origin_ned_m)
        done = 0
        while done < n_steps:
            if done > 0 and vehicle.t_s + 1e-9 >= stop_before_s:
                break
            self._begin_step(vehicle)
            wind.refill()
            pending = self._pending
            due, demand = pending[0] if pending else (math.inf, self._no_demand)
            next_due = pending[1][0] if len(pending) > 1 else math.inf
            k, ended, applied = pk.advance(
                n_steps - done,
                stop_before_s,
                stop_after_s,
                on,
                oe,
                od,
                stop_beyond_m,
                due,
                demand,
                next_due,
                vehicle._s,
                vehicle._buf,
                vehicle._p,
                self._s,
                self._p,
                self._noise,
                wind._s,
                wind._p,
                wind._block,
            )
            if applied:
                pending.popleft()
            done += k
            if ended:
                break
        return done
