"""Camera calibration (``companion calibrate``): intrinsics and distortion from views of a chessboard.

The views come from a folder of images or from the camera's own source (``v4l2://``, ``gst://``,
``mcap://`` — what ``companion run`` reads), taken while the board is moved in front of the lens
at varied distances and tilts, over the whole field. OpenCV finds the board's inner corners
(``findChessboardCornersSB``) and fits the pinhole camera with its five distortion coefficients
(k1, k2, p1, p2, k3: ``calibrateCamera``), the model ``companion.optics`` undistorts with. The
result is written into the camera's entry of the configuration (``fx_px``, ``fy_px``, ``cx_px``,
``cy_px``, ``distortion``, ``calibration_rms_px``; ``hfov_deg`` goes), the rest of the file
untouched, comments and all.
"""

from __future__ import annotations

import asyncio
import math
import os
import time
from collections.abc import AsyncGenerator, Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from companion.errors import CompanionError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm")
MIN_VIEWS = 6  # fewer views of a planar board leave the focal length and distortion ill-determined
CALIBRATED_FIELDS = ("fx_px", "fy_px", "cx_px", "cy_px", "distortion", "calibration_rms_px")


class CalibrationError(CompanionError):
    """The views do not calibrate the camera, or the result cannot be written."""


@dataclass(frozen=True)
class Chessboard:
    """A flat chessboard: ``columns`` × ``rows`` inner corners, squares of ``square_m``."""

    columns: int
    rows: int
    square_m: float

    @classmethod
    def parse(cls, corners: str, square_mm: float) -> Chessboard:
        """From ``"9x6"`` (inner corners, as OpenCV counts them) and the square's side in mm."""
        try:
            columns, rows = (int(n) for n in corners.lower().split("x"))
        except ValueError:
            raise CalibrationError(
                f"--board {corners!r}: expected COLUMNSxROWS of inner corners, e.g. 9x6"
            ) from None
        if columns < 3 or rows < 3 or columns == rows:
            raise CalibrationError(
                f"--board {corners}: need at least 3×3 inner corners, and unequal counts (so that the "
                "board's orientation is unambiguous)"
            )
        if not (math.isfinite(square_mm) and square_mm > 0.0):
            raise CalibrationError(f"--square-mm {square_mm:g}: must be a positive length")
        return cls(columns, rows, square_mm / 1e3)

    def object_points(self) -> NDArray[np.float32]:
        """The inner corners on the board (m, z = 0), in the order OpenCV finds them: row by row."""
        y, x = np.mgrid[0 : self.rows, 0 : self.columns]
        points = np.zeros((self.rows * self.columns, 3), np.float32)
        points[:, 0] = x.ravel() * self.square_m
        points[:, 1] = y.ravel() * self.square_m
        return points


@dataclass(frozen=True)
class Calibration:
    """A fitted pinhole camera with its distortion, and how well it explains the views."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    distortion: tuple[float, float, float, float, float]
    rms_px: float  # the reprojection error, RMS over every corner of every view used
    views_used: int
    views_seen: int

    def config_fields(self) -> dict[str, Any]:
        """The camera's config fields that this calibration sets."""
        return {
            "fx_px": round(self.fx_px, 3),
            "fy_px": round(self.fy_px, 3),
            "cx_px": round(self.cx_px, 3),
            "cy_px": round(self.cy_px, 3),
            "distortion": [float(f"{k:.6g}") for k in self.distortion],
            "calibration_rms_px": round(self.rms_px, 4),
        }

    def summary(self) -> str:
        """One paragraph for the person calibrating."""
        k = ", ".join(f"{v:.4g}" for v in self.distortion)
        hfov = math.degrees(2.0 * math.atan(self.width_px / (2.0 * self.fx_px)))
        return (
            f"{self.width_px}×{self.height_px} px from {self.views_used} of {self.views_seen} views: "
            f"fx {self.fx_px:.2f} fy {self.fy_px:.2f} cx {self.cx_px:.2f} cy {self.cy_px:.2f} px "
            f"(hfov {hfov:.1f}°), distortion [{k}], reprojection error {self.rms_px:.3f} px RMS"
        )


