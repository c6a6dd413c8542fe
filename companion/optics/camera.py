"""The companion's calibrated pinhole cameras: pixel ↔ body-frame bearing, and the pixels of each aperture.

Camera frame: x right, y down, z along the optical axis (OpenCV's). ``R_body_to_cam`` takes FRD
body vectors to the camera frame; its rows are the camera axes in the body frame. Pixel coordinates
follow OpenCV: the centre of pixel (column i, row j) is at ``(i, j)``. Distortion is OpenCV's
``(k1, k2, p1, p2, k3)``. ``latency_s`` is how long after the exposure instant (middle of exposure)
a frame's timestamp is taken, so the exposure instant of a frame stamped ``t`` is ``t − latency_s``.

Bearings outside the calibrated field of view are never projected: a distortion polynomial is only
valid over the image it was fitted on and folds back beyond it, so a direction whose undistorted
radius exceeds the image's own (plus a small margin) or that lies behind the camera gets NaN pixels.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.errors import ConfigError
from companion.optics.aperture import Aperture

# The standard mounts, by name (the companion's config and the SITL's scenarios name them alike).
Mount = Literal["down", "forward", "right", "left", "forward_down"]

# Rows are the camera axes (x right, y down, z optical) in the FRD body frame: the one mount table,
# the SITL's cameras are mounted by it too.
MOUNTS: dict[str, NDArray[np.float64]] = {
    # optical axis body +z (down), image right = body right, image top = body forward
    "down": np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
    # optical axis body +x (forward), image right = body right, image down = body down
    "forward": np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]),
    # optical axis body +y (right), image right = body backward, image down = body down
    "right": np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]),
    # optical axis body −y (left), image right = body forward, image down = body down
    "left": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
    # the forward mount pitched 45° down: optical axis between body +x and +z
    "forward_down": np.array(
        [[0.0, 1.0, 0.0], [-math.sqrt(0.5), 0.0, math.sqrt(0.5)], [math.sqrt(0.5), 0.0, math.sqrt(0.5)]]
    ),
}
assert tuple(MOUNTS) == get_args(Mount)
DEFAULT_POINTS = 210  # points per aperture, as in the paper
_FOV_MARGIN = 1.05  # bearings up to 5 % beyond the image's undistorted radius are still projected
_MIN_Z = 1e-6
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-6)  # eps in pixels
_FIELDS = (
    "name",
    "width_px",
    "height_px",
    "fx_px",
    "fy_px",
    "cx_px",
    "cy_px",
    "hfov_deg",
    "distortion",
    "mount",
    "R_body_to_cam",
    "latency_s",
)


def mount_rotation(name: str) -> NDArray[np.float64]:
    """``R_body_to_cam`` of a standard mount: "down" (optical axis body +z), "forward", "right", "left"."""
    if name not in MOUNTS:
        raise ValueError(f"unknown mount {name!r} (known: {', '.join(MOUNTS)})")
    return MOUNTS[name].copy()


@dataclass(frozen=True)
class AperturePoints:
    """The points of one aperture to track in one frame: pixels, exact bearings and solid-angle weights."""

    pixels: NDArray[np.float64]  # (K, 2) OpenCV pixel coordinates
    bearings_body: NDArray[np.float64]  # (K, 3) unit vectors, FRD body frame at the exposure
    weights_sr: NDArray[np.float64]  # (K,) solid angle each point stands for
    sample_index: NDArray[np.intp]  # (K,) index of each point among the n directions sampled
    n_sampled: int  # directions sampled over the cap (kept or not)

    @property
    def n_kept(self) -> int:
        """Points inside the image."""
        return int(self.pixels.shape[0])


@dataclass(frozen=True, eq=False)
class CameraModel:
    """A calibrated pinhole camera with OpenCV distortion, its mounting rotation and its stamp latency."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)  # k1 k2 p1 p2 k3
    R_body_to_cam: NDArray[np.float64] = field(default_factory=lambda: mount_rotation("down"))
    latency_s: float = 0.0  # exposure instant → timestamp
    name: str = "cam0"

    def __post_init__(self) -> None:
        for k in ("width_px", "height_px"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 2:
                raise ValueError(f"{k} must be an integer ≥ 2, got {v!r}")
            object.__setattr__(self, k, int(v))
        for k in ("fx_px", "fy_px"):
            v = float(getattr(self, k))
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{k} must be a finite number > 0, got {v}")
            object.__setattr__(self, k, v)
        for k in ("cx_px", "cy_px"):
            v = float(getattr(self, k))
            if not math.isfinite(v):
                raise ValueError(f"{k} must be finite, got {v}")
            object.__setattr__(self, k, v)
        lat = float(self.latency_s)
        if not (math.isfinite(lat) and lat >= 0.0):
            raise ValueError(f"latency_s must be a finite number ≥ 0, got {lat}")
        object.__setattr__(self, "latency_s", lat)
        dist = tuple(float(c) for c in self.distortion)
        if len(dist) == 4:
            dist = (*dist, 0.0)
        if len(dist) != 5 or not all(math.isfinite(c) for c in dist):
            raise ValueError(
                f"distortion must be 5 finite numbers (k1, k2, p1, p2, k3), got {self.distortion}"
            )
        object.__setattr__(self, "distortion", dist)
        R = np.array(self.R_body_to_cam, dtype=np.float64)
        if (
            R.shape != (3, 3)
            or not np.all(np.isfinite(R))
            or not np.allclose(R @ R.T, np.eye(3), atol=1e-9)
            or np.linalg.det(R) < 0.0
        ):
            raise ValueError("R_body_to_cam must be a 3×3 rotation matrix")
        R.setflags(write=False)
        object.__setattr__(self, "R_body_to_cam", R)
        self._check_distortion_monotonic()

    # -- construction ------------------------------------------------------------------------------

    @classmethod
    def from_hfov(
        cls,
        width_px: int,
        height_px: int,
        hfov_rad: float,
        mount: str | ArrayLike = "down",
        **kwargs: Any,
    ) -> CameraModel:
        """A centred camera with square pixels and horizontal field of view ``hfov_rad``."""
        if not 0.0 < hfov_rad < math.pi:
            raise ValueError(f"hfov_rad must be in (0, π), got {hfov_rad}")
        f = 0.5 * width_px / math.tan(0.5 * hfov_rad)
        R = mount_rotation(mount) if isinstance(mount, str) else np.asarray(mount, dtype=np.float64)
        return cls(
            width_px, height_px, f, f, 0.5 * (width_px - 1), 0.5 * (height_px - 1), R_body_to_cam=R, **kwargs
        )

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "camera") -> CameraModel:
        """A camera from a plain dict (as ``to_dict`` writes, or with ``hfov_deg`` and ``mount``).

        Raises ``ConfigError`` naming the bad field for any mistake.
        """
        if not isinstance(d, Mapping):
            raise ConfigError(source, "", f"expected a mapping of camera parameters, got {type(d).__name__}")
        unknown = sorted(set(d) - set(_FIELDS))
        if unknown:
            raise ConfigError(source, str(unknown[0]), f"unknown field (allowed: {', '.join(_FIELDS)})")
        for k in ("width_px", "height_px"):
            if k not in d:
                raise ConfigError(source, k, "missing")
            v = d[k]
            if isinstance(v, bool) or not isinstance(v, int) or v < 2:
                raise ConfigError(source, k, f"expected an integer ≥ 2, got {v!r}")
        w, h = int(d["width_px"]), int(d["height_px"])
        focal = [k for k in ("fx_px", "fy_px") if k in d]
        if "hfov_deg" in d:
            if focal:
                raise ConfigError(source, focal[0], "give either hfov_deg or fx_px and fy_px, not both")
            hfov = _number(d["hfov_deg"], source, "hfov_deg")
            if not 0.0 < hfov < 180.0:
                raise ConfigError(source, "hfov_deg", f"expected a field of view in (0, 180)°, got {hfov}")
            fx = fy = 0.5 * w / math.tan(math.radians(0.5 * hfov))
        else:
            for k in ("fx_px", "fy_px"):
                if k not in d:
                    raise ConfigError(source, k, "missing (or give hfov_deg)")
            fx, fy = _number(d["fx_px"], source, "fx_px"), _number(d["fy_px"], source, "fy_px")
            for k, v in (("fx_px", fx), ("fy_px", fy)):
                if v <= 0.0:
                    raise ConfigError(source, k, f"expected a focal length > 0, got {v}")
        cx = _number(d.get("cx_px", 0.5 * (w - 1)), source, "cx_px")
        cy = _number(d.get("cy_px", 0.5 * (h - 1)), source, "cy_px")
        dist_in = d.get("distortion", [0.0] * 5)
        if isinstance(dist_in, str) or not hasattr(dist_in, "__len__") or len(dist_in) not in (4, 5):
            raise ConfigError(source, "distortion", f"expected [k1, k2, p1, p2, k3], got {dist_in!r}")
        dist = tuple(_number(c, source, f"distortion[{i}]") for i, c in enumerate(dist_in))
        if "mount" in d and "R_body_to_cam" in d:
            raise ConfigError(source, "R_body_to_cam", "give either mount or R_body_to_cam, not both")
        if "R_body_to_cam" in d:
            R = _matrix3(d["R_body_to_cam"], source, "R_body_to_cam")
        else:
            mount = d.get("mount", "down")
            if mount not in MOUNTS:
                raise ConfigError(source, "mount", f"expected one of {', '.join(MOUNTS)}, got {mount!r}")
            R = mount_rotation(str(mount))
        latency = _number(d.get("latency_s", 0.0), source, "latency_s")
        name = d.get("name", "cam0")
        if not isinstance(name, str):
            raise ConfigError(source, "name", f"expected a string, got {name!r}")
        try:
            return cls(w, h, fx, fy, cx, cy, dist, R, latency, name)  # type: ignore[arg-type]
        except ValueError as e:
            text = str(e)
            where = next((k for k in _FIELDS if text.startswith(k)), "")
            raise ConfigError(source, where, text) from None

    def to_dict(self) -> dict[str, Any]:
        """A plain dict that ``from_dict`` reads back into the same camera."""
        return {
            "name": self.name,
            "width_px": self.width_px,
            "height_px": self.height_px,
            "fx_px": self.fx_px,
            "fy_px": self.fy_px,
            "cx_px": self.cx_px,
            "cy_px": self.cy_px,
            "distortion": list(self.distortion),
            "R_body_to_cam": self.R_body_to_cam.tolist(),
            "latency_s": self.latency_s,
        }

    # -- properties ----------------------------------------------------------------------------------

    @property
    def K(self) -> NDArray[np.float64]:
        """The intrinsic matrix."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> NDArray[np.float64]:
        """OpenCV's distortion vector ``(k1, k2, p1, p2, k3)``."""
        return np.array(self.distortion, dtype=np.float64)

    @property
    def distorted(self) -> bool:
        """Whether the lens has any distortion."""
        return any(c != 0.0 for c in self.distortion)

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)`` of a frame, as numpy orders it."""
        return self.height_px, self.width_px

    def exposure_time_s(self, t_stamp_s: float) -> float:
        """The exposure instant of a frame stamped ``t_stamp_s``."""
        return t_stamp_s - self.latency_s

    @functools.cached_property
    def _focal(self) -> NDArray[np.float64]:
        return np.array([self.fx_px, self.fy_px])

    @functools.cached_property
    def _centre(self) -> NDArray[np.float64]:
        return np.array([self.cx_px, self.cy_px])

    @functools.cached_property
    def max_radius_norm(self) -> float:
        """Largest undistorted normalised radius ``√(x² + y²)`` that is projected (the image's, +5 %)."""
        w, h = self.width_px, self.height_px
        t = np.linspace(0.0, 1.0, 65)
        xs, ys = -0.5 + t * w, -0.5 + t * h
        border = np.vstack(
            [
                np.column_stack([xs, np.full_like(xs, -0.5)]),
                np.column_stack([xs, np.full_like(xs, h - 0.5)]),
                np.column_stack([np.full_like(ys, -0.5), ys]),
                np.column_stack([np.full_like(ys, w - 0.5), ys]),
            ]
        )
        xy = self._undistort(border, (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-9))
        return float(_FOV_MARGIN * np.max(np.hypot(xy[:, 0], xy[:, 1])))

    def _check_distortion_monotonic(self) -> None:
        """Raise ValueError if the radial distortion folds back inside the field of view."""
        k1, k2, _, _, k3 = self.distortion
        if k1 == 0.0 and k2 == 0.0 and k3 == 0.0:
            return
        r = np.linspace(0.0, self.max_radius_norm, 400)
        r2 = r * r
        slope = 1.0 + 3.0 * k1 * r2 + 5.0 * k2 * r2 * r2 + 7.0 * k3 * r2 * r2 * r2
        if np.any(slope <= 0.0):
            raise ValueError("distortion folds back inside the field of view (radial mapping not monotonic)")

    # -- pixels ↔ bearings ---------------------------------------------------------------------------

    def _undistort(self, px: NDArray[np.float64], criteria: tuple[int, int, float]) -> NDArray[np.float64]:
        """Normalised image coordinates ``(x/z, y/z)`` (n, 2) of pixels (n, 2)."""
        if not self.distorted:
            return np.column_stack(
                [(px[:, 0] - self.cx_px) / self.fx_px, (px[:, 1] - self.cy_px) / self.fy_px]
            )
        out = cv2.undistortPoints(px.reshape(-1, 1, 2), self.K, self.dist_coeffs, criteria=criteria)
        return np.asarray(out.reshape(-1, 2), dtype=np.float64)

    def pixels_to_bearings_cam(self, pixels: ArrayLike) -> NDArray[np.float64]:
        """Unit rays (n, 3) in the camera frame of pixels (n, 2); NaN rows for non-finite pixels."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        if self.distorted:
            ok = np.isfinite(px).all(axis=1)
            xy = np.full(px.shape, np.nan)
            if ok.any():
                xy[ok] = self._undistort(np.ascontiguousarray(px[ok]), _UNDISTORT_CRITERIA)
        else:
            xy = (px - self._centre) / self._focal  # NaN stays NaN
        rays = np.empty((px.shape[0], 3))
        rays[:, :2] = xy
        rays[:, 2] = 1.0
        rays /= np.sqrt(np.einsum("ij,ij->i", rays, rays))[:, None]
        return rays

    def pixels_to_bearings_body(self, pixels: ArrayLike) -> NDArray[np.float64]:
        """Unit bearings (n, 3) in the FRD body frame of pixels (n, 2) (undistorted, then un-mounted)."""
        return np.asarray(self.pixels_to_bearings_cam(pixels) @ self.R_body_to_cam)

    def bearings_cam_to_pixels(self, bearings_cam: ArrayLike) -> NDArray[np.float64]:
        """Pixels (n, 2) of camera-frame directions (n, 3); NaN rows outside the calibrated field of view."""
        c = np.asarray(bearings_cam, dtype=np.float64).reshape(-1, 3)
        x, y, z = c.T
        z2 = z * z
        r2 = x * x + y * y
        # in front (z > _MIN_Z |c|), and within the calibrated radius (comparisons with NaN are False)
        ok = (z > 0.0) & (z2 > _MIN_Z * _MIN_Z * (r2 + z2)) & (r2 <= self.max_radius_norm**2 * z2)
        zs = np.where(ok, z, np.nan)  # NaN rows where not seen
        if not self.distorted:
            px = np.empty((c.shape[0], 2))
            px[:, 0] = x / zs * self.fx_px + self.cx_px
            px[:, 1] = y / zs * self.fy_px + self.cy_px
            return px
        xy = np.column_stack([x / zs, y / zs])
        px = np.full((c.shape[0], 2), np.nan)
        if ok.any():
            pts = np.column_stack([xy[ok], np.ones(int(np.count_nonzero(ok)))])
            out, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.dist_coeffs)
            px[ok] = out.reshape(-1, 2)
        return px

    def bearings_body_to_pixels(self, bearings_body: ArrayLike) -> NDArray[np.float64]:
        """Pixels (n, 2) of body-frame directions (n, 3) (``cv2.projectPoints``); NaN where not visible."""
        b = np.asarray(bearings_body, dtype=np.float64).reshape(-1, 3)
        return self.bearings_cam_to_pixels(b @ self.R_body_to_cam.T)

    def in_image(self, pixels: ArrayLike, margin_px: float = 0.0) -> NDArray[np.bool_]:
        """Whether each pixel (n, 2) lies at least ``margin_px`` inside the image (False for NaN)."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        hi = np.array([self.width_px - 1 - margin_px, self.height_px - 1 - margin_px])
        inside = (px >= margin_px) & (px <= hi)
        return np.asarray(inside[:, 0] & inside[:, 1])

    # -- apertures -----------------------------------------------------------------------------------

    def aperture_points(
        self,
        aperture: Aperture,
        R_body_to_ned: ArrayLike,
        n: int = DEFAULT_POINTS,
        margin_px: float = 11.0,
        directions_ned: NDArray[np.float64] | None = None,
    ) -> AperturePoints:
        """The points to track for ``aperture`` under the attitude ``R_body_to_ned``.

        The cap is sampled uniformly in solid angle (``Aperture.sample_directions_ned(n)``, each
        point standing for ``area / n``), turned into the body frame, projected, and the points
        behind the camera, outside its field of view or closer than ``margin_px`` to the border
        dropped. ``directions_ned`` may pass a cached ``sample_directions_ned(n)``.
        """
        q_ned = aperture.sample_directions_ned(n) if directions_ned is None else directions_ned
        if q_ned.shape != (n, 3):
            raise ValueError(f"directions_ned must have shape ({n}, 3), got {q_ned.shape}")
        px, b_body, keep = self.visible_directions(q_ned, R_body_to_ned, margin_px)
        return AperturePoints(
            pixels=px,
            bearings_body=b_body,
            weights_sr=np.full(keep.shape[0], aperture.area_sr / n),
            sample_index=keep,
            n_sampled=n,
        )

    def visible_directions(
        self, directions_ned: ArrayLike, R_body_to_ned: ArrayLike, margin_px: float = 0.0
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.intp]]:
        """Pixels (K, 2), body bearings (K, 3) and indices (K,) of those NED directions (n, 3) in the image.

        A direction is seen when it is in front of the camera, inside its calibrated field of view
        and projects at least ``margin_px`` inside the image under the attitude ``R_body_to_ned``.
        """
        q_ned = np.asarray(directions_ned, dtype=np.float64).reshape(-1, 3)
        R = np.asarray(R_body_to_ned, dtype=np.float64)
        if R.shape != (3, 3):
            raise ValueError(f"R_body_to_ned must be 3×3, got shape {R.shape}")
        b_body = q_ned @ R  # rows: Rᵀ q
        px = self.bearings_body_to_pixels(b_body)
        keep = np.flatnonzero(self.in_image(px, margin_px))
        return px[keep], b_body[keep], keep


def _number(x: object, source: str, where: str) -> float:
    """``x`` as a finite float, or a ConfigError naming ``where``."""
    if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(float(x)):
        raise ConfigError(source, where, f"expected a finite number, got {x!r}")
    return float(x)


def _matrix3(x: object, source: str, where: str) -> NDArray[np.float64]:
    """``x`` as a 3×3 rotation matrix, or a ConfigError naming ``where``."""
    try:
        m = np.array(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(source, where, f"expected a 3×3 matrix, got {x!r}") from None
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        raise ConfigError(source, where, f"expected a 3×3 matrix of finite numbers, got shape {m.shape}")
    if not np.allclose(m @ m.T, np.eye(3), atol=1e-6) or np.linalg.det(m) < 0.0:
        raise ConfigError(source, where, "not a rotation matrix (rows must be orthonormal, det +1)")
    return m
