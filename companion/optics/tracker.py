"""Per-camera tracking of the apertures' points: pyramidal Lucas–Kanade, texture and forward–backward checks.

For each frame pair of one camera, every aperture's cap is sampled anew in the *previous* frame,
under the attitude at that exposure (``CameraModel.aperture_points``), and tracked forward into the
current frame. The bearings at the previous exposure are the exact sampled directions; those at the
current exposure come from the tracked pixels. Both are in the body frame at their own instant,
ready for ``average_flow``.

Per point, in order (each count in ``ApertureTracks`` is of the points still standing):
1. in view: the sampled direction projects inside the image, ``margin_px`` from its border;
2. textured: the minimum eigenvalue of the window's gradient matrix in the previous frame (what
   ``cv2.calcOpticalFlowPyrLK`` returns as ``err`` with ``OPTFLOW_LK_GET_MIN_EIGENVALS``: the
   weakest direction's mean squared gradient, grey levels² per pixel²) is at least ``min_eigenvalue``;
3. tracked: LK converged and the point stayed ``margin_px`` inside the current frame;
4. consistent: tracked back from the current frame to the previous one, it returns within
   ``fb_threshold_px`` of where it started (``FbCheck``: seeded at the start on the finest level,
   the default and a quarter of a forward track's cost; or the classical check on the whole
   pyramid, seeded only by the rotation).

With ``predict_rotation`` the body's rotation between the exposures (from the two attitudes) seeds
the forward track (``OPTFLOW_USE_INITIAL_FLOW``), so LK only has to find the translational flow:
fewer pyramid levels are needed, and fast turns are tracked.

Pyramids: OpenCV's Python binding of ``calcOpticalFlowPyrLK`` does not accept the pyramids of
``buildOpticalFlowPyramid`` (opencv/opencv#4777, open since 2014), so a frame's pyramid cannot be
kept from one call to the next: each call rebuilds both images' pyramids and the derivatives of
the first. What can be saved is saved: all apertures of a camera are tracked in one call per
direction, and each call gets only the part of the images its points can reach (``_track``, the
one place to change if prebuilt pyramids become usable).
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.errors import EstimationError
from companion.measurements import Frame
from companion.optics.aperture import Aperture
from companion.optics.camera import DEFAULT_POINTS, CameraModel


class FrameError(EstimationError):
    """A frame the tracker cannot use (wrong size, type or time)."""


class TrackStatus(enum.Enum):
    """Why an aperture's tracks are (or are not) enough to estimate its flow."""

    OK = "ok"
    NO_PREVIOUS_FRAME = "no_previous_frame"  # first frame, or after a reset / time going backwards
    OUT_OF_VIEW = "out_of_view"  # too few of the cap's directions fall inside the image
    LOW_TEXTURE = "low_texture"  # too few points with enough texture (uniform, black or saturated image)
    LOST = "lost"  # too few points that LK could track
    INCONSISTENT = "inconsistent"  # too few points that pass the forward–backward check


class FbCheck(enum.Enum):
    """How each tracked point is tracked back to check it returns to where it started."""

    SEEDED = "seeded"  # back from where it was found, seeded at its start, finest level only (cheap)
    FULL = "full"  # back on the whole pyramid, seeded only by the reverse rotation (the classical check)
    OFF = "off"


