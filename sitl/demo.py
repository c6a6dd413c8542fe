"""``companion demo``: the SITL and the companion as two processes, flying the 25 % ramp in real time.

``companion-sitl serve`` runs the vehicle, an emulated ArduCopter on MAVLink/UDP and the rendered
cameras on the loopback frame stream; ``companion run`` connects to it, rests its estimator, engages
GUIDED_NOGPS, follows the ramp on the images, and hands back to ALT_HOLD when stopped with SIGTERM.
The demo then writes the flight log's plot (``companion plot``: what the companion saw and did,
``demo-flight.png``), a side view of the true path with the SITL's truth against the companion's
estimates (``demo-sitl.png``) and the SITL's report (what really happened). ``--lockstep`` flies
the same scenario in one process instead, as fast as the CPU allows.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import yaml

from companion.control.terrain import lemma1_chi
from sitl.serving import start_serve
from sitl.shipped import CONFIG_DIR, scenario_path

DEMO_SCENARIO = "exp-ramp-25"
SCENARIO = scenario_path(DEMO_SCENARIO)
CONFIG = CONFIG_DIR / "sitl-ardupilot.yaml"


def _chi_d_star() -> float:
    c = yaml.safe_load(SCENARIO.read_text())["controller"]
    return lemma1_chi(math.atan(0.25), math.radians(20.0), c["k_p"], c["k_d"]) * c["d_star_m"]


def run_two_process_demo(out: Path, flight_s: float, progress: bool = True) -> dict[str, Any]:
    """Serve + run over loopback for ``flight_s``; SIGTERM; report, log and plot under ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    scenario = yaml.safe_load(SCENARIO.read_text())
    scenario["initial"]["v_ned_m_s"] = [0.0, 0.0, 0.0]  # hovering still when the companion starts
    scenario["autopilot"] = {"flavour": "ardupilot"}
    (out / "demo-scenario.yaml").write_text(yaml.safe_dump(scenario))
    report_path, log_path = out / "demo-sitl-report.json", out / "demo-flight.mcap"
    options = ("--frames-port", "0", "--companion", "127.0.0.1:9", "--report", str(report_path))
    sitl = start_serve(out / "demo-scenario.yaml", *options, frames=True)
    daemon: subprocess.Popen[str] | None = None
    try:
        cfg = yaml.safe_load(CONFIG.read_text())
        for cam in cfg["cameras"]:
            cam["source"] = f"sitl://127.0.0.1:{sitl.frames_port}"
        cfg["autopilot"]["url"] = f"udpout://127.0.0.1:{sitl.udp_port}"
        cfg["engage"] = {"trigger": "at_start", "rest_s": 5.0}
        (out / "demo-companion.yaml").write_text(yaml.safe_dump(cfg))
        daemon = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "companion.cli",
                "run",
                "--config",
                str(out / "demo-companion.yaml"),
                "--log",
                str(log_path),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        start = time.monotonic()
        while (elapsed := time.monotonic() - start) < flight_s:
            if daemon.poll() is not None:
                break
            if progress:
                print(f"\r  flying: {elapsed:5.1f} / {flight_s:.0f} s", end="", file=sys.stderr, flush=True)
            time.sleep(0.5)
        if progress:
            print(file=sys.stderr)
        if daemon.poll() is None:
            daemon.send_signal(signal.SIGTERM)
        _, daemon_err = daemon.communicate(timeout=30.0)
        time.sleep(1.0)
    finally:
        if daemon is not None and daemon.poll() is None:
            daemon.kill()
        sitl.proc.send_signal(signal.SIGINT)
        try:
            sitl.proc.communicate(timeout=30.0)
        except subprocess.TimeoutExpired:
            sitl.proc.kill()
    report: dict[str, Any] = json.loads(report_path.read_text())
    report["daemon_exit_code"] = daemon.returncode if daemon is not None else None
    report["daemon_log_tail"] = daemon_err.strip().splitlines()[-6:]
    report["lemma1_chi_d_star_m"] = _chi_d_star()
    report["plot"], report["sitl_plot"] = _plots(report, log_path, out)
    (out / "demo-report.json").write_text(
        json.dumps({k: v for k, v in report.items() if k != "trajectory"}, indent=2) + "\n"
    )
    report["log"] = str(log_path)
    return report


