"""Error-state EKF on filterpy: attitude, gyro bias, NED velocity, height, baro and accel biases.

Nominal state ``(q, b_g, v, p_d, b_baro, b_a)``: attitude (body → NED), gyro bias (FRD), NED
velocity, down position of the NED origin frame, barometer altitude bias, accelerometer bias (FRD).
Error state (14): ``δx = (δθ, δb_g, δv, δp_d, δb_baro, δb_a)`` with the multiplicative, body-frame
attitude error ``R_true = R · exp(δθ×)``; after every correction the error is injected into the
nominal state and reset to zero (Solà 2017, "Quaternion kinematics for the error-state Kalman
filter", §6–7). ``filterpy.kalman.ExtendedKalmanFilter`` holds ``P`` and does the covariance
algebra (``predict``: ``P ← F P Fᵀ + Q``; ``update``: Joseph form); the nominal propagation,
Jacobians and residuals are here.

Process model, at IMU rate (the rotor-drag model of the paper's experiments, §7; Leishman, Macdonald,
Beard & McLain 2014, "Quadrotors and accelerometers"):

    Ṙ = R (ω_m − b_g)×,   v̇ = R a_b + g e3,   a_b = (−k V_x, −k V_y, f_z − b_az),   V = Rᵀ v,
    ṗ_d = v_d,   ḃ_g, ḃ_a, ḃ_baro: random walks.

The accelerometer's body z axis is the collective-thrust input: ``f_z = −T/m − k_z V_z`` with the
thrust unknown, so ``f_z − b_az`` is integrated as measured (``T/m`` is reported as
``thrust_accel_m_s2``, using the vertical drag ``k_z``). Its x and y axes are *not* integrated:
they are the drag measurement ``f_xy = −k V_xy + b_a,xy``, which makes the body-frame horizontal
velocity observable without GPS, and the roll/pitch (and their gyro biases) observable through
the velocity dynamics ``v̇_xy ≈ g·tilt − k v_xy``.

Observability, what the filter cannot know by itself (see the tests for the figures):
- yaw and the gyro's z bias: no heading reference; ``update_at_rest`` (gyro reads its bias) or the
  autopilot's attitude fix them; otherwise yaw drifts with the residual z bias;
- the accelerometer's x/y bias against a constant velocity: separated by an episode of known
  velocity (at rest before take-off, ``update_at_rest``), by heading changes, by the autopilot's
  velocity, or by its attitude (a known tilt pins ``v̇``); a bias ``b`` left unknown biases the
  velocity by ``b/k`` (0.05 m/s² → 0.13 m/s);
- baro bias against height: separated only by the initial height (the first baro sample is
  aligned to it); the bias then drifts as the random walk allows;
- wind: the drag measures the *air-relative* velocity; the filter has no wind state.

Robustness: every input is checked (shape, finiteness, sensor range, timestamps, and for the IMU a
jump from the previous sample that the airframe cannot make); a bad sample is rejected and counted
and leaves the state untouched; innovations beyond a χ² gate are rejected too. After
``gate_override_count`` consecutive rejections of one channel the filter takes it that its own state
is wrong, not the sensor: it scales up the variance of the states that channel observes most
directly (velocity for the drag, height for the baro, ...) until the innovation is about one sigma
(a soft reset of those states to the measurement) and fuses, and keeps doing so for each sample of
that channel until one passes the gate again, so the filter cannot lock itself out.

Time is only ever taken from the samples; nothing here reads a clock or draws random numbers, so
the same inputs give the same outputs.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, fields

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from numpy.typing import ArrayLike, NDArray
from scipy.special import gammainccinv

from companion.atmosphere import ISA_SEA_LEVEL_PRESSURE_PA, ISA_SEA_LEVEL_TEMPERATURE_K, isa_altitude_m
from companion.errors import ConfigError
from companion.estimation.state_history import (
    Float4,
    StateHistory,
    quat_conj,
    quat_exp,
    quat_log,
    quat_mul,
    quat_mul_exp,
    quat_to_matrix,
    quat_unit,
)
from companion.geometry import GRAVITY_M_S2, Mat3, Quat, Vec3, euler_to_quat
from companion.measurements import BaroSample, ImuSample

__all__ = [
    "Channel",
    "ChannelCounts",
    "Ekf",
    "EkfConfig",
    "EkfCounters",
    "EkfState",
    "Outcome",
    "attitude_from_gravity",
]

N_ERR = 14
TH, BG, VEL, PD, BB, BA = slice(0, 3), slice(3, 6), slice(6, 9), 9, 10, slice(11, 14)
_TIME_EPS_S = 1e-9
_MAX_SPEED_M_S = 100.0  # an autopilot velocity beyond this is out of range
_BARO_PA_PER_M = 12.0  # |dp/dh| at sea level (ISA), for the default noise figures below
_EYE3 = np.eye(3)
_ZERO_Z = np.zeros(0)


def _skew(x: NDArray[np.float64] | tuple[float, float, float]) -> Mat3:
    """The matrix ``x×``."""
    a, b, c = float(x[0]), float(x[1]), float(x[2])
    return np.array([[0.0, -c, b], [c, 0.0, -a], [-b, a, 0.0]])


def attitude_from_gravity(accel_frd_m_s2: ArrayLike, yaw_rad: float = 0.0) -> Quat:
    """The attitude at rest from the accelerometer (``f = −g Rᵀ e3``: roll, pitch) and a given yaw."""
    f = np.asarray(accel_frd_m_s2, dtype=np.float64).reshape(3)
    roll = math.atan2(-float(f[1]), -float(f[2]))
    pitch = math.atan2(float(f[0]), math.hypot(float(f[1]), float(f[2])))
    return euler_to_quat(roll, pitch, yaw_rad)


@dataclass(frozen=True)
class EkfConfig:
    """Noise, model and robustness parameters; defaults match ``sitl.sensors`` (ICM-42688-P, MS5611).

    Densities follow the IEEE 952 conventions of ``sitl.sensors``. The baro figures are the
    MS5611's in metres at sea level (12 Pa/m): 1.2 Pa → 0.10 m white noise; its thermal drift
    (4 Pa steady-state std, 300 s correlation) becomes a random walk of the same short-term growth,
    ``√(2σ²/τ)`` (no mean reversion, so a wrong QNH does not decay away).
    """

    imu_rate_hz: float = 200.0  # nominal, for the per-sample noise of the accelerometer updates
    gyro_noise_density_rad_s_rt_hz: float = 4.9e-5
    gyro_bias_random_walk_rad_s2_rt_hz: float = 2.0e-5
    accel_noise_density_m_s2_rt_hz: float = 6.9e-4
    accel_bias_random_walk_m_s3_rt_hz: float = 3.0e-4
    # rotor drag: f_xy = −k V_xy, and −k_z V_z along body z (1/s); SITL vehicle: 0.39, 0.36
    rotor_drag_1_s: float = 0.39
    vertical_drag_1_s: float = 0.36
    drag_model_std_m_s2: float = 0.02  # per-sample model error of f_xy (vibration, drag misfit)
    horizontal_accel_noise_m_s2_rt_hz: float = 0.05  # unmodelled horizontal forces (gusts)
    # barometer: altitude = ISA(pressure) − origin_altitude_m = −p_d + b_baro
    baro_noise_std_m: float = 1.2 / _BARO_PA_PER_M
    baro_bias_random_walk_m_rt_s: float = 4.0 / _BARO_PA_PER_M * math.sqrt(2.0 / 300.0)
    baro_align_on_first_sample: bool = True  # the first baro sample sets b_baro (height as given)
    sea_level_pressure_pa: float = ISA_SEA_LEVEL_PRESSURE_PA
    sea_level_temperature_k: float = ISA_SEA_LEVEL_TEMPERATURE_K
    origin_altitude_m: float = 0.0
    baro_min_pressure_pa: float = 30_000.0  # ≈ 9 km
    baro_max_pressure_pa: float = 110_000.0
    # at rest (landed, disarmed): v = 0, gyro = b_g, f = −g Rᵀ e3 + b_a
    at_rest_velocity_std_m_s: float = 0.005
    # the autopilot's own estimates (ATTITUDE_QUATERNION, LOCAL_POSITION_NED), off by default
    fuse_autopilot_attitude: bool = False
    autopilot_tilt_std_rad: float = math.radians(0.5)
    autopilot_yaw_std_rad: float = math.radians(2.0)
    fuse_autopilot_velocity: bool = False
    autopilot_velocity_std_m_s: float = 0.1
    # initial uncertainty (the initial state is given to the constructor)
    initial_tilt_std_rad: float = math.radians(2.0)
    initial_yaw_std_rad: float = math.radians(0.1)  # the initial heading defines the NED frame
    initial_gyro_bias_std_rad_s: float = 5.0e-3
    initial_velocity_std_m_s: float = 0.05
    initial_down_std_m: float = 0.01
    initial_accel_bias_std_m_s2: float = 0.05
    initial_baro_bias_std_m: float = 0.5  # used when baro_align_on_first_sample is off
    # robustness
    gyro_limit_rad_s: float = math.radians(2000.0)
    accel_limit_m_s2: float = 16.0 * GRAVITY_M_S2
    max_imu_gap_s: float = 0.25  # a longer step between IMU samples is a time jump
    # a jump between consecutive samples beyond these is a glitch (this airframe: ≈ 2.4 rad/s and
    # ≈ 1 g per 5 ms at most); after 3 in a row the new level is believed
    gyro_max_step_rad_s: float = 10.0
    accel_max_step_m_s2: float = 60.0
    max_measurement_delay_s: float = 0.5  # baro/autopilot samples older (or newer) than this
    gate_sigma: float = 5.0  # χ² gate with the tail probability of a one-dimensional gate_sigma
    gate_override_count: int = 100  # consecutive gated samples of one channel before recovering
    # state history (for exposure instants, derotation, prediction to the setpoint's time)
    history_capacity: int = 512
    history_max_prediction_s: float = 0.5

    def __post_init__(self) -> None:
        """Check every numeric field, naming the bad one."""
        owner = type(self).__name__
        positive = {
            "imu_rate_hz",
            "baro_noise_std_m",
            "at_rest_velocity_std_m_s",
            "autopilot_tilt_std_rad",
            "autopilot_yaw_std_rad",
            "autopilot_velocity_std_m_s",
            "initial_tilt_std_rad",
            "initial_yaw_std_rad",
            "initial_gyro_bias_std_rad_s",
            "initial_velocity_std_m_s",
            "initial_down_std_m",
            "initial_accel_bias_std_m_s2",
            "initial_baro_bias_std_m",
            "sea_level_pressure_pa",
            "sea_level_temperature_k",
            "baro_min_pressure_pa",
            "gyro_limit_rad_s",
            "accel_limit_m_s2",
            "max_imu_gap_s",
            "gyro_max_step_rad_s",
            "accel_max_step_m_s2",
            "max_measurement_delay_s",
            "gate_sigma",
            "rotor_drag_1_s",
        }
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool):
                continue
            if f.name in ("gate_override_count", "history_capacity"):
                if not (isinstance(value, int) and value >= 2):
                    raise ConfigError(owner, f.name, f"must be an integer >= 2, got {value!r}")
                continue
            if not (isinstance(value, float | int) and math.isfinite(value)):
                raise ConfigError(owner, f.name, f"must be a finite number, got {value!r}")
            if f.name == "origin_altitude_m":
                continue
            if f.name in positive and value <= 0.0:
                raise ConfigError(owner, f.name, f"must be > 0, got {value!r}")
            if value < 0.0:
                raise ConfigError(owner, f.name, f"must be >= 0, got {value!r}")
        if self.baro_max_pressure_pa <= self.baro_min_pressure_pa:
            raise ConfigError(owner, "baro_max_pressure_pa", "must be above baro_min_pressure_pa")


class Outcome(enum.Enum):
    """What became of one input."""

    ACCEPTED = "accepted"
    MALFORMED = "malformed"  # wrong shape or type
    NON_FINITE = "non_finite"  # NaN or ±inf anywhere, timestamp included
    OUT_OF_RANGE = "out_of_range"  # beyond the sensor's range, or an impossible jump from the last
    BAD_TIME = "bad_time"  # not after the filter's time, too old, or a jump not yet confirmed
    GATED = "gated"  # innovation beyond the χ² gate
    NUMERICAL = "numerical"  # the update would have produced a non-finite state (state kept)
    DISABLED = "disabled"  # this fusion is off in the config
    TIME_RESET = "time_reset"  # an IMU time jump confirmed by a second sample: time re-anchored


class Channel(enum.Enum):
    """The inputs the filter counts separately."""

    IMU = "imu"  # the prediction
    ACCEL = "accel"  # the drag measurement
    AT_REST = "at_rest"
    BARO = "baro"
    AUTOPILOT_ATTITUDE = "autopilot_attitude"
    AUTOPILOT_VELOCITY = "autopilot_velocity"


@dataclass(frozen=True)
class ChannelCounts:
    """How many inputs of one channel ended each way."""

    accepted: int = 0
    malformed: int = 0
    non_finite: int = 0
    out_of_range: int = 0
    bad_time: int = 0
    gated: int = 0
    numerical: int = 0
    disabled: int = 0
    time_reset: int = 0

    @property
    def rejected(self) -> int:
        """Every input not used (disabled ones excluded)."""
        return (
            self.malformed + self.non_finite + self.out_of_range + self.bad_time + self.gated + self.numerical
        )


@dataclass(frozen=True)
class EkfCounters:
    """Per-channel counts, plus the gate overrides (gated samples fused in a lock-out recovery)."""

    imu: ChannelCounts
    accel: ChannelCounts
    at_rest: ChannelCounts
    baro: ChannelCounts
    autopilot_attitude: ChannelCounts
    autopilot_velocity: ChannelCounts
    gate_overrides: int

    @property
    def rejected(self) -> int:
        """Inputs rejected over all channels."""
        return sum(
            c.rejected
            for c in (
                self.imu,
                self.accel,
                self.at_rest,
                self.baro,
                self.autopilot_attitude,
                self.autopilot_velocity,
            )
        )


@dataclass(frozen=True)
class EkfState:
    """The estimate at ``t_s`` with one-sigma uncertainties (attitude error in body axes)."""

    t_s: float
    q_body_to_ned: Quat
    omega_frd_rad_s: Vec3  # the last bias-corrected body rate
    gyro_bias_frd_rad_s: Vec3
    v_ned_m_s: Vec3
    down_m: float
    baro_bias_m: float
    accel_bias_frd_m_s2: Vec3
    thrust_accel_m_s2: float  # T/m from the last accelerometer z sample and the vertical drag
    attitude_std_rad: Vec3
    gyro_bias_std_rad_s: Vec3
    v_std_ned_m_s: Vec3
    down_std_m: float
    accel_bias_std_frd_m_s2: Vec3
    baro_bias_std_m: float
    covariance: NDArray[np.float64] = field(repr=False)  # the 14×14 error-state covariance

    @property
    def altitude_m(self) -> float:
        """Height above the NED origin (``−p_d``)."""
        return -self.down_m

    @property
    def R_body_to_ned(self) -> Mat3:
        """The attitude as a rotation matrix."""
        w, x, y, z = (float(c) for c in self.q_body_to_ned)
        return quat_to_matrix((w, x, y, z))


# the states whose variance a channel's gate recovery widens: what it observes most directly
_RECOVERY_STATES: dict[Channel, list[int]] = {
    Channel.ACCEL: [6, 7, 8],
    Channel.AT_REST: [6, 7, 8, 3, 4, 5],
    Channel.BARO: [PD],
    Channel.AUTOPILOT_ATTITUDE: [0, 1, 2],
    Channel.AUTOPILOT_VELOCITY: [6, 7, 8],
}


def _chi2_threshold(dof: int, gate_sigma: float) -> float:
    """The χ² quantile of ``dof`` degrees of freedom at the two-sided tail of a ``gate_sigma`` gate."""
    p = math.erfc(gate_sigma / math.sqrt(2.0))
    return float(2.0 * gammainccinv(0.5 * dof, p))


class Ekf:
    """The error-state EKF (model in the module docstring); one verb per input, time from the samples.

    ``predict(imu)`` then ``update_accel(imu)`` (in flight) or ``update_at_rest(imu)`` (landed) for
    each IMU sample, or ``step_imu(imu, at_rest)`` for both; ``update_baro``,
    ``update_autopilot_attitude`` and ``update_autopilot_velocity`` whenever such a sample arrives
    (they may be up to ``max_measurement_delay_s`` old: they are compared with the state history at
    their own instant). Every method returns an ``Outcome`` and never raises on a bad sample.
    """

    def __init__(
        self,
        config: EkfConfig,
        t0_s: float,
        q0_body_to_ned: ArrayLike,
        v0_ned_m_s: ArrayLike = (0.0, 0.0, 0.0),
        down0_m: float = 0.0,
        gyro_bias0_frd_rad_s: ArrayLike = (0.0, 0.0, 0.0),
    ) -> None:
        c = config
        self.config = c
        try:
            q0 = np.asarray(q0_body_to_ned, dtype=np.float64).reshape(4)
            v0 = np.asarray(v0_ned_m_s, dtype=np.float64).reshape(3)
            bg0 = np.asarray(gyro_bias0_frd_rad_s, dtype=np.float64).reshape(3)
        except (TypeError, ValueError) as exc:
            raise ConfigError("Ekf", "initial state", f"needs a 4-quaternion and 3-vectors: {exc}") from exc
        values = [t0_s, down0_m, *q0.tolist(), *v0.tolist(), *bg0.tolist()]
        if not all(math.isfinite(x) for x in values) or float(q0 @ q0) == 0.0:
            raise ConfigError("Ekf", "initial state", f"must be finite with a non-zero quaternion: {values}")
        self._t = float(t0_s)
        self._q: Float4 = quat_unit((float(q0[0]), float(q0[1]), float(q0[2]), float(q0[3])))
        self._bg = bg0.copy()
        self._v = v0.copy()
        self._pd = float(down0_m)
        self._bb = 0.0
        self._ba = np.zeros(3)
        self._omega = np.zeros(3)
        self._fz = -GRAVITY_M_S2
        self._baro_aligned = not c.baro_align_on_first_sample
        self._jump_t: float | None = None
        self._last_gyro: NDArray[np.float64] | None = None
        self._last_accel = np.zeros(3)
        self._glitch_run = 0

        kf = ExtendedKalmanFilter(dim_x=N_ERR, dim_z=1)
        kf.x = np.zeros(N_ERR)
        p0 = np.zeros(N_ERR)
        p0[0:2] = c.initial_tilt_std_rad**2
        p0[2] = c.initial_yaw_std_rad**2
        p0[BG] = c.initial_gyro_bias_std_rad_s**2
        p0[VEL] = c.initial_velocity_std_m_s**2
        p0[PD] = c.initial_down_std_m**2
        p0[BB] = c.initial_baro_bias_std_m**2 if self._baro_aligned else 0.0
        p0[BA] = c.initial_accel_bias_std_m_s2**2
        kf.P = np.diag(p0)
        self._kf = kf

        # constant parts of the transition and the process noise (per second)
        self._q_diag = np.zeros(N_ERR)
        self._q_diag[TH] = c.gyro_noise_density_rad_s_rt_hz**2
        self._q_diag[BG] = c.gyro_bias_random_walk_rad_s2_rt_hz**2
        self._q_diag[BB] = c.baro_bias_random_walk_m_rt_s**2
        self._q_diag[BA] = c.accel_bias_random_walk_m_s3_rt_hz**2
        self._q_vel_body = np.array(
            [c.horizontal_accel_noise_m_s2_rt_hz**2] * 2 + [c.accel_noise_density_m_s2_rt_hz**2]
        )
        sigma_f2 = c.accel_noise_density_m_s2_rt_hz**2 * c.imu_rate_hz
        self._r_accel = np.eye(2) * (sigma_f2 + c.drag_model_std_m_s2**2)
        sigma_g2 = c.gyro_noise_density_rad_s_rt_hz**2 * c.imu_rate_hz
        self._r_rest = np.diag(
            [c.at_rest_velocity_std_m_s**2] * 3 + [sigma_g2] * 3 + [sigma_f2 + c.drag_model_std_m_s2**2] * 3
        )
        self._r_baro = np.array([[c.baro_noise_std_m**2]])
        self._r_att = np.diag([c.autopilot_tilt_std_rad**2] * 2 + [c.autopilot_yaw_std_rad**2])
        self._r_vel = np.eye(3) * c.autopilot_velocity_std_m_s**2
        self._gate = {m: _chi2_threshold(m, c.gate_sigma) for m in (1, 2, 3, 9)}
        self._gated_run = dict.fromkeys(Channel, 0)
        self._counts = {ch: dict.fromkeys(Outcome, 0) for ch in Channel}
        self._gate_overrides = 0

        self.history = StateHistory(
            capacity=c.history_capacity,
            max_extrapolation_s=2.0 / c.imu_rate_hz,
            max_prediction_s=c.history_max_prediction_s,
            max_gap_s=c.max_imu_gap_s,
        )
        self.history._record(self._t, self._q, (0.0, 0.0, 0.0), self._v3(), self._pd)

    # --- outputs -----------------------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        """The filter's time: that of the last IMU sample predicted."""
        return self._t

    def state(self) -> EkfState:
        """A snapshot of the estimate."""
        P = np.array(self._kf.P, dtype=np.float64)
        sd = np.sqrt(np.maximum(np.diag(P), 0.0))
        V = quat_to_matrix(self._q).T @ self._v
        return EkfState(
            t_s=self._t,
            q_body_to_ned=np.array(self._q),
            omega_frd_rad_s=self._omega.copy(),
            gyro_bias_frd_rad_s=self._bg.copy(),
            v_ned_m_s=self._v.copy(),
            down_m=self._pd,
            baro_bias_m=self._bb,
            accel_bias_frd_m_s2=self._ba.copy(),
            thrust_accel_m_s2=-(self._fz - float(self._ba[2])) - self.config.vertical_drag_1_s * float(V[2]),
            attitude_std_rad=sd[TH].copy(),
            gyro_bias_std_rad_s=sd[BG].copy(),
            v_std_ned_m_s=sd[VEL].copy(),
            down_std_m=float(sd[PD]),
            accel_bias_std_frd_m_s2=sd[BA].copy(),
            baro_bias_std_m=float(sd[BB]),
            covariance=P,
        )

    @property
    def counters(self) -> EkfCounters:
        """What became of every input so far."""

        def counts(ch: Channel) -> ChannelCounts:
            return ChannelCounts(**{o.value: n for o, n in self._counts[ch].items()})

        return EkfCounters(
            imu=counts(Channel.IMU),
            accel=counts(Channel.ACCEL),
            at_rest=counts(Channel.AT_REST),
            baro=counts(Channel.BARO),
            autopilot_attitude=counts(Channel.AUTOPILOT_ATTITUDE),
            autopilot_velocity=counts(Channel.AUTOPILOT_VELOCITY),
            gate_overrides=self._gate_overrides,
        )

    # --- IMU: prediction and the accelerometer updates ---------------------------------------------

    def step_imu(self, imu: ImuSample, at_rest: bool = False) -> Outcome:
        """``predict(imu)`` then ``update_at_rest`` or ``update_accel``: the prediction's outcome."""
        outcome = self.predict(imu)
        if outcome is Outcome.ACCEPTED:
            if at_rest:
                self.update_at_rest(imu)
            else:
                self.update_accel(imu)
        return outcome

    def predict(self, imu: ImuSample) -> Outcome:
        """Propagate to ``imu.t_s`` with its gyro (attitude) and accel z (thrust) held since the last one."""
        outcome, gyro, accel, t = self._check_imu(imu)
        if outcome is not Outcome.ACCEPTED:
            return self._count(Channel.IMU, outcome)
        dt = t - self._t
        if not (0.0 < dt <= self.config.max_imu_gap_s):
            return self._count(Channel.IMU, self._time_anomaly(t))
        if self._is_glitch(gyro, accel, dt):
            return self._count(Channel.IMU, Outcome.OUT_OF_RANGE)
        self._jump_t = None
        self._last_gyro = gyro
        self._last_accel = accel
        self._propagate(gyro, accel, dt)
        self._t = t
        self.history._record(t, self._q, self._w3(), self._v3(), self._pd)
        return self._count(Channel.IMU, Outcome.ACCEPTED)

    def update_accel(self, imu: ImuSample) -> Outcome:
        """Rotor drag: ``f_xy = −k (Rᵀ v)_xy + b_a,xy`` with the sample just predicted."""
        ch = Channel.ACCEL
        outcome, _, accel, t = self._check_imu(imu)
        if outcome is not Outcome.ACCEPTED:
            return self._count(ch, outcome)
        if abs(t - self._t) > _TIME_EPS_S:
            return self._count(ch, Outcome.BAD_TIME)
        k = self.config.rotor_drag_1_s
        Rt = quat_to_matrix(self._q).T
        V = Rt @ self._v
        y = accel[:2] - (-k * V[:2] + self._ba[:2])
        H = np.zeros((2, N_ERR))
        H[:, TH] = -k * _skew(V)[:2]
        H[:, VEL] = -k * Rt[:2]
        H[0, 11] = 1.0
        H[1, 12] = 1.0
        return self._fuse(ch, y, H, self._r_accel)

    def update_at_rest(self, imu: ImuSample) -> Outcome:
        """Landed: ``v = 0``, gyro ``= b_g``, accel ``= −g Rᵀ e3 + b_a``, with the sample just predicted."""
        ch = Channel.AT_REST
        outcome, gyro, accel, t = self._check_imu(imu)
        if outcome is not Outcome.ACCEPTED:
            return self._count(ch, outcome)
        if abs(t - self._t) > _TIME_EPS_S:
            return self._count(ch, Outcome.BAD_TIME)
        Rt = quat_to_matrix(self._q).T
        down_body = Rt[:, 2]
        y = np.concatenate([-self._v, gyro - self._bg, accel - (-GRAVITY_M_S2 * down_body + self._ba)])
        H = np.zeros((9, N_ERR))
        H[0:3, VEL] = _EYE3
        H[3:6, BG] = _EYE3
        H[6:9, TH] = -GRAVITY_M_S2 * _skew(down_body)
        H[6:9, BA] = _EYE3
        return self._fuse(ch, y, H, self._r_rest)

    # --- the other sensors -------------------------------------------------------------------------

    def update_baro(self, baro: BaroSample) -> Outcome:
        """``ISA altitude(p) − origin = −p_d(t_baro) + b_baro``, ``p_d(t_baro) ≈ p_d − v_d (t − t_baro)``."""
        ch = Channel.BARO
        c = self.config
        try:
            t_b = float(baro.t_s)
            pressure = float(baro.pressure_pa)
        except (TypeError, ValueError, AttributeError):
            return self._count(ch, Outcome.MALFORMED)
        if not (math.isfinite(t_b) and math.isfinite(pressure)):
            return self._count(ch, Outcome.NON_FINITE)
        if not (c.baro_min_pressure_pa <= pressure <= c.baro_max_pressure_pa):
            return self._count(ch, Outcome.OUT_OF_RANGE)
        lag = self._t - t_b
        if abs(lag) > c.max_measurement_delay_s:
            return self._count(ch, Outcome.BAD_TIME)
        z = isa_altitude_m(pressure, c.sea_level_pressure_pa, c.sea_level_temperature_k) - c.origin_altitude_m
        vd = float(self._v[2])
        if not self._baro_aligned:
            # b_baro = z + p_d(t_baro): a measurement of b_baro alone, given the height as initialised
            self._bb = z + self._pd - vd * lag
            P = self._kf.P
            J = np.zeros(N_ERR)
            J[PD] = 1.0
            J[VEL.start + 2] = -lag
            row = J @ P
            P[BB, :] = row
            P[:, BB] = row
            P[BB, BB] = float(row @ J) + c.baro_noise_std_m**2
            self._baro_aligned = True
            return self._count(ch, Outcome.ACCEPTED)
        y = np.array([z - (-(self._pd - vd * lag) + self._bb)])
        H = np.zeros((1, N_ERR))
        H[0, PD] = -1.0
        H[0, VEL.start + 2] = lag
        H[0, BB] = 1.0
        return self._fuse(ch, y, H, self._r_baro)

    def update_autopilot_attitude(self, t_s: float, q_body_to_ned: ArrayLike) -> Outcome:
        """The autopilot's attitude at ``t_s``: ``log(R̂(t)ᵀ R_ap) = R_rel δθ`` (body axes at ``t_s``)."""
        ch = Channel.AUTOPILOT_ATTITUDE
        if not self.config.fuse_autopilot_attitude:
            return self._count(ch, Outcome.DISABLED)
        checked = self._check_vector(t_s, q_body_to_ned, 4)
        if isinstance(checked, Outcome):
            return self._count(ch, checked)
        t, qa = checked
        n2 = float(qa @ qa)
        if not 0.25 <= n2 <= 4.0:
            return self._count(ch, Outcome.OUT_OF_RANGE)
        past = self._past(t)
        if past is None:
            return self._count(ch, Outcome.BAD_TIME)
        q_meas = quat_unit((float(qa[0]), float(qa[1]), float(qa[2]), float(qa[3])))
        q_past: Float4 = self._q
        R_rel = _EYE3
        if past != self._t:
            qh = self.history.attitude_at(past)
            q_past = (float(qh[0]), float(qh[1]), float(qh[2]), float(qh[3]))
            R_rel = self.history.rotation_between(past, self._t)
        y = np.array(quat_log(quat_mul(quat_conj(q_past), q_meas)))
        H = np.zeros((3, N_ERR))
        H[:, TH] = R_rel
        return self._fuse(ch, y, H, self._r_att)

    def update_autopilot_velocity(self, t_s: float, v_ned_m_s: ArrayLike) -> Outcome:
        """The autopilot's NED velocity at ``t_s`` against the history's velocity at that instant."""
        ch = Channel.AUTOPILOT_VELOCITY
        if not self.config.fuse_autopilot_velocity:
            return self._count(ch, Outcome.DISABLED)
        checked = self._check_vector(t_s, v_ned_m_s, 3)
        if isinstance(checked, Outcome):
            return self._count(ch, checked)
        t, v_meas = checked
        if float(v_meas @ v_meas) > _MAX_SPEED_M_S**2:
            return self._count(ch, Outcome.OUT_OF_RANGE)
        past = self._past(t)
        if past is None:
            return self._count(ch, Outcome.BAD_TIME)
        v_past = self._v if past == self._t else self.history.state_at(past).v_ned_m_s
        y = v_meas - v_past
        H = np.zeros((3, N_ERR))
        H[:, VEL] = _EYE3
        return self._fuse(ch, y, H, self._r_vel)

    # --- internals ---------------------------------------------------------------------------------

    def _v3(self) -> tuple[float, float, float]:
        """The velocity as floats."""
        v = self._v
        return (float(v[0]), float(v[1]), float(v[2]))

    def _w3(self) -> tuple[float, float, float]:
        """The last bias-corrected rate as floats."""
        w = self._omega
        return (float(w[0]), float(w[1]), float(w[2]))

    def _count(self, ch: Channel, outcome: Outcome) -> Outcome:
        """Count ``outcome`` for ``ch`` and return it."""
        self._counts[ch][outcome] += 1
        return outcome

    def _check_imu(self, imu: ImuSample) -> tuple[Outcome, NDArray[np.float64], NDArray[np.float64], float]:
        """Shape, finiteness and range of one IMU sample."""
        empty = _ZERO_Z
        try:
            t = float(imu.t_s)
            g = np.asarray(imu.gyro_frd_rad_s, dtype=np.float64)
            a = np.asarray(imu.accel_frd_m_s2, dtype=np.float64)
        except (TypeError, ValueError, AttributeError):
            return Outcome.MALFORMED, empty, empty, math.nan
        if g.shape != (3,) or a.shape != (3,):
            return Outcome.MALFORMED, empty, empty, math.nan
        gl = g.tolist()
        al = a.tolist()
        if not (math.isfinite(t) and all(math.isfinite(x) for x in gl) and all(math.isfinite(x) for x in al)):
            return Outcome.NON_FINITE, empty, empty, t
        lg = self.config.gyro_limit_rad_s
        la = self.config.accel_limit_m_s2
        if max(gl) > lg or min(gl) < -lg or max(al) > la or min(al) < -la:
            return Outcome.OUT_OF_RANGE, empty, empty, t
        return Outcome.ACCEPTED, g, a, t

    def _check_vector(self, t_s: float, x: ArrayLike, n: int) -> Outcome | tuple[float, NDArray[np.float64]]:
        """A timestamp and an ``n``-vector checked for type, shape and finiteness."""
        try:
            t = float(t_s)
            v = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError):
            return Outcome.MALFORMED
        if v.shape != (n,):
            return Outcome.MALFORMED
        if not (math.isfinite(t) and bool(np.isfinite(v).all())):
            return Outcome.NON_FINITE
        return t, v

    def _past(self, t: float) -> float | None:
        """The instant to compare a delayed measurement with: ``t`` itself, now, or None (too old/new)."""
        if abs(t - self._t) > self.config.max_measurement_delay_s:
            return None
        if t >= self._t:
            return self._t  # a little ahead of the IMU: take it as now
        return t if self.history.covers(t) else None

    def _is_glitch(self, gyro: NDArray[np.float64], accel: NDArray[np.float64], dt: float) -> bool:
        """A jump from the last accepted sample too large for the airframe (three in a row pass)."""
        last_g = self._last_gyro
        if last_g is None or dt > 3.0 / self.config.imu_rate_hz:
            self._glitch_run = 0
            return False
        c = self.config
        jump_g = float(np.max(np.abs(gyro - last_g)))
        jump_a = float(np.max(np.abs(accel - self._last_accel)))
        if (jump_g > c.gyro_max_step_rad_s or jump_a > c.accel_max_step_m_s2) and self._glitch_run < 2:
            self._glitch_run += 1
            return True
        self._glitch_run = 0
        return False

    def _time_anomaly(self, t: float) -> Outcome:
        """An IMU sample not in (t, t + max gap]: rejected, unless it confirms a previous jump."""
        jump = self._jump_t
        gap = self.config.max_imu_gap_s
        if jump is not None and 0.0 < t - jump <= gap:
            # two samples agree on the new time base: re-anchor there, with the uncertainty of a gap
            self._jump_t = None
            self._last_gyro = None
            self._t = t
            R = quat_to_matrix(self._q)
            self._kf.P = self._kf.P + self._process_noise(R, gap)
            self.history.clear()
            self.history._record(t, self._q, self._w3(), self._v3(), self._pd)
            return Outcome.TIME_RESET
        self._jump_t = t
        return Outcome.BAD_TIME

    def _process_noise(self, R: Mat3, dt: float) -> NDArray[np.float64]:
        """``Q`` over ``dt``: white gyro noise, bias walks, and the velocity noise in body axes."""
        Q = np.diag(self._q_diag * dt)
        Q[VEL, VEL] = (R * (self._q_vel_body * dt)) @ R.T
        return Q

    def _propagate(self, gyro: NDArray[np.float64], accel: NDArray[np.float64], dt: float) -> None:
        """Nominal state and covariance over ``dt`` (first order; the attitude block exact)."""
        k = self.config.rotor_drag_1_s
        w = gyro - self._bg
        self._omega = w
        self._fz = float(accel[2])
        R = quat_to_matrix(self._q)
        v = self._v
        V = R.T @ v
        ab = np.array([-k * V[0], -k * V[1], accel[2] - self._ba[2]])
        acc = R @ ab
        acc[2] += GRAVITY_M_S2
        self._pd += float(v[2]) * dt + 0.5 * float(acc[2]) * dt * dt
        self._v = v + acc * dt
        wx, wy, wz = float(w[0]) * dt, float(w[1]) * dt, float(w[2]) * dt
        self._q = quat_mul_exp(self._q, wx, wy, wz)

        F = np.eye(N_ERR)
        F[TH, TH] = quat_to_matrix(quat_exp(wx, wy, wz)).T
        F[TH, BG] = -dt * _EYE3
        RP = R.copy()
        RP[:, 2] = 0.0
        F[VEL, TH] = (-dt) * (R @ _skew(ab) + k * (RP @ _skew(V)))
        F[VEL, VEL] -= (k * dt) * (RP @ R.T)
        F[VEL, 13] = -dt * R[:, 2]
        F[PD, VEL.start + 2] = dt
        kf = self._kf
        kf.F = F
        kf.Q = self._process_noise(R, dt)
        kf.predict()
        P = kf.P
        kf.P = 0.5 * (P + P.T)

    def _fuse(
        self, ch: Channel, y: NDArray[np.float64], H: NDArray[np.float64], Rm: NDArray[np.float64]
    ) -> Outcome:
        """Gate the residual ``y``, then filterpy's update and the injection into the nominal state."""
        kf = self._kf
        P = kf.P
        S = H @ P @ H.T + Rm
        try:
            d2 = float(y @ np.linalg.solve(S, y))
        except np.linalg.LinAlgError:
            return self._count(ch, Outcome.NUMERICAL)
        if not math.isfinite(d2):
            return self._count(ch, Outcome.NUMERICAL)
        gate = self._gate[len(y)]
        if d2 > gate:
            self._gated_run[ch] += 1
            if self._gated_run[ch] <= self.config.gate_override_count:
                return self._count(ch, Outcome.GATED)
            # recovery: the state, not the sensor, is off; widen what this channel observes
            self._gate_overrides += 1
            scale = np.ones(N_ERR)
            scale[_RECOVERY_STATES[ch]] = math.sqrt(d2 / len(y))  # the innovation becomes ≈ 1σ
            kf.P = P * np.outer(scale, scale)
        else:
            self._gated_run[ch] = 0
        zeros = np.zeros(len(y))
        kf.x = np.zeros(N_ERR)
        kf.update(y, HJacobian=lambda _x: H, Hx=lambda _x: zeros, R=Rm)
        dx = np.asarray(kf.x, dtype=np.float64).reshape(N_ERR)
        kf.x = np.zeros(N_ERR)
        if not (np.isfinite(dx).all() and np.isfinite(kf.P).all()):
            kf.P = P
            return self._count(ch, Outcome.NUMERICAL)
        self._inject(dx)
        return self._count(ch, Outcome.ACCEPTED)

    def _inject(self, dx: NDArray[np.float64]) -> None:
        """Add the error estimate to the nominal state and reset it (``P ← G P Gᵀ`` for the attitude)."""
        th = dx[TH]
        self._q = quat_mul_exp(self._q, float(th[0]), float(th[1]), float(th[2]))
        self._bg = self._bg + dx[BG]
        self._v = self._v + dx[VEL]
        self._pd += float(dx[PD])
        self._bb += float(dx[BB])
        self._ba = self._ba + dx[BA]
        G = _EYE3 - 0.5 * _skew(th)  # only the attitude rows and columns of P change
        P = np.array(self._kf.P, dtype=np.float64)
        P[TH, :] = G @ P[TH, :]
        P[:, TH] = P[:, TH] @ G.T
        self._kf.P = P
        self.history._replace_latest(self._q, self._v3(), self._pd)
