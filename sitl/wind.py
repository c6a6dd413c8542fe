"""Wind: a constant mean plus seeded gusts, each NED axis a first-order Gauss–Markov process.

A first-order Gauss–Markov process is the simplest Dryden-like gust model: exponential
autocorrelation ``σ² exp(−|τ|/T)`` (Dryden's longitudinal spectrum, with ``T = L/V``). It is
discretised exactly, ``x ← φ x + σ √(1 − φ²) n`` with ``φ = exp(−dt/T)``, and starts from its
stationary distribution, so its statistics do not depend on the step or the time since start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.errors import ConfigError
from sitl.vehicle import DEFAULT_DT_S, ZERO3, Float3

_BLOCK = 1024  # normals drawn per call to the generator (one draw per call costs ~1 µs)


@dataclass(frozen=True)
class WindParams:
    """Mean wind (NED, m/s) plus gusts of per-axis standard deviation and correlation time."""

    mean_ned_m_s: Float3 = ZERO3
    gust_std_ned_m_s: Float3 = ZERO3
    correlation_time_ned_s: Float3 = (2.0, 2.0, 2.0)

    def __post_init__(self) -> None:
        """Check every field, naming the bad one."""
        owner = type(self).__name__
        for name in ("mean_ned_m_s", "gust_std_ned_m_s", "correlation_time_ned_s"):
            values = getattr(self, name)
            if len(values) != 3:
                raise ConfigError(owner, name, f"needs 3 values (N, E, D), got {len(values)}")
            for i, v in enumerate(values):
                if not math.isfinite(v):
                    raise ConfigError(owner, f"{name}[{i}]", f"must be finite, got {v!r}")
        for i, v in enumerate(self.gust_std_ned_m_s):
            if v < 0.0:
                raise ConfigError(owner, f"gust_std_ned_m_s[{i}]", f"must be ≥ 0, got {v!r}")
        for i, v in enumerate(self.correlation_time_ned_s):
            if v <= 0.0:
                raise ConfigError(owner, f"correlation_time_ned_s[{i}]", f"must be > 0, got {v!r}")

    @staticmethod
    def isotropic(mean_ned_m_s: Float3, gust_std_m_s: float, correlation_time_s: float) -> WindParams:
        """The same gust intensity and correlation time on every axis."""
        return WindParams(
            mean_ned_m_s=mean_ned_m_s,
            gust_std_ned_m_s=(gust_std_m_s, gust_std_m_s, gust_std_m_s),
            correlation_time_ned_s=(correlation_time_s, correlation_time_s, correlation_time_s),
        )


class Wind:
    """The wind at a fixed step: ``step()`` advances it by ``dt_s`` and returns the new NED vector."""

    __slots__ = ("_a", "_block", "_dt", "_i", "_mean", "_phi", "_rng", "_x", "params", "wind_ned_m_s")

    def __init__(self, params: WindParams, rng: np.random.Generator, dt_s: float = DEFAULT_DT_S) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ConfigError("Wind", "dt_s", f"must be finite and > 0, got {dt_s!r}")
        self.params = params
        self._rng = rng
        self._dt = dt_s
        self._mean = tuple(float(v) for v in params.mean_ned_m_s)
        self._phi = tuple(math.exp(-dt_s / T) for T in params.correlation_time_ned_s)
        self._a = tuple(
            s * math.sqrt(1.0 - p * p) for s, p in zip(params.gust_std_ned_m_s, self._phi, strict=True)
        )
        self._block: list[list[float]] = []
        self._i = _BLOCK
        x0 = self._normals()
        self._x = [s * n for s, n in zip(params.gust_std_ned_m_s, x0, strict=True)]
        self.wind_ned_m_s: Float3 = self._total()

    @property
    def dt_s(self) -> float:
        """The fixed step in seconds."""
        return self._dt

    @property
    def gust_ned_m_s(self) -> Float3:
        """The gust part alone (the wind minus its mean)."""
        return (self._x[0], self._x[1], self._x[2])

    def _normals(self) -> list[float]:
        """Three standard normals from the pre-drawn block."""
        if self._i >= _BLOCK:
            self._block = self._rng.standard_normal((_BLOCK, 3)).tolist()
            self._i = 0
        n = self._block[self._i]
        self._i += 1
        return n

    def _total(self) -> Float3:
        """Mean plus gust as a tuple."""
        m, x = self._mean, self._x
        return (m[0] + x[0], m[1] + x[1], m[2] + x[2])

    def step(self) -> Float3:
        """Advance the gusts by one step and return the wind (NED, m/s)."""
        n = self._normals()
        x, p, a = self._x, self._phi, self._a
        x[0] = p[0] * x[0] + a[0] * n[0]
        x[1] = p[1] * x[1] + a[1] * n[1]
        x[2] = p[2] * x[2] + a[2] * n[2]
        m = self._mean
        w = (m[0] + x[0], m[1] + x[1], m[2] + x[2])
        self.wind_ned_m_s = w
        return w
