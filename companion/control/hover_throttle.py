"""The hover throttle learnt in flight: a one-state Kalman filter on the thrust the IMU measures.

As PX4's ``mc_hover_thrust_estimator`` (``ZeroOrderHoverThrustEkf``): the state is the hover
throttle ``h``, a random walk (``process_std_per_rt_s``); each IMU sample measures the thrust per
unit mass the accelerometer reads along body z (``Ekf.thrust_accel_m_s2``: bias and vertical drag
taken off) against the throttle sent, through the configured thrust curve:

    y = (T/m)·c = g · f(τ/h),   f(x) = x (linear) or x² (quadratic),

with ``τ`` the throttle in force at the sample (the setpoint sent ``latency_s`` before it) and
``c = cos(tilt)`` when the autopilot divides the throttle by it (ArduPilot's angle boost), else 1.
The measurement is linearised at the estimate, ``H = ∂y/∂h = −g f'(τ/h) τ/h²``; an innovation
beyond ``gate_sd`` sigmas is not fused, and a run of rejections the same way (the low-passed
signed test ratio beyond 0.2, PX4's test) bumps the variance so that a real change is followed.

What the law flies is not the filter's state but ``estimate``, which follows it at no more than
``max_rate_per_s`` (throttle per second) and stays within ``range_fraction`` of the seed: a
transient the filter takes for a change of thrust (ground effect, a gust's vertical load, a
bump) moves the thrust the law asks for slowly and boundedly. Time constant: for a steady
throttle the filter's gain settles where its time constant is ``σ_y/(q |H| √f_s)`` (``σ_y`` the
measurement noise per sample, ``q`` the process noise, ``f_s`` the IMU rate): with the defaults
and ``H ≈ g/h`` that is about 4.4 s at 200 Hz (steady sigma ≈ 0.2 % of a 0.365 hover). From 20 %
off the filter itself settles within a second (its prior sigma is wide) and the rate bound sets the
pace (0.073 of throttle at 0.03/s is 2.4 s); a sag of 15 % over 10 min (≈ 0.0001/s) is followed
within ``rate·τ`` ≈ 0.0005 of throttle.

It learns only from samples the shell says the core's setpoint was flown for (``learning``):
not while the guard holds, climbs or hands back, not before engagement or at rest, where the
throttle in force is not the one the core sent. While frozen the estimate is kept and its
variance grows as the random walk says. The filter is deterministic: the same samples give the
same estimate (replay).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

from companion.control.setpoint import ThrustCurve, ThrustModel
from companion.geometry import GRAVITY_M_S2


@dataclass(frozen=True)
class HoverEstimatorConfig:
    """The filter's tuning (defaults: PX4's where it has one; ``initial_std`` its HTE_HT_ERR_INIT)."""

    enabled: bool = True
    initial_std: float = 0.1  # throttle: the seed's sigma
    process_std_per_rt_s: float = 3.0e-4  # throttle/√s: the hover throttle's random walk
    # per IMU sample (vibration, the motors' unmodelled lag): the start, then learnt from the residuals
    # (PX4's updateMeasurementNoise) within [min, max]
    accel_noise_std_m_s2: float = 0.5
    min_accel_noise_std_m_s2: float = 0.05
    max_accel_noise_std_m_s2: float = 20.0
    gate_sd: float = 3.0
    max_rate_per_s: float = 0.03  # throttle/s: the most the flown estimate moves
    range_fraction: float = 0.5  # the estimate stays within seed·(1 ± this)
    latency_s: float = 0.02  # from the setpoint's instant to its thrust (transport, the motors)

    def __post_init__(self) -> None:
        for name in (
            "initial_std",
            "process_std_per_rt_s",
            "accel_noise_std_m_s2",
            "min_accel_noise_std_m_s2",
            "max_accel_noise_std_m_s2",
            "gate_sd",
            "max_rate_per_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"hover estimation {name} must be finite and > 0, got {v!r}")
        if not 0.0 < self.range_fraction < 1.0:
            raise ValueError(
                f"hover estimation range_fraction must be in (0, 1), got {self.range_fraction!r}"
            )
        if not self.min_accel_noise_std_m_s2 <= self.accel_noise_std_m_s2 <= self.max_accel_noise_std_m_s2:
            raise ValueError("hover estimation accel_noise_std_m_s2 must be within its min and max")
        if not (math.isfinite(self.latency_s) and 0.0 <= self.latency_s <= 1.0):
            raise ValueError(f"hover estimation latency_s must be in [0, 1] s, got {self.latency_s!r}")


@dataclass(frozen=True)
class HoverEstimate:
    """The estimate flown, the filter's state and sigma, and whether it learnt at its last sample."""

    hover_throttle: float
    filter_hover_throttle: float
    std: float
    accel_noise_std_m_s2: float  # the measurement noise as learnt
    learning: bool
    samples_fused: int
    samples_rejected: int


