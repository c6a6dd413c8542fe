"""Latency calibration: a latency injected in SITL camera stamps is recovered from the rotation in the frames.

The logs are made in-process as the daemon records them: the config text first, then the IMU
samples (``sitl.sensors.Imu`` with its noise and bias, 200 Hz) and both cameras' frames (rendered by
``sitl.render.Renderer`` at the true pose of each exposure, 160×120 at 25 Hz) interleaved in log
time. A frame's stamp is its exposure plus the injected latency (and the SITL's stamp jitter), as a
driver stamps at delivery; the recorded config claims another latency, which must not matter.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from companion.cli import main
from companion.geometry import (
    GRAVITY_M_S2,
    euler_to_rotation,
    rotation_to_quat,
    rotation_to_rotvec,
    rotvec_to_rotation,
)
from companion.measurements import Frame
from companion.record import Recorder
from companion.tune.latency import (
    CameraLatency,
    GyroIntegral,
    LatencyError,
    LatencyOptions,
    NotEnoughRotationError,
    PairRotation,
    align,
    estimate_latency,
    robust_rotation,
)
from sitl.camera import CameraModel as SitlCamera
from sitl.interfaces import TruthState
from sitl.render import Renderer
from sitl.sensors import Imu, ImuParams
from sitl.world import room_corner

CONFIG = Path(__file__).resolve().parents[3] / "configs" / "sitl-px4.yaml"
T0_S = 100.0  # the log's time base does not start at zero
IMU_RATE_HZ = 200.0
CAMERA_RATE_HZ = 25.0
CONFIGURED_LATENCY_S = 0.010  # what the recorded config claims (the stamps are raw: it must not matter)
TOLERANCE_S = 0.005


@dataclass(frozen=True)
class Trajectory:
    """Roll, pitch and yaw oscillations (seeded frequencies 1–2.5 Hz and phases) and a slow drift."""

    freq_hz: NDArray[np.float64]
    phase_rad: NDArray[np.float64]
    angle_amp_rad: NDArray[np.float64]

    @staticmethod
    def seeded(seed: int, rate_rad_s: float) -> Trajectory:
        """Peak rates of ``rate_rad_s`` × 0.6–1 about each axis."""
        rng = np.random.default_rng(seed)
        f = rng.uniform(1.0, 2.5, 3)
        rate = rate_rad_s * rng.uniform(0.6, 1.0, 3)
        return Trajectory(f, rng.uniform(0.0, 2.0 * math.pi, 3), rate / (2.0 * math.pi * f))

    def R_body_to_ned(self, t_s: float) -> NDArray[np.float64]:
        a = self.angle_amp_rad * np.sin(2.0 * math.pi * self.freq_hz * (t_s - T0_S) + self.phase_rad)
        return euler_to_rotation(a[0], a[1], a[2] + 0.3)

    @staticmethod
    def p_ned_m(t_s: float) -> NDArray[np.float64]:
        """Up to 0.3 m/s at 1.5 m over the floor, 4 m from the front wall (v/d up to 0.2 1/s)."""
        t = t_s - T0_S
        return np.array(
            [
                0.3 * math.sin(2.0 * math.pi * 0.15 * t),
                0.2 * math.sin(2.0 * math.pi * 0.11 * t + 1.0),
                -1.5 + 0.1 * math.sin(2.0 * math.pi * 0.2 * t),
            ]
        )

    def truth(self, t_s: float) -> TruthState:
        h = 1e-4
        omega = rotation_to_rotvec(self.R_body_to_ned(t_s - h).T @ self.R_body_to_ned(t_s + h)) / (2.0 * h)
        p_minus, p, p_plus = self.p_ned_m(t_s - h), self.p_ned_m(t_s), self.p_ned_m(t_s + h)
        a_ned = (p_plus - 2.0 * p + p_minus) / (h * h)
        R = self.R_body_to_ned(t_s)
        f_frd = R.T @ (a_ned - np.array([0.0, 0.0, GRAVITY_M_S2]))
        return TruthState(t_s, p, (p_plus - p_minus) / (2.0 * h), rotation_to_quat(R), omega, f_frd)


def config_text() -> str:
    """The SITL config (down and forward cameras) claiming ``CONFIGURED_LATENCY_S`` for both."""
    cfg = yaml.safe_load(CONFIG.read_text())
    for camera in cfg["cameras"]:
        camera["latency_s"] = CONFIGURED_LATENCY_S
    return str(yaml.safe_dump(cfg, sort_keys=False))


def write_sitl_log(
    path: Path,
    latency_s: float,
    seed: int,
    *,
    rate_rad_s: float = 1.0,
    duration_s: float = 7.0,
    with_config: bool = True,
    with_imu: bool = True,
    with_frames: bool = True,
) -> None:
    """A SITL flight log with camera stamps ``latency_s`` after the exposures."""
    trajectory = Trajectory.seeded(seed, rate_rad_s)
    world = room_corner(front_x_m=4.0, side_y_m=3.0, seed=seed)
    cameras = [
        SitlCamera.from_hfov(
            160,
            120,
            math.radians(70.0),
            mount=mount,
            rate_hz=CAMERA_RATE_HZ,
            latency_s=latency_s,
            timestamp_jitter_s=5e-4,
            pixel_noise_std_grey=1.0,
            seed=10 * seed + i,
            name=mount,
        )
        for i, mount in enumerate(("down", "forward"))
    ]
    renderers = [Renderer(world, camera) for camera in cameras]
    imu = Imu(ImuParams(rate_hz=IMU_RATE_HZ), np.random.default_rng(seed + 1))
    timing_rng = np.random.default_rng(seed + 2)
    events: list[tuple[float, int, float]] = []  # (log time, source: -1 IMU or camera index, time)
    if with_imu:
        for k in range(round(duration_s * IMU_RATE_HZ) + 1):
            t_s = T0_S + k / IMU_RATE_HZ
            events.append((t_s + ImuParams().latency_s, -1, t_s))
    if with_frames:
        for i, camera in enumerate(cameras):
            k = 0
            while (t_exp := T0_S + 0.3 + 0.013 * i + k / camera.rate_hz) < T0_S + duration_s - 0.3:
                events.append((t_exp + camera.latency_s, i, float(k)))
                k += 1
    events.sort()
    with Recorder(path) as rec:
        if with_config:
            rec.write_config(config_text(), round(T0_S * 1e9))
        for t_log_s, source, x in events:
            if source < 0:
                rec.write_imu(imu.sample(trajectory.truth(x)), round(t_log_s * 1e9))
                continue
            timing = cameras[source].frame_timing(int(x), timing_rng, T0_S + 0.3 + 0.013 * source)
            truth = trajectory.truth(timing.t_exposure_s)
            image = renderers[source].render(truth.p_ned_m, truth.q_body_to_ned)
            stamp_s = timing.t_stamp_s + latency_s  # exposure + jitter + latency: the driver's stamp
            rec.write_frame(Frame(source, stamp_s, image, timing.seq), round(t_log_s * 1e9))


def configured_latencies(out: str) -> dict[int, float]:
    """The ``cameras[i].latency_s: VALUE`` lines of the command's output."""
    return {int(i): float(v) for i, v in re.findall(r"cameras\[(\d+)\]\.latency_s: ([0-9.]+)  # ", out)}


