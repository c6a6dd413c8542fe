"""Camera latency calibration: each camera's stamp offset to the IMU, from the rotation its frames see.

What is estimated. A frame stamped ``t`` was exposed at ``t − latency_s`` on the IMU's time base
(``CameraModel.exposure_time_s``). The daemon records each frame with the stamp its camera source
gave it: the configured ``latency_s`` is applied in one place only, the core (``Pipeline`` through
``CameraModel.exposure_time_s``), never before recording. So the offset between a log's frame
stamps and its gyro *is* the ``latency_s`` to configure, whatever the log's own config said (the
configured value is shown next to it, for comparison only). Positive: the stamp is late.

How. Per camera, for each pair of consecutive frames (stamps ``s0 < s1``):

1. points sampled over the whole image are tracked with the project's tracker (``CameraTracker``
   with one cap covering the image, the attitude held at identity and no rotation seed: the rotation
   is what is measured), giving unit bearing pairs in the body frame through the camera's mount;
2. the body's rotation between the two exposures is the orthogonal Procrustes (Kabsch) fit of those
   bearings (``b0 ≈ R b1``), points with large residuals (parallax, moving things) rejected
   iteratively: a rotation vector ``θ_k`` ≈ ∫ω dt over the pair.

From the gyro, ``Θ(t) = ∫ω dt`` (the samples linearly interpolated and integrated exactly), so for an
offset τ the gyro's rotation over the pair's exposures is ``Θ(s1 − τ) − Θ(s0 − τ)``. τ minimises::

    J(τ) = min_b Σ_k ‖θ_k − [Θ(s1_k − τ) − Θ(s0_k − τ)] + b (s1_k − s0_k)‖²

with the gyro's bias ``b`` profiled out (closed form): first on a grid over the search window
(1 ms steps), then with outlying pairs dropped, then refined by a bounded Brent search within one
step of the grid's minimum. The uncertainty is the linearised (Gauss–Newton) one about τ̂ with a
Newey–West variance of the score, because the residuals of neighbouring pairs are correlated
(translation, the same texture): ``σ² = Σ_l w_l Σ_k u_k u_{k+l} / (Σ_k ‖g̃_k‖²)²`` with
``u_k = g̃_k · r_k``, ``g̃_k = ∂r_k/∂τ = ω(s1_k − τ) − ω(s0_k − τ)`` with the bias direction
projected out, and Bartlett weights ``w_l`` over ``hac_window_s`` of pairs. When the residual is
mostly slow translation rather than noise, σ is conservative (about twice the error's spread in SITL).

Rotation increments are compared as vectors: ∫ω dt and the rotation vector of the composed rotation
differ by the coning term, ≈ |ω × ω̇| Δt³ / 12 (under 10⁻⁴ rad at 1 rad/s and 2 Hz between 25 Hz
frames), well below what 1 ms of offset changes (|ω̇| Δt · 1 ms ≈ 5·10⁻⁴ rad) and not aligned with it.

What the data must hold. The offset shows only through changes of the rotation rate, so the vehicle
must rotate: a wiggle about each axis — held in hand on the bench, or a roll, pitch and yaw
oscillation in flight — of a few tens of °/s at 1–3 Hz for 10 s or more, in front of texture.
Translation is a nuisance (the fit takes part of the translational flow for rotation): keep the
rotation rate well above v/d. A camera that saw less than ``min_rotation_rms_rad_s`` of rotation is
refused (``NotEnoughRotationError``) rather than given a number the data cannot support; so is one
whose rotation the shifted gyro does not explain (a wrong mount in the config) and one whose best
offset lies on the edge of the search window. ``companion tune latency LOG.mcap`` prints the results.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import minimize_scalar

from companion.assemble import camera_models
from companion.config import config_from_dict, load_config
from companion.errors import CompanionError, ConfigError
from companion.geometry import rotation_to_rotvec
from companion.measurements import Frame, ImuSample
from companion.optics.aperture import Aperture
from companion.optics.camera import CameraModel
from companion.optics.tracker import CameraTracker, FbCheck, FrameError, TrackerConfig, TrackStatus
from companion.record import ConfigRecord, read_log

_I3 = np.eye(3)
_MAX_CAP_RAD = math.radians(85.0)
_MAD_TO_SIGMA = 1.4826
_GRID_BLOCK_POINTS = 200_000  # offsets × pairs evaluated at once on the grid


class LatencyError(CompanionError):
    """The latency cannot be estimated from this data; the message says which camera or log, and why."""


class NotEnoughRotationError(LatencyError):
    """The camera saw too little rotation for its offset to the gyro to be observable."""

    def __init__(self, camera: str, rms_rad_s: float, need_rad_s: float) -> None:
        self.camera = camera
        self.rms_rad_s = rms_rad_s
        self.need_rad_s = need_rad_s
        super().__init__(
            f"camera {camera}: not enough rotation: {rms_rad_s:.2f} rad/s RMS, need ≥ {need_rad_s:g} "
            "(rotate the vehicle about each axis: a wiggle in hand, or a roll/pitch/yaw oscillation)"
        )


@dataclass(frozen=True)
class LatencyOptions:
    """The search window and the thresholds of the calibration."""

    window_s: tuple[float, float] = (-0.05, 0.15)  # offsets searched (stamp minus exposure)
    grid_step_s: float = 0.001
    min_rotation_rms_rad_s: float = 0.2
    min_pairs: int = 30
    n_points: int = 300  # points sampled over the cap around the image (about 60 % fall inside)
    max_flow_rad: float = 0.15  # largest rotation between frames LK must find (no rotation seed)
    min_inliers: int = 20  # bearing pairs left after outlier rejection for a rotation to count
    outlier_sigmas: float = 4.0  # point residuals beyond this many robust σ are dropped
    pair_outlier_sigmas: float = 6.0  # frame pairs whose residual is beyond this many robust σ are dropped
    hac_window_s: float = 0.5  # the Newey–West lag window
    min_explained: float = 0.5  # fraction of the camera's rotation the shifted gyro must explain

    def __post_init__(self) -> None:
        lo, hi = (float(v) for v in self.window_s)
        if not (math.isfinite(lo) and math.isfinite(hi) and hi - lo >= 4.0 * self.grid_step_s):
            raise ValueError(
                f"window_s must be a finite (low, high) at least 4 steps wide, got {self.window_s}"
            )
        if max(abs(lo), abs(hi)) > 1.0:
            raise ValueError(f"window_s must lie within ±1 s, got {self.window_s}")
        object.__setattr__(self, "window_s", (lo, hi))
        if not (math.isfinite(self.grid_step_s) and 0.0 < self.grid_step_s <= 0.01):
            raise ValueError(f"grid_step_s must be in (0, 0.01] s, got {self.grid_step_s}")
        for k in ("min_rotation_rms_rad_s", "hac_window_s"):
            v = float(getattr(self, k))
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{k} must be a finite number ≥ 0, got {v}")
        if not 0.0 <= self.min_explained < 1.0:
            raise ValueError(f"min_explained must be in [0, 1), got {self.min_explained}")
        for k in ("outlier_sigmas", "pair_outlier_sigmas"):
            v = float(getattr(self, k))
            if not (math.isfinite(v) and v > 1.0):
                raise ValueError(f"{k} must be a finite number > 1, got {v}")
        for k in ("min_pairs", "n_points", "min_inliers"):
            if int(getattr(self, k)) < 3:
                raise ValueError(f"{k} must be ≥ 3, got {getattr(self, k)}")

    def tracker_config(self, camera: CameraModel) -> TrackerConfig:
        """The tracker's settings: points over the whole image, no rotation seed, deep enough a pyramid."""
        return TrackerConfig(
            n_points=self.n_points,
            max_flow_rad=self.max_flow_rad,
            min_points=self.min_inliers,
            fb_check=FbCheck.SEEDED,
            predict_rotation=False,
        ).resolved(camera)