_LPF_TIME_CONSTANT_S = 1.0  # PX4's low-pass of the signed test ratio and of the residual
_NOISE_TIME_CONSTANT_S = 2.0  # PX4's learning of the measurement noise
_LARGE_OFFSET_RATIO = 0.2  # PX4's: a run of rejections on one side


class HoverThrottleEstimator:
    """``throttle_sent`` at each setpoint, ``imu`` at each sample: ``estimate`` and ``thrust_model``."""

    def __init__(self, config: HoverEstimatorConfig, model: ThrustModel) -> None:
        self.config = config
        self.seed = model.hover_throttle
        self._model = model
        # the thrust model's limits need throttle_min < h < throttle_max: keep a margin inside
        lo = max(self.seed * (1.0 - config.range_fraction), model.throttle_min + 0.01)
        hi = min(self.seed * (1.0 + config.range_fraction), model.throttle_max - 0.01)
        self.bounds = (min(lo, self.seed), max(hi, self.seed))
        self._h = self.seed  # the filter's state
        self._p = config.initial_std**2
        self._out = self.seed  # the rate-bounded estimate the law flies
        self._t: float | None = None  # the last sample's time
        self._ratio_lpf = 0.0
        self._residual_lpf = 0.0
        self._r = config.accel_noise_std_m_s2**2
        # (instant, throttle, flown) of the core's setpoints, oldest first
        self._sent: deque[tuple[float, float, bool]] = deque(maxlen=64)
        self._learning = False
        self.fused = 0
        self.rejected = 0

    # ------------------------------------------------------------------ inputs
    def setpoint_sent(self, t_s: float, throttle: float) -> None:
        """The core's setpoint of ``t_s`` carried ``throttle`` (flown unless ``last_not_flown`` says)."""
        if math.isfinite(t_s) and math.isfinite(throttle):
            self._sent.append((t_s, throttle, True))

    def last_not_flown(self) -> None:
        """The shell did not fly the last setpoint (the guard reacted, or control ended)."""
        if self._sent:
            t, thr, _ = self._sent[-1]
            self._sent[-1] = (t, thr, False)

    def no_setpoint(self, t_s: float) -> None:
        """From ``t_s`` nothing of the core's is in force (no setpoint, or not flown)."""
        if math.isfinite(t_s) and (not self._sent or t_s >= self._sent[-1][0]):
            self._sent.append((t_s, math.nan, False))

    def _throttle_at(self, t_s: float) -> float | None:
        """The throttle of the core's setpoint in force at ``t_s`` if it was flown, else None."""
        for t, thr, flown in reversed(self._sent):
            if t <= t_s:
                return thr if flown and math.isfinite(thr) else None
        return None

    def imu(self, t_s: float, thrust_accel_m_s2: float, cos_tilt: float) -> None:
        """One IMU sample: the thrust per unit mass along body z, and the cosine of the tilt."""
        if not (math.isfinite(t_s) and math.isfinite(thrust_accel_m_s2) and math.isfinite(cos_tilt)):
            return
        dt = 0.0 if self._t is None else t_s - self._t
        if dt < 0.0:  # out of order: the filter's time does not go back
            return
        self._t = t_s
        cfg = self.config
        self._p = min(self._p + cfg.process_std_per_rt_s**2 * dt, cfg.initial_std**2)
        throttle = self._throttle_at(t_s - cfg.latency_s)
        self._learning = throttle is not None and throttle > 0.0 and cos_tilt > 0.5
        if self._learning:
            assert throttle is not None
            c = cos_tilt if self._model.autopilot_tilt_compensation else 1.0
            self._fuse(thrust_accel_m_s2 * c, throttle, dt)
        self._follow(dt)

    # ------------------------------------------------------------------ the filter
    def _fuse(self, y: float, throttle: float, dt: float) -> None:
        cfg, h = self.config, self._h
        x = throttle / h
        if self._model.curve is ThrustCurve.LINEAR:
            predicted, H = GRAVITY_M_S2 * x, -GRAVITY_M_S2 * x / h
        else:
            predicted, H = GRAVITY_M_S2 * x * x, -2.0 * GRAVITY_M_S2 * x * x / h
        s = H * H * self._p + self._r
        innov = y - predicted
        residual = innov
        ratio = innov * innov / (cfg.gate_sd * cfg.gate_sd * s)
        if ratio < 1.0:
            k = self._p * H / s
            self._h = min(max(h + k * innov, self.bounds[0]), self.bounds[1])
            self._p = max((1.0 - k * H) * self._p, 1e-12)
            self.fused += 1
            residual = innov - H * (self._h - h)  # the innovation the new state leaves
        else:
            self.rejected += 1
            if abs(self._ratio_lpf) > _LARGE_OFFSET_RATIO:
                # rejected on one side for a while: the hover throttle changed, or the filter is wrong
                self._p = min(self._p + 1e3 * cfg.process_std_per_rt_s**2 * dt, cfg.initial_std**2)
        alpha = dt / (_LPF_TIME_CONSTANT_S + dt) if dt > 0.0 else 0.0
        signed = math.copysign(min(ratio, 1.0), innov)
        self._ratio_lpf += alpha * (signed - self._ratio_lpf)
        self._residual_lpf += alpha * (residual - self._residual_lpf)
        # the measurement noise from the residuals about their mean (PX4's updateMeasurementNoise)
        beta = dt / (_NOISE_TIME_CONSTANT_S + dt) if dt > 0.0 else 0.0
        unbiased = residual - self._residual_lpf
        r = self._r + beta * (unbiased * unbiased + H * H * self._p - self._r)
        self._r = min(max(r, cfg.min_accel_noise_std_m_s2**2), cfg.max_accel_noise_std_m_s2**2)

    def _follow(self, dt: float) -> None:
        """The flown estimate toward the filter's, at the bounded rate."""
        step = self.config.max_rate_per_s * dt
        self._out = min(max(self._h, self._out - step), self._out + step)

    # ------------------------------------------------------------------ outputs
    @property
    def learning(self) -> bool:
        """Whether the last sample was fused or tested (the core's setpoint was in force, flown)."""
        return self._learning

    @property
    def estimate(self) -> HoverEstimate:
        """The estimate flown and the filter's state."""
        return HoverEstimate(
            self._out,
            self._h,
            math.sqrt(self._p),
            math.sqrt(self._r),
            self._learning,
            self.fused,
            self.rejected,
        )

    def thrust_model(self) -> ThrustModel:
        """The configured thrust model with the estimated hover throttle."""
        if self._out == self._model.hover_throttle:
            return self._model
        return replace(self._model, hover_throttle=self._out)


