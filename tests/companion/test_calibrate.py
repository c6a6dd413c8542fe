"""``companion calibrate``: a camera recovered from chessboard views rendered through a known camera.

Each view is the board's texture warped by the homography of a known pose through the known pinhole
camera (``warpPerspective``), then distorted by the known coefficients: every pixel takes the ideal
image where its undistorted position (``undistortPoints``, the exact inverse of the model) falls.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from numpy.typing import NDArray

from companion.calibrate import (
    Calibration,
    CalibrationError,
    Chessboard,
    calibrate,
    images_in_folder,
    with_calibration,
)
from companion.cli import main
from companion.config import CompanionConfig, config_from_dict, load_config
from companion.measurements import Frame
from companion.record import Recorder

ROOT = Path(__file__).resolve().parents[2]
W, H = 640, 480
FX, FY, CX, CY = 500.0, 505.0, 322.0, 236.0
DISTORTION = np.array([-0.15, 0.06, 0.0, 0.0, 0.0])
BOARD = Chessboard(9, 6, 0.03)
TEXEL_PER_SQUARE = 40
MARGIN_SQUARES = 2  # white paper around the squares (the detector needs a quiet border)


def camera_matrix() -> NDArray[np.float64]:
    return np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])


def board_texture() -> tuple[NDArray[np.uint8], NDArray[np.float64]]:
    """The printed board (black and white squares on white paper), and board metres → texel."""
    p, m = TEXEL_PER_SQUARE, MARGIN_SQUARES
    squares_x, squares_y = BOARD.columns + 1 + 2 * m, BOARD.rows + 1 + 2 * m
    y, x = np.mgrid[0 : squares_y * p, 0 : squares_x * p] // p
    inside = (x >= m) & (x < squares_x - m) & (y >= m) & (y < squares_y - m)
    texture = np.where(inside & ((x + y) % 2 == 1), 20, 235).astype(np.uint8)
    # texel i is centred on board coordinate ((i + 0.5)/p − m − 1) squares; the first inner corner at 0
    scale = p / BOARD.square_m
    to_texel = np.array([[scale, 0.0, (m + 1) * p - 0.5], [0.0, scale, (m + 1) * p - 0.5], [0.0, 0.0, 1.0]])
    return texture, to_texel


def distortion_map() -> NDArray[np.float32]:
    """For each pixel of the distorted image, where it falls in the ideal (pinhole) image."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    pixels = np.stack([u, v], axis=-1).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
    ideal = cv2.undistortPoints(pixels, camera_matrix(), DISTORTION, P=camera_matrix(), criteria=criteria)
    return ideal.reshape(H, W, 2).astype(np.float32)


def render(
    texture: tuple[NDArray[np.uint8], NDArray[np.float64]],
    to_ideal: NDArray[np.float32],
    tilt_deg: tuple[float, float, float],
    centre_m: tuple[float, float, float],
) -> NDArray[np.uint8]:
    """The board seen from a pose: ``tilt_deg`` rotates it (about x, y, z), ``centre_m`` is its
    centre in the camera frame; grey beyond the paper."""
    image, to_texel = texture
    r, _ = cv2.Rodrigues(np.radians(np.array(tilt_deg, dtype=np.float64)))
    half = np.array([(BOARD.columns - 1) / 2, (BOARD.rows - 1) / 2, 0.0]) * BOARD.square_m
    t = np.asarray(centre_m) - r @ half  # the board's origin (its first inner corner) in the camera
    board_to_ideal = camera_matrix() @ np.column_stack([r[:, 0], r[:, 1], t])
    homography = board_to_ideal @ np.linalg.inv(to_texel)
    ideal = cv2.warpPerspective(image, homography, (W, H), flags=cv2.INTER_LINEAR, borderValue=120)
    return cv2.remap(ideal, to_ideal[..., 0], to_ideal[..., 1], cv2.INTER_LINEAR, borderValue=120)


