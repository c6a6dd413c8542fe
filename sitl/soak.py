"""The soak: an hour's lockstep flight with faults sprinkled in; no growth in memory or timing, log complete.

The product's pipeline behind the daemon's supervisor flies through the emulated autopilot in lockstep
(``sitl.companion_shell.fly_guarded``, rendered cameras at 160×120, as a fault-matrix row flies) over a
flat floor made long enough for the flight. Every ``FAULT_EVERY_S`` (drawn, seeded; the first at
half the shortest interval) one fault of ``SOAK_FAULTS`` starts — the faults the matrix declares
recovered from (continued or degraded), each kind once per round in a seeded order — and none
starts within ``RESUME_WITHIN_S`` of the previous one's end. Each controller update is recorded
as the daemon records it (``companion.record.Recorder``: ``/telemetry`` with the update's number
and the guard's decision, ``/setpoint`` when one was sent, ``/events`` for the guard's events and
each fault's start and end; no frames), at log time = flight time + the pre-roll (log times are
unsigned).

Figures and targets (the report's ``targets``):
- memory: VmRSS every simulated minute; its growth from 5 min to the end;
- timing: wall and CPU time (all the process's threads) per simulated second in each 5-minute
  window, and their drift (last full window over the first). The target is judged on the lesser
  of the two drifts: a cost growing with flight time grows both, while the load of other
  processes on a shared machine inflates the wall time alone and the threads' scheduling (OpenCV
  works on several) the CPU time alone;
- the lockstep clock: the controller's update instants against ``k · period``, and the median
  camera and IMU sample periods the controller saw in each window against the first window's;
- per fault: the guard's outcome (``sitl.fault_matrix.classify`` over the fault's window), when it
  flew the core's setpoint again after the fault's end; recovered = not handed back and flying
  again within ``RESUME_WITHIN_S``; no hand-back in the whole flight; no collision;
- the log: reread with ``companion.record.read_log``, it holds every update written, in order,
  numbered without a gap, every setpoint and event written, its summary and footer (read
  through its index), and ``companion log info`` (``companion.logtools.describe``) finds it
  complete with no gap on ``/telemetry``.

Memory and timing need the hour: on a flight shorter than two windows they are reported and not
judged (``None``).
"""

from __future__ import annotations

import math
import os
import statistics
import time
from array import array
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion.daemon import telemetry_values
from companion.errors import CompanionError
from companion.logtools import describe
from companion.record import Recorder, Severity, read_log
from companion.record import schemas as rs
from companion.record.schemas import TelemetryRecord
from sitl.companion_shell import GuardedUpdate, fly_guarded
from sitl.fault_matrix import EXPECTED_ALL, FAULTS, Outcome, classify
from sitl.faults import FaultSpec
from sitl.lockstep import FlightLog
from sitl.perception import PRE_ROLL_S
from sitl.scenario import AutopilotFlavour, Scenario

# the faults of the matrix that the guard recovers from (declared continued or degraded there)
SOAK_FAULTS = (
    "camera dropout 0.2 s",
    "camera dropout 2 s",
    "black frames 1 s",
    "textureless frames 1 s",
    "IMU dropout 0.5 s",
    "IMU spikes 2 s",
    "packet loss 10 %",
    "packet duplication 20 %",
    "packet reordering 20 %",
    "latency spike +0.5 s",
    "wind gust 3 m/s",
)
FAULT_EVERY_S = (60.0, 120.0)
RESUME_WITHIN_S = 5.0  # after a fault's end the guard flies the core's setpoint again this soon
WINDOW_S = 300.0
RSS_EVERY_S = 60.0
RSS_FROM_S = 300.0
RSS_GROWTH_MAX = 0.10
TIME_DRIFT_MAX = 1.2
CLOCK_ERROR_MAX_S = 1e-6  # lockstep instants are exact: only float rounding
PERIOD_DRIFT_MAX = 0.01  # a window's median sample period against the first window's
FLOOR_MARGIN_M = 50.0


@dataclass(frozen=True)
class ScheduledFault:
    """One fault of the soak: its name in ``sitl.fault_matrix.FAULTS`` and its spec, moved to its start."""

    name: str
    spec: FaultSpec  # every soak fault has a duration: its end_s is finite


def _spec(name: str) -> FaultSpec:
    """The matrix's fault ``name`` (a soak fault: one with a spec and a duration)."""
    spec = FAULTS[name]
    if spec is None or spec.duration_s is None:
        raise ValueError(f"{name!r} is not a fault with a duration")
    return spec