def find_board(image: NDArray[np.uint8], board: Chessboard) -> NDArray[np.float32] | None:
    """The board's inner corners in a grey image, sub-pixel, row by row; None where it is not seen whole.

    OpenCV's classic detector refined by ``cornerSubPix`` first (fast: a frame without the board is
    turned down in milliseconds), the sector-based one where it fails (slower, surer on blur and
    uneven light).
    """
    import cv2

    size = (board.columns, board.rows)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    found, corners = cv2.findChessboardCorners(image, size, flags=flags)
    if found and corners is not None and len(corners) == board.columns * board.rows:
        criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3)
        corners = cv2.cornerSubPix(image, corners, (5, 5), (-1, -1), criteria)
        return np.asarray(corners, np.float32).reshape(-1, 1, 2)
    found, corners = cv2.findChessboardCornersSB(image, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found or corners is None or len(corners) != board.columns * board.rows:
        return None
    return np.asarray(corners, np.float32).reshape(-1, 1, 2)


def calibrate(images: Iterable[NDArray[np.uint8]], board: Chessboard, *, fit_k3: bool = False) -> Calibration:
    """Fit the camera to the board's corners in ``images`` (all of one size, grey).

    ``k3`` (the r⁶ term) stays 0 unless ``fit_k3``: views of a board rarely reach the image's
    corners, where it acts, so fitted it mostly bends the model where no corner constrains it
    (OpenCV's advice too, for lenses other than fish-eyes).
    """
    import cv2

    size: tuple[int, int] | None = None
    image_points: list[NDArray[np.float32]] = []
    seen = 0
    for image in images:
        seen += 1
        if image.ndim != 2 or image.dtype != np.uint8:
            raise CalibrationError(f"view {seen}: not a grey 8-bit image ({image.dtype} {image.shape})")
        here = (int(image.shape[1]), int(image.shape[0]))
        if size is not None and here != size:
            raise CalibrationError(
                f"view {seen} is {here[0]}×{here[1]} px, the first {size[0]}×{size[1]}: "
                "one camera mode at a time"
            )
        size = here
        corners = find_board(image, board)
        if corners is not None:
            image_points.append(corners)
    if size is None:
        raise CalibrationError("no image to calibrate from")
    if len(image_points) < MIN_VIEWS:
        raise CalibrationError(
            f"the {board.columns}×{board.rows} board was found in {len(image_points)} of {seen} views; "
            f"at least {MIN_VIEWS} are needed (the whole board in view, sharp, at varied tilts and places)"
        )
    object_points = [board.object_points()] * len(image_points)
    flags = 0 if fit_k3 else cv2.CALIB_FIX_K3
    rms, matrix, distortion, _, _ = cv2.calibrateCamera(
        object_points, image_points, size, None, None, flags=flags
    )
    k = [float(v) for v in np.asarray(distortion).ravel()[:5]]
    fx, fy, cx, cy = (float(matrix[0, 0]), float(matrix[1, 1]), float(matrix[0, 2]), float(matrix[1, 2]))
    if not all(math.isfinite(v) for v in (rms, fx, fy, cx, cy, *k)) or fx <= 0.0 or fy <= 0.0:
        raise CalibrationError(
            f"the fit diverged (fx {fx:g}, fy {fy:g}, rms {rms:g}): take more varied views"
        )
    return Calibration(
        size[0], size[1], fx, fy, cx, cy, (k[0], k[1], k[2], k[3], k[4]), float(rms), len(image_points), seen
    )


def images_in_folder(folder: str | os.PathLike[str]) -> Iterator[NDArray[np.uint8]]:
    """The folder's images (by name), read as grey; an unreadable one is a ``CalibrationError``."""
    import cv2

    path = Path(folder)
    if not path.is_dir():
        raise CalibrationError(f"{path}: not a folder of images")
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise CalibrationError(f"{path}: no image ({', '.join(IMAGE_SUFFIXES)})")
    for file in files:
        image = cv2.imread(str(file), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise CalibrationError(f"{file}: not an image OpenCV can read")
        yield np.asarray(image, np.uint8)


async def views_from_source(
    url: str,
    camera: Any,
    board: Chessboard,
    *,
    views: int,
    min_interval_s: float,
    timeout_s: float,
    clock: Callable[[], float] = time.monotonic,
    progress: Callable[[int, int], None] | None = None,
) -> list[NDArray[np.uint8]]:
    """Frames of the camera's source in which the board is seen, ``min_interval_s`` apart on their
    stamps (so that the board has moved between them), until ``views`` of them or ``timeout_s``."""
    from companion.io.camera_source import open_camera_source

    source = open_camera_source(url, [(0, camera)], clock, realtime=False)
    taken: list[NDArray[np.uint8]] = []
    frames_seen = 0
    last_s = -math.inf
    frames = source.frames()
    try:
        async with asyncio.timeout(timeout_s):
            async for frame in frames:
                frames_seen += 1
                if frame.t_stamp_s - last_s < min_interval_s:
                    continue
                # detection takes tens of ms: off the loop, so the source keeps reading
                corners = await asyncio.to_thread(find_board, frame.image, board)
                if corners is None:
                    continue
                taken.append(frame.image)
                last_s = frame.t_stamp_s
                if progress is not None:
                    progress(len(taken), frames_seen)
                if len(taken) >= views:
                    break
    except TimeoutError:
        pass
    finally:
        if isinstance(frames, AsyncGenerator):
            await frames.aclose()
        await source.close()
    return taken


# ------------------------------------------------------------------------------------------ the config


def _content_end(node: yaml.Node) -> int:
    """Where a node's own text ends (a block collection's end mark is the next token's start)."""
    if isinstance(node, yaml.MappingNode) and not node.flow_style and node.value:
        return _content_end(node.value[-1][1])
    if isinstance(node, yaml.SequenceNode) and not node.flow_style and node.value:
        return _content_end(node.value[-1])
    return int(node.end_mark.index)


def _camera_node(root: yaml.Node | None, name: str, source: str) -> yaml.MappingNode:
    """The mapping node of camera ``name`` in the composed config."""
    if isinstance(root, yaml.MappingNode):
        for key, value in root.value:
            if key.value == "cameras" and isinstance(value, yaml.SequenceNode):
                for item in value.value:
                    if isinstance(item, yaml.MappingNode) and any(
                        k.value == "name" and getattr(v, "value", None) == name for k, v in item.value
                    ):
                        return item
    raise CalibrationError(f"{source}: no camera named {name!r}")


def with_calibration(text: str, camera_name: str, calibration: Calibration, source: str = "<config>") -> str:
    """The config ``text`` with camera ``camera_name``'s entry set to ``calibration``, all else as it was.

    The camera's entry is re-written in its own style (block or flow) at its place; its own
    comments go, the file's others stay. The result is validated before it is returned.
    """
    from companion.config import config_from_dict

    before = yaml.safe_load(text)
    node = _camera_node(yaml.compose(text), camera_name, source)
    cameras = before["cameras"]
    index = next(i for i, c in enumerate(cameras) if c.get("name") == camera_name)
    entry = dict(cameras[index])
    configured = (entry.get("width_px"), entry.get("height_px"))
    if configured != (calibration.width_px, calibration.height_px):
        raise CalibrationError(
            f"{source}: camera {camera_name!r} is configured {configured[0]}×{configured[1]} px, "
            f"the views are {calibration.width_px}×{calibration.height_px} px: calibrate in the mode it flies"
        )
    fields = calibration.config_fields()
    updated: dict[str, Any] = {}
    for key, value in entry.items():
        if key == "hfov_deg" or key in fields:
            if not any(k in updated for k in fields):
                updated.update(fields)
            continue
        updated[key] = value
    if not any(k in updated for k in fields):
        updated.update(fields)
    if node.flow_style:
        new = yaml.safe_dump(updated, default_flow_style=True, sort_keys=False, width=10_000).strip()
    else:
        dumped = yaml.safe_dump(updated, default_flow_style=None, sort_keys=False, width=10_000)
        new = ("\n" + " " * node.start_mark.column).join(dumped.rstrip("\n").split("\n"))
    out = text[: node.start_mark.index] + new + text[_content_end(node) :]
    after = yaml.safe_load(out)
    config_from_dict(after, source)
    expected = dict(before)
    expected["cameras"] = [*cameras[:index], updated, *cameras[index + 1 :]]
    if after != expected:  # a splice that moved anything else is a bug, never written
        raise CalibrationError(f"{source}: cannot re-write camera {camera_name!r} in place")
    return out


def write_calibration(
    config_path: str | os.PathLike[str], camera_name: str, calibration: Calibration
) -> Path:
    """Write ``calibration`` into the camera's entry of the config file; the old file kept as ``.bak``."""
    path = Path(config_path)
    text = path.read_text()
    out = with_calibration(text, camera_name, calibration, str(path))
    backup = path.with_name(path.name + ".bak")
    backup.write_text(text)
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(out)
    os.replace(temporary, path)
    return backup