POSES = [  # tilts (°) and board centres (m): over the field, near and far, tilted each way
    ((0, 0, 0), (0.0, 0.0, 0.45)),
    ((25, 0, 5), (0.05, 0.03, 0.5)),
    ((-25, 0, -5), (-0.05, -0.03, 0.5)),
    ((0, 25, 0), (0.08, 0.0, 0.45)),
    ((0, -25, 10), (-0.08, 0.0, 0.45)),
    ((20, 20, 0), (0.12, 0.09, 0.55)),
    ((-20, 20, -10), (-0.12, 0.09, 0.55)),
    ((20, -20, 10), (0.12, -0.09, 0.55)),
    ((-20, -20, 0), (-0.12, -0.09, 0.55)),
    ((10, -10, 30), (0.0, 0.0, 0.38)),
    ((30, 10, -20), (0.0, 0.05, 0.6)),
    ((-10, 30, 20), (0.0, -0.05, 0.6)),
]


@pytest.fixture(scope="module")
def views() -> list[NDArray[np.uint8]]:
    texture, to_ideal = board_texture(), distortion_map()
    return [render(texture, to_ideal, tilt, centre) for tilt, centre in POSES]


@pytest.fixture(scope="module")
def result(views: list[NDArray[np.uint8]]) -> Calibration:
    return calibrate(views, BOARD)


def test_that_the_focal_length_and_centre_of_a_known_camera_are_recovered(result: Calibration) -> None:
    # the corners of these rendered views are found to about 0.1 px; 0.5 % of focal length (2.5 px)
    # and 2 px of centre are what a real calibration is good for, and well below what a wrong
    # model gives (fx for fy: 1 %; a fit without distortion: 7 %)
    assert result.views_used == len(POSES)
    assert result.fx_px == pytest.approx(FX, rel=0.005)
    assert result.fy_px == pytest.approx(FY, rel=0.005)
    assert result.cx_px == pytest.approx(CX, abs=2.0)
    assert result.cy_px == pytest.approx(CY, abs=2.0)
    assert result.rms_px < 0.2


def test_that_the_distortion_of_a_known_camera_is_recovered(result: Calibration) -> None:
    """Compared where it matters: where the fitted model puts the field's corners (not k1, k2 apart,
    which trade off against each other)."""
    corners = np.array(
        [[[0.0, 0.0]], [[W - 1.0, 0.0]], [[0.0, H - 1.0]], [[W - 1.0, H - 1.0]], [[0.0, H / 2]]]
    )
    truth = cv2.undistortPoints(corners, camera_matrix(), DISTORTION)
    fitted_matrix = np.array([[result.fx_px, 0, result.cx_px], [0, result.fy_px, result.cy_px], [0, 0, 1]])
    fitted = cv2.undistortPoints(corners, fitted_matrix, np.array(result.distortion))
    assert np.abs(fitted - truth).max() * FX < 2.0  # px, at the image's corners (k1 alone off: 20 px)
    assert result.distortion[0] < -0.1  # barrel, as rendered


def test_that_too_few_views_of_the_board_is_a_clear_error(views: list[NDArray[np.uint8]]) -> None:
    blank = np.full((H, W), 120, np.uint8)
    with pytest.raises(CalibrationError, match=r"found in 3 of 5 views; at least 6 are needed"):
        calibrate([*views[:3], blank, blank], BOARD)


def test_that_views_of_two_sizes_are_a_clear_error(views: list[NDArray[np.uint8]]) -> None:
    with pytest.raises(CalibrationError, match=r"view 2 is 320×240 px, the first 640×480"):
        calibrate([views[0], cv2.resize(views[1], (320, 240))], BOARD)


@pytest.mark.parametrize(
    ("board", "square", "problem"),
    [("9by6", 25.0, "expected COLUMNSxROWS"), ("6x6", 25.0, "unequal"), ("9x6", 0.0, "positive")],
)
def test_that_a_bad_board_is_a_clear_error(board: str, square: float, problem: str) -> None:
    with pytest.raises(CalibrationError, match=problem):
        Chessboard.parse(board, square)