@dataclass(frozen=True)
class TrackerConfig:
    """Lucas–Kanade window and pyramid, the two checks' thresholds and the points per aperture."""

    n_points: int = DEFAULT_POINTS
    win_size_px: int | None = None  # LK window side; default: the odd number nearest √(focal length in px)
    max_level: int | None = None  # pyramid levels above the image; default: enough for max_flow_rad
    max_flow_rad: float = 0.04  # largest image motion LK must find beyond the rotation prediction
    max_iterations: int = 30
    epsilon_px: float = 0.01
    min_eigenvalue: float = 2.0  # grey levels² / pixel², mean over the window
    fb_threshold_px: float = 0.25
    fb_check: FbCheck = FbCheck.SEEDED
    margin_px: float | None = None  # default: half the window plus one pixel
    min_points: int = 20
    predict_rotation: bool = True

    def __post_init__(self) -> None:
        if self.n_points < 1:
            raise ValueError(f"n_points must be ≥ 1, got {self.n_points}")
        if self.win_size_px is not None and (self.win_size_px < 3 or self.win_size_px % 2 == 0):
            raise ValueError(f"win_size_px must be an odd integer ≥ 3, got {self.win_size_px}")
        if self.max_level is not None and not 0 <= self.max_level <= 8:
            raise ValueError(f"max_level must be in 0..8, got {self.max_level}")
        if not (math.isfinite(self.max_flow_rad) and 0.0 < self.max_flow_rad < 1.0):
            raise ValueError(f"max_flow_rad must be in (0, 1) rad, got {self.max_flow_rad}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be ≥ 1, got {self.max_iterations}")
        for k in ("epsilon_px", "fb_threshold_px"):
            v = float(getattr(self, k))
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{k} must be a finite number > 0, got {v}")
        if not (math.isfinite(self.min_eigenvalue) and self.min_eigenvalue >= 0.0):
            raise ValueError(f"min_eigenvalue must be a finite number ≥ 0, got {self.min_eigenvalue}")
        if self.margin_px is not None and not (math.isfinite(self.margin_px) and self.margin_px >= 0.0):
            raise ValueError(f"margin_px must be a finite number ≥ 0, got {self.margin_px}")
        if self.min_points < 1:
            raise ValueError(f"min_points must be ≥ 1, got {self.min_points}")

    def lk_parameters(self, camera: CameraModel) -> tuple[int, int, float]:
        """``(window px, pyramid levels above the image, margin px)`` for ``camera``, defaults filled in.

        Window: the odd number nearest √f (f the focal length in pixels; 11 px at 160×120 and 21 px
        at 640×480 with 70° of field of view), a compromise measured on rendered frames between the
        pixels a window averages over and how much it deforms between frames (in-window rotation).
        Pyramid: the fewest levels whose LK basin (a quarter window, doubling per level) spans
        ``max_flow_rad`` of image motion. Margin: half the window plus one pixel.
        """
        f_px = max(camera.fx_px, camera.fy_px)
        win = self.win_size_px
        if win is None:
            win = max(7, 2 * round((math.sqrt(f_px) - 1.0) / 2.0) + 1)
        levels = self.max_level
        if levels is None:
            ratio = self.max_flow_rad * f_px / (0.25 * win)
            levels = min(max(math.ceil(math.log2(max(ratio, 1.0))), 0), 4)
        margin = float(win // 2 + 1) if self.margin_px is None else float(self.margin_px)
        return win, levels, margin

    def resolved(self, camera: CameraModel) -> TrackerConfig:
        """This config with the window, pyramid depth and margin chosen for ``camera`` written in."""
        win, levels, margin = self.lk_parameters(camera)
        return dataclasses.replace(self, win_size_px=win, max_level=levels, margin_px=margin)


@dataclass(frozen=True)
class ApertureTracks:
    """One aperture's bearing pairs between two exposures of one camera, and how many points survived."""

    status: TrackStatus
    t0_s: float  # previous exposure
    t1_s: float  # current exposure
    bearings0_body: NDArray[np.float64]  # (K, 3) body frame at t0
    bearings1_body: NDArray[np.float64]  # (K, 3) body frame at t1
    weights_sr: NDArray[np.float64]  # (K,) solid angle of each point
    pixels0: NDArray[np.float64]  # (K, 2)
    pixels1: NDArray[np.float64]  # (K, 2)
    n_sampled: int  # directions sampled over the cap
    n_in_view: int  # of which inside the image
    n_textured: int  # of which with min eigenvalue ≥ threshold
    n_tracked: int  # of which LK tracked into the current frame
    n_consistent: int  # of which passed the forward–backward check (= K)
    median_min_eigenvalue: float  # over the points in view (NaN if none): the texture seen
    median_fb_error_px: float  # over the tracked points (NaN if none)
    # directions in view with no texture (sky, a blank surface), body frame at t0, and their solid angle
    empty_bearings0_body: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    empty_weights_sr: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros(0))

    @property
    def dt_s(self) -> float:
        """Time between the exposures."""
        return self.t1_s - self.t0_s

    @property
    def usable(self) -> bool:
        """Whether there are enough consistent tracks for ``average_flow``."""
        return self.status is TrackStatus.OK

    @property
    def kept_fraction(self) -> float:
        """Consistent tracks over points in view (0 if none in view)."""
        return self.n_consistent / self.n_in_view if self.n_in_view else 0.0


@dataclass(frozen=True)
class CameraTracks:
    """The tracks of every aperture a camera hosts, for one frame pair."""

    camera_name: str
    seq: int
    t0_s: float
    t1_s: float
    apertures: tuple[ApertureTracks, ...]


