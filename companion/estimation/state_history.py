"""A timestamped ring buffer of EKF states: attitude at past instants, rotation between two, prediction.

Each entry holds the EKF's estimate at one IMU instant (attitude, NED velocity, down position)
and the bias-corrected body rate the EKF integrated over the interval that ends there. From the
rates the buffer keeps a gyro-integrated body orientation ``G(t)`` (relative to an arbitrary start):
between two entries the rate is held, so ``G`` is exact for what the EKF integrated.

- ``rotation_between(t0, t1) = G(t0)ᵀ G(t1) = R(t0)ᵀ R(t1)``: body vectors at ``t1`` into the body
  frame at ``t0`` (for derotation); smooth, untouched by the EKF's corrections.
- ``attitude_at(t) = R_latest · G(t_latest)ᵀ G(t)``: the latest (best) estimate carried back by the
  gyro (a fixed-lag smoother for attitude), so an exposure instant gets every correction made since.
- ``predict(t)`` beyond the latest entry: constant body rate, constant velocity.

Bounded memory: ``capacity`` entries, the oldest overwritten. Outside the stored window (older than
the oldest entry, newer than the latest beyond ``max_extrapolation_s``, or a prediction further than
``max_prediction_s``) queries raise ``OutsideHistoryError``; ``covers(t)`` says beforehand. A gap of
more than ``max_gap_s`` between two recorded instants (an IMU dropout) clears the buffer, since no
rate is known across it. Nothing here reads a clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from companion.errors import EstimationError
from companion.geometry import Mat3, Quat, Vec3

Float4 = tuple[float, float, float, float]

__all__ = [
    "HistoryState",
    "OutsideHistoryError",
    "StateHistory",
    "exposure_time_s",
]


def exposure_time_s(t_capture_s: float, camera_latency_s: float) -> float:
    """The exposure instant of a frame stamped ``t_capture_s`` by a camera with this latency."""
    return t_capture_s - camera_latency_s


class OutsideHistoryError(EstimationError):
    """A history query for an instant the buffer cannot answer (names the instant and the window)."""

    def __init__(self, what: str, t_s: float, oldest_s: float | None, newest_s: float | None) -> None:
        self.t_s = t_s
        self.oldest_s = oldest_s
        self.newest_s = newest_s
        window = "empty" if oldest_s is None else f"[{oldest_s:.6f}, {newest_s:.6f}] s"
        super().__init__(f"{what}: t = {t_s:.6f} s is outside the state history (window {window})")


@dataclass(frozen=True)
class HistoryState:
    """The estimate at one instant read from the history (interpolated or predicted)."""

    t_s: float
    q_body_to_ned: Quat
    omega_frd_rad_s: Vec3  # bias-corrected body rate held around ``t_s``
    v_ned_m_s: Vec3
    down_m: float

    @property
    def R_body_to_ned(self) -> Mat3:
        """The attitude as a rotation matrix."""
        return quat_to_matrix(_as_float4(self.q_body_to_ned))


# --- small float quaternion helpers (numpy costs microseconds per call on 4-vectors) ---------------


def quat_mul(p: Float4, q: Float4) -> Float4:
    """The Hamilton product ``p ⊗ q`` of two float 4-tuples (w, x, y, z)."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


def quat_conj(q: Float4) -> Float4:
    """The inverse of a unit quaternion."""
    return (q[0], -q[1], -q[2], -q[3])


def quat_exp(rx: float, ry: float, rz: float) -> Float4:
    """The unit quaternion of the rotation vector ``(rx, ry, rz)`` (radians)."""
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    half = 0.5 * angle
    if half < 1e-9:
        return (1.0 - 0.125 * angle * angle, 0.5 * rx, 0.5 * ry, 0.5 * rz)
    s = math.sin(half) / angle
    return (math.cos(half), rx * s, ry * s, rz * s)


def quat_unit(q: Float4) -> Float4:
    """``q`` normalised, with a non-negative scalar part."""
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return (w / n, x / n, y / n, z / n)


def quat_mul_exp(q: Float4, rx: float, ry: float, rz: float) -> Float4:
    """``q ⊗ exp(r)`` normalised: ``q`` turned by the body-frame rotation vector ``r``."""
    return quat_unit(quat_mul(q, quat_exp(rx, ry, rz)))


def quat_log(q: Float4) -> tuple[float, float, float]:
    """The rotation vector of a unit quaternion (angle in [0, π])."""
    w, x, y, z = q
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return (2.0 * x, 2.0 * y, 2.0 * z)
    k = 2.0 * math.atan2(s, w) / s
    return (x * k, y * k, z * k)


def quat_to_matrix(q: Float4) -> Mat3:
    """The rotation matrix of a unit quaternion (body → NED for an attitude)."""
    w, x, y, z = q
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return np.array(
        [
            [1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy)],
            [2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx)],
            [2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy)],
        ]
    )


def _as_float4(q: ArrayLike) -> Float4:
    """A unit float 4-tuple from any quaternion-like input."""
    a = np.asarray(q, dtype=np.float64).reshape(4)
    return quat_unit((float(a[0]), float(a[1]), float(a[2]), float(a[3])))


