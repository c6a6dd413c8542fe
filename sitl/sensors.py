"""IMU, barometer and autopilot-attitude models: seeded noise, drift, clipping, rates, latencies.

Noise follows the continuous-time conventions of IEEE 952 / Kalibr, so the parameters are the ones a
datasheet or an Allan-deviation plot gives, whatever the sample rate:

- white noise of density ``N`` (unit/√Hz) is drawn per sample with std ``N·√rate_hz``;
  its Allan deviation is ``N/√τ``;
- bias random walk of density ``K`` (unit/s/√Hz) steps by ``K·√(1/rate_hz)`` per sample;
  its Allan deviation is ``K·√(τ/3)``;
- the barometer's slow drift is a first-order Gauss–Markov process of steady-state std
  ``drift_std_pa`` and correlation time ``drift_tau_s``.

Vibration is not sensor noise: the airframe shakes with its rotors, and a 200 Hz IMU sees the
shaking aliased into a broadband error. It is modelled as white noise given per sample and per axis
(FRD) at hover thrust, scaled by ``(thrust / weight) ** vibration_exponent`` and absent with the
motors stopped; exponent 0 is PX4 SIH's step (one noise level armed, another at rest,
``src/modules/simulation/simulator_sih/sih.cpp``). Its random numbers come from a generator of its
own, so a scenario without vibration draws the very samples it drew before vibration existed.
The autopilot's own bias correction leaves a residual (PX4 sends HIGHRES_IMU corrected by its EKF's
estimate): a constant offset per axis, added to every sample.

Each sensor is driven at the physics rate with ``push(truth)``; it samples at its own rate (linearly
interpolating the truth when a sample instant falls between two physics steps, so the sample times
are exactly ``t0 + k/rate_hz``), stamps each sample with its measurement time and hands it out from
``ready(t_s)`` once ``t_s`` has reached measurement time + latency. Random numbers are drawn from the
injected ``numpy.random.Generator`` in blocks, in a fixed order, so a seed gives the same samples
whatever the physics step.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, fields
from typing import Any, Generic, Protocol, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.atmosphere import (
    ISA_SEA_LEVEL_PRESSURE_PA,
    ISA_SEA_LEVEL_TEMPERATURE_K,
    KELVIN_TO_CELSIUS,
    isa_pressure_pa,
    isa_temperature_k,
)
from companion.geometry import GRAVITY_M_S2, euler_to_rotation, quat_to_rotation, rotation_to_quat
from companion.measurements import AutopilotVelocitySample, BaroSample, ImuSample, VelocityAiding
from sitl.interfaces import TruthState

_T = TypeVar("_T")
_S = TypeVar("_S")

# Two instants closer than this are the same instant (physics time is a sum of float steps).
TIME_EPS_S = 1e-6
# Samples drawn per block of random numbers.
BLOCK_SAMPLES = 4096


def _check_fields(params: Any, positive: tuple[str, ...], signed: tuple[str, ...] = ()) -> None:
    """Raise ``ValueError`` naming the first field of ``params`` that is not finite and > 0 (those in
    ``positive``, checked first), finite (those in ``signed``) or finite and ≥ 0 (every other field);
    a tuple field is checked component by component."""
    owner = type(params).__name__
    for name in positive:
        value = getattr(params, name)
        if not (math.isfinite(value) and value > 0.0):
            raise ValueError(f"{owner}.{name} must be finite and > 0, got {value}")
    for f in fields(params):
        value = getattr(params, f.name)
        values = value if isinstance(value, tuple) else (value,)
        if f.name in signed:
            if not all(math.isfinite(v) for v in values):
                raise ValueError(f"{owner}.{f.name} must be finite, got {value}")
        elif f.name not in positive and not all(math.isfinite(v) and v >= 0.0 for v in values):
            raise ValueError(f"{owner}.{f.name} must be finite and >= 0, got {value}")


Float3 = tuple[float, float, float]
ZERO3: Float3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ImuParams:
    """A 6-axis MEMS IMU; defaults are an ICM-42688-P at 200 Hz ODR (datasheet noise, ±2000 °/s, ±16 g)."""

    rate_hz: float = 200.0
    gyro_noise_density_rad_s_rt_hz: float = 4.9e-5  # 0.0028 °/s/√Hz
    gyro_bias_random_walk_rad_s2_rt_hz: float = 2.0e-5
    gyro_initial_bias_std_rad_s: float = 5.0e-3  # residual after the autopilot's calibration
    accel_noise_density_m_s2_rt_hz: float = 6.9e-4  # 70 µg/√Hz
    accel_bias_random_walk_m_s3_rt_hz: float = 3.0e-4
    accel_initial_bias_std_m_s2: float = 0.05  # residual after the autopilot's calibration
    gyro_range_rad_s: float = math.radians(2000.0)
    accel_range_m_s2: float = 16.0 * GRAVITY_M_S2
    latency_s: float = 0.002  # digital filter group delay + transfer
    # what the autopilot's own bias correction leaves (a constant, FRD)
    accel_offset_frd_m_s2: Float3 = ZERO3
    gyro_offset_frd_rad_s: Float3 = ZERO3
    # vibration: white, std per sample at hover thrust (FRD), times (thrust/weight) ** exponent
    vibration_accel_std_frd_m_s2: Float3 = ZERO3
    vibration_gyro_std_frd_rad_s: Float3 = ZERO3
    vibration_exponent: float = 1.0

    def __post_init__(self) -> None:
        _check_fields(
            self,
            positive=("rate_hz", "gyro_range_rad_s", "accel_range_m_s2"),
            signed=("accel_offset_frd_m_s2", "gyro_offset_frd_rad_s"),
        )

    @property
    def vibrates(self) -> bool:
        """Whether the airframe's vibration reaches the IMU at all."""
        return any(self.vibration_accel_std_frd_m_s2) or any(self.vibration_gyro_std_frd_rad_s)

    def white_std(self) -> tuple[float, float]:
        """The per-sample std of the sensor's own white noise (gyro rad/s, accel m/s²)."""
        root = math.sqrt(self.rate_hz)
        return self.gyro_noise_density_rad_s_rt_hz * root, self.accel_noise_density_m_s2_rt_hz * root

    def std_per_sample(self, thrust_per_weight: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The per-axis std of one sample's error about its offset and bias (gyro rad/s, accel m/s²) at
        this thrust (in weights): white noise and vibration add in quadrature."""
        gyro_white, accel_white = self.white_std()
        load = vibration_load(thrust_per_weight, self.vibration_exponent)
        gyro_vib = load * np.array(self.vibration_gyro_std_frd_rad_s)
        accel_vib = load * np.array(self.vibration_accel_std_frd_m_s2)
        return np.hypot(gyro_white, gyro_vib), np.hypot(accel_white, accel_vib)


def vibration_load(thrust_per_weight: float, exponent: float) -> float:
    """How much of the hover vibration the airframe has at this thrust: none with the motors stopped."""
    if not thrust_per_weight > 0.0:
        return 0.0
    return float(thrust_per_weight**exponent)


class ImuPreset(enum.Enum):
    """Named IMUs a scenario may pick (``imu: {preset: ...}``)."""

    QUIET_MEMS = "quiet_mems"  # the ICM-42688-P of ``ImuParams()``, on a vibration-free airframe
    PX4_SIH = "px4_sih"  # the IMU stream of PX4's SIH as PX4 sends it (HIGHRES_IMU), measured


# PX4 SIH (sihsim_quadx): white noise per sample of its 250 Hz loop (src/modules/simulation/
# simulator_sih/sih.cpp, reconstruct_sensors_signals); PX4 averages two of them into each HIGHRES_IMU
# (125 Hz), which keeps the noise density. tests/px4_sih.py holds what the real SIH sent.
SIH_LOOP_HZ = 250.0
SIH_REST_ACCEL_STD_M_S2 = 0.1  # disarmed, every axis
SIH_REST_GYRO_STD_RAD_S = 0.01
SIH_HOVER_ACCEL_STD_FRD_M_S2: Float3 = (0.5, 1.7, 1.4)  # armed (thrust > 0)
SIH_HOVER_GYRO_STD_FRD_RAD_S: Float3 = (0.14, 0.07, 0.03)
# PX4's bias correction's residual while hovering, as measured (it wanders from flight to flight)
SIH_ACCEL_OFFSET_FRD_M_S2: Float3 = (-0.23, 0.12, 0.01)
SIH_GYRO_OFFSET_FRD_RAD_S: Float3 = ZERO3
SIH_PRESET_RATE_HZ = 200.0  # the rate the daemon asks for, at SIH's noise density


def _vibration_above(total: Float3, white: float) -> Float3:
    """The vibration std that, added in quadrature to ``white``, gives ``total`` on each axis."""
    x, y, z = (math.sqrt(max(t * t - white * white, 0.0)) for t in total)
    return (x, y, z)


def imu_preset(preset: ImuPreset) -> ImuParams:
    """The IMU of a named preset."""
    if preset is ImuPreset.QUIET_MEMS:
        return ImuParams()
    to_rate = math.sqrt(SIH_PRESET_RATE_HZ / SIH_LOOP_HZ)  # the same density at the preset's rate

    def scaled(std: Float3) -> Float3:
        x, y, z = (v * to_rate for v in std)
        return (x, y, z)

    rest_accel, rest_gyro = SIH_REST_ACCEL_STD_M_S2 * to_rate, SIH_REST_GYRO_STD_RAD_S * to_rate
    root = math.sqrt(SIH_PRESET_RATE_HZ)
    return ImuParams(
        rate_hz=SIH_PRESET_RATE_HZ,
        gyro_noise_density_rad_s_rt_hz=rest_gyro / root,
        accel_noise_density_m_s2_rt_hz=rest_accel / root,
        gyro_initial_bias_std_rad_s=0.0,  # SIH's sensors have none: what is left is PX4's residual
        accel_initial_bias_std_m_s2=0.0,
        accel_offset_frd_m_s2=SIH_ACCEL_OFFSET_FRD_M_S2,
        gyro_offset_frd_rad_s=SIH_GYRO_OFFSET_FRD_RAD_S,
        vibration_accel_std_frd_m_s2=_vibration_above(scaled(SIH_HOVER_ACCEL_STD_FRD_M_S2), rest_accel),
        vibration_gyro_std_frd_rad_s=_vibration_above(scaled(SIH_HOVER_GYRO_STD_FRD_RAD_S), rest_gyro),
        vibration_exponent=0.0,  # SIH: one level whenever the motors turn
    )


@dataclass(frozen=True)
class BaroParams:
    """A MEMS barometer; defaults are an MS5611 at OSR 4096 read at 50 Hz."""

    rate_hz: float = 50.0
    pressure_noise_std_pa: float = 1.2  # 0.012 mbar RMS
    drift_std_pa: float = 4.0  # steady-state std of the slow (thermal) drift, ≈ 0.33 m
    drift_tau_s: float = 300.0  # correlation time of the drift
    latency_s: float = 0.01  # conversion time (9.04 ms) + transfer
    sea_level_pressure_pa: float = ISA_SEA_LEVEL_PRESSURE_PA
    sea_level_temperature_k: float = ISA_SEA_LEVEL_TEMPERATURE_K
    origin_altitude_m: float = 0.0  # altitude above mean sea level of the NED origin

    def __post_init__(self) -> None:
        positive = ("rate_hz", "drift_tau_s", "sea_level_pressure_pa", "sea_level_temperature_k")
        _check_fields(self, positive, signed=("origin_altitude_m",))
        if not math.isfinite(self.origin_altitude_m):
            raise ValueError(f"BaroParams.origin_altitude_m must be finite, got {self.origin_altitude_m}")


class SampledSensor(Protocol[_T]):
    """A sensor driven at the physics rate that delivers timestamped samples after its latency."""

    def push(self, truth: TruthState) -> None:
        """Offer the truth at one physics step; samples falling due are taken and queued."""
        ...

    def ready(self, t_s: float) -> list[_T]:
        """The queued samples whose delivery time is ≤ ``t_s``, oldest first."""
        ...


class _Scheduler(Generic[_S]):
    """Sample instants ``t0 + k/rate`` and the delivery queue shared by the sensors."""

    def __init__(self, rate_hz: float, latency_s: float) -> None:
        self.period_s = 1.0 / rate_hz
        self.latency_s = latency_s
        self.t0_s: float | None = None
        self.k = 0
        self.t_next_s = math.inf
        self.queue: deque[tuple[float, _S]] = deque()

    def start(self, t_s: float) -> None:
        """Put the first sample instant at ``t_s``."""
        self.t0_s = t_s
        self.k = 0
        self.t_next_s = t_s

    def advance(self) -> None:
        """Move to the next sample instant (computed, not accumulated, so the rate is exact)."""
        assert self.t0_s is not None
        self.k += 1
        self.t_next_s = self.t0_s + self.k * self.period_s

    def pop_ready(self, t_s: float) -> list[_S]:
        """Remove and return the queued samples whose delivery time is ≤ ``t_s``."""
        out: list[_S] = []
        q = self.queue
        limit = t_s + TIME_EPS_S
        while q and q[0][0] <= limit:
            out.append(q.popleft()[1])
        return out


class Imu:
    """Gyroscope and accelerometer (FRD) with white noise, bias random walk, clipping and latency."""

    def __init__(self, params: ImuParams, rng: np.random.Generator) -> None:
        self.params = params
        self._rng = rng
        self._sched: _Scheduler[ImuSample] = _Scheduler(params.rate_hz, params.latency_s)
        dt = 1.0 / params.rate_hz
        p = params
        self._scale = np.array(
            [p.gyro_noise_density_rad_s_rt_hz * math.sqrt(p.rate_hz)] * 3
            + [p.accel_noise_density_m_s2_rt_hz * math.sqrt(p.rate_hz)] * 3
            + [p.gyro_bias_random_walk_rad_s2_rt_hz * math.sqrt(dt)] * 3
            + [p.accel_bias_random_walk_m_s3_rt_hz * math.sqrt(dt)] * 3
        )
        self._bias = np.concatenate(
            [
                rng.normal(0.0, p.gyro_initial_bias_std_rad_s, 3),
                rng.normal(0.0, p.accel_initial_bias_std_m_s2, 3),
            ]
        )
        self._err_gyro = np.empty((0, 3))
        self._err_accel = np.empty((0, 3))
        self._bias_block = np.empty((0, 6))
        self._i = 0
        self._prev: TruthState | None = None
        self._prev_load = 0.0
        self._limit_gyro = p.gyro_range_rad_s
        self._limit_accel = p.accel_range_m_s2
        self._offset = np.array(p.accel_offset_frd_m_s2 + p.gyro_offset_frd_rad_s)  # accel, gyro
        self._has_offset = bool(np.any(self._offset))
        # a stream of its own (spawned: ``rng``'s own stream is not advanced), so the noise and
        # bias of a scenario without vibration are the samples it drew before vibration existed
        self._vib_rng = rng.spawn(1)[0] if p.vibrates else None
        self._vib_std = np.array(p.vibration_gyro_std_frd_rad_s + p.vibration_accel_std_frd_m_s2)
        self._vib = np.empty((0, 6))
        self._j = 0

    def bias(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The true (gyro rad/s, accel m/s²) biases of the last sample taken (for logs and tests)."""
        b = self._bias if self._i == 0 else self._bias_block[self._i - 1]
        return b[:3].copy(), b[3:].copy()

    def _refill(self) -> None:
        """Draw the next block of white noise and bias increments."""
        z = self._rng.standard_normal((BLOCK_SAMPLES, 12)) * self._scale
        steps = z[:, 6:]
        walk = np.cumsum(steps, axis=0)
        biases = self._bias + walk - steps  # bias of sample i excludes the i-th increment
        self._bias = self._bias + walk[-1]
        self._bias_block = biases
        self._err_gyro = biases[:, :3] + z[:, :3]
        self._err_accel = biases[:, 3:] + z[:, 3:6]
        self._i = 0

    def _vibration(self, thrust_per_weight: float) -> NDArray[np.float64] | None:
        """The airframe's vibration in one sample (gyro, accel), None without vibration or thrust."""
        if self._vib_rng is None:
            return None
        j = self._j
        if j >= len(self._vib):
            self._vib = self._vib_rng.standard_normal((BLOCK_SAMPLES, 6)) * self._vib_std
            j = 0
        self._j = j + 1  # drawn whatever the load: the noise does not depend on the flight's path
        load = vibration_load(thrust_per_weight, self.params.vibration_exponent)
        return self._vib[j] * load if load > 0.0 else None

    def _measure(
        self,
        t_s: float,
        omega_frd_rad_s: NDArray[np.float64],
        f_frd_m_s2: NDArray[np.float64],
        thrust_per_weight: float = 0.0,
    ) -> ImuSample:
        """One sample of the given true rates and specific force at ``t_s``, at this thrust (weights)."""
        i = self._i
        if i >= len(self._err_gyro):
            self._refill()
            i = 0
        self._i = i + 1
        gyro = omega_frd_rad_s + self._err_gyro[i]
        accel = f_frd_m_s2 + self._err_accel[i]
        if self._has_offset:
            accel = accel + self._offset[:3]
            gyro = gyro + self._offset[3:]
        vib = self._vibration(thrust_per_weight)
        if vib is not None:
            gyro = gyro + vib[:3]
            accel = accel + vib[3:]
        lg = self._limit_gyro
        g = gyro.tolist()
        if max(g) > lg or min(g) < -lg:
            np.clip(gyro, -lg, lg, out=gyro)
        la = self._limit_accel
        a = accel.tolist()
        if max(a) > la or min(a) < -la:
            np.clip(accel, -la, la, out=accel)
        return ImuSample(t_s, gyro, accel)

    def sample(self, truth: TruthState, thrust_per_weight: float = 0.0) -> ImuSample:
        """One measurement of ``truth`` now, the motors giving this thrust in weights (advances noise,
        vibration and bias by one sample period)."""
        return self._measure(
            truth.t_s, truth.omega_frd_rad_s, truth.specific_force_frd_m_s2, thrust_per_weight
        )

    def push(self, truth: TruthState, thrust_per_weight: float = 0.0) -> None:
        """Offer the truth at one physics step, the motors giving this thrust in weights (0: stopped);
        samples falling due are taken and queued."""
        sched = self._sched
        t = truth.t_s
        if sched.t0_s is None:
            sched.start(t)
        while sched.t_next_s <= t + TIME_EPS_S:
            t_k = sched.t_next_s
            prev = self._prev
            if t - t_k <= TIME_EPS_S or prev is None or t - prev.t_s <= TIME_EPS_S:
                s = self._measure(
                    t_k, truth.omega_frd_rad_s, truth.specific_force_frd_m_s2, thrust_per_weight
                )
            else:
                w = (t_k - prev.t_s) / (t - prev.t_s)
                omega = prev.omega_frd_rad_s + w * (truth.omega_frd_rad_s - prev.omega_frd_rad_s)
                f = prev.specific_force_frd_m_s2 + w * (
                    truth.specific_force_frd_m_s2 - prev.specific_force_frd_m_s2
                )
                load = self._prev_load + w * (thrust_per_weight - self._prev_load)
                s = self._measure(t_k, omega, f, load)
            sched.queue.append((t_k + sched.latency_s, s))
            sched.advance()
        self._prev = truth
        self._prev_load = thrust_per_weight

    def ready(self, t_s: float) -> list[ImuSample]:
        """The queued samples whose delivery time is ≤ ``t_s``, oldest first."""
        return self._sched.pop_ready(t_s)


class Barometer:
    """ISA pressure at the true altitude with white noise and Gauss–Markov drift; ISA air temperature."""

    def __init__(self, params: BaroParams, rng: np.random.Generator) -> None:
        self.params = params
        self._rng = rng
        self._sched: _Scheduler[BaroSample] = _Scheduler(params.rate_hz, params.latency_s)
        self._a = math.exp(-1.0 / (params.rate_hz * params.drift_tau_s))
        self._drift_step_std = params.drift_std_pa * math.sqrt(1.0 - self._a * self._a)
        self._drift = float(rng.normal(0.0, params.drift_std_pa))  # start in steady state
        self._err: list[float] = []
        self._drifts: list[float] = []
        self._i = 0
        self._prev: TruthState | None = None

    def drift_pa(self) -> float:
        """The true drift of the last sample taken (for logs and tests)."""
        return self._drifts[self._i - 1] if self._i > 0 else self._drift

    def _refill(self) -> None:
        """Draw the next block of white noise and drift."""
        z = self._rng.standard_normal((BLOCK_SAMPLES, 2))
        white = (z[:, 0] * self.params.pressure_noise_std_pa).tolist()
        steps = (z[:, 1] * self._drift_step_std).tolist()
        a = self._a
        d = self._drift
        drifts = []
        for step in steps:
            drifts.append(d)
            d = a * d + step
        self._drift = d
        self._drifts = drifts
        self._err = [w + x for w, x in zip(white, drifts, strict=True)]
        self._i = 0

    def _measure(self, t_s: float, altitude_m: float) -> BaroSample:
        """One sample at ``t_s`` of the static pressure at ``altitude_m`` above the NED origin."""
        i = self._i
        if i >= len(self._err):
            self._refill()
            i = 0
        self._i = i + 1
        p = self.params
        h_msl = p.origin_altitude_m + altitude_m
        pressure = isa_pressure_pa(h_msl, p.sea_level_pressure_pa, p.sea_level_temperature_k)
        temperature_c = isa_temperature_k(h_msl, p.sea_level_temperature_k) + KELVIN_TO_CELSIUS
        return BaroSample(t_s, pressure + self._err[i], temperature_c)

    def sample(self, truth: TruthState) -> BaroSample:
        """One measurement of ``truth`` now (advances noise and drift by one sample period)."""
        return self._measure(truth.t_s, -float(truth.p_ned_m[2]))

    def push(self, truth: TruthState) -> None:
        """Offer the truth at one physics step; samples falling due are taken and queued."""
        sched = self._sched
        t = truth.t_s
        if sched.t0_s is None:
            sched.start(t)
        while sched.t_next_s <= t + TIME_EPS_S:
            t_k = sched.t_next_s
            h = -float(truth.p_ned_m[2])
            prev = self._prev
            if not (t - t_k <= TIME_EPS_S or prev is None or t - prev.t_s <= TIME_EPS_S):
                w = (t_k - prev.t_s) / (t - prev.t_s)
                h_prev = -float(prev.p_ned_m[2])
                h = h_prev + w * (h - h_prev)
            sched.queue.append((t_k + sched.latency_s, self._measure(t_k, h)))
            sched.advance()
        self._prev = truth

    def ready(self, t_s: float) -> list[BaroSample]:
        """The queued samples whose delivery time is ≤ ``t_s``, oldest first."""
        return self._sched.pop_ready(t_s)


@dataclass(frozen=True)
class AttitudeParams:
    """The autopilot's attitude stream (ATTITUDE_QUATERNION) as the daemon requests it."""

    rate_hz: float = 100.0
    latency_s: float = 0.005  # the autopilot's estimator and the link
    # how far the autopilot's estimate is off the truth: roll, pitch, yaw of a rotation in NED
    error_rpy_rad: Float3 = ZERO3

    def __post_init__(self) -> None:
        _check_fields(self, positive=("rate_hz",), signed=("error_rpy_rad",))


def attitude_with_error(q_body_to_ned: ArrayLike, error_rpy_rad: Float3) -> NDArray[np.float64]:
    """The attitude an estimator off the truth by ``error_rpy_rad`` reports: ``R_err · R_true``.

    The error is a rotation of the NED frame (roll about north, pitch about east, yaw about down),
    so a yaw error turns the reported heading whatever the tilt, as an estimator's heading error does.
    """
    if not any(error_rpy_rad):
        return np.array(q_body_to_ned, dtype=np.float64)
    R_err = euler_to_rotation(*error_rpy_rad)
    return rotation_to_quat(R_err @ quat_to_rotation(q_body_to_ned))


class AutopilotAttitude:
    """The emulated autopilot's attitude estimate: the truth (as ``sitl.mavlink_autopilot``'s) turned by
    its ``error_rpy_rad``, at its rate.

    Each sample is ``(t_s, q_body_to_ned)`` of the first physics step at or after its instant,
    stamped with that step's time (no interpolation of attitudes needed: the steps are short).
    """

    def __init__(self, params: AttitudeParams | None = None) -> None:
        self.params = params or AttitudeParams()
        self._sched: _Scheduler[tuple[float, NDArray[np.float64]]] = _Scheduler(
            self.params.rate_hz, self.params.latency_s
        )

    def push(self, truth: TruthState) -> None:
        """Offer the truth at one physics step; a sample falling due is taken and queued."""
        sched = self._sched
        t = truth.t_s
        if sched.t0_s is None:
            sched.start(t)
        if sched.t_next_s <= t + TIME_EPS_S:
            q = attitude_with_error(truth.q_body_to_ned, self.params.error_rpy_rad)
            sched.queue.append((t + sched.latency_s, (t, q)))
            while sched.t_next_s <= t + TIME_EPS_S:
                sched.advance()

    def ready(self, t_s: float) -> list[tuple[float, NDArray[np.float64]]]:
        """The queued samples whose delivery time is ≤ ``t_s``, oldest first."""
        return self._sched.pop_ready(t_s)


@dataclass(frozen=True)
class VelocityEstimateParams:
    """The autopilot's own velocity estimate as its stream reaches the companion (the truth).

    ``aided``: its estimator fuses GPS (or vision), so the estimate is the ground velocity plus
    white noise of ``std_m_s`` per axis, and its status says aided; not aided, the same values go
    out flagged as not aided (a dead-reckoning estimate the companion must not fly on).
    ``reports_std``: the estimate carries its sigma (PX4's ODOMETRY covariance; ArduPilot's
    LOCAL_POSITION_NED carries none).
    """

    aided: bool = False
    std_m_s: float = 0.05
    rate_hz: float = 30.0  # PX4's ODOMETRY and LOCAL_POSITION_NED on the onboard link
    latency_s: float = 0.01  # the estimator's output and the link
    reports_std: bool = False

    def __post_init__(self) -> None:
        _check_fields(self, positive=("rate_hz",))


class AutopilotVelocityEstimate:
    """The emulated autopilot's velocity estimate at its rate: the truth plus its noise, with the
    aiding its estimator reports at each sample (``push``'s ``aided``: the scenario's, less faults)."""

    def __init__(self, params: VelocityEstimateParams, rng: np.random.Generator) -> None:
        self.params = params
        self._rng = rng
        self._sched: _Scheduler[AutopilotVelocitySample] = _Scheduler(params.rate_hz, params.latency_s)

    def push(self, truth: TruthState, aided: bool | None = None) -> None:
        """Offer the truth at one physics step (``aided`` None: the params'); a sample due is queued."""
        sched, p = self._sched, self.params
        t = truth.t_s
        if sched.t0_s is None:
            sched.start(t)
        if sched.t_next_s <= t + TIME_EPS_S:
            v = np.asarray(truth.v_ned_m_s, dtype=np.float64) + self._rng.normal(0.0, 1.0, 3) * p.std_m_s
            now_aided = p.aided if aided is None else aided
            sample = AutopilotVelocitySample(
                t,
                (float(v[0]), float(v[1]), float(v[2])),
                p.std_m_s if p.reports_std else None,
                VelocityAiding.AIDED if now_aided else VelocityAiding.NOT_AIDED,
            )
            sched.queue.append((t + sched.latency_s, sample))
            while sched.t_next_s <= t + TIME_EPS_S:
                sched.advance()

    def ready(self, t_s: float) -> list[AutopilotVelocitySample]:
        """The queued samples whose delivery time is ≤ ``t_s``, oldest first."""
        return self._sched.pop_ready(t_s)
