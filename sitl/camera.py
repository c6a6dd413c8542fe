"""The SITL's pinhole cameras: intrinsics, optional OpenCV distortion, mounting, timing and pixel noise.

The lens — intrinsics, distortion, mount — is the companion's model (``companion.optics.camera``):
one model of a lens and one mount table for what renders and what a calibration would know.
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
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.geometry import quat_to_rotation
from companion.optics.camera import CameraModel as Calibration


@dataclass(frozen=True)
class FrameTiming:
    """When frame ``seq`` was exposed, what its timestamp says, and when it is delivered (seconds)."""

    seq: int
    t_exposure_s: float  # true middle of exposure
    t_stamp_s: float  # reported exposure time (with jitter)
    t_delivery_s: float  # when the frame reaches the consumer


@dataclass(frozen=True, eq=False)
class CameraModel:
    """A camera on the vehicle: its lens, where it sits, when its frames come, and their noise.

    The lens (intrinsics, distortion, mount) is the companion's own model
    (``companion.optics.camera.CameraModel``) with no stamp latency: what a perfect calibration of
    this camera, stamped at exposure, would tell the companion.
    """

    lens: Calibration
    lever_arm_frd_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # optical centre from the CoM
    rate_hz: float = 25.0
    latency_s: float = 0.0  # exposure to delivery
    timestamp_jitter_s: float = 0.0  # std of the stamp's error
    pixel_noise_std_grey: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        v = float(self.rate_hz)
        if not (math.isfinite(v) and v > 0.0):
            raise ValueError(f"rate_hz must be > 0, got {v}")
        for k in ("latency_s", "timestamp_jitter_s", "pixel_noise_std_grey"):
            v = float(getattr(self, k))
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{k} must be ≥ 0, got {v}")
        object.__setattr__(self, "lever_arm_frd_m", tuple(float(c) for c in self.lever_arm_frd_m))

    @classmethod
    def from_hfov(cls, *lens: Any, **kwargs: Any) -> CameraModel:
        """A centred camera with square pixels and a horizontal field of view.

        ``lens`` (width, height, field of view in radians) and the keywords ``mount``, ``distortion``
        and ``name`` make the lens (``companion.optics.camera.CameraModel.from_hfov``); the other
        keywords are this camera's.
        """
        lens_kwargs = {k: kwargs.pop(k) for k in ("mount", "distortion", "name") if k in kwargs}
        return cls(Calibration.from_hfov(*lens, **lens_kwargs), **kwargs)

    @property
    def width_px(self) -> int:
        return self.lens.width_px

    @property
    def height_px(self) -> int:
        return self.lens.height_px

    @property
    def fx_px(self) -> float:
        return self.lens.fx_px

    @property
    def fy_px(self) -> float:
        return self.lens.fy_px

    @property
    def cx_px(self) -> float:
        return self.lens.cx_px

    @property
    def cy_px(self) -> float:
        return self.lens.cy_px

    @property
    def R_body_to_cam(self) -> NDArray[np.float64]:
        return self.lens.R_body_to_cam

    @property
    def distortion(self) -> tuple[float, float, float, float, float]:
        """OpenCV's ``(k1, k2, p1, p2, k3)``."""
        return self.lens.distortion

    @property
    def name(self) -> str:
        return self.lens.name

    @property
    def K(self) -> NDArray[np.float64]:
        """The intrinsic matrix."""
        return self.lens.K

    @property
    def distorted(self) -> bool:
        """Whether the camera has any lens distortion."""
        return self.lens.distorted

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
