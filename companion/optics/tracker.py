"""Per-camera tracking of the apertures' points: pyramidal Lucas–Kanade, texture and forward–backward checks.

For each frame pair of one camera, every aperture's cap is sampled anew in the *previous* frame,
under the attitude at that exposure (``CameraModel.aperture_points``), and tracked forward into the
current frame. The bearings at the previous exposure are the exact sampled directions; those at the
current exposure come from the tracked pixels. Both are in the body frame at their own instant,
ready for ``average_flows``.

Per point, in order (each count in ``ApertureTracks`` is of the points still standing):
1. in view: the sampled direction projects inside the image, ``margin_px`` from its border;
2. textured: the minimum eigenvalue of the window's gradient matrix in the previous frame (what
   ``cv2.calcOpticalFlowPyrLK`` returns as ``err`` with ``OPTFLOW_LK_GET_MIN_EIGENVALS``: the
   weakest direction's mean squared gradient, grey levels² per pixel²) is at least ``min_eigenvalue``;
3. tracked: LK converged and the point stayed ``margin_px`` inside the current frame;
4. consistent: tracked back from the current frame to the previous one, it returns within
   ``fb_threshold_px`` of where it started (``FbCheck``: seeded at the start on the finest level,
   the default; or the classical check on the whole pyramid, seeded only by the rotation).

With ``predict_rotation`` the body's rotation between the exposures (from the two attitudes) seeds
the forward track (``OPTFLOW_USE_INITIAL_FLOW``), so LK only has to find the translational flow:
fewer pyramid levels are needed, and fast turns are tracked.

Coarse to fine (``probe_points``): LK's cost is per point and per pyramid level, and a pyramid deep
enough for ``max_flow_rad`` of motion has 4 or 5 levels at 640×480. So a few probe directions per
cap (32; a coarser spiral over the same cap) are searched over the whole pyramid, on images 2 or 4
times smaller (``coarse_image``; 4 from 640×480 up), and every point is then tracked on the finest
``fine_levels`` levels only (the image itself by default), from where the probes' motion puts it
(``_probe_seeds``: an affine fit of the probes, robust to half of them wrong, corrected by the
point's nearest probes). On rendered planes, four periods apart, the seeds are within 1.5 px of the
true motion (a 17 px window's search reaches 4), and against searching every point over the whole
pyramid, as many points or more are kept, those kept by both within LK's epsilon of each other, for
the same ŵ; so too across a step's edge (tests/companion/optics/test_tracker.py). With fewer than
three probes tracked, every point is searched over the whole pyramid.

Pyramids: OpenCV's Python binding of ``calcOpticalFlowPyrLK`` does not accept the pyramids of
``buildOpticalFlowPyramid`` (opencv/opencv#4777, open since 2014), so a frame's pyramid cannot be
kept from one call to the next: each call rebuilds both images' pyramids and the derivatives of
the first. What can be saved is saved: all apertures of a camera are tracked in one call per
stage (probes, forward, back), and each call gets only the part of the images its points can
reach (``_track``, the one place to change if prebuilt pyramids become usable).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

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
    win_size_px: int | None = None  # LK window side; default: see lk_parameters
    max_level: int | None = None  # pyramid levels above the image; default: enough for max_flow_rad
    max_flow_rad: float = 0.04  # largest image motion LK must find beyond the rotation prediction
    max_iterations: int = 30
    # LK stops when its step is below epsilon_px for the tracks that are measured, and below
    # rough_epsilon_px for the probes (which only seed the fine search, to a quarter window) and the
    # forward–backward check (to fb_threshold_px): the same tracks kept, 2 % of a step's time
    epsilon_px: float = 0.01
    rough_epsilon_px: float = 0.05
    min_eigenvalue: float = 2.0  # grey levels² / pixel², mean over the window
    fb_threshold_px: float = 0.25
    fb_check: FbCheck = FbCheck.SEEDED
    margin_px: float | None = None  # default: half the window plus one pixel
    min_points: int = 20
    predict_rotation: bool = True
    # coarse to fine: this many probe directions per aperture are searched over the whole pyramid
    # (on images 2 or 4 times smaller), then every point on fine_levels levels only, seeded with its
    # nearest probes' motion; 0: every point searched over the whole pyramid
    probe_points: int = 32
    fine_levels: int = 0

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
        for k in ("epsilon_px", "rough_epsilon_px", "fb_threshold_px"):
            v = float(getattr(self, k))
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{k} must be a finite number > 0, got {v}")
        if not (math.isfinite(self.min_eigenvalue) and self.min_eigenvalue >= 0.0):
            raise ValueError(f"min_eigenvalue must be a finite number ≥ 0, got {self.min_eigenvalue}")
        if self.margin_px is not None and not (math.isfinite(self.margin_px) and self.margin_px >= 0.0):
            raise ValueError(f"margin_px must be a finite number ≥ 0, got {self.margin_px}")
        if self.min_points < 1:
            raise ValueError(f"min_points must be ≥ 1, got {self.min_points}")
        if self.probe_points < 0:
            raise ValueError(f"probe_points must be ≥ 0, got {self.probe_points}")
        if not 0 <= self.fine_levels <= 8:
            raise ValueError(f"fine_levels must be in 0..8, got {self.fine_levels}")

    def lk_parameters(self, camera: CameraModel) -> tuple[int, int, float]:
        """``(window px, pyramid levels above the image, margin px)`` for ``camera``, defaults filled in.

        Window: the odd number nearest √f (f the focal length in pixels; 11 px at 160×120 and 15 px
        at 320×240 with 70° of field of view), a compromise between the pixels a window averages
        over and how much it deforms between frames (in-window rotation); from 17 px up, rounded
        down to 8k + 1 (17 px at 640×480), because OpenCV's LK reads a window's rows 8 pixels at a
        time: a window of 8k + 1 costs least for its size, and on rendered frames lost no accuracy
        (BENCHMARKS.md, the tracker's window).
        Pyramid: the fewest levels whose LK basin (a quarter window, doubling per level) spans
        ``max_flow_rad`` of image motion. Margin: half the window plus one pixel.
        """
        f_px = max(camera.fx_px, camera.fy_px)
        win = self.win_size_px
        if win is None:
            win = max(7, 2 * round((math.sqrt(f_px) - 1.0) / 2.0) + 1)
            if win >= 17:
                win = 8 * ((win - 1) // 8) + 1
        levels = self.max_level
        if levels is None:
            ratio = self.max_flow_rad * f_px / (0.25 * win)
            levels = min(max(math.ceil(math.log2(max(ratio, 1.0))), 0), 4)
        margin = float(win // 2 + 1) if self.margin_px is None else float(self.margin_px)
        return win, levels, margin

    def uses_probes(self, camera: CameraModel) -> bool:
        """Whether ``camera``'s points are tracked coarse to fine: its pyramid deeper than ``fine_levels``."""
        return self.probe_points > 0 and self.lk_parameters(camera)[1] > self.fine_levels

    def probe_scale(self, camera: CameraModel) -> int:
        """How many times smaller the images the probes are tracked on are (``coarse_image``): 4
        where that leaves 120 px or more across (640×480 and up), else 2; 0 without probes."""
        if not self.uses_probes(camera):
            return 0
        return 4 if min(camera.shape) >= 480 else 2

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
    min_eigenvalues: NDArray[np.float32]  # (n_in_view,) each point in view's texture (see module doc)
    # (n_in_view,) forward–backward error: inf where the back track failed, NaN where not tracked
    fb_errors_px: NDArray[np.float64]
    # directions in view with no texture (sky, a blank surface), body frame at t0, and their solid angle
    empty_bearings0_body: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    empty_weights_sr: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros(0))

    @property
    def dt_s(self) -> float:
        """Time between the exposures."""
        return self.t1_s - self.t0_s

    @property
    def median_min_eigenvalue(self) -> float:
        """The texture seen: the median min eigenvalue over the points in view (NaN if none)."""
        return _median(self.min_eigenvalues)

    @property
    def usable(self) -> bool:
        """Whether there are enough consistent tracks for ``average_flows``."""
        return self.status is TrackStatus.OK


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
        np.zeros(0, dtype=np.float32), np.zeros(0),
    )  # fmt: skip


