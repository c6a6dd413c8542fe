"""Wall time of ``companion plot`` on a 60 s flight log (``plot_60s_s``), against the issue's 10 s.

Run ``python -m benchmarks.bench_plot`` (or through ``python -m benchmarks``). Not a test: it
prints figures only. The log is written here with the ``Recorder``, shaped like the daemon's:
two 160×120 cameras at 25 Hz (textured frames with sensor noise: the bulk of the file), IMU at 200 Hz, baro at
20 Hz, telemetry at 25 Hz (one down aperture), setpoints at 50 Hz while engaged, and the
daemon's events (engaged, a guard reaction, released). The figure is the whole plot: reading
the log (frames skipped), deriving β and the forward flow, drawing and writing the PNG.
"""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path

import numpy as np

from companion.control.setpoint import AttitudeSetpoint
from companion.geometry import euler_to_quat
from companion.measurements import BaroSample, Frame, ImuSample
from companion.record import Recorder, Severity

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "configs" / "sitl-ardupilot.yaml"
_REPEATS = 3


def write_flight_log(path: Path, seconds: float = 60.0, *, frames: bool = True, seed: int = 0) -> None:
    """A daemon-shaped log of ``seconds``: the config, sensors, telemetry, setpoints and events."""
    rng = np.random.default_rng(seed)
    texture = rng.integers(0, 256, (240, 320), dtype=np.uint8)
    t0_ns = 1_000_000_000_000
    engage_s, guard_s, cleared_s = 5.0, 0.6 * seconds, 0.6 * seconds + 0.8
    d_star, v_star = 1.5, 0.3
    with Recorder(path) as rec:
        rec.write_config(CONFIG.read_text(), t0_ns)
        rec.write_event("connected", "ardupilot on udpout://127.0.0.1:14550", t0_ns + 1000)
        n = round(seconds * 200)
        for k in range(n):
            t_s = k / 200.0
            t_ns = t0_ns + round(t_s * 1e9)
            rec.write_imu(ImuSample(t_s, rng.normal(0, 0.01, 3), np.array([0.0, 0.0, -9.81])), t_ns)
            if k % 10 == 0:
                rec.write_baro(BaroSample(t_s, 101_325.0 - 12.0 * min(t_s, 10.0), 20.0), t_ns)
            if k % 8 == 0 and frames:
                x = int(4 * t_s) % 80
                for camera in (0, 1):
                    crop = texture[x : x + 120, camera * 80 : camera * 80 + 160]
                    image = (crop + rng.integers(0, 8, crop.shape, dtype=np.uint8)).astype(np.uint8)
                    rec.write_frame(Frame(camera, t_s - 0.01, image, k // 8), t_ns)
            if k % 8 == 4:
                rec.write_telemetry(_telemetry(t_s, engage_s, guard_s, cleared_s, d_star, v_star), t_ns)
            if k % 4 == 0 and t_s >= engage_s:
                pitch = -0.05 * math.exp(-(t_s - engage_s)) - 0.01
                q = euler_to_quat(0.0, pitch, 0.0)
                rec.write_setpoint(AttitudeSetpoint(q, 0.365 + 0.02 * math.sin(t_s), False, False), t_ns)
            if k == round(2.0 * 200):
                rec.write_event("ready", "trigger at_start: engaging", t_ns)
            if k == round(engage_s * 200):
                rec.write_event("engaged", "at start; heading 0.0°", t_ns)
            if k == round(guard_s * 200):
                rec.write_event(
                    "guard", "hold on no_flow: no fresh setpoint from the core", t_ns, Severity.WARNING
                )
            if k == round(cleared_s * 200):
                rec.write_event("guard_cleared", "after 0.80 s", t_ns)
        t_end = t0_ns + round(seconds * 1e9)
        rec.write_event("released", "control handed back (altitude_hold)", t_end)


def _telemetry(
    t_s: float, engage_s: float, guard_s: float, cleared_s: float, d_star: float, v_star: float
) -> dict:
    """One step's telemetry, as ``Daemon.pipeline_step`` records it."""
    flying = t_s >= engage_s
    tau = max(0.0, t_s - engage_s)
    v = np.array([v_star * (1.0 - math.exp(-tau / 2.0)) if flying else 0.0, 0.0, 0.0])
    d = d_star + 0.3 * math.exp(-tau / 5.0) * math.cos(tau)
    v[2] = -0.3 * math.exp(-tau / 5.0) * math.sin(tau) if flying else 0.0
    no_flow = guard_s <= t_s < cleared_s
    guard = "initialising" if t_s < 2.0 else ("no_flow" if no_flow else "ok")
    aperture = {
        "status": "no_texture" if no_flow else "ok",
        "t_s": 1000.0 + t_s - 0.08,
        "w_ned_1_s": [v[0] / d, v[1] / d, v[2] / d],
        "points": 60,
        "inliers": 40 if no_flow else 55,
    }
    return {
        "guard": guard,
        "reason": "no fresh flow in any aperture" if no_flow else "",
        "pseudo_distance_m": math.nan if t_s < 2.0 else d,
        "v_ned_m_s": list(v),
        "down_m": -d,
        "apertures": [aperture],
    }


def run(seconds: float = 60.0) -> dict[str, float]:
    """``plot_60s_s``: the median wall time of ``plot_log`` on a ``seconds`` flight log."""
    from companion.plot import plot_log

    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "flight.mcap"
        write_flight_log(log, seconds)
        times = []
        for _ in range(_REPEATS):
            t0 = time.perf_counter()
            plot_log(log, Path(tmp) / "flight.png")
            times.append(time.perf_counter() - t0)
        size_mb = log.stat().st_size / 1e6
    return {"plot_60s_s": float(np.median(times)), "plot_60s_log_mb": size_mb}


def main() -> None:
    """Print the plot time of a 60 s flight."""
    result = run()
    print(
        f"plot of a 60 s flight ({result['plot_60s_log_mb']:.1f} MB log): "
        f"{result['plot_60s_s']:.2f} s (issue: < 10 s)"
    )


if __name__ == "__main__":
    main()
