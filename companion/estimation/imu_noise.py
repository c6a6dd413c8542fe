"""The IMU's white noise, measured from its own samples: per axis, for the gyro and the accelerometer.

Why: an airframe's vibration is part of what the accelerometer reads, and it is not on any datasheet.
PX4's SIH, armed, reads 0.5 / 1.7 / 1.4 m/s² per sample (x/y/z), about a hundred times the
ICM-42688-P's 70 µg/√Hz; a filter that believes the datasheet rejects nearly every drag update at
its χ² gate. The filter's measurement noise ``R`` and its process noise follow what is measured here.

What is measured, per axis, as a variance per sample ``σ²``:

- at rest (landed, disarmed: the signal is constant), the spread about the running mean: the
  residual ``r = x − m̄`` with ``m̄`` the mean before ``x`` (exponential, of weight ``α``), whose
  variance is ``σ² · 2/(2 − α)`` for white noise, so ``σ² ≈ r² (2 − α)/2``;
- in flight (the signal moves: drag, thrust, rotation), the spread of the high-passed samples, the
  second difference: ``E[(x_n − 2x_{n−1} + x_{n−2})²] = 6σ²`` for white noise, while a signal
  adds only its curvature ``(s̈ dt²)²`` (a first difference would add the slope's ``(ṡ dt)²``: a
  manoeuvre's 1 rad/s² at 200 Hz is 5 mrad/s, seven times the gyro's datasheet noise). A vibration
  (a tone) above a sixth of the sample rate reads high by this measure (``(2 − 2 cos 2πf/fs)²/6``:
  up to 2.7× the variance at Nyquist): the filter then believes the sensor noisier than it is,
  which is the safe side.

Each squared residual enters an exponential average of time constant ``time_constant_s``: the
estimate changes slowly (its own scatter is ``√(dt/τ)`` of the variance: 7 % at 200 Hz over 1 s).
Until that many samples have arrived the average is the plain mean of those seen (weight ``1/n``),
so that the first estimate is there within a few samples. After that a residual is clipped at
``clip_sigma`` of the current estimate: one outlier (a glitch, a thrust step) moves it by at most
``α · clip_sigma²`` of itself, while a real rise of the noise is still followed within a few dozen
samples (each clipped sample multiplies the variance by ``1 + α (clip_sigma² − 1)``).

The sample interval is averaged likewise: the noise *density* of the process noise is
``σ · √dt``. Nothing here reads a clock; the same samples give the same estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.geometry import Float3

_AXES = 6  # gyro x, y, z; accel x, y, z
_GAP = 3.0  # an interval this many mean intervals long is a gap (a dropped sample or two is not)
_GAP_WEIGHT = 1.0 / 16.0  # a gap's weight in the mean interval


@dataclass(frozen=True)
class ImuNoise:
    """The IMU's measured white noise: one-sigma per sample (FRD axes), and the mean sample interval."""

    gyro_std_frd_rad_s: Float3
    accel_std_frd_m_s2: Float3
    sample_interval_s: float
    samples: int  # how many samples the estimate rests on (0: none yet, the figures are nan)

    def gyro_density_rad_s_rt_hz(self, axis: int) -> float:
        """The gyro's noise density on ``axis`` (``σ √dt``)."""
        return self.gyro_std_frd_rad_s[axis] * math.sqrt(self.sample_interval_s)

    def accel_density_m_s2_rt_hz(self, axis: int) -> float:
        """The accelerometer's noise density on ``axis`` (``σ √dt``)."""
        return self.accel_std_frd_m_s2[axis] * math.sqrt(self.sample_interval_s)


