"""Wall time of ``companion replay`` on a 60 s flight log (``replay_60s_s``), against the issue's 10 s.

Run ``python -m benchmarks.bench_replay`` (or through ``python -m benchmarks``). Not a test: it
prints figures only. Replay needs a log in which the core really ran, so the log is recorded
first by the daemon's own shell code (its queues, core start, steps and recorder:
``Daemon.on_sample`` / ``on_frame`` / ``start_pipeline_when_healthy`` / ``pipeline_step``) flown
in lockstep on the SITL instead of over MAVLink: the ramp of ``exp-ramp-25`` with two rendered
160×120 cameras at 25 Hz, IMU at 200 Hz and baro through the sensor models, the config of
``configs/sitl-ardupilot.yaml`` (as the end-to-end test flies it): a 5 s rest, then terrain
following, 60 s in all. The figure is the whole replay of those 60 s: reading the log, every
step through the core, comparing with the recorded outputs (it checks they are bit-identical).
``replay_60s_cpu_s`` is its CPU time, which a machine shared with other work does not inflate.
"""

from __future__ import annotations

import copy
import math
import tempfile
import time
from pathlib import Path

import yaml

from companion.config import config_from_dict
from companion.control.setpoint import ThrustModel
from companion.daemon import Daemon
from companion.io.mavlink_link import AttitudeSample
from companion.record import Recorder
from companion.replay import replay
from sitl.lockstep import ControllerOutput, Observation, fly
from sitl.scenario import Scenario, scenario_from_dict
from sitl.world import World

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "configs" / "scenarios" / "exp-ramp-25.yaml"
CONFIG = ROOT / "configs" / "sitl-ardupilot.yaml"
REST_S = 5.0


class RecordingDaemon:
    """The daemon's shell as a lockstep controller: its sample queues, core, steps and recording.

    The autopilot's attitude samples are the truth's (what the SITL's ATTITUDE_QUATERNION sends).
    """

    def __init__(self, config_text: str, recorder: Recorder, thrust_model: ThrustModel) -> None:
        data = yaml.safe_load(config_text)
        data["engage"] = {"trigger": "at_start", "rest_s": REST_S}
        self.config_text = yaml.safe_dump(data)
        cfg = config_from_dict(data, str(CONFIG))
        self.t_s = 0.0
        self.daemon = Daemon(cfg, self.config_text, clock=lambda: self.t_s)
        self.daemon.recorder = recorder
        self.daemon.supervisor.thrust_model = cfg.thrust_model(thrust_model.autopilot_tilt_compensation)
        recorder.write_config(self.config_text, 0)

    def update(self, obs: Observation) -> ControllerOutput:
        """One period of the daemon: what arrived queued and recorded, then a step of the core."""
        d = self.daemon
        self.t_s = obs.t_s
        for sample in (*obs.imu, *obs.baro):
            d.on_sample(sample)
        d.on_sample(AttitudeSample(obs.t_s, obs.truth.q_body_to_ned, obs.truth.omega_frd_rad_s))
        for frame in obs.frames:
            d.on_frame(frame)
        d.start_pipeline_when_healthy()
        d.pipeline_step()
        sp = d.state.setpoint if d.state.setpoint is not None else d.supervisor.hold
        if sp is None:
            sp = d.supervisor.level_setpoint(0.0)
        return ControllerOutput(sp, d.state.pseudo_distance_m)


def record_flight(path: Path, seconds: float = 60.0) -> dict[str, object]:
    """Fly the ramp for ``seconds`` (``REST_S`` of rest first) in lockstep with the daemon's shell."""
    d = copy.deepcopy(yaml.safe_load(SCENARIO.read_text()))
    d["name"] = "replay-bench-ramp"
    d["duration_s"] = seconds
    d["initial"]["v_ned_m_s"] = [0.0, 0.0, 0.0]  # hovering still while the estimator rests
    d["autopilot"] = {"flavour": "ardupilot"}
    scenario = scenario_from_dict(d)
    with Recorder(path) as recorder:

        def make(_scenario: Scenario, _world: World, thrust_model: ThrustModel) -> RecordingDaemon:
            return RecordingDaemon(CONFIG.read_text(), recorder, thrust_model)

        result = fly(scenario, make, render=True, sensors=True)
    return result.report


def run(seconds: float = 60.0) -> dict[str, float]:
    """``replay_60s_s``: the wall time of replaying a ``seconds`` flight (and the recording's figures)."""
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "flight.mcap"
        t0 = time.perf_counter()
        report = record_flight(log, seconds)
        record_s = time.perf_counter() - t0
        cpu0 = time.process_time()
        summary = replay(log)
        cpu_s = time.process_time() - cpu0
    if not summary.identical:
        raise RuntimeError(f"replay of the benchmark flight is not bit-identical:\n{summary.format()}")
    return {
        "replay_60s_s": summary.wall_s,
        "replay_60s_cpu_s": cpu_s,
        "replay_60s_steps": float(summary.steps),
        "replay_60s_ms_per_step": 1e3 * summary.wall_s / max(summary.steps, 1),
        "replay_record_flight_s": record_s,
        "replay_flight_collided": float(bool(report["collided"])),
    }


def main() -> None:
    """Print the figures."""
    import cv2

    cv2.setNumThreads(1)
    figures = run()
    for key, value in figures.items():
        print(f"{key:32s} {value:10.3f}")
    verdict = "meets" if figures["replay_60s_s"] < 10.0 else "MISSES"
    print(f"replay of a 60 s flight: {figures['replay_60s_s']:.2f} s ({verdict} the 10 s target)")
    if not math.isfinite(figures["replay_60s_s"]):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