# ------------------------------------------------------------------------------ frame pairs → rotations


@dataclass(frozen=True)
class PairRotation:
    """The body's rotation between two exposures of one camera, from its tracked bearings."""

    t0_stamp_s: float
    t1_stamp_s: float
    rotvec_body_rad: NDArray[np.float64]  # body 1 → body 0 (≈ ∫ω dt over the pair), FRD
    n_inliers: int
    residual_rad: float  # RMS angle between the inlier bearings and the fitted rotation's


def kabsch(target: ArrayLike, source: ArrayLike, weights: ArrayLike | None = None) -> NDArray[np.float64]:
    """The rotation ``R`` minimising ``Σ w ‖target_i − R source_i‖²`` (orthogonal Procrustes, det +1)."""
    a = np.asarray(target, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(source, dtype=np.float64).reshape(-1, 3)
    w = np.ones(a.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if a.shape != b.shape or w.shape[0] != a.shape[0] or a.shape[0] < 2:
        raise ValueError(f"need matching (n ≥ 2, 3) bearings and n weights, got {a.shape}, {b.shape}")
    H = (b * w[:, None]).T @ a  # Σ w b aᵀ
    U, _, Vt = np.linalg.svd(H)
    d = 1.0 if np.linalg.det(Vt.T @ U.T) >= 0.0 else -1.0
    return np.asarray(Vt.T @ np.diag([1.0, 1.0, d]) @ U.T, dtype=np.float64)


def robust_rotation(
    target: ArrayLike,
    source: ArrayLike,
    weights: ArrayLike | None = None,
    *,
    floor_rad: float = 0.0,
    sigmas: float = 4.0,
    min_inliers: int = 20,
    iterations: int = 4,
) -> tuple[NDArray[np.float64], NDArray[np.bool_]] | None:
    """``kabsch`` with outliers dropped: residuals beyond ``sigmas`` robust σ (and ``floor_rad``).

    Returns the rotation and the inlier mask, or None when fewer than ``min_inliers`` remain.
    """
    a = np.asarray(target, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(source, dtype=np.float64).reshape(-1, 3)
    w = np.ones(a.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    inliers = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
    for _ in range(iterations):
        if np.count_nonzero(inliers) < min_inliers:
            return None
        R = kabsch(a[inliers], b[inliers], w[inliers])
        res = np.linalg.norm(a - b @ R.T, axis=1)
        res[~np.isfinite(res)] = np.inf
        scale = _MAD_TO_SIGMA * float(np.median(res[inliers]))
        keep = res <= max(sigmas * scale, floor_rad)
        if np.array_equal(keep, inliers):
            break
        inliers = keep
    if np.count_nonzero(inliers) < min_inliers:
        return None
    return kabsch(a[inliers], b[inliers], w[inliers]), inliers


def image_cap(camera: CameraModel) -> Aperture:
    """A cap around the optical axis wide enough to reach the image's corners, in the body frame.

    (The tracker runs with the attitude held at identity, so the directions it calls NED are body ones.)
    """
    w, h = camera.width_px, camera.height_px
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
    z = camera.pixels_to_bearings_cam(corners)[:, 2]
    theta0 = min(float(np.max(np.arccos(np.clip(z, -1.0, 1.0)))) * 1.02, _MAX_CAP_RAD)
    return Aperture.around(camera.R_body_to_cam[2], theta0)


class PairRotations:
    """One camera's frames in, the rotation between each consecutive pair out (``pairs``)."""

    def __init__(self, camera: CameraModel, options: LatencyOptions | None = None) -> None:
        self.camera = camera
        self.options = LatencyOptions() if options is None else options
        self._tracker = CameraTracker(camera, [image_cap(camera)], self.options.tracker_config(camera))
        self._floor_rad = 0.5 / max(camera.fx_px, camera.fy_px)  # half a pixel
        self.pairs: list[PairRotation] = []
        self.frames = 0
        self.rejected: Counter[str] = Counter()  # frame pairs not used, by reason

    def add(self, frame: Frame) -> PairRotation | None:
        """Track ``frame`` from the previous one; the pair's rotation, or None (the reason is counted)."""
        self.frames += 1
        try:
            tracks = self._tracker.step(frame, _I3)
        except FrameError as exc:
            raise LatencyError(str(exc)) from None  # it names the camera; the config's size is wrong
        ap = tracks.apertures[0]
        if ap.status is TrackStatus.NO_PREVIOUS_FRAME:
            return None
        if not ap.usable:
            self.rejected[ap.status.value] += 1
            return None
        fit = robust_rotation(
            ap.bearings0_body,
            ap.bearings1_body,
            ap.weights_sr,
            floor_rad=self._floor_rad,
            sigmas=self.options.outlier_sigmas,
            min_inliers=self.options.min_inliers,
        )
        if fit is None:
            self.rejected["rotation_fit"] += 1
            return None
        R, inliers = fit
        res = np.linalg.norm(ap.bearings0_body[inliers] - ap.bearings1_body[inliers] @ R.T, axis=1)
        pair = PairRotation(
            tracks.t0_s,
            tracks.t1_s,
            rotation_to_rotvec(R),
            int(np.count_nonzero(inliers)),
            float(np.sqrt(np.mean(res * res))),
        )
        self.pairs.append(pair)
        return pair


# ------------------------------------------------------------------------------ the gyro


class GyroIntegral:
    """``Θ(t) = ∫ω dt`` of gyro samples, linearly interpolated between them and integrated exactly."""

    def __init__(self, t_s: ArrayLike, omega_frd_rad_s: ArrayLike, gap_factor: float = 5.0) -> None:
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        w = np.asarray(omega_frd_rad_s, dtype=np.float64).reshape(-1, 3)
        if t.shape[0] != w.shape[0]:
            raise ValueError(f"need one rate per time, got {t.shape[0]} times and {w.shape[0]} rates")
        ok = np.isfinite(t) & np.all(np.isfinite(w), axis=1)
        t, w = t[ok], w[ok]
        order = np.argsort(t, kind="stable")
        t, w = t[order], w[order]
        if t.size:
            distinct = np.concatenate([[True], np.diff(t) > 0.0])
            t, w = t[distinct], w[distinct]
        if t.size < 2:
            raise ValueError(f"need at least 2 gyro samples with distinct finite times, got {t.size}")
        self.t_s = t
        self.omega_frd_rad_s = w
        h = np.diff(t)
        self.period_s = float(np.median(h))
        self.theta_rad = np.concatenate(
            [np.zeros((1, 3)), np.cumsum(0.5 * (w[1:] + w[:-1]) * h[:, None], axis=0)]
        )
        gap = h > gap_factor * self.period_s
        self._gap_start = t[:-1][gap]
        self._gap_end = t[1:][gap]

    @classmethod
    def from_samples(cls, samples: Iterable[ImuSample]) -> GyroIntegral:
        """The integral of the gyro of these IMU samples."""
        items = list(samples)
        t = np.array([s.t_s for s in items], dtype=np.float64)
        w = np.array([np.asarray(s.gyro_frd_rad_s, dtype=np.float64) for s in items]).reshape(-1, 3)
        return cls(t, w)

    @property
    def span_s(self) -> tuple[float, float]:
        """First and last sample times."""
        return float(self.t_s[0]), float(self.t_s[-1])

    def _locate(
        self, t: NDArray[np.float64]
    ) -> tuple[NDArray[np.intp], NDArray[np.float64], NDArray[np.float64]]:
        i = np.clip(np.searchsorted(self.t_s, t, side="right") - 1, 0, self.t_s.size - 2)
        h = self.t_s[i + 1] - self.t_s[i]
        s = np.clip(t - self.t_s[i], 0.0, h)
        return i, s, h

    def angle(self, t_s: ArrayLike) -> NDArray[np.float64]:
        """``Θ`` (n, 3) at times (n,), held at the ends outside the samples' span."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        i, s, h = self._locate(t)
        w0, w1 = self.omega_frd_rad_s[i], self.omega_frd_rad_s[i + 1]
        return np.asarray(
            self.theta_rad[i] + w0 * s[:, None] + (w1 - w0) * (0.5 * s * s / h)[:, None], dtype=np.float64
        )

    def rate(self, t_s: ArrayLike) -> NDArray[np.float64]:
        """The interpolated rate ω (n, 3) at times (n,)."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        i, s, h = self._locate(t)
        w0, w1 = self.omega_frd_rad_s[i], self.omega_frd_rad_s[i + 1]
        return np.asarray(w0 + (w1 - w0) * (s / h)[:, None], dtype=np.float64)

    def covers(self, a_s: ArrayLike, b_s: ArrayLike) -> NDArray[np.bool_]:
        """Whether each interval ``[a, b]`` lies within the samples' span and across no gap."""
        a = np.asarray(a_s, dtype=np.float64).reshape(-1)
        b = np.asarray(b_s, dtype=np.float64).reshape(-1)
        inside = (a >= self.t_s[0]) & (b <= self.t_s[-1])
        overlapping = np.searchsorted(self._gap_start, b, side="left") - np.searchsorted(
            self._gap_end, a, side="right"
        )
        return np.asarray(inside & (overlapping <= 0))


# ------------------------------------------------------------------------------ the alignment


@dataclass(frozen=True)
class Alignment:
    """The offset that aligns a camera's rotations with the gyro's, and how well it is determined."""

    tau_s: float  # stamp minus exposure
    sigma_s: float  # 1σ
    gyro_bias_rad_s: NDArray[np.float64]  # fitted with it
    used: NDArray[np.bool_]  # the pairs used, of those given
    rotation_rms_rad_s: float  # the gyro's, over the pairs used
    residual_rms_rad_s: float  # camera minus gyro rotation rate, over the pairs used
    explained: float  # 1 − Σ‖r‖² / Σ‖θ‖²


class _ProfiledCost:
    """The profiled cost ``J(τ)`` of a camera's pair rotations against the gyro."""

    def __init__(
        self, s0: NDArray[np.float64], s1: NDArray[np.float64], theta: NDArray[np.float64], gyro: GyroIntegral
    ) -> None:
        self.s0, self.s1, self.theta, self.gyro = s0, s1, theta, gyro
        self.dt = s1 - s0

    def residuals(
        self, tau_s: float, mask: NDArray[np.bool_]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Residuals (n, 3) of the pairs in ``mask`` at ``τ`` with the bias profiled out, and the bias."""
        s0, s1, dt = self.s0[mask], self.s1[mask], self.dt[mask]
        e = self.theta[mask] - (self.gyro.angle(s1 - tau_s) - self.gyro.angle(s0 - tau_s))
        bias = -(dt @ e) / float(dt @ dt)
        return e + dt[:, None] * bias, np.asarray(bias, dtype=np.float64)

    def cost(self, tau_s: float, mask: NDArray[np.bool_]) -> float:
        r, _ = self.residuals(tau_s, mask)
        return float(np.sum(r * r))

    def grid_minimum(self, grid: NDArray[np.float64], mask: NDArray[np.bool_]) -> int:
        """Index of the smallest ``J`` over the offsets of ``grid`` (evaluated in blocks of offsets)."""
        s0, s1, dt, theta = self.s0[mask], self.s1[mask], self.dt[mask], self.theta[mask]
        block = max(1, _GRID_BLOCK_POINTS // max(s0.size, 1))
        costs = []
        for start in range(0, grid.size, block):
            taus = grid[start : start + block, None]
            n = taus.size * s0.size
            turn = self.gyro.angle((s1 - taus).reshape(n)) - self.gyro.angle((s0 - taus).reshape(n))
            e = theta[None, :, :] - turn.reshape(taus.size, s0.size, 3)
            bias = -np.einsum("k,tkj->tj", dt, e) / float(dt @ dt)
            r = e + dt[None, :, None] * bias[:, None, :]
            costs.append(np.einsum("tkj,tkj->t", r, r))
        return int(np.argmin(np.concatenate(costs)))


def align(
    camera_name: str, pairs: Sequence[PairRotation], gyro: GyroIntegral, options: LatencyOptions | None = None
) -> Alignment:
    """The offset τ that best aligns the pairs' rotations with the gyro's, with its uncertainty.

    Raises ``LatencyError`` (``NotEnoughRotationError``) when the pairs cannot determine τ.
    """
    opt = LatencyOptions() if options is None else options
    lo, hi = opt.window_s
    if not pairs:
        raise LatencyError(f"camera {camera_name}: no frame pair could be measured")
    s0 = np.array([p.t0_stamp_s for p in pairs])
    s1 = np.array([p.t1_stamp_s for p in pairs])
    theta = np.array([p.rotvec_body_rad for p in pairs]).reshape(-1, 3)
    dt = s1 - s0
    period = float(np.median(dt))
    ok = (dt > 0.5 * period) & (dt < 2.5 * period)  # a dropped frame: a longer pair, kept; a gap: not
    ok &= gyro.covers(s0 - hi, s1 - lo)
    n_ok = int(np.count_nonzero(ok))
    if n_ok < opt.min_pairs:
        t_lo, t_hi = gyro.span_s
        raise LatencyError(
            f"camera {camera_name}: only {n_ok} frame pairs lie within the IMU's samples "
            f"({t_lo:.3f}…{t_hi:.3f} s, less the search window), need ≥ {opt.min_pairs}"
        )
    # how much the vehicle rotated, by the gyro (the camera's own estimate includes translation)
    mid = 0.5 * (lo + hi)
    gyro_turn = np.linalg.norm(gyro.angle(s1 - mid) - gyro.angle(s0 - mid), axis=1)
    rates = gyro_turn / np.where(dt > 0.0, dt, np.inf)
    rms = float(np.sqrt(np.mean(rates[ok] ** 2)))
    if rms < opt.min_rotation_rms_rad_s:
        raise NotEnoughRotationError(camera_name, rms, opt.min_rotation_rms_rad_s)

    problem = _ProfiledCost(s0, s1, theta, gyro)
    n_steps = round((hi - lo) / opt.grid_step_s)
    grid = lo + (hi - lo) * np.arange(n_steps + 1) / n_steps
    used = ok.copy()
    k = problem.grid_minimum(grid, used)
    for _ in range(3):  # drop outlying pairs at the current minimum and search again
        r, _ = problem.residuals(float(grid[k]), ok)
        norms = np.linalg.norm(r, axis=1)
        med = float(np.median(norms))
        scale = _MAD_TO_SIGMA * float(np.median(np.abs(norms - med)))
        keep = ok.copy()
        keep[ok] = norms <= med + opt.pair_outlier_sigmas * max(scale, 1e-12)
        if np.count_nonzero(keep) < opt.min_pairs:
            break
        k_new = problem.grid_minimum(grid, keep)
        changed = not np.array_equal(keep, used) or k_new != k
        used, k = keep, k_new
        if not changed:
            break
    r, _ = problem.residuals(float(grid[k]), used)
    seen = float(np.sum(theta[used] ** 2))
    explained = 1.0 - float(np.sum(r * r)) / seen if seen > 0.0 else -math.inf
    if explained < opt.min_explained:  # whatever the offset: the axes disagree
        raise LatencyError(
            f"camera {camera_name}: its rotation does not match the gyro's (only "
            f"{max(100 * explained, 0.0):.0f} % explained at the best offset): check its mount "
            "(mount or R_body_to_cam) in the config"
        )
    if k in (0, grid.size - 1):
        raise LatencyError(
            f"camera {camera_name}: the best offset is at the edge of the search window "
            f"({grid[k] * 1e3:.0f} ms of {lo * 1e3:.0f}…{hi * 1e3:.0f} ms): widen it (--window-ms)"
        )
    step = float(grid[1] - grid[0])
    best = minimize_scalar(
        lambda tau: problem.cost(float(tau), used),
        bounds=(float(grid[k]) - step, float(grid[k]) + step),
        method="bounded",
        options={"xatol": 1e-7},
    )
    tau = float(best.x)
    r, bias = problem.residuals(tau, used)
    explained = 1.0 - float(np.sum(r * r)) / seen
    # the score's sensitivity, with the bias regressors (dt per axis) projected out
    dt_u = dt[used]
    g = gyro.rate(s1[used] - tau) - gyro.rate(s0[used] - tau)
    g_perp = g - dt_u[:, None] * ((dt_u @ g) / float(dt_u @ dt_u))
    information = float(np.sum(g_perp * g_perp))
    if not information > 0.0:
        raise LatencyError(
            f"camera {camera_name}: the rotation rate never changes: the offset is not observable"
        )
    u = np.sum(g_perp * r, axis=1)
    lags = math.ceil(opt.hac_window_s / period)
    var_score = float(u @ u)
    for lag in range(1, min(lags, u.size - 1) + 1):
        var_score += 2.0 * (1.0 - lag / (lags + 1.0)) * float(u[lag:] @ u[:-lag])
    sigma = math.sqrt(max(var_score, 0.0)) / information
    residual_rms = float(np.sqrt(np.mean(np.sum(r * r, axis=1) / dt_u**2)))
    return Alignment(
        tau_s=tau,
        sigma_s=sigma,
        gyro_bias_rad_s=bias,
        used=used,
        rotation_rms_rad_s=float(np.sqrt(np.mean(rates[used] ** 2))),
        residual_rms_rad_s=residual_rms,
        explained=explained,
    )


# ------------------------------------------------------------------------------ results


@dataclass(frozen=True)
class CameraLatency:
    """One camera's latency (stamp minus exposure, on the IMU's time base) and how well it is known."""

    camera_index: int
    camera_name: str
    latency_s: float
    sigma_s: float  # 1σ
    pairs_used: int
    pairs_measured: int  # frame pairs with a rotation (before the alignment's own rejections)
    frames: int
    rotation_rms_rad_s: float  # the gyro's over the pairs used
    residual_rms_rad_s: float  # camera minus gyro rate over the pairs used, at the estimate
    gyro_bias_rad_s: tuple[float, float, float]  # the gyro bias fitted with it
    configured_latency_s: float | None = None  # what the log's (or the given) config said
    rejected: dict[str, int] = field(default_factory=dict)  # frame pairs not measured, by reason

    def config_line(self) -> str:
        """The line to put in the config, e.g. ``cameras[0].latency_s: 0.0420  # ± 0.0015 s (1σ), …``."""
        sigma = f"{self.sigma_s:.4f}" if self.sigma_s >= 5e-5 else "< 0.0001"
        note = f"# ± {sigma} s (1σ), from {self.pairs_used} frame pairs"
        if self.configured_latency_s is not None:
            note += f"; was {self.configured_latency_s:.4f}"
        value = self.latency_s
        if value < 0.0:  # the config takes no negative latency
            note += f"; estimate {value * 1e3:.2f} ms, 0 is the least allowed"
            if value < -max(3.0 * self.sigma_s, 0.001):
                note += " (stamps before exposure: check the IMU's and the camera's time bases)"
            value = 0.0
        return f"cameras[{self.camera_index}].latency_s: {value:.4f}  {note}"

    def summary(self) -> str:
        """A one-line report of the estimate."""
        return (
            f"camera {self.camera_index} ({self.camera_name}): latency {self.latency_s * 1e3:.2f} ms "
            f"± {self.sigma_s * 1e3:.2f} ms (1σ), {self.pairs_used} of {self.frames - 1} frame pairs, "
            f"rotation {self.rotation_rms_rad_s:.2f} rad/s RMS, "
            f"residual {self.residual_rms_rad_s:.3f} rad/s RMS"
            + (
                f", configured {self.configured_latency_s * 1e3:.2f} ms"
                if self.configured_latency_s is not None
                else ""
            )
        )


def _result(
    rotations: PairRotations,
    gyro: GyroIntegral,
    opt: LatencyOptions,
    camera_index: int,
    configured_latency_s: float | None,
) -> CameraLatency:
    name = rotations.camera.name
    if len(rotations.pairs) < opt.min_pairs:
        why = ", ".join(f"{n} {k}" for k, n in rotations.rejected.most_common()) or "none rejected"
        raise LatencyError(
            f"camera {name}: only {len(rotations.pairs)} of {max(rotations.frames - 1, 0)} frame pairs "
            f"could be measured ({why}), need ≥ {opt.min_pairs}: the images need texture in view"
        )
    fit = align(name, rotations.pairs, gyro, opt)
    bias = fit.gyro_bias_rad_s
    return CameraLatency(
        camera_index=camera_index,
        camera_name=name,
        latency_s=fit.tau_s,
        sigma_s=fit.sigma_s,
        pairs_used=int(np.count_nonzero(fit.used)),
        pairs_measured=len(rotations.pairs),
        frames=rotations.frames,
        rotation_rms_rad_s=fit.rotation_rms_rad_s,
        residual_rms_rad_s=fit.residual_rms_rad_s,
        gyro_bias_rad_s=(float(bias[0]), float(bias[1]), float(bias[2])),
        configured_latency_s=configured_latency_s,
        rejected=dict(rotations.rejected),
    )


# ------------------------------------------------------------------------------ from a flight log


@dataclass(frozen=True)
class LatencyReport:
    """Every camera's calibration from one log: an estimate, or why there is none."""

    path: str
    imu_samples: int
    frames: int
    duration_s: float
    log_note: str  # "" for a complete log, else how it was recovered
    cameras: tuple[CameraLatency | LatencyError, ...]

    @property
    def ok(self) -> bool:
        """Whether every camera asked for was calibrated."""
        return all(isinstance(c, CameraLatency) for c in self.cameras)


ProgressCallback = Callable[[int, int], None]  # (frames read, IMU samples read)


def _recorded_cameras(path: str) -> tuple[list[CameraModel], list[float]] | None:
    """The cameras of the config recorded in the log, or None if it has none."""
    with read_log(path) as records:
        for record in records:
            if isinstance(record.value, ConfigRecord):
                return _cameras_from_text(record.value.text, f"{path} (recorded config)")
    return None


def _cameras_from_text(text: str, source: str) -> tuple[list[CameraModel], list[float]]:
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(source, "", f"not valid YAML: {getattr(exc, 'problem', exc)}") from None
    cfg = config_from_dict(data, source)
    return camera_models(cfg), [c.latency_s for c in cfg.cameras]


def select_cameras(cameras: Sequence[CameraModel], wanted: str | None) -> list[int]:
    """Indices of the cameras to calibrate: all, or the one named (or numbered) ``wanted``."""
    if wanted is None:
        return list(range(len(cameras)))
    names = [c.name for c in cameras]
    if wanted in names:
        return [names.index(wanted)]
    if wanted.isdigit() and int(wanted) < len(cameras):
        return [int(wanted)]
    raise LatencyError(f"no camera {wanted!r}: the config's cameras are {', '.join(names)}")


def estimate_latency(
    path: str | Path,
    *,
    camera: str | None = None,
    config_path: str | Path | None = None,
    options: LatencyOptions | None = None,
    progress: ProgressCallback | None = None,
) -> LatencyReport:
    """Each camera's latency from a flight log (its frames, its IMU samples and its recorded config).

    ``config_path`` gives the cameras when the log holds no config (or to override it); ``camera``
    picks one camera by name or index. Raises ``LatencyError`` for a log without frames, without IMU
    samples or without cameras; a camera that cannot be calibrated gets its ``LatencyError`` in the report.
    """
    opt = LatencyOptions() if options is None else options
    log = str(path)
    if config_path is not None:
        cfg = load_config(config_path)
        models, configured = camera_models(cfg), [c.latency_s for c in cfg.cameras]
    else:
        found = _recorded_cameras(log)
        if found is None:
            raise LatencyError(f"{log}: the log holds no config: give the cameras with --config FILE")
        models, configured = found
    chosen = select_cameras(models, camera)
    per_camera = {i: PairRotations(models[i], opt) for i in chosen}
    imu: list[ImuSample] = []
    frames = 0
    t_first: int | None = None
    t_last = 0
    with read_log(log) as records:
        for record in records:
            value = record.value
            t_first = record.log_time_ns if t_first is None else t_first
            t_last = record.log_time_ns
            if isinstance(value, ImuSample):
                imu.append(value)
            elif isinstance(value, Frame):
                frames += 1
                target = per_camera.get(value.camera_id)
                if target is not None:
                    target.add(value)
                if progress is not None and frames % 25 == 0:
                    progress(frames, len(imu))
        status = records.status
    if progress is not None:
        progress(frames, len(imu))
    if frames == 0:
        raise LatencyError(f"{log}: the log holds no camera frames")
    if not imu:
        raise LatencyError(f"{log}: the log holds no IMU samples")
    try:
        gyro = GyroIntegral.from_samples(imu)
    except ValueError as exc:
        raise LatencyError(f"{log}: no usable IMU samples: {exc}") from None
    results: list[CameraLatency | LatencyError] = []
    for i in chosen:
        rotations = per_camera[i]
        if rotations.frames == 0:
            results.append(LatencyError(f"camera {models[i].name}: the log holds no frames of camera {i}"))
            continue
        try:
            results.append(_result(rotations, gyro, opt, i, configured[i]))
        except LatencyError as exc:
            results.append(exc)
    note = "" if status.complete else f"recovered (stopped at byte {status.stopped_at}: {status.reason})"
    duration = 0.0 if t_first is None else (t_last - t_first) / 1e9
    return LatencyReport(log, len(imu), frames, duration, note, tuple(results))