@pytest.fixture(scope="module")
def calibration_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A rotation-rich log with 30 ms of camera latency."""
    path = tmp_path_factory.mktemp("latency") / "wiggle.mcap"
    write_sitl_log(path, 0.030, seed=5)
    return path


# ------------------------------------------------------------------------------------ the acceptance test


@pytest.mark.slow
@pytest.mark.parametrize(("latency_ms", "seed"), [(0.0, 1), (20.0, 2), (45.0, 3), (80.0, 4)])
def test_that_latency_calibration_recovers_the_latency_injected_in_sitl(
    tmp_path: Path, latency_ms: float, seed: int
) -> None:
    path = tmp_path / "wiggle.mcap"
    injected_s = latency_ms / 1e3
    write_sitl_log(path, injected_s, seed)
    report = estimate_latency(path)
    assert report.ok, report.cameras
    assert [c.camera_name for c in report.cameras if isinstance(c, CameraLatency)] == ["down", "forward"]
    for result in report.cameras:
        assert isinstance(result, CameraLatency)
        error_s = result.latency_s - injected_s
        assert abs(error_s) < TOLERANCE_S, result.summary()
        assert 0.0 < result.sigma_s < 0.002, result.summary()  # informative …
        assert abs(error_s) < 4.0 * result.sigma_s, result.summary()  # … and consistent with the error
        assert result.pairs_used > 0.9 * (result.frames - 1)
        assert result.rotation_rms_rad_s > 0.4
        assert result.configured_latency_s == CONFIGURED_LATENCY_S
        value = float(result.config_line().split(":")[1].split("#")[0])
        assert result.config_line().startswith(f"cameras[{result.camera_index}].latency_s: ")
        assert abs(value - max(injected_s, 0.0)) < TOLERANCE_S


@pytest.mark.slow
def test_that_a_log_without_rotation_is_refused_with_how_much_there_was(tmp_path: Path) -> None:
    path = tmp_path / "still.mcap"
    write_sitl_log(path, 0.04, seed=6, rate_rad_s=0.1, duration_s=4.0)
    report = estimate_latency(path)
    assert not report.ok
    for result in report.cameras:
        assert isinstance(result, NotEnoughRotationError)
        assert 0.03 < result.rms_rad_s < 0.15
        assert "not enough rotation" in str(result)
        assert "need ≥ 0.2" in str(result)


# ------------------------------------------------------------------------------------ the command


@pytest.mark.slow
def test_that_the_command_prints_each_cameras_estimate_and_config_line(
    calibration_log: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["tune", "latency", str(calibration_log)]) == 0
    out = capsys.readouterr().out
    assert "camera 0 (down): latency " in out and "camera 1 (forward): latency " in out
    assert configured_latencies(out) == {
        0: pytest.approx(0.030, abs=TOLERANCE_S),
        1: pytest.approx(0.030, abs=TOLERANCE_S),
    }
    assert "frame pairs" in out and "rad/s RMS" in out and "(1σ)" in out


@pytest.mark.slow
def test_that_the_command_calibrates_one_camera_by_name(
    calibration_log: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["tune", "latency", str(calibration_log), "--camera", "forward"]) == 0
    assert configured_latencies(capsys.readouterr().out) == {1: pytest.approx(0.030, abs=TOLERANCE_S)}
    assert main(["tune", "latency", str(calibration_log), "--camera", "rear"]) == 2
    assert "no camera 'rear'" in capsys.readouterr().err


@pytest.mark.slow
def test_that_an_optimum_at_the_edge_of_the_window_is_not_reported(
    calibration_log: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["tune", "latency", str(calibration_log), "--camera", "down", "--window-ms", "40", "150"])
    assert code == 2
    assert "edge of the search window" in capsys.readouterr().out


def test_that_logs_without_frames_imu_or_config_are_clear_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cases: dict[str, tuple[dict[str, bool], str]] = {
        "no-frames.mcap": ({"with_frames": False}, "holds no camera frames"),
        "no-imu.mcap": ({"with_imu": False}, "holds no IMU samples"),
        "no-config.mcap": ({"with_config": False}, "--config"),
    }
    for name, (kwargs, message) in cases.items():
        path = tmp_path / name
        write_sitl_log(path, 0.02, seed=8, duration_s=1.0, **kwargs)
        with pytest.raises(LatencyError, match=message):
            estimate_latency(path)
        assert main(["tune", "latency", str(path)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("companion: error: ") and message in err
    # the cameras given by hand: a one-second log has too few frame pairs, and says so
    assert main(["tune", "latency", str(tmp_path / "no-config.mcap"), "--config", str(CONFIG)]) == 2
    assert "frame pairs" in capsys.readouterr().out


@pytest.mark.slow
def test_that_a_wrong_mount_in_the_config_is_caught(
    calibration_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    wrong = tmp_path / "wrong-mount.yaml"
    wrong.write_text(CONFIG.read_text().replace("mount: down", "mount: left"))
    assert main(["tune", "latency", str(calibration_log), "--camera", "down", "--config", str(wrong)]) == 2
    assert "check its mount" in capsys.readouterr().out


# ------------------------------------------------------------------------------------ the parts


@settings(max_examples=40, deadline=None)
@given(
    rotvec=st.tuples(*[st.floats(-0.3, 0.3)] * 3),
    seed=st.integers(0, 2**32 - 1),
)
def test_that_the_robust_rotation_fit_ignores_outliers(rotvec: tuple[float, float, float], seed: int) -> None:
    rng = np.random.default_rng(seed)
    R = rotvec_to_rotation(rotvec)
    source = rng.normal(size=(200, 3))
    source /= np.linalg.norm(source, axis=1, keepdims=True)
    target = source @ R.T + rng.normal(0.0, 1e-4, (200, 3))
    bad = rng.random(200) < 0.25
    target[bad] = rng.normal(size=(int(np.count_nonzero(bad)), 3))  # a quarter of wild tracks
    fit = robust_rotation(target, source, floor_rad=1e-3)
    assert fit is not None
    R_fit, inliers = fit
    assert np.linalg.norm(rotation_to_rotvec(R_fit.T @ R)) < 5e-5
    assert not np.any(inliers & bad & (np.linalg.norm(target - source @ R.T, axis=1) > 0.01))


def test_that_the_gyro_integral_is_exact_for_linear_rates_and_knows_its_gaps() -> None:
    t = np.concatenate([np.arange(0.0, 1.0, 0.005), np.arange(1.5, 2.0, 0.005)])  # a 0.5 s gap
    a, b = np.array([0.1, -0.2, 0.3]), np.array([1.0, 0.5, -2.0])
    gyro = GyroIntegral(t, a + np.outer(t, b))
    q = np.array([0.0, 0.0123, 0.4567, 0.9944])
    expected = np.outer(q, a) + 0.5 * np.outer(q * q, b)
    np.testing.assert_allclose(gyro.angle(q), expected, atol=1e-12)
    np.testing.assert_allclose(gyro.rate(q), a + np.outer(q, b), atol=1e-12)
    np.testing.assert_array_equal(
        gyro.covers([0.1, 0.9, 1.6, -0.1, 1.9], [0.2, 1.6, 1.7, 0.1, 2.5]), [True, False, True, False, False]
    )


@pytest.mark.slow
def test_that_the_alignment_and_its_uncertainty_hold_for_white_measurement_noise() -> None:
    # exact gyro rotations over the true exposures, the camera's rotation with white noise: the
    # spread of the error over many noise draws matches the reported σ
    t = np.arange(0.0, 12.0, 1.0 / IMU_RATE_HZ)
    w = np.column_stack(
        [
            np.sin(2 * math.pi * 1.3 * t),
            0.8 * np.cos(2 * math.pi * 2.1 * t),
            0.5 * np.sin(2 * math.pi * 0.7 * t + 1.0),
        ]
    )
    gyro = GyroIntegral(t, w)
    true_tau = 0.037
    s0 = 1.0 + np.arange(250) / CAMERA_RATE_HZ
    s1 = s0 + 1.0 / CAMERA_RATE_HZ
    turn = gyro.angle(s1 - true_tau) - gyro.angle(s0 - true_tau)
    rng = np.random.default_rng(3)
    z = []
    for _ in range(30):
        noisy = turn + rng.normal(0.0, 2e-3, turn.shape)
        pairs = [PairRotation(a, b, r, 100, 0.0) for a, b, r in zip(s0, s1, noisy, strict=True)]
        fit = align("synthetic", pairs, gyro, LatencyOptions())
        z.append((fit.tau_s - true_tau) / fit.sigma_s)
    assert abs(float(np.mean(z))) < 0.6
    assert 0.6 < float(np.std(z)) < 1.4