@dataclass(frozen=True)
class HoverSeed:
    """The hover throttle the estimator starts from, where it came from, and what to log of it."""

    hover_throttle: float
    from_autopilot: bool
    warning: bool  # the autopilot's value could not be used, or differs from the config by much
    message: str


def hover_seed(
    configured: float,
    reported: float | None,
    param_name: str,
    warn_fraction: float,
    limits: tuple[float, float],
    why_missing: str = "",
) -> HoverSeed:
    """The estimator's seed: the autopilot's ``reported`` hover throttle when it is one the thrust
    model can fly (strictly within ``limits``), else the ``configured`` one, said why.

    A reported value off the configured one by more than ``warn_fraction`` (relative) is used, and
    said as a warning: one of the two is wrong, and the config's is what a user checks first.
    """
    lo, hi = limits
    if reported is None or not math.isfinite(reported):
        why = why_missing or "no answer"
        return HoverSeed(
            configured, False, True, f"{param_name} not read ({why}): the configured {configured:.3f} is used"
        )
    if not lo < reported < hi:
        return HoverSeed(
            configured,
            False,
            True,
            f"{param_name} is {reported:g}, outside the throttle limits ({lo:g}, {hi:g}): "
            f"the configured {configured:.3f} is used",
        )
    off = reported / configured - 1.0
    if abs(off) > warn_fraction:
        return HoverSeed(
            reported,
            True,
            True,
            f"{param_name} is {reported:.3f}, {100 * off:+.0f} % from the configured "
            f"vehicle.hover_throttle {configured:.3f} (more than {100 * warn_fraction:g} %): "
            "seeded from the autopilot's; check the config",
        )
    return HoverSeed(
        reported,
        True,
        False,
        f"{param_name} is {reported:.3f} ({100 * off:+.1f} % from the configured {configured:.3f}): "
        "seeded from it",
    )