def schedule(
    duration_s: float,
    seed: int,
    every_s: tuple[float, float] = FAULT_EVERY_S,
    names: Sequence[str] = SOAK_FAULTS,
) -> list[ScheduledFault]:
    """The faults of a ``duration_s`` flight: seeded, each kind once per round, none ending too late."""
    longest = max(_spec(n).end_s - _spec(n).start_s for n in names)
    if not every_s[0] >= longest + RESUME_WITHIN_S or every_s[1] < every_s[0]:
        raise ValueError(
            f"faults every {every_s[0]}–{every_s[1]} s overlap: the longest lasts {longest} s "
            f"and is recovered from within {RESUME_WITHIN_S} s"
        )
    rng = np.random.default_rng([seed, 0x50A4])
    out: list[ScheduledFault] = []
    bag: list[str] = []
    t = every_s[0] / 2.0  # the first one half an interval in: past the engagement's transient
    while True:
        if not bag:
            bag = [names[i] for i in rng.permutation(len(names))]
        name = bag.pop()
        spec = _spec(name).model_copy(update={"start_s": round(t, 3)})
        if spec.end_s + RESUME_WITHIN_S > duration_s:
            return out
        out.append(ScheduledFault(name, spec))
        t += float(rng.uniform(*every_s))


def soak_scenario(
    base: Scenario,
    duration_s: float,
    faults: Sequence[ScheduledFault],
    flavour: AutopilotFlavour | None = None,
) -> Scenario:
    """``base`` (a flat floor) lengthened to ``duration_s`` at its v*, with the faults (its own replaced)."""
    data = base.model_dump(mode="json")
    shapes = data["world"].get("shapes", [])
    if len(shapes) != 1 or shapes[0].get("kind") != "flat_ground" or data["world"].get("facets"):
        raise CompanionError(f"the soak flies a flat floor; scenario {base.name!r} is not one flat_ground")
    reach = 1.2 * base.controller.v_star_m_s * duration_s + FLOOR_MARGIN_M
    shapes[0]["half_size_m"] = max(float(shapes[0].get("half_size_m", 100.0)), reach)
    data["duration_s"] = duration_s
    data["faults"] = [f.spec.model_dump(mode="json") for f in faults]
    if flavour is not None:
        data["autopilot"]["flavour"] = flavour.value
    return Scenario.model_validate(data)


def rss_kb() -> int:
    """This process's resident set (VmRSS), kB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


@dataclass
class _Window:
    """What one window of the flight accumulates (bounded: its sample intervals only)."""

    start_s: float
    wall0_s: float
    cpu0_s: float
    ctrl_min_s: float = math.inf
    ctrl_max_s: float = -math.inf
    ctrl_sum_s: float = 0.0
    ctrl_n: int = 0
    camera_dt_s: dict[int, array[float]] = field(default_factory=dict)
    imu_dt_s: array[float] = field(default_factory=lambda: array("d"))

    def close(self, end_s: float, wall_s: float, cpu_s: float, full: bool) -> dict[str, Any]:
        span = end_s - self.start_s
        return {
            "start_s": self.start_s,
            "end_s": end_s,
            "full": full,
            "wall_per_sim_s": (wall_s - self.wall0_s) / span if span > 0 else math.nan,
            "cpu_per_sim_s": (cpu_s - self.cpu0_s) / span if span > 0 else math.nan,
            "controller_period_s": {
                "mean": self.ctrl_sum_s / self.ctrl_n if self.ctrl_n else math.nan,
                "min": self.ctrl_min_s,
                "max": self.ctrl_max_s,
            },
            "camera_period_s": {
                str(c): statistics.median(dts) for c, dts in sorted(self.camera_dt_s.items()) if dts
            },
            "imu_period_s": statistics.median(self.imu_dt_s) if self.imu_dt_s else math.nan,
        }


@dataclass
class _FaultWatch:
    """One fault's window of updates, from its start to ``RESUME_WITHIN_S`` after its end."""

    fault: ScheduledFault
    timeline: list[tuple[float, str, str | None, str]] = field(default_factory=list)
    resumed_at_s: float | None = None
    handed_back: dict[str, Any] | None = None
    logged_start: bool = False
    logged_end: bool = False
    done: dict[str, Any] | None = None  # the result, once the window has passed (its timeline dropped)

    def close(self, period_s: float) -> dict[str, Any]:
        """The fault's result; the window's updates are not kept after it."""
        if self.done is None:
            self.done = self._result(period_s)
            self.timeline = []
        return self.done

    def _result(self, period_s: float) -> dict[str, Any]:
        f = self.fault
        outcome, guard_s = classify(self.timeline, self.handed_back is not None, f.spec.start_s, period_s)
        resumed = self.resumed_at_s
        recovered = (
            outcome is not Outcome.HANDED_BACK
            and resumed is not None
            and resumed - f.spec.end_s <= RESUME_WITHIN_S + 1e-9
        )
        return {
            "fault": f.name,
            "start_s": f.spec.start_s,
            "end_s": f.spec.end_s,
            "spec": f.spec.model_dump(mode="json"),
            "outcome": outcome.value,
            "matrix_expects": EXPECTED_ALL[f.name].value,
            "guard_s": round(guard_s, 3),
            "resumed_after_end_s": None if resumed is None else round(resumed - f.spec.end_s, 3),
            "handed_back": self.handed_back,
            "recovered": recovered,
        }