def test_that_the_config_gets_the_calibration_and_keeps_the_rest(result: Calibration) -> None:
    text = (ROOT / "configs" / "vehicle-px4-example.yaml").read_text()
    for name in ("forward", "down"):  # a flow-style entry with hfov_deg, a block one with intrinsics
        out = with_calibration(text, name, result, "vehicle.yaml")
        cameras = {c.name: c for c in load_config_text(out).cameras}
        camera = cameras[name]
        assert camera.hfov_deg is None
        assert (camera.fx_px, camera.fy_px) == (round(result.fx_px, 3), round(result.fy_px, 3))
        assert camera.distortion == pytest.approx(result.distortion, rel=1e-5)
        assert camera.calibration_rms_px == pytest.approx(result.rms_px, abs=1e-4)
        comments = [line for line in text.splitlines() if line.lstrip().startswith("#")]
        assert [line for line in out.splitlines() if line.lstrip().startswith("#")] == comments
        before, after = yaml.safe_load(text), yaml.safe_load(out)
        others = [c for c in before["cameras"] if c["name"] != name]
        assert [c for c in after["cameras"] if c["name"] != name] == others
        assert {k: v for k, v in after.items() if k != "cameras"} == {
            k: v for k, v in before.items() if k != "cameras"
        }


def load_config_text(text: str) -> CompanionConfig:
    return config_from_dict(yaml.safe_load(text))


def test_that_a_calibration_of_another_mode_is_refused(result: Calibration, tmp_path: Path) -> None:
    text = (
        (ROOT / "configs" / "vehicle-px4-example.yaml")
        .read_text()
        .replace("width_px: 640", "width_px: 1280", 1)
    )
    with pytest.raises(CalibrationError, match=r"configured 1280×480 px, the views are 640×480 px"):
        with_calibration(text, "down", result)
    with pytest.raises(CalibrationError, match=r"no camera named 'side'"):
        with_calibration(text, "side", result)


def write_config(tmp_path: Path, source: str) -> Path:
    """The PX4 example config, its down camera reading from ``source``."""
    text = (ROOT / "configs" / "vehicle-px4-example.yaml").read_text()
    path = tmp_path / "vehicle.yaml"
    path.write_text(text.replace('source: "v4l2:///dev/video0"', f'source: "{source}"'))
    return path


def test_that_calibrate_writes_the_config_from_a_folder_of_images(
    views: list[NDArray[np.uint8]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shots = tmp_path / "shots"
    shots.mkdir()
    for i, view in enumerate(views):
        cv2.imwrite(str(shots / f"view-{i:02d}.png"), view)
    assert len(list(images_in_folder(shots))) == len(views)
    config = write_config(tmp_path, "v4l2:///dev/video0")
    original = config.read_text()
    argv = ["calibrate", "--config", str(config), "--camera", "down", "--board", "9x6", "--square-mm", "30"]
    assert main([*argv, "--images", str(shots)]) == 0
    out = capsys.readouterr().out
    assert f"from {len(views)} of {len(views)} views" in out and "reprojection error" in out
    down = load_config(config).cameras[0]
    assert down.fx_px == pytest.approx(FX, rel=0.005) and down.calibration_rms_px is not None
    assert (tmp_path / "vehicle.yaml.bak").read_text() == original


def test_that_calibrate_takes_views_from_the_camera_source(
    views: list[NDArray[np.uint8]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The live path, on a recorded source (``mcap://``): views spaced in time, the board's found."""
    log = tmp_path / "board.mcap"
    blank = np.full((H, W), 120, np.uint8)
    with Recorder(log) as rec:
        for k, image in enumerate(v for view in views for v in (view, view, blank)):
            t_s = 100.0 + 0.25 * k
            assert rec.write_frame(Frame(0, t_s, image, k), round(t_s * 1e9))
    config = write_config(tmp_path, f"mcap://{log}")
    argv = ["calibrate", "--config", str(config), "--camera", "down", "--board", "9x6", "--square-mm", "30"]
    assert main([*argv, "--views", "8", "--interval-s", "0.5", "--dry-run"]) == 0
    out = capsys.readouterr().out
    # a view every 0.5 s of stamps: the second copy of each view (0.25 s later) is skipped
    assert "from 8 of 8 views" in out and "not written (--dry-run)" in out
    assert not (tmp_path / "vehicle.yaml.bak").exists()
    assert math.isclose(load_config(config).cameras[0].fx_px or 0.0, 457.0)