def _plots(report: dict[str, Any], log_path: Path, out: Path) -> tuple[str | None, str | None]:
    """The flight log's plot (``companion plot``) and the SITL's side view; None for one not drawn."""
    from companion.errors import CompanionError
    from companion.plot import plot_log

    flight_png, sitl_png = out / "demo-flight.png", out / "demo-sitl.png"
    try:
        result = plot_log(log_path, flight_png)
    except CompanionError as exc:
        report["plot_error"] = str(exc)
        return None, None
    report["plot_notes"] = list(result.notes)
    plot_demo(report, log_path, sitl_png)
    return str(flight_png), str(sitl_png)


def plot_demo(report: dict[str, Any], log_path: Path, out: Path) -> None:
    """The SITL's side view: the true path over the ramp; true clearance against the log's estimates."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from companion.record import read_log

    traj = np.array(report["trajectory"]) if report["trajectory"] else np.zeros((0, 5))
    tel_t, pseudo, speed, sp_t, thrust = [], [], [], [], []
    from companion.control.setpoint import AttitudeSetpoint
    from companion.record.schemas import TelemetryRecord

    for rec in read_log(str(log_path), topics=("/telemetry", "/setpoint")):
        if isinstance(rec.value, TelemetryRecord):
            v = rec.value.values
            tel_t.append(rec.log_time_ns * 1e-9)
            pd = v.get("pseudo_distance_m", float("nan"))
            pseudo.append(float(pd) if isinstance(pd, int | float) else float("nan"))
            speed.append(float(np.linalg.norm(np.array(v.get("v_ned_m_s", [np.nan] * 3), dtype=float))))
        elif isinstance(rec.value, AttitudeSetpoint):
            sp_t.append(rec.log_time_ns * 1e-9)
            thrust.append(float(rec.value.thrust_norm))
    t0 = min(tel_t[0] if tel_t else 0.0, sp_t[0] if sp_t else 0.0)
    fig, axes = plt.subplots(4, 1, figsize=(9, 10), gridspec_kw={"height_ratios": [2, 1.3, 1, 1]})
    ax = axes[0]
    xs = np.linspace(
        min(-1.0, traj[:, 1].min() if len(traj) else 0.0), max(10.0, traj[:, 1].max() if len(traj) else 10.0)
    )
    ax.fill_between(xs, np.where(xs < 6.0, 0.0, 0.25 * (xs - 6.0)), -1.0, color="0.8")
    if len(traj):
        ax.plot(traj[:, 1], -traj[:, 3], "b-", label="vehicle (SITL truth)")
    ax.set_xlabel("north (m)")
    ax.set_ylabel("height (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("make demo: SITL + companion daemon over loopback, 25 % ramp, real time")
    ax.legend(loc="upper left")
    ax = axes[1]
    if len(traj):
        ax.plot(traj[:, 0] - traj[0, 0], traj[:, 4], label="true clearance (SITL)")
    ax.plot(np.array(tel_t) - t0, pseudo, ".", ms=2, label="companion's pseudo-distance")
    ax.axhline(1.5, color="k", ls="--", lw=0.8, label="d*")
    ax.axhline(report["lemma1_chi_d_star_m"], color="r", ls=":", lw=0.8, label="χ d* (Lemma 1)")
    ax.set_ylim(0.0, 3.0)
    ax.set_ylabel("m")
    ax.legend(fontsize=7, loc="upper right")
    axes[2].plot(np.array(tel_t) - t0, speed, label="EKF speed")
    axes[2].axhline(0.3, color="k", ls="--", lw=0.8, label="v*")
    axes[2].set_ylabel("m/s")
    axes[2].legend(fontsize=7)
    axes[3].plot(np.array(sp_t) - t0, thrust)
    axes[3].set_ylabel("thrust setpoint")
    axes[3].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def run_demo(out_dir: Path) -> dict[str, Any]:
    """The lockstep variant: fly the demo scenario in one process; report and plot."""
    from sitl.lockstep import fly
    from sitl.plot import plot_flight
    from sitl.scenario import load_scenario

    out_dir.mkdir(parents=True, exist_ok=True)
    scenario = load_scenario(SCENARIO)
    result = fly(scenario)
    report = dict(result.report)
    report["lemma1_chi_d_star_m"] = _chi_d_star()
    (out_dir / "demo-report.json").write_text(json.dumps(report, indent=2) + "\n")
    plot_flight(result, scenario, out_dir / "demo-flight.png")
    return report