class ImuNoiseEstimator:
    """Per-axis white-noise variance of the gyro and accelerometer samples (see the module docstring).

    ``add(gyro, accel, dt, at_rest)`` with each accepted sample and the interval since the last one;
    ``estimate()`` the figures so far.
    """

    __slots__ = ("_alpha_dt", "_before", "_clip2", "_dt", "_last", "_mean", "_n", "_var", "_warm")

    def __init__(self, time_constant_s: float, clip_sigma: float = 6.0) -> None:
        if not (math.isfinite(time_constant_s) and time_constant_s > 0.0):
            raise ValueError(f"time_constant_s must be a positive number, got {time_constant_s!r}")
        self._alpha_dt = 1.0 / time_constant_s  # α = dt / τ
        self._clip2 = clip_sigma * clip_sigma
        self._var = [0.0] * _AXES
        self._mean = [0.0] * _AXES
        self._last: tuple[float, ...] | None = None
        self._before: tuple[float, ...] | None = None  # the sample before the last
        self._dt = 0.0
        self._n = 0
        self._warm = 0  # how many samples the running mean holds (0: none, it starts at the last)

    def add(self, gyro: Float3, accel: Float3, dt: float, at_rest: bool) -> None:
        """One sample, ``dt`` after the last one added. A first sample, or one after a gap (``dt``
        not positive, or over ``_GAP`` of the mean interval: across it the differences would hold
        whatever the vehicle did), only restarts the differences and the running mean."""
        x = (*gyro, *accel)
        last, before = self._last, self._before
        if last is None or not (0.0 < dt <= _GAP * self._dt or (self._n == 0 and 0.0 < dt < math.inf)):
            if self._n > 0 and 0.0 < dt < math.inf:
                # a slower stream (PX4 falling back to 50 Hz) is a gap only until the mean follows it
                self._dt += (dt - self._dt) * _GAP_WEIGHT
            self._last, self._before = x, None
            self._warm = 0  # the running mean restarts from this sample, if the next is at rest
            return
        self._last, self._before = x, last
        alpha = min(dt * self._alpha_dt, 1.0)
        if at_rest:
            # the spread about the running mean of the samples before (a plain mean while it warms
            # up): Var(x − m̄) = σ² (1 + 1/k) for a mean of k samples (w = 1/(k + 1): σ² = r² (1 − w)),
            # σ² · 2/(2 − w) for an exponential one
            if self._warm == 0:
                self._mean, self._warm = list(last), 1
            wm = max(1.0 / (self._warm + 1), alpha)
            shrink = 1.0 - wm if wm > alpha else 1.0 - 0.5 * wm
            mean = self._mean
            sample = []
            for i in range(_AXES):
                r = x[i] - mean[i]
                mean[i] += wm * r
                sample.append(r * r * shrink)
            self._warm += 1
        elif before is not None:
            # in flight: the second difference, E[(x_n − 2x_{n−1} + x_{n−2})²] = 6σ²
            d = [xi - 2.0 * li + bi for xi, li, bi in zip(x, last, before)]  # noqa: B905 (six each)
            sample = [di * di * (1.0 / 6.0) for di in d]
            self._warm = 0
        else:
            self._warm = 0
            return
        n = self._n + 1
        self._n = n
        w = max(1.0 / n, alpha)
        self._dt += w * (dt - self._dt)
        var = self._var
        if 1.0 / n > alpha:  # warming up: the plain mean, unclipped
            self._var = [v + w * (si - v) for v, si in zip(var, sample)]  # noqa: B905
        else:
            # a residual clipped at clip_sigma of the estimate: one outlier moves it by α clip² at most
            clip2 = self._clip2
            self._var = [v + w * (min(si, clip2 * v) - v) for v, si in zip(var, sample)]  # noqa: B905

    def estimate(self) -> ImuNoise:
        """The figures so far (nan before two samples)."""
        if self._n == 0:
            nan3 = (math.nan, math.nan, math.nan)
            return ImuNoise(nan3, nan3, math.nan, 0)
        s = [math.sqrt(v) for v in self._var]
        return ImuNoise((s[0], s[1], s[2]), (s[3], s[4], s[5]), self._dt, self._n)