def _median(x: NDArray[np.floating[Any]]) -> float:
    """The median of ``x`` (NaN if empty), as ``np.median``: numpy's sort is vectorised, its median not."""
    k = x.size
    if k == 0:
        return math.nan
    xs = np.sort(x)
    return float(xs[k // 2]) if k % 2 else float(0.5 * (xs[k // 2 - 1] + xs[k // 2]))


def checked_image(camera: CameraModel, image: object) -> NDArray[np.uint8]:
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


def coarse_image(image: NDArray[np.uint8], scale: int) -> NDArray[np.uint8]:
    """The image ``scale`` (a power of 2) times smaller: each pixel the mean of a ``scale``×``scale``
    block, to a grey level (halved in turn with ``cv2.INTER_AREA``, whose 2× path is OpenCV's
    fastest, cheaper than ``cv2.pyrDown``'s Gaussian and than its own path for other factors; the
    last rows and columns replicated to fill a block). Its pixel ``j`` is centred at full-resolution
    ``scale j + (scale − 1) / 2``.
    """
    if scale < 1 or scale & (scale - 1):
        raise ValueError(f"a coarse image's scale must be a power of 2, got {scale}")
    h, w = image.shape[:2]
    pad_h, pad_w = -h % scale, -w % scale
    small = image
    if pad_h or pad_w:
        padded = cv2.copyMakeBorder(image, 0, pad_h, 0, pad_w, cv2.BORDER_REPLICATE)
        small = np.asarray(padded, dtype=np.uint8)
    while scale > 1:
        h, w = small.shape[:2]
        small = np.asarray(cv2.resize(small, (w // 2, h // 2), interpolation=cv2.INTER_AREA))
        scale //= 2
    return small


@dataclass(frozen=True)
class CoarseImages:
    """Two frames' ``coarse_image`` at ``scale``: what the probes are tracked on."""

    prev: NDArray[np.uint8]
    cur: NDArray[np.uint8]
    scale: int

    def checked(self, camera: CameraModel, scale: int) -> CoarseImages:
        """These images, if they are ``camera``'s at ``scale``; else a FrameError."""
        if self.scale != scale:
            raise FrameError(
                f"camera {camera.name}: coarse images at 1/{self.scale}, the probes need 1/{scale}"
            )
        h, w = camera.shape
        shape = (-(-h // scale), -(-w // scale))
        for image in (self.prev, self.cur):
            if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.shape == shape):
                raise FrameError(
                    f"camera {camera.name}: a coarse image at 1/{scale} must be mono8 of shape {shape}"
                )
        return self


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
    coarse: CoarseImages | None = None,
    rough: bool = False,
) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.float32]]:
    """LK from ``prev`` to ``nxt``: new positions (n, 2), status, and the min eigenvalue at each start.

    With ``reach_px`` (how far from the points and their guesses LK may read pixels, window and
    search included) both images are cropped to that region before OpenCV builds its pyramids and
    derivatives, which it does on every call; the crop's origin is a multiple of 2^max_level, so the
    pyramid inside it is the full image's. A point that ends outside the region fails. With
    ``coarse`` (both images' ``coarse_image``) LK runs on those over the same region (``win`` and
    ``max_level`` counted there); positions stay in full-resolution pixels. ``rough``: LK stops at
    ``config.rough_epsilon_px`` instead of ``config.epsilon_px``.
    """
    eps = config.rough_epsilon_px if rough else config.epsilon_px
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, config.max_iterations, eps)
    flags = cv2.OPTFLOW_LK_GET_MIN_EIGENVALS
    if guess is not None:
        flags |= cv2.OPTFLOW_USE_INITIAL_FLOW
    h, w = prev.shape
    x0 = y0 = 0
    x1, y1 = w, h
    if reach_px is not None:
        # cv2.boundingRect of float points: [x, x + bw) covers them (numpy's min/max along an axis
        # of an (n, 2) array costs 50 times more)
        bx, by, bw, bh = cv2.boundingRect(pts)
        if guess is not None:
            gx, gy, gw, gh = cv2.boundingRect(guess)
            bw, bh = max(bx + bw, gx + gw), max(by + bh, gy + gh)
            bx, by = min(bx, gx), min(by, gy)
            bw, bh = bw - bx, bh - by
        step = (1 << max_level) * (1 if coarse is None else coarse.scale)
        x0 = max(math.floor((bx - reach_px) / step) * step, 0)
        y0 = max(math.floor((by - reach_px) / step) * step, 0)
        x1, y1 = min(math.ceil(bx + bw + reach_px) + 1, w), min(math.ceil(by + bh + reach_px) + 1, h)
    if coarse is None:
        a, b, scale = prev[y0:y1, x0:x1], nxt[y0:y1, x0:x1], 1.0
    else:  # the same region of the coarse images (x0 and y0 are multiples of their scale)
        k = coarse.scale
        cx0, cy0, cx1, cy1 = x0 // k, y0 // k, -(-x1 // k), -(-y1 // k)
        a, b, scale = coarse.prev[cy0:cy1, cx0:cx1], coarse.cur[cy0:cy1, cx0:cx1], 1.0 / k
    shift = np.array([x0 * scale, y0 * scale], dtype=np.float32)
    if coarse is not None:  # a coarse pixel j is centred at full-resolution k j + (k − 1) / 2
        shift += np.float32(0.5 * (1.0 - scale))
    p1, st, err = cv2.calcOpticalFlowPyrLK(
        a,
        b,
        (pts * np.float32(scale) - shift).reshape(-1, 1, 2),
        None if guess is None else (guess * np.float32(scale) - shift).reshape(-1, 1, 2),
        winSize=(win, win),
        maxLevel=max_level,
        criteria=crit,
        flags=flags,
        minEigThreshold=max(min_eig * _LK_EIG_PER_GREY2_PX2, 1e-7),
    )
    p1 = p1.reshape(-1, 2)
    ok = st.reshape(-1) == 1
    if reach_px is not None or coarse is not None:
        rim = win // 2 + 1
        ch, cw = a.shape
        inside = (p1 >= rim) & (p1 <= np.array([cw - 1 - rim, ch - 1 - rim], dtype=np.float32))
        ok &= inside[:, 0] & inside[:, 1]
    out = np.add(p1, shift, dtype=np.float64)  # float64 from here on
    if coarse is not None:
        out *= float(coarse.scale)
    return out, np.asarray(ok), np.asarray(err.reshape(-1) * (1.0 / _LK_EIG_PER_GREY2_PX2))


@functools.lru_cache(maxsize=64)
def _cap_spiral(theta0_rad: float, n: int) -> NDArray[np.float64]:
    """``Aperture.sample_directions_ned(n)`` in the cap's own frame (its axis z), before ``R_cap_to_ned``."""
    ap = Aperture.around([0.0, 0.0, 1.0], theta0_rad)
    q = ap.sample_directions_ned(n) @ ap.R_cap_to_ned
    q.setflags(write=False)
    return q


@functools.lru_cache(maxsize=64)
def _probe_neighbours(theta0_rad: float, n: int, m: int, first: int) -> NDArray[np.intp]:
    """For each of a cap's ``n`` spiral directions, the ``first``-th to ``first + 2``-th nearest probes."""
    cos = _cap_spiral(theta0_rad, n) @ _cap_spiral(theta0_rad, m).T
    order = np.argsort(-cos, axis=1, kind="stable")
    nn = order[:, [min(first + k, m - 1) for k in range(3)]]
    nn.setflags(write=False)
    return nn


@functools.lru_cache(maxsize=64)
def _probe_table(theta0s_rad: tuple[float, ...], n: int, m: int, first: int = 0) -> NDArray[np.intp]:
    """``_probe_neighbours`` of each aperture stacked, as indices among all the apertures' probes."""
    table = np.concatenate([a * m + _probe_neighbours(t, n, m, first) for a, t in enumerate(theta0s_rad)])
    table.setflags(write=False)
    return table


def _probe_seeds(
    apertures: Sequence[Aperture],
    prev: NDArray[np.uint8],
    cur: NDArray[np.uint8],
    coarse: CoarseImages,
    keep0: NDArray[np.intp],
    start: NDArray[np.float32],
    probes0: NDArray[np.float32],
    probes_start: NDArray[np.float32],
    probes_keep: NDArray[np.intp],
    cfg: TrackerConfig,
    win: int,
    levels: int,
    reach_px: float | None,
) -> NDArray[np.float32] | None:
    """Where to start each point's fine search: ``start`` moved as the probes around it moved.

    ``start`` is each point's position predicted by the rotation (or its own, unseeded);
    ``probes0``, ``probes_start`` and ``probes_keep`` are the same for the probes in view (each
    aperture's cap sampled again with ``cfg.probe_points`` directions) and their indices among
    them. The probes are tracked on the coarse images (``coarse``: ``prev``'s and ``cur``'s
    ``coarse_image``, 2 or 4 times smaller) with half the window (9 px at least), over the levels
    that reach the scale twice the whole-pyramid search's top (``levels`` above the image at half
    resolution): its basin, a quarter window doubling per level, in full-resolution pixels; what
    LK's coarse levels would do for every point, done for few. Where they ended is fitted by an
    affine function of where they started (RANSAC, so half of them may be wrong): the first order
    of a surface's flow, which across a near, tilted plane varies between neighbouring probes by
    more than a fine search reaches. A point starts at that fit, corrected by the median of its
    three nearest probes' misfits (a surface of its own: an obstacle, a step); a misfit counts only
    within a quarter window of the fit or of a neighbouring probe's (two probes agree on another
    surface), else the fit stands, as for an untracked probe. None when fewer than three probes
    were tracked, or no fit was found.
    """
    n, m = cfg.n_points, cfg.probe_points
    coarse_levels = max(levels + 2 - coarse.scale.bit_length(), 0)  # the top at 2^(levels + 1)
    q1, ok, _ = _track(
        prev, cur, probes0, probes_start, cfg, cfg.min_eigenvalue, max(9, (win // 2) | 1), coarse_levels,
        reach_px, coarse, rough=True,
    )  # fmt: skip
    if np.count_nonzero(ok) < 3:
        return None
    reach = 0.25 * win  # a fine search's reach
    q_start, q_end = probes_start[ok], q1[ok].astype(np.float32)
    # RANSAC (OpenCV's, deterministic: its generator is seeded afresh each call), then least
    # squares on its inliers (OpenCV's own refinement costs ten times more): half the probes can be
    # wrong (half the image changed) and the fit still holds
    fit, inliers = cv2.estimateAffine2D(
        q_start, q_end, method=cv2.RANSAC, ransacReprojThreshold=reach, refineIters=0
    )
    if fit is None:
        return None
    use = inliers.reshape(-1).astype(bool)
    x = np.ones((int(np.count_nonzero(use)), 3))
    x[:, :2] = q_start[use]
    solved, refined = cv2.solve(x.T @ x, x.T @ q_end[use], flags=cv2.DECOMP_LU)
    if solved:  # else the inliers are collinear: RANSAC's fit stands
        fit = refined.T
    misfit = q_end - (q_start @ fit[:, :2].T + fit[:, 2])
    theta0s = tuple(ap.theta0_rad for ap in apertures)
    R = np.full((len(apertures) * m, 2), np.nan)
    R[probes_keep[ok]] = misfit
    # a probe's misfit is confirmed by one of its three nearest probes' (NaN, untracked, does not)
    others = R[_probe_table(theta0s, m, m, first=1)]  # (probes, 3, 2)
    d = others - R[:, None, :]
    confirmed = np.any(d[:, :, 0] * d[:, :, 0] + d[:, :, 1] * d[:, :, 1] <= reach * reach, axis=1)
    small = R[:, 0] * R[:, 0] + R[:, 1] * R[:, 1] <= reach * reach
    R[~(confirmed | small)] = 0.0  # and an untracked probe's (NaN): the fit stands
    near = R[_probe_table(theta0s, n, m)[keep0]]  # (points, 3, 2)
    a, b, c = near[:, 0], near[:, 1], near[:, 2]
    seeds = np.fmax(np.fmin(a, b), np.fmin(np.fmax(a, b), c))  # the median of three, elementwise
    seeds += start @ fit[:, :2].T + fit[:, 2]
    return seeds.astype(np.float32)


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
    coarse: CoarseImages | None = None,
) -> tuple[ApertureTracks, ...]:
    """Track every aperture's cap, sampled in ``prev_image`` under ``R_body0_to_ned``, into ``image``.

    ``R_body1_to_ned`` (the attitude at the current exposure) only seeds the tracks with the body's
    rotation when ``config.predict_rotation``. ``directions_ned`` may pass each aperture's cached
    ``sample_directions_ned(config.n_points)``, and ``coarse`` both images' ``coarse_image`` at
    ``config.probe_scale(camera)``, which the probes are tracked on (a frame's is made once, and
    used again when it is the previous one).
    """
    cfg = TrackerConfig() if config is None else config
    prev = checked_image(camera, prev_image)
    cur = checked_image(camera, image)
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
    n_ap = len(apertures)
    # coarse to fine when the pyramid is deeper than the fine levels (a probe scale, else 0): the
    # probes' directions are projected with the points' (one pass for both)
    scale = cfg.probe_scale(camera)
    m = cfg.probe_points if scale else 0
    if m:
        dirs += [_cap_spiral(ap.theta0_rad, m) @ ap.R_cap_to_ned.T for ap in apertures]
    q_all = np.concatenate(dirs)
    n_all = q_all.shape[0]
    # one projection for both attitudes: a direction q is R0ᵀ q in body 0 and R1ᵀ q in body 1, so
    # its pixel predicted by the body's rotation is its projection under R1
    R_to_cam = camera.R_body_to_cam.T
    both = (q_all @ np.hstack([R0 @ R_to_cam, R1 @ R_to_cam])).reshape(2 * n_all, 3)
    px_both = camera.bearings_cam_to_pixels(both).reshape(n_all, 4)
    px_all = px_both[:, :2]
    seen = np.flatnonzero(camera.in_image(px_all, border))
    n_pts = n_ap * n
    split = int(np.searchsorted(seen, n_pts))
    keep0 = seen[:split]
    total = int(keep0.size)
    if total == 0:
        return tuple(_empty_tracks(TrackStatus.OUT_OF_VIEW, t0_s, t1_s, n) for _ in apertures)
    p0 = px_all[keep0]
    b0 = q_all[keep0] @ R0  # rows: R0ᵀ q, body frame at t0
    aperture_of = keep0 // n
    counts = np.bincount(aperture_of, minlength=n_ap).tolist()
    w0 = np.array([ap.area_sr / n for ap in apertures])[aperture_of]
    p0_32 = p0.astype(np.float32)
    R10 = R0.T @ R1  # body 1 → body 0

    # forward, seeded with the rotation (where not visible in body 1, from where it was);
    # LK reads its window at every level and searches about max_flow_rad around the seed
    start_all: NDArray[np.float32] | None = None
    if cfg.predict_rotation:
        rotated = px_both[seen, 2:]
        lost = np.isnan(rotated[:, 0])
        rotated[lost] = px_all[seen[lost]]
        start_all = rotated.astype(np.float32)
    guess = None if start_all is None else start_all[:split]
    reach = (win // 2 + 3) * (1 << levels) + cfg.max_flow_rad * max(camera.fx_px, camera.fy_px)
    reach_fwd = reach if cfg.predict_rotation else None  # unseeded, the motion is not bounded
    seeds = None
    if m and seen.size - split >= 3:
        probes0 = px_all[seen[split:]].astype(np.float32)
        probes_start = probes0 if start_all is None else start_all[split:]
        if coarse is None:
            coarse = CoarseImages(coarse_image(prev, scale), coarse_image(cur, scale), scale)
        seeds = _probe_seeds(
            apertures, prev, cur, coarse.checked(camera, scale), keep0, p0_32 if guess is None else guess,
            probes0, probes_start, seen[split:] - n_pts, cfg, win, levels, reach_fwd,
        )  # fmt: skip
    if seeds is None:
        p1, st, min_eig = _track(prev, cur, p0_32, guess, cfg, cfg.min_eigenvalue, win, levels, reach_fwd)
    else:  # LK reads its window on each fine level and searches about half a window around the seed
        fine = cfg.fine_levels
        reach_fine = (win // 2 + 3 + win // 2) * (1 << fine)
        p1, st, min_eig = _track(prev, cur, p0_32, seeds, cfg, cfg.min_eigenvalue, win, fine, reach_fine)
    textured = min_eig >= cfg.min_eigenvalue
    tracked = textured & st & camera.in_image(p1, border)
    idx = np.flatnonzero(tracked)
    fb_err = np.full(total, np.nan)  # NaN: not tracked (a NaN passes no threshold)
    if idx.size and cfg.fb_check is not FbCheck.OFF:
        p0_idx, p1_idx = p0[idx], p1[idx]
        p1_32 = p1_idx.astype(np.float32)
        if cfg.fb_check is FbCheck.SEEDED:
            p0_back, st_back, _ = _track(
                cur, prev, p1_32, p0_idx.astype(np.float32), cfg, 0.0, win, 0,
                win // 2 + 3 + cfg.fb_threshold_px, rough=True,
            )  # fmt: skip
        else:  # seeded with the reverse rotation of where the point was found, never with p0
            back_guess = None
            if cfg.predict_rotation:
                b1_idx = camera.pixels_to_bearings_body(p1_idx)
                back_guess = _rotated_pixels(camera, b1_idx, R10.T, p1_idx)
            p0_back, st_back, _ = _track(
                cur, prev, p1_32, back_guess, cfg, 0.0, win, levels, reach_fwd, rough=True
            )
        d = p0_back - p0_idx
        err = np.hypot(d[:, 0], d[:, 1])
        err[~(st_back & np.isfinite(err))] = np.inf
        fb_err[idx] = err
    elif idx.size:
        fb_err[idx] = 0.0
    consistent = tracked & (fb_err <= cfg.fb_threshold_px)

    # gathered once for all the apertures (in order along the points), then cut per aperture
    keep = np.flatnonzero(consistent)
    empty = np.flatnonzero(~textured)
    ends = list(itertools.accumulate(counts))
    keep_ends = np.searchsorted(keep, ends).tolist()
    empty_ends = np.searchsorted(empty, ends).tolist()
    n_tex = np.bincount(aperture_of, weights=textured, minlength=n_ap).tolist()
    n_trk = np.bincount(aperture_of, weights=tracked, minlength=n_ap).tolist()
    b0_k, w0_k, p0_k, p1_k = b0[keep], w0[keep], p0[keep], p1[keep]
    b1_k = camera.pixels_to_bearings_body(p1_k)
    b0_e, w0_e = b0[empty], w0[empty]
    out: list[ApertureTracks] = []
    a0 = k0 = e0 = 0
    for i, k in enumerate(counts):
        a1, k1, e1 = a0 + k, keep_ends[i], empty_ends[i]
        n_ok = k1 - k0
        if k < cfg.min_points:
            status = TrackStatus.OUT_OF_VIEW
        elif n_tex[i] < cfg.min_points:
            status = TrackStatus.LOW_TEXTURE
        elif n_trk[i] < cfg.min_points:
            status = TrackStatus.LOST
        elif n_ok < cfg.min_points:
            status = TrackStatus.INCONSISTENT
        else:
            status = TrackStatus.OK
        out.append(
            ApertureTracks(
                status=status,
                t0_s=t0_s,
                t1_s=t1_s,
                bearings0_body=b0_k[k0:k1],
                bearings1_body=b1_k[k0:k1],
                weights_sr=w0_k[k0:k1],
                pixels0=p0_k[k0:k1],
                pixels1=p1_k[k0:k1],
                n_sampled=n,
                n_in_view=k,
                n_textured=int(n_tex[i]),
                n_tracked=int(n_trk[i]),
                n_consistent=n_ok,
                min_eigenvalues=min_eig[a0:a1],
                fb_errors_px=fb_err[a0:a1],
                empty_bearings0_body=b0_e[e0:e1],
                empty_weights_sr=w0_e[e0:e1],
            )
        )
        a0, k0, e0 = a1, k1, e1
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
        self._probe_scale = self.config.probe_scale(camera)
        # the previous frame: image, attitude, exposure and (for the probes) its coarse_image
        self._prev: tuple[NDArray[np.uint8], NDArray[np.float64], float, NDArray[np.uint8] | None] | None
        self._prev = None

    def reset(self) -> None:
        """Forget the previous frame (the next step starts a new track)."""
        self._prev = None

    def step(self, frame: Frame, R_body_to_ned: ArrayLike) -> CameraTracks:
        """Track from the previous frame into ``frame`` (exposed under the attitude ``R_body_to_ned``)."""
        image = checked_image(self.camera, frame.image)
        R1 = _check_rotation(R_body_to_ned, "R_body_to_ned")
        t1 = float(frame.t_stamp_s)
        if not math.isfinite(t1):
            raise FrameError(f"camera {self.camera.name}: exposure time is not finite ({t1})")
        k = self._probe_scale
        small = coarse_image(image, k) if k else None
        prev = self._prev
        self._prev = (image.copy(), R1, t1, small)  # a copy: the caller may reuse its buffer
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
            coarse=None if prev[3] is None or small is None else CoarseImages(prev[3], small, k),
        )
        return CameraTracks(self.camera.name, frame.seq, prev[2], t1, tracks)
