"""Wind: a constant mean plus seeded gusts, each NED axis a first-order Gauss–Markov process.

A first-order Gauss–Markov process is the simplest Dryden-like gust model: exponential
autocorrelation ``σ² exp(−|τ|/T)`` (Dryden's longitudinal spectrum, with ``T = L/V``). It is
discretised exactly, ``x ← φ x + σ √(1 − φ²) n`` with ``φ = exp(−dt/T)``, and starts from its
stationary distribution, so its statistics do not depend on the step or the time since start.
The step itself is the numba kernel ``sitl.plant_kernels.wind_step``; the normals are drawn here,
in blocks, from the injected generator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.errors import ConfigError
from sitl import plant_kernels as pk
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

    __slots__ = ("_block", "_dt", "_p", "_rng", "_s", "params")

    def __init__(self, params: WindParams, rng: np.random.Generator, dt_s: float = DEFAULT_DT_S) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ConfigError("Wind", "dt_s", f"must be finite and > 0, got {dt_s!r}")
        self.params = params
        self._rng = rng
        self._dt = dt_s
        phi = [math.exp(-dt_s / T) for T in params.correlation_time_ned_s]
        c = np.zeros(pk.WP_N)
        c[pk.WP_PHI : pk.WP_PHI + 3] = phi
        c[pk.WP_A : pk.WP_A + 3] = [
            s * math.sqrt(1.0 - p * p) for s, p in zip(params.gust_std_ned_m_s, phi, strict=True)
        ]
        c[pk.WP_MEAN : pk.WP_MEAN + 3] = params.mean_ned_m_s
        self._p = c
        self._s = np.zeros(pk.WS_N)
        self._block = np.empty((0, 3))
        self.refill()
        # the gusts start from their stationary distribution
        self._s[pk.W_X : pk.W_X + 3] = np.array(params.gust_std_ned_m_s, dtype=np.float64) * self._block[0]
        self._s[pk.W_I] = 1.0
        self._s[pk.W_W : pk.W_W + 3] = c[pk.WP_MEAN : pk.WP_MEAN + 3] + self._s[pk.W_X : pk.W_X + 3]

    @property
    def dt_s(self) -> float:
        """The fixed step in seconds."""
        return self._dt

    @property
    def gust_ned_m_s(self) -> Float3:
        """The gust part alone (the wind minus its mean)."""
        x, y, z = self._s[pk.W_X : pk.W_X + 3].tolist()
        return (x, y, z)

    @property
    def wind_ned_m_s(self) -> Float3:
        """The wind (NED, m/s) of the last step: mean plus gust."""
        x, y, z = self._s[pk.W_W : pk.W_W + 3].tolist()
        return (x, y, z)

    def set_mean(self, mean_ned_m_s: Float3 | np.ndarray) -> None:
        """Change the mean wind from the next step on (a gust added to it; the gusts' state is kept)."""
        self._p[pk.WP_MEAN : pk.WP_MEAN + 3] = np.asarray(mean_ned_m_s, dtype=np.float64)

    def refill(self) -> None:
        """Draw the next block of normals if the present one is used up (as the next step needs)."""
        if self._s[pk.W_I] >= self._block.shape[0]:
            self._block = self._rng.standard_normal((_BLOCK, 3))
            self._s[pk.W_I] = 0.0

    def step(self) -> Float3:
        """Advance the gusts by one step and return the wind (NED, m/s)."""
        self.refill()
        return pk.wind_step(self._s, self._p, self._block)