class SoakMonitor:
    """The soak's observer of each guarded update: records it, samples RSS, times the windows."""

    def __init__(
        self,
        recorder: Recorder,
        faults: Sequence[ScheduledFault],
        period_s: float,
        duration_s: float,
        pre_roll_s: float,
        progress: Callable[[str], None] | None = None,
    ) -> None:
        self.recorder = recorder
        self.period_s = period_s
        self.duration_s = duration_s
        self.pre_roll_s = pre_roll_s
        self.progress = progress
        self.watches = [_FaultWatch(f) for f in sorted(faults, key=lambda f: f.spec.start_s)]
        self._watch_i = 0
        self.updates = 0
        self.setpoints = 0
        self.events = 0
        self.flight_updates = 0
        self.clock_error_s = 0.0
        self.rss_kb: list[tuple[float, int]] = []
        self._next_rss_s = 0.0
        self.windows: list[dict[str, Any]] = []
        self._window: _Window | None = None
        self._last_t: float | None = None
        self._last_frame_s: dict[int, float] = {}
        self._last_imu_s: float | None = None
        self._engaged_before = False
        self.hand_back: dict[str, Any] | None = None
        self.engaged_at_s: float | None = None

    def t_ns(self, t_s: float) -> int:
        """Log time of flight time ``t_s``."""
        return round((t_s + self.pre_roll_s) * 1e9)

    def __call__(self, u: GuardedUpdate) -> None:
        t = u.obs.t_s
        self._record(u)
        if u.obs.at_rest or t < -1e-9:
            return
        if u.engaged and not self._engaged_before:
            self.engaged_at_s = t
        if self._engaged_before and not u.engaged and self.hand_back is None:
            why = next((e.get("detail", "") for e in u.events if e.get("event") == "disengaged"), "")
            self.hand_back = {"t_s": t, "why": why}
        self._engaged_before = u.engaged
        self._clock(u)
        self._faults(u)
        if t + 1e-9 >= self._next_rss_s or t + self.period_s > self.duration_s - 1e-9:
            self.rss_kb.append((round(t, 3), rss_kb()))
            self._next_rss_s += RSS_EVERY_S
            if self.progress is not None and len(self.rss_kb) > 1:
                started = sum(w.fault.spec.start_s <= t for w in self.watches)
                self.progress(
                    f"{t:7.1f} / {self.duration_s:.0f} s simulated, RSS {self.rss_kb[-1][1] / 1024:.0f} MB, "
                    f"{self.setpoints} setpoints, {started} faults"
                )

    def _record(self, u: GuardedUpdate) -> None:
        t, out, rec = u.obs.t_s, u.output, self.recorder
        t_ns = self.t_ns(t)
        values: dict[str, Any] = {
            "update": self.updates,
            "t_s": t,
            "at_rest": u.obs.at_rest,
            "engaged": u.engaged,
            "action": None if u.action is None else u.action.value,
            "cause": None if u.cause is None else u.cause.value,
            "sent": out.send,
            "release": out.release,
            "thrust_norm": out.setpoint.thrust_norm if out.send else None,
        }
        if u.telemetry is not None:
            values.update(telemetry_values(u.telemetry))
        rec.write_telemetry(values, t_ns)
        self.updates += 1
        if out.send:
            rec.write_setpoint(out.setpoint, t_ns)
            self.setpoints += 1
        for e in u.events:
            rec.write_event(str(e.get("event", "")), str(e.get("detail", "")), t_ns)
            self.events += 1

    def _clock(self, u: GuardedUpdate) -> None:
        t = u.obs.t_s
        self.clock_error_s = max(self.clock_error_s, abs(t - self.flight_updates * self.period_s))
        self.flight_updates += 1
        wall, cpu = time.perf_counter(), time.process_time()
        w = self._window
        if w is None or t + 1e-9 >= w.start_s + WINDOW_S:
            if w is not None:
                self.windows.append(w.close(w.start_s + WINDOW_S, wall, cpu, True))
            w = self._window = _Window(len(self.windows) * WINDOW_S, wall, cpu)
        if self._last_t is not None:
            dt = t - self._last_t
            w.ctrl_min_s, w.ctrl_max_s = min(w.ctrl_min_s, dt), max(w.ctrl_max_s, dt)
            w.ctrl_sum_s += dt
            w.ctrl_n += 1
        self._last_t = t
        for frame in u.obs.frames:
            last = self._last_frame_s.get(frame.camera_id)
            if last is not None:
                w.camera_dt_s.setdefault(frame.camera_id, array("d")).append(frame.t_stamp_s - last)
            self._last_frame_s[frame.camera_id] = frame.t_stamp_s
        for s in u.obs.imu:
            if self._last_imu_s is not None:
                w.imu_dt_s.append(s.t_s - self._last_imu_s)
            self._last_imu_s = s.t_s

    def _faults(self, u: GuardedUpdate) -> None:
        t = u.obs.t_s
        while self._watch_i < len(self.watches):
            w = self.watches[self._watch_i]
            if t + 1e-9 < w.fault.spec.start_s:
                return
            if not w.logged_start:
                self._fault_event(w.fault, "fault_start", w.fault.spec.start_s)
                w.logged_start = True
            if not w.logged_end and t + 1e-9 >= w.fault.spec.end_s:
                self._fault_event(w.fault, "fault_end", w.fault.spec.end_s)
                w.logged_end = True
            if t > w.fault.spec.end_s + RESUME_WITHIN_S + 1e-9:
                w.close(self.period_s)
                self._watch_i += 1
                continue
            action = "stopped" if u.action is None else u.action.value
            core = u.telemetry.guard.value if u.telemetry is not None else ""
            w.timeline.append((t, action, None if u.cause is None else u.cause.value, core))
            if w.resumed_at_s is None and t + 1e-9 >= w.fault.spec.end_s and action == "fly":
                w.resumed_at_s = t
            if self.hand_back is not None and w.handed_back is None:
                w.handed_back = self.hand_back
            return

    def _fault_event(self, f: ScheduledFault, kind: str, t_s: float) -> None:
        message = f"{f.name} ({f.spec.kind}), flight time {f.spec.start_s:.3f} s → {f.spec.end_s:.3f} s"
        self.recorder.write_event(kind, message, self.t_ns(t_s), Severity.WARNING)
        self.events += 1

    def finish(self) -> None:
        """Close the last window (partial) at the last update."""
        w = self._window
        if w is not None and self._last_t is not None:
            end = self._last_t + self.period_s
            full = end >= w.start_s + WINDOW_S - 1e-6
            self.windows.append(w.close(end, time.perf_counter(), time.process_time(), full))
            self._window = None