# OpenCV's min eigenvalue is of Σ (Scharr/32 · 32)² · 2⁻²⁰ over the window, divided by its area:
# the window's mean squared gradient in grey levels²/px², divided by 1024
_LK_EIG_PER_GREY2_PX2 = 1.0 / 1024.0
_I3 = np.eye(3)
_EMPTY2 = np.zeros((0, 2))
_EMPTY3 = np.zeros((0, 3))


def _empty_tracks(
    status: TrackStatus, t0_s: float, t1_s: float, n_sampled: int, n_in_view: int = 0
) -> ApertureTracks:
    return ApertureTracks(
        status, t0_s, t1_s, _EMPTY3, _EMPTY3, np.zeros(0), _EMPTY2, _EMPTY2, n_sampled, n_in_view, 0, 0, 0,
        math.nan, math.nan,
    )  # fmt: skip


def _check_image(camera: CameraModel, image: object) -> NDArray[np.uint8]:
    """``image`` as a contiguous mono8 array of the camera's size, or a FrameError."""
    if not isinstance(image, np.ndarray):
        raise FrameError(f"camera {camera.name}: expected a numpy image, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise FrameError(f"camera {camera.name}: expected a mono8 (uint8) image, got dtype {image.dtype}")
    if image.shape != camera.shape:
        raise FrameError(
            f"camera {camera.name}: expected a {camera.width_px}×{camera.height_px} mono8 image "
            f"(shape {camera.shape}), got shape {image.shape}"
        )
    return np.ascontiguousarray(image)


def _check_rotation(R: ArrayLike, what: str) -> NDArray[np.float64]:
    """``R`` as a float 3×3 rotation matrix, or an EstimationError (NaN fails the comparison)."""
    m = np.asarray(R, dtype=np.float64)
    if m.shape != (3, 3) or not float(np.abs(m @ m.T - _I3).max()) <= 1e-6:
        raise EstimationError(f"{what} is not a finite 3×3 rotation matrix")
    return m


def _track(
    prev: NDArray[np.uint8],
    nxt: NDArray[np.uint8],
    pts: NDArray[np.float32],
    guess: NDArray[np.float32] | None,
    config: TrackerConfig,
    min_eig: float,
    win: int,
    max_level: int,
    reach_px: float | None,
) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.float64]]:
    """LK from ``prev`` to ``nxt``: new positions (n, 2), status, and the min eigenvalue at each start.

    With ``reach_px`` (how far from the points and their guesses LK may read pixels, window and
    search included) both images are cropped to that region before OpenCV builds its pyramids and
    derivatives, which it does on every call; the crop's origin is a multiple of 2^max_level, so the
    pyramid inside it is the full image's. A point that ends outside the region fails.
    """
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, config.max_iterations, config.epsilon_px)
    flags = cv2.OPTFLOW_LK_GET_MIN_EIGENVALS
    if guess is not None:
        flags |= cv2.OPTFLOW_USE_INITIAL_FLOW
    h, w = prev.shape
    x0 = y0 = 0
    x1, y1 = w, h
    if reach_px is not None:
        ends = pts if guess is None else np.concatenate([pts, guess])
        lo = ends.min(axis=0) - reach_px
        hi = ends.max(axis=0) + reach_px
        step = 1 << max_level
        x0 = max(math.floor(float(lo[0]) / step) * step, 0)
        y0 = max(math.floor(float(lo[1]) / step) * step, 0)
        x1, y1 = min(math.ceil(float(hi[0])) + 1, w), min(math.ceil(float(hi[1])) + 1, h)
    offset = np.array([x0, y0], dtype=np.float32)
    p1, st, err = cv2.calcOpticalFlowPyrLK(
        prev[y0:y1, x0:x1],
        nxt[y0:y1, x0:x1],
        (pts - offset).reshape(-1, 1, 2),
        None if guess is None else (guess - offset).reshape(-1, 1, 2),
        winSize=(win, win),
        maxLevel=max_level,
        criteria=crit,
        flags=flags,
        minEigThreshold=max(min_eig * _LK_EIG_PER_GREY2_PX2, 1e-7),
    )
    p1 = p1.reshape(-1, 2)
    ok = st.reshape(-1) == 1
    if reach_px is not None:
        half = win // 2 + 1
        ok &= (p1[:, 0] >= half) & (p1[:, 0] <= x1 - x0 - 1 - half)
        ok &= (p1[:, 1] >= half) & (p1[:, 1] <= y1 - y0 - 1 - half)
    return (
        np.asarray(p1 + offset, dtype=np.float64),
        np.asarray(ok),
        np.asarray(err.reshape(-1), dtype=np.float64) / _LK_EIG_PER_GREY2_PX2,
    )


