"""The SITL's pinhole cameras: intrinsics, optional OpenCV distortion, mounting, timing and pixel noise.

Camera frame: x right, y down, z along the optical axis. ``R_body_to_cam`` takes FRD body vectors to
the camera frame. Pixel coordinates follow OpenCV: the centre of pixel (column i, row j) is at
``(i, j)``, so a centred principal point is ``((W − 1)/2, (H − 1)/2)``. Distortion is OpenCV's
``(k1, k2, p1, p2, k3)``.

Timing: frame ``k`` is exposed at ``t0 + k / rate_hz`` (middle of exposure), delivered
``latency_s`` later, and stamped with the exposure instant plus zero-mean Gaussian jitter of
``timestamp_jitter_s``, as a driver's timestamp would be.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.geometry import quat_to_rotation
from companion.optics.camera import CameraModel as Calibration
from companion.optics.camera import mount_rotation


@dataclass(frozen=True)
class FrameTiming:
    """When frame ``seq`` was exposed, what its timestamp says, and when it is delivered (seconds)."""

    seq: int
    t_exposure_s: float  # true middle of exposure
    t_stamp_s: float  # reported exposure time (with jitter)
    t_delivery_s: float  # when the frame reaches the consumer


@dataclass(frozen=True, eq=False)
class CameraModel:
    """A pinhole camera with optional distortion, its mount on the body, timing and noise."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    R_body_to_cam: NDArray[np.float64] = field(default_factory=lambda: mount_rotation("down"))
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)  # k1 k2 p1 p2 k3
    lever_arm_frd_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # optical centre from the CoM
    rate_hz: float = 25.0
    latency_s: float = 0.0  # exposure to delivery
    timestamp_jitter_s: float = 0.0  # std of the stamp's error
    pixel_noise_std_grey: float = 0.0
    seed: int = 0
    name: str = "cam0"

    def __post_init__(self) -> None:
        if self.width_px < 2 or self.height_px < 2:
            raise ValueError(f"resolution must be at least 2×2, got {self.width_px}×{self.height_px}")
        for k in ("fx_px", "fy_px", "rate_hz"):
            v = float(getattr(self, k))
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{k} must be > 0, got {v}")
        for k in ("latency_s", "timestamp_jitter_s", "pixel_noise_std_grey"):
            v = float(getattr(self, k))
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{k} must be ≥ 0, got {v}")
        R = np.array(self.R_body_to_cam, dtype=np.float64)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0.0:
            raise ValueError("R_body_to_cam must be a 3×3 rotation matrix")
        R.setflags(write=False)
        object.__setattr__(self, "R_body_to_cam", R)
        if len(self.distortion) != 5:
            raise ValueError(f"distortion must be (k1, k2, p1, p2, k3), got {self.distortion}")
        object.__setattr__(self, "distortion", tuple(float(c) for c in self.distortion))
        object.__setattr__(self, "lever_arm_frd_m", tuple(float(c) for c in self.lever_arm_frd_m))

    @classmethod
    def from_hfov(
        cls,
        width_px: int,
        height_px: int,
        hfov_rad: float,
        mount: str | ArrayLike = "down",
        **kwargs: object,
    ) -> CameraModel:
        """A centred camera with square pixels and horizontal field of view ``hfov_rad`` (e.g. 70°).

        The intrinsics and the mount are the companion's own (``companion.optics.camera``), so that a
        perfectly calibrated companion computes them as the SITL renders with them, bit for bit.
        """
        lens = Calibration.from_hfov(width_px, height_px, hfov_rad, mount=mount)
        return cls(
            width_px,
            height_px,
            lens.fx_px,
            lens.fy_px,
            lens.cx_px,
            lens.cy_px,
            lens.R_body_to_cam,
            **kwargs,  # type: ignore[arg-type]
        )

    @property
    def K(self) -> NDArray[np.float64]:
        """The intrinsic matrix."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    @property
    def distorted(self) -> bool:
        """Whether the camera has any lens distortion."""
        return any(c != 0.0 for c in self.distortion)

    @property
    def period_s(self) -> float:
        """Time between frames."""
        return 1.0 / self.rate_hz

    @functools.cached_property
    def _rays(self) -> NDArray[np.float64]:
        """Unit rays of every pixel centre in the camera frame, (H, W, 3)."""
        xs, ys = np.meshgrid(
            np.arange(self.width_px, dtype=np.float64), np.arange(self.height_px, dtype=np.float64)
        )
        xn, yn = self.undistort_pixels(np.column_stack([xs.ravel(), ys.ravel()])).T
        rays = np.column_stack([xn, yn, np.ones_like(xn)])
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        out = rays.reshape(self.height_px, self.width_px, 3)
        out.setflags(write=False)
        return out

    def pixel_rays_cam(self) -> NDArray[np.float64]:
        """Unit ray of every pixel centre in the camera frame, (H, W, 3); computed once per camera."""
        return self._rays

    def undistort_pixels(self, pixels: ArrayLike) -> NDArray[np.float64]:
        """Normalised image coordinates ``(x/z, y/z)`` of pixels (n, 2) (``cv2.undistortPoints``)."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        if not self.distorted:
            return np.column_stack(
                [(px[:, 0] - self.cx_px) / self.fx_px, (px[:, 1] - self.cy_px) / self.fy_px]
            )
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
        out = cv2.undistortPoints(px.reshape(-1, 1, 2), self.K, np.array(self.distortion), criteria=crit)
        return np.asarray(out.reshape(-1, 2), dtype=np.float64)

    def distort_normalized(self, xy_norm: ArrayLike) -> NDArray[np.float64]:
        """Pixels (n, 2) of normalised image coordinates (n, 2), with the lens distortion applied."""
        xy = np.asarray(xy_norm, dtype=np.float64).reshape(-1, 2)
        if not self.distorted:
            return np.column_stack([self.fx_px * xy[:, 0] + self.cx_px, self.fy_px * xy[:, 1] + self.cy_px])
        pts = np.column_stack([xy, np.ones(len(xy))])
        out, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, np.array(self.distortion))
        return np.asarray(out.reshape(-1, 2), dtype=np.float64)

    def project_cam(self, points_cam: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """Pixels (n, 2) of camera-frame points (n, 3), and whether each is in front and inside the image."""
        p = np.atleast_2d(np.asarray(points_cam, dtype=np.float64))
        front = p[:, 2] > 1e-9
        z = np.where(front, p[:, 2], 1.0)
        px = self.distort_normalized(p[:, :2] / z[:, None])
        inside = (
            front
            & (px[:, 0] >= -0.5)
            & (px[:, 0] <= self.width_px - 0.5)
            & (px[:, 1] >= -0.5)
            & (px[:, 1] <= self.height_px - 0.5)
        )
        return px, inside

    def pose_cam_to_ned(
        self, p_ned_m: ArrayLike, q_body_to_ned: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The optical centre in NED and ``R_cam_to_ned`` for a vehicle pose."""
        R_bn = quat_to_rotation(q_body_to_ned)
        o = np.asarray(p_ned_m, dtype=np.float64) + R_bn @ np.asarray(self.lever_arm_frd_m)
        return o, R_bn @ self.R_body_to_cam.T

    def project_ned(
        self, points_ned: ArrayLike, p_ned_m: ArrayLike, q_body_to_ned: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """Pixels of NED points seen from a vehicle pose, and whether each is visible in the image."""
        o, R_cn = self.pose_cam_to_ned(p_ned_m, q_body_to_ned)
        return self.project_cam((np.atleast_2d(np.asarray(points_ned, dtype=np.float64)) - o) @ R_cn)

    def frame_timing(self, seq: int, rng: np.random.Generator, t0_s: float = 0.0) -> FrameTiming:
        """Exposure, stamp and delivery times of frame ``seq`` (jitter drawn from ``rng``)."""
        t_exp = t0_s + seq / self.rate_hz
        jitter = float(rng.normal(0.0, self.timestamp_jitter_s)) if self.timestamp_jitter_s > 0.0 else 0.0
        return FrameTiming(seq, t_exp, t_exp + jitter, t_exp + self.latency_s)
