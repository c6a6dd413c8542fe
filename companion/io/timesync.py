"""TIMESYNC clock-offset estimation between the autopilot's boot clock and the companion's clock.

The companion sends TIMESYNC requests (``tc1 = 0``, ``ts1`` = its own time in ns); the autopilot
answers with ``ts1`` echoed and ``tc1`` = its boot time in ns. The offset (companion − autopilot)
is taken at the round trip's midpoint and smoothed as PX4's ``Timesync`` does: a double
exponential filter (offset and per-sample skew) whose gains fall from 0.05 to 0.003 over 500
samples along PX4's curve; samples with a round trip over 10 ms are rejected. A departure from
PX4: the check for large deviations (> 100 ms) starts after a few samples rather than after the
500-sample convergence window, so that an autopilot reboot early in a flight resets the filter
(after more than 5 consecutive deviating samples) instead of being smoothed in slowly.

Pure and synchronous: times are handed in, nothing reads a clock.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

from companion.errors import ConfigError

NS_PER_S = 1_000_000_000


@dataclass(frozen=True)
class TimesyncConfig:
    """Filter parameters (PX4's ``Timesync.hpp`` values by default)."""

    max_rtt_ns: int = 10_000_000
    alpha_initial: float = 0.05
    alpha_final: float = 0.003
    beta_initial: float = 0.05
    beta_final: float = 0.003
    convergence_window: int = 500
    max_deviation_ns: int = 100_000_000
    max_consecutive_deviations: int = 5
    deviation_check_after: int = 5  # samples before deviations count (PX4: the convergence window)
    max_outstanding: int = 32  # requests remembered for matching answers

    def __post_init__(self) -> None:
        """Reject parameters the filter cannot use."""
        for name in ("alpha_initial", "alpha_final", "beta_initial", "beta_final"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 < v <= 1.0):
                raise ConfigError("TimesyncConfig", name, f"must be in (0, 1], got {v!r}")
        for name in ("max_rtt_ns", "convergence_window", "max_deviation_ns", "max_outstanding"):
            if getattr(self, name) <= 0:
                raise ConfigError("TimesyncConfig", name, f"must be > 0, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class TimesyncStats:
    """Counters of what the estimator did with the answers it got."""

    requests: int
    accepted: int
    rejected_rtt: int
    rejected_deviation: int
    unmatched: int  # answers to no request of ours (stale, duplicated or forged)
    resets: int
    last_rtt_ns: int | None


class TimesyncEstimator:
    """Offset between the autopilot's boot clock and the companion's clock, from TIMESYNC round trips."""

    def __init__(self, config: TimesyncConfig | None = None) -> None:
        self._cfg = config or TimesyncConfig()
        self._outstanding: OrderedDict[int, None] = OrderedDict()
        self._offset_ns = 0.0
        self._skew_ns = 0.0
        self._sequence = 0
        self._high_deviation = 0
        self._requests = 0
        self._accepted = 0
        self._rejected_rtt = 0
        self._rejected_deviation = 0
        self._unmatched = 0
        self._resets = 0
        self._last_rtt_ns: int | None = None

    @property
    def has_estimate(self) -> bool:
        """Whether at least one round trip has been accepted since the last reset."""
        return self._sequence > 0

    @property
    def samples(self) -> int:
        """Accepted round trips since the last reset."""
        return self._sequence

    @property
    def converged(self) -> bool:
        """Whether the gains have reached their final values (PX4's convergence window)."""
        return self._sequence >= self._cfg.convergence_window

    @property
    def offset_ns(self) -> float | None:
        """Companion time minus autopilot time (ns), None before the first accepted round trip."""
        return self._offset_ns if self._sequence > 0 else None

    @property
    def stats(self) -> TimesyncStats:
        """Counters so far."""
        return TimesyncStats(
            self._requests,
            self._accepted,
            self._rejected_rtt,
            self._rejected_deviation,
            self._unmatched,
            self._resets,
            self._last_rtt_ns,
        )

    def on_request_sent(self, ts1_ns: int) -> None:
        """Remember a request whose ``ts1`` (companion time, ns) an answer must echo."""
        self._requests += 1
        self._outstanding[int(ts1_ns)] = None
        while len(self._outstanding) > self._cfg.max_outstanding:
            self._outstanding.popitem(last=False)

    def on_response(self, ts1_ns: int, tc1_ns: int, now_ns: int) -> bool:
        """Take an answer (``ts1`` echoed, ``tc1`` autopilot ns) received at ``now_ns``; True if used."""
        if ts1_ns not in self._outstanding or tc1_ns <= 0:
            self._unmatched += 1
            return False
        del self._outstanding[ts1_ns]
        rtt_ns = now_ns - ts1_ns
        self._last_rtt_ns = rtt_ns
        if rtt_ns < 0 or rtt_ns > self._cfg.max_rtt_ns:
            self._rejected_rtt += 1
            return False
        offset_ns = (ts1_ns + now_ns) / 2.0 - tc1_ns
        if self._sequence >= self._cfg.deviation_check_after and (
            abs(offset_ns - self._offset_ns) > self._cfg.max_deviation_ns
        ):
            self._rejected_deviation += 1
            self._high_deviation += 1
            if self._high_deviation > self._cfg.max_consecutive_deviations:
                self.reset()
            return False
        self._high_deviation = 0
        self._add_sample(offset_ns)
        self._accepted += 1
        return True

    def reset(self) -> None:
        """Forget the estimate (a clock jump or an autopilot reboot)."""
        self._offset_ns = 0.0
        self._skew_ns = 0.0
        self._sequence = 0
        self._high_deviation = 0
        self._resets += 1

    def autopilot_to_companion_s(self, t_autopilot_s: float) -> float:
        """An autopilot boot time (s) on the companion's clock (s); raises before any estimate."""
        if self._sequence == 0:
            raise RuntimeError("no TIMESYNC estimate yet")
        return t_autopilot_s + self._offset_ns / NS_PER_S

    def _gains(self) -> tuple[float, float]:
        """PX4's interpolation of α and β with the progress through the convergence window."""
        cfg = self._cfg
        progress = min(self._sequence / cfg.convergence_window, 1.0)
        p = 1.0 if progress >= 1.0 else 1.0 - math.exp(0.5 * (1.0 - 1.0 / (1.0 - progress)))
        alpha = p * cfg.alpha_final + (1.0 - p) * cfg.alpha_initial
        beta = p * cfg.beta_final + (1.0 - p) * cfg.beta_initial
        return alpha, beta

    def _add_sample(self, offset_ns: float) -> None:
        """Double exponential smoothing of the offset and its per-sample skew (PX4 add_sample)."""
        if self._sequence == 0:
            self._offset_ns = offset_ns
            self._skew_ns = 0.0
        else:
            alpha, beta = self._gains()
            prev = self._offset_ns
            self._offset_ns = alpha * offset_ns + (1.0 - alpha) * (self._offset_ns + self._skew_ns)
            self._skew_ns = beta * (self._offset_ns - prev) + (1.0 - beta) * self._skew_ns
        self._sequence += 1