def _rotated_pixels(
    camera: CameraModel,
    bearings_body: NDArray[np.float64],
    R_from_to: NDArray[np.float64],
    fallback: NDArray[np.float64],
) -> NDArray[np.float32]:
    """Pixels of ``bearings_body @ R_from_to`` (a body rotation); ``fallback`` where not visible."""
    px = camera.bearings_body_to_pixels(bearings_body @ R_from_to)
    bad = ~np.all(np.isfinite(px), axis=1)
    px[bad] = fallback[bad]
    return np.asarray(px, dtype=np.float32)


def track_pair(
    camera: CameraModel,
    apertures: Sequence[Aperture],
    prev_image: NDArray[np.uint8],
    R_body0_to_ned: ArrayLike,
    image: NDArray[np.uint8],
    R_body1_to_ned: ArrayLike,
    *,
    t0_s: float = 0.0,
    t1_s: float = 0.0,
    config: TrackerConfig | None = None,
    directions_ned: Sequence[NDArray[np.float64]] | None = None,
) -> tuple[ApertureTracks, ...]:
    """Track every aperture's cap, sampled in ``prev_image`` under ``R_body0_to_ned``, into ``image``.

    ``R_body1_to_ned`` (the attitude at the current exposure) only seeds the tracks with the body's
    rotation when ``config.predict_rotation``. ``directions_ned`` may pass each aperture's cached
    ``sample_directions_ned(config.n_points)``.
    """
    cfg = TrackerConfig() if config is None else config
    prev = _check_image(camera, prev_image)
    cur = _check_image(camera, image)
    R0 = _check_rotation(R_body0_to_ned, "R_body0_to_ned")
    R1 = _check_rotation(R_body1_to_ned, "R_body1_to_ned")
    win, levels, border = cfg.lk_parameters(camera)
    n = cfg.n_points
    if not apertures:
        return ()
    # every aperture's cap, sampled in the previous frame (as CameraModel.aperture_points, all at once)
    dirs = (
        [ap.sample_directions_ned(n) for ap in apertures] if directions_ned is None else list(directions_ned)
    )
    for d in dirs:
        if d.shape != (n, 3):
            raise ValueError(f"directions_ned must be ({n}, 3) arrays, got shape {d.shape}")
    p0, b0, keep0 = camera.visible_directions(np.concatenate(dirs), R0, border)
    counts = np.bincount(keep0 // n, minlength=len(apertures)).tolist()
    total = int(keep0.size)
    if total == 0:
        return tuple(_empty_tracks(TrackStatus.OUT_OF_VIEW, t0_s, t1_s, n) for _ in apertures)
    w0 = np.array([ap.area_sr / n for ap in apertures])[keep0 // n]
    p0_32 = np.asarray(p0, dtype=np.float32)
    R10 = R0.T @ R1  # body 1 → body 0

    # forward, seeded with the rotation: a body-0 bearing b is R10ᵀ b in body 1 (rows: b @ R10);
    # LK reads its window at every level and searches about max_flow_rad around the seed
    guess = _rotated_pixels(camera, b0, R10, p0) if cfg.predict_rotation else None
    reach = (win // 2 + 3) * (1 << levels) + cfg.max_flow_rad * max(camera.fx_px, camera.fy_px)
    reach_fwd = reach if cfg.predict_rotation else None  # unseeded, the motion is not bounded
    p1, st, min_eig = _track(prev, cur, p0_32, guess, cfg, cfg.min_eigenvalue, win, levels, reach_fwd)
    textured = min_eig >= cfg.min_eigenvalue
    tracked = textured & st & camera.in_image(p1, border)
    idx = np.flatnonzero(tracked)
    fb_err = np.full(total, np.inf)
    b1 = np.full((total, 3), np.nan)
    if idx.size:
        b1[idx] = camera.pixels_to_bearings_body(p1[idx])
    if idx.size and cfg.fb_check is not FbCheck.OFF:
        p1_32 = np.asarray(p1[idx], dtype=np.float32)
        if cfg.fb_check is FbCheck.SEEDED:
            seed = p0_32[idx]
            p0_back, st_back, _ = _track(
                cur, prev, p1_32, seed, cfg, 0.0, win, 0, win // 2 + 3 + cfg.fb_threshold_px
            )
        else:  # seeded with the reverse rotation of where the point was found, never with p0
            back_guess = _rotated_pixels(camera, b1[idx], R10.T, p1[idx]) if cfg.predict_rotation else None
            p0_back, st_back, _ = _track(cur, prev, p1_32, back_guess, cfg, 0.0, win, levels, reach_fwd)
        err = np.linalg.norm(p0_back - p0[idx], axis=1)
        fb_err[idx] = np.where(st_back & np.isfinite(err), err, np.inf)
    elif idx.size:
        fb_err[idx] = 0.0
    consistent = tracked & (fb_err <= cfg.fb_threshold_px)

    out: list[ApertureTracks] = []
    start = 0
    for k in counts:
        sl = slice(start, start + k)
        start += k
        n_tex = int(np.count_nonzero(textured[sl]))
        n_trk = int(np.count_nonzero(tracked[sl]))
        keep = np.flatnonzero(consistent[sl]) + sl.start
        empty = np.flatnonzero(~textured[sl]) + sl.start
        n_ok = int(keep.size)
        if k < cfg.min_points:
            status = TrackStatus.OUT_OF_VIEW
        elif n_tex < cfg.min_points:
            status = TrackStatus.LOW_TEXTURE
        elif n_trk < cfg.min_points:
            status = TrackStatus.LOST
        elif n_ok < cfg.min_points:
            status = TrackStatus.INCONSISTENT
        else:
            status = TrackStatus.OK
        fb_sl = fb_err[sl][tracked[sl]]
        out.append(
            ApertureTracks(
                status=status,
                t0_s=t0_s,
                t1_s=t1_s,
                bearings0_body=b0[keep],
                bearings1_body=b1[keep],
                weights_sr=w0[keep],
                pixels0=p0[keep],
                pixels1=p1[keep],
                n_sampled=n,
                n_in_view=k,
                n_textured=n_tex,
                n_tracked=n_trk,
                n_consistent=n_ok,
                median_min_eigenvalue=float(np.median(min_eig[sl])) if k else math.nan,
                median_fb_error_px=float(np.median(fb_sl)) if fb_sl.size else math.nan,
                empty_bearings0_body=b0[empty],
                empty_weights_sr=w0[empty],
            )
        )
    return tuple(out)


class CameraTracker:
    """Tracks one camera's apertures from frame to frame; keeps the previous frame and its attitude."""

    def __init__(
        self, camera: CameraModel, apertures: Sequence[Aperture], config: TrackerConfig | None = None
    ) -> None:
        self.camera = camera
        self.apertures = tuple(apertures)
        self.config = (TrackerConfig() if config is None else config).resolved(camera)
        self._directions = tuple(ap.sample_directions_ned(self.config.n_points) for ap in self.apertures)
        self._prev: tuple[NDArray[np.uint8], NDArray[np.float64], float] | None = None

    def reset(self) -> None:
        """Forget the previous frame (the next step starts a new track)."""
        self._prev = None

    def step(self, frame: Frame, R_body_to_ned: ArrayLike) -> CameraTracks:
        """Track from the previous frame into ``frame`` (exposed under the attitude ``R_body_to_ned``)."""
        image = _check_image(self.camera, frame.image)
        R1 = _check_rotation(R_body_to_ned, "R_body_to_ned")
        t1 = float(frame.t_exposure_s)
        if not math.isfinite(t1):
            raise FrameError(f"camera {self.camera.name}: exposure time is not finite ({t1})")
        prev, self._prev = self._prev, (image.copy(), R1, t1)  # a copy: the caller may reuse its buffer
        n = self.config.n_points
        if prev is None or not t1 > prev[2]:
            t0 = t1 if prev is None else prev[2]
            empty = tuple(_empty_tracks(TrackStatus.NO_PREVIOUS_FRAME, t0, t1, n) for _ in self.apertures)
            return CameraTracks(self.camera.name, frame.seq, t0, t1, empty)
        tracks = track_pair(
            self.camera,
            self.apertures,
            prev[0],
            prev[1],
            image,
            R1,
            t0_s=prev[2],
            t1_s=t1,
            config=self.config,
            directions_ned=self._directions,
        )
        return CameraTracks(self.camera.name, frame.seq, prev[2], t1, tracks)