class StateHistory:
    """Ring buffer of ``capacity`` timestamped EKF states; queries by time (see the module docstring)."""

    def __init__(
        self,
        capacity: int = 512,
        max_extrapolation_s: float = 0.02,
        max_prediction_s: float = 0.5,
        max_gap_s: float = 0.25,
    ) -> None:
        if capacity < 2:
            raise ValueError(f"StateHistory.capacity must be at least 2, got {capacity}")
        for name, value in (
            ("max_extrapolation_s", max_extrapolation_s),
            ("max_prediction_s", max_prediction_s),
            ("max_gap_s", max_gap_s),
        ):
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"StateHistory.{name} must be finite and >= 0, got {value}")
        self.capacity = capacity
        self.max_extrapolation_s = max_extrapolation_s
        self.max_prediction_s = max_prediction_s
        self.max_gap_s = max_gap_s
        self._t = [0.0] * capacity
        self._g: list[Float4] = [(1.0, 0.0, 0.0, 0.0)] * capacity  # gyro-integrated orientation
        self._w: list[tuple[float, float, float]] = [(0.0, 0.0, 0.0)] * capacity  # rate into entry
        self._q: list[Float4] = [(1.0, 0.0, 0.0, 0.0)] * capacity
        self._v: list[tuple[float, float, float]] = [(0.0, 0.0, 0.0)] * capacity
        self._d = [0.0] * capacity
        self._start = 0  # physical index of the oldest entry
        self._n = 0
        self.rejected = 0  # records refused (non-finite, or not after the latest instant)
        self.gaps = 0  # times the buffer was cleared by a gap

    # --- writing -----------------------------------------------------------------------------------

    def clear(self) -> None:
        """Forget every entry."""
        self._start = 0
        self._n = 0

    def record(
        self,
        t_s: float,
        q_body_to_ned: ArrayLike,
        omega_frd_rad_s: ArrayLike,
        v_ned_m_s: ArrayLike,
        down_m: float,
    ) -> bool:
        """Append the state at ``t_s``; ``omega_frd_rad_s`` is the rate held since the previous entry.

        Returns False (and counts it) for a non-finite entry or one not after the latest instant.
        """
        w = np.asarray(omega_frd_rad_s, dtype=np.float64).reshape(3)
        v = np.asarray(v_ned_m_s, dtype=np.float64).reshape(3)
        qa = np.asarray(q_body_to_ned, dtype=np.float64).reshape(4)
        if not (
            math.isfinite(t_s)
            and math.isfinite(down_m)
            and bool(np.isfinite(w).all() and np.isfinite(v).all() and np.isfinite(qa).all())
            and float(qa @ qa) > 0.0
        ):
            self.rejected += 1
            return False
        return self._record(
            float(t_s),
            _as_float4(qa),
            (float(w[0]), float(w[1]), float(w[2])),
            (float(v[0]), float(v[1]), float(v[2])),
            float(down_m),
        )

    def _record(
        self,
        t_s: float,
        q: Float4,
        w: tuple[float, float, float],
        v: tuple[float, float, float],
        down_m: float,
    ) -> bool:
        """``record`` on checked floats (the EKF's path)."""
        n = self._n
        cap = self.capacity
        if n > 0:
            last = (self._start + n - 1) % cap
            dt = t_s - self._t[last]
            if not dt > 0.0:
                self.rejected += 1
                return False
            if dt > self.max_gap_s:
                self.gaps += 1
                self.clear()
                n = 0
                g: Float4 = (1.0, 0.0, 0.0, 0.0)
            else:
                g = quat_mul_exp(self._g[last], w[0] * dt, w[1] * dt, w[2] * dt)
        else:
            g = (1.0, 0.0, 0.0, 0.0)
        if n < cap:
            i = (self._start + n) % cap
            self._n = n + 1
        else:
            i = self._start
            self._start = (self._start + 1) % cap
        self._t[i] = t_s
        self._g[i] = g
        self._w[i] = w
        self._q[i] = q
        self._v[i] = v
        self._d[i] = down_m
        return True

    def replace_latest(self, q_body_to_ned: ArrayLike, v_ned_m_s: ArrayLike, down_m: float) -> bool:
        """Overwrite the latest entry's estimate (after a correction at that instant); False if empty."""
        if self._n == 0:
            return False
        v = np.asarray(v_ned_m_s, dtype=np.float64).reshape(3)
        qa = np.asarray(q_body_to_ned, dtype=np.float64).reshape(4)
        if not (math.isfinite(down_m) and np.isfinite(v).all() and np.isfinite(qa).all()):
            self.rejected += 1
            return False
        self._replace_latest(_as_float4(qa), (float(v[0]), float(v[1]), float(v[2])), float(down_m))
        return True

    def _replace_latest(self, q: Float4, v: tuple[float, float, float], down_m: float) -> None:
        """``replace_latest`` on checked floats (the EKF's path)."""
        last = (self._start + self._n - 1) % self.capacity
        self._q[last] = q
        self._v[last] = v
        self._d[last] = down_m

    # --- reading -----------------------------------------------------------------------------------

    def __len__(self) -> int:
        return self._n

    @property
    def oldest_s(self) -> float | None:
        """The instant of the oldest entry (None when empty)."""
        return self._t[self._start] if self._n else None

    @property
    def latest_s(self) -> float | None:
        """The instant of the latest entry (None when empty)."""
        return self._t[(self._start + self._n - 1) % self.capacity] if self._n else None

    def covers(self, t_s: float) -> bool:
        """Whether ``attitude_at``/``state_at``/``rotation_between`` can answer for ``t_s``."""
        if self._n == 0 or not math.isfinite(t_s):
            return False
        oldest = self._t[self._start]
        latest = self._t[(self._start + self._n - 1) % self.capacity]
        return oldest <= t_s <= latest + self.max_extrapolation_s

    def latest(self) -> HistoryState:
        """The latest entry."""
        if self._n == 0:
            raise OutsideHistoryError("latest", math.nan, None, None)
        return self.state_at(self._t[(self._start + self._n - 1) % self.capacity])

    def _bracket(self, what: str, t_s: float, extrapolation_s: float) -> int:
        """Logical index ``k`` of the entry at or before ``t_s`` (the latest one past the end)."""
        n = self._n
        if n == 0:
            raise OutsideHistoryError(what, t_s, None, None)
        cap = self.capacity
        start = self._start
        ts = self._t
        oldest = ts[start]
        latest = ts[(start + n - 1) % cap]
        if not (oldest <= t_s <= latest + extrapolation_s):  # also false for NaN
            raise OutsideHistoryError(what, t_s, oldest, latest)
        if t_s >= latest:
            return n - 1
        lo, hi = 0, n - 1  # ts[lo] <= t_s < ts[hi]
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if ts[(start + mid) % cap] <= t_s:
                lo = mid
            else:
                hi = mid
        return lo

    def _gyro_at(self, k: int, t_s: float) -> Float4:
        """``G(t_s)`` from the entry of logical index ``k`` at or before ``t_s`` (rate of the next one)."""
        cap = self.capacity
        i = (self._start + k) % cap
        dt = t_s - self._t[i]
        if dt == 0.0:
            return self._g[i]
        w = self._w[(i + 1) % cap] if k + 1 < self._n else self._w[i]
        return quat_mul_exp(self._g[i], w[0] * dt, w[1] * dt, w[2] * dt)

    def _attitude(self, k: int, t_s: float) -> Float4:
        """The latest estimate carried back (or forward) to ``t_s`` by the gyro."""
        last = (self._start + self._n - 1) % self.capacity
        g_t = self._gyro_at(k, t_s)
        return quat_unit(quat_mul(quat_mul(self._q[last], quat_conj(self._g[last])), g_t))

    def attitude_at(self, t_s: float) -> Quat:
        """The attitude (w, x, y, z, body → NED) at ``t_s`` within the window."""
        k = self._bracket("attitude_at", t_s, self.max_extrapolation_s)
        return np.array(self._attitude(k, t_s))

    def rotation_between(self, t0_s: float, t1_s: float) -> Mat3:
        """``R(t0)ᵀ R(t1)``: body vectors at ``t1`` expressed in the body frame at ``t0``."""
        g0 = self._gyro_at(self._bracket("rotation_between", t0_s, self.max_extrapolation_s), t0_s)
        g1 = self._gyro_at(self._bracket("rotation_between", t1_s, self.max_extrapolation_s), t1_s)
        return quat_to_matrix(quat_unit(quat_mul(quat_conj(g0), g1)))

    def state_at(self, t_s: float) -> HistoryState:
        """The state at ``t_s`` within the window: attitude as ``attitude_at``, velocity interpolated."""
        k = self._bracket("state_at", t_s, self.max_extrapolation_s)
        return self._state(k, t_s)

    def _state(self, k: int, t_s: float) -> HistoryState:
        """The state at ``t_s`` from the bracketing entry of logical index ``k``."""
        cap = self.capacity
        i = (self._start + k) % cap
        q = self._attitude(k, t_s)
        t_i = self._t[i]
        if k + 1 < self._n:
            j = (i + 1) % cap
            w = self._w[j]
            a = (t_s - t_i) / (self._t[j] - t_i)
            vi, vj = self._v[i], self._v[j]
            v = (vi[0] + a * (vj[0] - vi[0]), vi[1] + a * (vj[1] - vi[1]), vi[2] + a * (vj[2] - vi[2]))
            d = self._d[i] + a * (self._d[j] - self._d[i])
        else:
            w = self._w[i]
            v = self._v[i]
            d = self._d[i] + v[2] * (t_s - t_i)
        return HistoryState(t_s, np.array(q), np.array(w), np.array(v), d)

    def predict(self, t_s: float) -> HistoryState:
        """The state at ``t_s``: from the window, or up to ``max_prediction_s`` past the latest entry.

        The prediction holds the latest bias-corrected body rate and the latest velocity.
        """
        k = self._bracket("predict", t_s, self.max_prediction_s)
        return self._state(k, t_s)