def check_log(path: str | os.PathLike[str], updates: int, setpoints: int, events: int) -> dict[str, Any]:
    """The log reread: every update in order without a gap, every setpoint and event, summary and footer."""
    seq_ok = True
    times_ok = True
    n_updates = n_setpoints = n_events = 0
    last_ns = -1
    topics = {rs.TELEMETRY.topic, rs.SETPOINT.topic, rs.EVENTS.topic}
    with read_log(path, topics=topics) as it:
        for record in it:
            if record.topic == rs.TELEMETRY.topic:
                value = record.value
                number = value.values.get("update") if isinstance(value, TelemetryRecord) else None
                seq_ok = seq_ok and number == n_updates
                times_ok = times_ok and record.log_time_ns > last_ns
                last_ns = record.log_time_ns
                n_updates += 1
            elif record.topic == rs.SETPOINT.topic:
                n_setpoints += 1
            else:
                n_events += 1
        status = it.status
    info = describe(path)
    telemetry = next((c for c in info.info.channels if c.topic == rs.TELEMETRY.topic), None)
    gaps = telemetry.gap_count if telemetry is not None else None
    complete = (
        status.complete
        and info.complete
        and seq_ok
        and times_ok
        and n_updates == updates
        and n_setpoints == setpoints
        and n_events == events
        and gaps == 0
    )
    return {
        "path": os.fspath(path),
        "bytes": status.file_size,
        "summary_and_footer": status.complete,
        "read_mode": status.mode.value,
        "updates_written": updates,
        "updates_read": n_updates,
        "numbered_in_order": seq_ok and times_ok,
        "setpoints_written": setpoints,
        "setpoints_read": n_setpoints,
        "events_written": events,
        "events_read": n_events,
        "telemetry_gaps": gaps,
        "log_info_complete": info.complete,
        "complete": complete,
    }


