"""IMU, barometer and autopilot-attitude models: seeded noise, drift, clipping, rates, latencies.

Noise follows the continuous-time conventions of IEEE 952 / Kalibr, so the parameters are the ones a
datasheet or an Allan-deviation plot gives, whatever the sample rate:

- white noise of density ``N`` (unit/√Hz) is drawn per sample with std ``N·√rate_hz``;
  its Allan deviation is ``N/√τ``;
- bias random walk of density ``K`` (unit/s/√Hz) steps by ``K·√(1/rate_hz)`` per sample;
  its Allan deviation is ``K·√(τ/3)``;
- the barometer's slow drift is a first-order Gauss–Markov process of steady-state std
  ``drift_std_pa`` and correlation time ``drift_tau_s``.

Each sensor is driven at the physics rate with ``push(truth)``; it samples at its own rate (linearly
interpolating the truth when a sample instant falls between two physics steps, so the sample times
are exactly ``t0 + k/rate_hz``), stamps each sample with its measurement time and hands it out from
``ready(t_s)`` once ``t_s`` has reached measurement time + latency. Random numbers are drawn from the
injected ``numpy.random.Generator`` in blocks, in a fixed order, so a seed gives the same samples
whatever the physics step.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, fields
from typing import Any, Generic, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from companion.atmosphere import (
    ISA_SEA_LEVEL_PRESSURE_PA,
    ISA_SEA_LEVEL_TEMPERATURE_K,
    KELVIN_TO_CELSIUS,
    isa_pressure_pa,
    isa_temperature_k,
)
from companion.geometry import GRAVITY_M_S2
from companion.measurements import BaroSample, ImuSample
from sitl.interfaces import TruthState

_T = TypeVar("_T")
_S = TypeVar("_S")

# Two instants closer than this are the same instant (physics time is a sum of float steps).
TIME_EPS_S = 1e-6
# Samples drawn per block of random numbers.
BLOCK_SAMPLES = 4096


def _check_fields(params: Any, positive: tuple[str, ...], signed: tuple[str, ...] = ()) -> None:
    """Raise ``ValueError`` naming the first field of ``params`` that is not finite and > 0 (those in
    ``positive``, checked first) or finite and ≥ 0 (every other field but those in ``signed``)."""
    owner = type(params).__name__
    for name in positive:
        value = getattr(params, name)
        if not (math.isfinite(value) and value > 0.0):
            raise ValueError(f"{owner}.{name} must be finite and > 0, got {value}")
    for f in fields(params):
        value = getattr(params, f.name)
        if f.name not in positive + signed and not (math.isfinite(value) and value >= 0.0):
            raise ValueError(f"{owner}.{f.name} must be finite and >= 0, got {value}")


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

    def __post_init__(self) -> None:
        _check_fields(self, positive=("rate_hz", "gyro_range_rad_s", "accel_range_m_s2"))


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
        self._limit_gyro = p.gyro_range_rad_s
        self._limit_accel = p.accel_range_m_s2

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

    def _measure(
        self, t_s: float, omega_frd_rad_s: NDArray[np.float64], f_frd_m_s2: NDArray[np.float64]
    ) -> ImuSample:
        """One sample of the given true rates and specific force at ``t_s``."""
        i = self._i
        if i >= len(self._err_gyro):
            self._refill()
            i = 0
        self._i = i + 1
        gyro = omega_frd_rad_s + self._err_gyro[i]
        accel = f_frd_m_s2 + self._err_accel[i]
        lg = self._limit_gyro
        g = gyro.tolist()
        if max(g) > lg or min(g) < -lg:
            np.clip(gyro, -lg, lg, out=gyro)
        la = self._limit_accel
        a = accel.tolist()
        if max(a) > la or min(a) < -la:
            np.clip(accel, -la, la, out=accel)
        return ImuSample(t_s, gyro, accel)

    def sample(self, truth: TruthState) -> ImuSample:
        """One measurement of ``truth`` now (advances noise and bias by one sample period)."""
        return self._measure(truth.t_s, truth.omega_frd_rad_s, truth.specific_force_frd_m_s2)

    def push(self, truth: TruthState) -> None:
        """Offer the truth at one physics step; samples falling due are taken and queued."""
        sched = self._sched
        t = truth.t_s
        if sched.t0_s is None:
            sched.start(t)
        while sched.t_next_s <= t + TIME_EPS_S:
            t_k = sched.t_next_s
            prev = self._prev
            if t - t_k <= TIME_EPS_S or prev is None or t - prev.t_s <= TIME_EPS_S:
                s = self._measure(t_k, truth.omega_frd_rad_s, truth.specific_force_frd_m_s2)
            else:
                w = (t_k - prev.t_s) / (t - prev.t_s)
                omega = prev.omega_frd_rad_s + w * (truth.omega_frd_rad_s - prev.omega_frd_rad_s)
                f = prev.specific_force_frd_m_s2 + w * (
                    truth.specific_force_frd_m_s2 - prev.specific_force_frd_m_s2
                )
                s = self._measure(t_k, omega, f)
            sched.queue.append((t_k + sched.latency_s, s))
            sched.advance()
        self._prev = truth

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

    def __post_init__(self) -> None:
        _check_fields(self, positive=("rate_hz",))


class AutopilotAttitude:
    """The emulated autopilot's attitude estimate: the truth (as ``sitl.mavlink_autopilot``'s), at its rate.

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
            sched.queue.append((t + sched.latency_s, (t, np.array(truth.q_body_to_ned, dtype=np.float64))))
            while sched.t_next_s <= t + TIME_EPS_S:
                sched.advance()

    def ready(self, t_s: float) -> list[tuple[float, NDArray[np.float64]]]:
        """The queued samples whose delivery time is ≤ ``t_s``, oldest first."""
        return self._sched.pop_ready(t_s)