def _drift(windows: Sequence[dict[str, Any]], key: str) -> float | None:
    full = [w for w in windows if w["full"]]
    if len(full) < 2:
        return None
    return float(full[-1][key] / full[0][key])


def _period_drift(windows: Sequence[dict[str, Any]]) -> float:
    """The largest relative change of a window's median camera or IMU period from the first window's."""
    if not windows:
        return math.nan
    first = windows[0]
    worst = 0.0
    for w in windows[1:]:
        pairs = [(w["imu_period_s"], first["imu_period_s"])]
        pairs += [(v, first["camera_period_s"].get(c, math.nan)) for c, v in w["camera_period_s"].items()]
        for a, b in pairs:
            worst = max(worst, abs(a / b - 1.0))
    return worst


def _min_clearance_at_s(log: FlightLog) -> float | None:
    """When the clearance sampled at the controller's updates was smallest."""
    if not len(log):
        return None
    return round(float(log.columns("t_s")[int(np.argmin(log.columns("clearance_m")))]), 2)


def run_soak(
    base: Scenario,
    duration_s: float,
    log_path: str | os.PathLike[str],
    seed: int | None = None,
    every_s: tuple[float, float] = FAULT_EVERY_S,
    flavour: AutopilotFlavour | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Fly the soak and write its log; the report (figures, per-fault outcomes, the log's check, targets)."""
    seed = base.seed if seed is None else seed
    faults = schedule(duration_s, seed, every_s)
    if not faults:
        raise ValueError(f"no fault and its recovery fit in {duration_s:g} s (faults every {every_s[0]:g} s)")
    scenario = soak_scenario(base, duration_s, faults, flavour)
    period = 1.0 / scenario.controller.rate_hz
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    wall0 = time.perf_counter()
    with Recorder(log_path) as recorder:
        monitor = SoakMonitor(recorder, faults, period, duration_s, PRE_ROLL_S, progress)
        recorder.write_event(
            "soak_start",
            f"{scenario.name}, {duration_s:.0f} s, seed {seed}, {scenario.autopilot.flavour.value}, "
            f"{len(faults)} faults",
            0,
        )
        monitor.events += 1
        result = fly_guarded(scenario, on_update=monitor)
        monitor.finish()
    wall = time.perf_counter() - wall0
    r = result.report
    log = check_log(log_path, monitor.updates, monitor.setpoints, monitor.events)
    status = recorder.status()
    log["recorder"] = {"state": status.state.value, "messages": status.messages, "dropped": status.dropped}
    per_fault = [w.close(period) for w in monitor.watches]
    rss = monitor.rss_kb
    at_5 = next((kb for t, kb in rss if t >= RSS_FROM_S - 1e-6), None)
    end_kb = rss[-1][1] if rss else None
    growth: float | None = None
    if at_5 and end_kb is not None and duration_s >= 2 * RSS_FROM_S:
        growth = (end_kb - at_5) / at_5
    windows = monitor.windows
    wall_drift, cpu_drift = _drift(windows, "wall_per_sim_s"), _drift(windows, "cpu_per_sim_s")
    period_drift = _period_drift(windows)
    ctrl_ok = all(
        abs(w["controller_period_s"]["min"] - period) <= CLOCK_ERROR_MAX_S
        and abs(w["controller_period_s"]["max"] - period) <= CLOCK_ERROR_MAX_S
        for w in windows
        if w["controller_period_s"]["min"] <= w["controller_period_s"]["max"]
    )
    ended = r.get("companion", {}).get("ended")
    targets: dict[str, bool | None] = {
        "memory": None if growth is None else growth <= RSS_GROWTH_MAX,
        "timing": None
        if wall_drift is None or cpu_drift is None
        else min(wall_drift, cpu_drift) <= TIME_DRIFT_MAX,
        "clock": monitor.clock_error_s <= CLOCK_ERROR_MAX_S and ctrl_ok and period_drift <= PERIOD_DRIFT_MAX,
        "faults_recovered": bool(per_fault)
        and all(f["recovered"] for f in per_fault)
        and ended is None
        and monitor.engaged_at_s is not None,
        "no_collision": not r["collided"],
        "log_complete": bool(log["complete"]),
    }
    return {
        "scenario": r["scenario"],
        "flavour": r["flavour"],
        "duration_s": r["duration_s"],
        "seed": seed,
        "fault_every_s": list(every_s),
        "wall_s": round(wall, 1),
        "realtime_factor": r["realtime_factor"],
        "collided": r["collided"],
        "min_clearance_m": r["min_clearance_m"],
        "min_clearance_at_s": _min_clearance_at_s(result.log),
        "d_star_m": r["d_star_m"],
        "final_d_m": r["final_d_m"],
        "rms_d_err_m": r["rms_d_err_m"],
        "setpoints": r["setpoints"],
        "engaged_at_s": monitor.engaged_at_s,
        "handed_back": ended,
        "faults": per_fault,
        "memory": {
            "rss_kb": [list(s) for s in rss],
            "rss_at_5min_kb": at_5,
            "rss_end_kb": end_kb,
            "growth": growth,
            "growth_max": RSS_GROWTH_MAX,
            "flight_log_bytes": result.log.nbytes,
        },
        "timing": {
            "window_s": WINDOW_S,
            "windows": windows,
            "wall_drift": wall_drift,
            "cpu_drift": cpu_drift,
            "drift_max": TIME_DRIFT_MAX,
            "judged_on": "the lesser of wall_drift and cpu_drift",
        },
        "clock": {
            "controller_period_s": period,
            "updates": monitor.flight_updates,
            "max_error_s": monitor.clock_error_s,
            "sample_period_drift": period_drift,
        },
        "log": log,
        "events": r["events"],
        "targets": targets,
        "ok": all(v is not False for v in targets.values()),
    }


def summary_lines(report: dict[str, Any]) -> list[str]:
    """The soak's figures in a few lines."""
    m, tm, c, lg, tg = report["memory"], report["timing"], report["clock"], report["log"], report["targets"]
    faults = report["faults"]

    def judged(key: str) -> str:
        v = tg[key]
        return "not judged (needs the hour)" if v is None else ("ok" if v else "MISSED")

    def mb(kb: int | None) -> str:
        return "–" if kb is None else f"{kb / 1024:.0f} MB"

    growth = "–" if m["growth"] is None else f"{100 * m['growth']:+.1f} %"
    wd = "–" if tm["wall_drift"] is None else f"{tm['wall_drift']:.2f}×"
    cd = "–" if tm["cpu_drift"] is None else f"{tm['cpu_drift']:.2f}×"
    first = next((w for w in tm["windows"] if w["full"]), tm["windows"][0] if tm["windows"] else None)
    last = next((w for w in reversed(tm["windows"]) if w["full"]), first)
    per = (
        f", {1e3 * first['wall_per_sim_s']:.0f} → {1e3 * last['wall_per_sim_s']:.0f} ms wall per simulated s"
        if first and last
        else ""
    )
    recovered = sum(f["recovered"] for f in faults)
    return [
        f"{report['scenario']} ({report['flavour']}): {report['duration_s']:.0f} s simulated in "
        f"{report['wall_s']:.0f} s, {'COLLIDED' if report['collided'] else 'no collision'}, "
        f"min clearance {report['min_clearance_m']:.2f} m (at {report['min_clearance_at_s']} s)",
        f"memory: RSS {mb(m['rss_at_5min_kb'])} at 5 min → {mb(m['rss_end_kb'])} at the end "
        f"({growth}): {judged('memory')}",
        f"timing: drift {cd} CPU, {wd} wall{per}: {judged('timing')}",
        f"clock: {c['updates']} updates, max error {c['max_error_s']:.1e} s, sample periods drift "
        f"{100 * c['sample_period_drift']:.2f} %: {judged('clock')}",
        f"faults: {recovered}/{len(faults)} recovered"
        + ("" if report["handed_back"] is None else f", HANDED BACK at {report['handed_back']['t_s']:.1f} s")
        + f": {judged('faults_recovered')}",
        f"log: {lg['updates_read']}/{lg['updates_written']} updates, {lg['setpoints_read']} setpoints, "
        f"{lg['events_read']} events, {lg['bytes'] / 1e6:.1f} MB, "
        f"{'summary and footer' if lg['summary_and_footer'] else 'NO SUMMARY'}: {judged('log_complete')}",
    ]
