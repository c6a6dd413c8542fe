"""``companion replay``: a recorded flight's inputs through the same core, and how far the new run departs.

The daemon's log says exactly what each step of the core consumed (``companion.record.schemas``):
``/core/build`` when the core was (re)built (heading, thrust model, estimator kept or not), and
``/core/step`` per step (its time, ``at_rest``, which IMU, barometer and autopilot attitude
samples and which frames, with their exact times, and the core's output). Replay reads the log
once in file order — the order the daemon wrote it, so each step comes after its inputs — and
for each step hands those very inputs to the core, built as the daemon builds it
(``companion.assemble``) and stepped as it steps it: this shell re-implements no estimation and
no control.

The configuration is the log's own (``/config``) unless ``--config`` names another, with
``--set law.k_p=12`` style overrides validated by the config model (a bad key or value is one
clear error naming it). With the recorded settings every step's output is bit for bit the
recorded one. A cut or damaged log is replayed up to where it stops, and the summary says so.

With ``--out`` a new MCAP holds every recorded message as it was (inputs and recorded outputs)
and the replay's outputs beside them: ``/replay/setpoint``, ``/replay/telemetry`` (the format of
``/telemetry``, for plots), ``/replay/core/step`` (exact), the effective config on
``/replay/config`` and a ``replay`` event with the summary.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import re
import sys
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import yaml

from companion.assemble import build_pipeline, reengaged_pipeline, step_core
from companion.config import CompanionConfig, config_from_dict, field_path, read_yaml
from companion.control.setpoint import AttitudeSetpoint
from companion.daemon import StepRefs, core_step_record, telemetry_values
from companion.errors import CompanionError, ConfigError
from companion.measurements import AutopilotVelocitySample, BaroSample, Frame, ImuSample
from companion.pipeline import Pipeline, PipelineInputs, Telemetry
from companion.record import (
    AttitudeRecord,
    ConfigRecord,
    CoreBuildRecord,
    CoreStepRecord,
    LogIterator,
    RawMessage,
    Recorder,
    RecorderState,
    Severity,
    schemas,
)
from companion.record.schemas import t_ns_from_s

PROGRESS_PERIOD_S = 0.5


class ReplayError(CompanionError):
    """A log that cannot be replayed at all (names the file and why)."""


# ------------------------------------------------------------------------------------ settings


_SEGMENT = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)$")


def _key_path(key: str) -> list[str | int]:
    """``law.k_p`` → ``["law", "k_p"]``; ``cameras[0].latency_s`` (or ``cameras.0.latency_s``) too."""
    path: list[str | int] = []
    for part in key.split("."):
        if part.isdigit():
            path.append(int(part))
            continue
        m = _SEGMENT.match(part)
        if m is None:
            raise ValueError(f"{part!r} is not a field name")
        path.append(m.group(1))
        path.extend(int(i) for i in re.findall(r"\[(\d+)\]", m.group(2)))
    return path


def apply_override(data: dict[str, Any], setting: str) -> CompanionConfig:
    """Set ``KEY=VALUE`` (VALUE read as YAML) in ``data`` and validate; ConfigError naming it if bad."""
    source = f"--set {setting}"
    key, sep, text = setting.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(source, "", "expected KEY=VALUE, e.g. law.k_p=12")
    try:
        path = _key_path(key)
        value = yaml.safe_load(text) if text.strip() else None
    except (ValueError, yaml.YAMLError) as exc:
        raise ConfigError(source, key, f"cannot read it: {exc}") from None
    node: Any = data
    for depth, part in enumerate(path[:-1]):
        here = field_path(tuple(path[: depth + 1]))
        if isinstance(part, int):
            if not isinstance(node, list) or not 0 <= part < len(node):
                size = len(node) if isinstance(node, list) else 0
                raise ConfigError(source, key, f"{here}: no such item (there are {size})")
            node = node[part]
        else:
            if not isinstance(node, dict):
                raise ConfigError(source, key, f"{here} is not a section")
            node = node.setdefault(part, {})
    last = path[-1]
    if isinstance(last, int):
        if not isinstance(node, list) or not 0 <= last < len(node):
            size = len(node) if isinstance(node, list) else 0
            raise ConfigError(source, key, f"no such item (there are {size})")
        node[last] = value
    elif isinstance(node, dict):
        node[last] = value
    else:
        raise ConfigError(source, key, f"{field_path(tuple(path[:-1]))} is not a section")
    return config_from_dict(data, source)


def replay_config(
    recorded_text: str | None,
    config_path: str | os.PathLike[str] | None,
    settings: Sequence[str],
    log: str,
) -> tuple[CompanionConfig, dict[str, Any]]:
    """The config to replay with (the log's, or ``config_path``), each ``--set`` applied in turn."""
    if config_path is not None:
        data = read_yaml(os.fspath(config_path), "configuration")
        source = os.fspath(config_path)
    elif recorded_text is not None:
        try:
            data = yaml.safe_load(recorded_text)
        except yaml.YAMLError as exc:
            raise ReplayError(f"{log}: the recorded configuration is not valid YAML ({exc})") from None
        source = f"{log} (recorded /config)"
    else:
        raise ReplayError(f"{log}: no recorded configuration (/config); give one with --config")
    cfg = config_from_dict(data, source)
    for setting in settings:
        cfg = apply_override(data, setting)
    return cfg, data


# ------------------------------------------------------------------------------------ summary


@dataclass(frozen=True)
class ApertureDeparture:
    """How far one aperture's replayed flows depart from the recorded ones."""

    index: int
    compared: int  # steps where both runs had a flow
    presence_differs: int  # steps where one run had a flow and the other not
    max_diff_1_s: float  # largest ‖Δw‖
    rms_diff_1_s: float


@dataclass(frozen=True)
class ReplaySummary:
    """What was replayed, and how far the new run departs from the recorded one."""

    log: str
    complete: bool  # the whole log was replayed (not cut, not damaged, no inconsistent step)
    note: str  # why not, where it stopped
    settings: tuple[str, ...]  # --set overrides, and the --config file if given
    steps: int
    identical_steps: int  # steps whose whole output (setpoint, law, telemetry) is bit for bit the recorded
    setpoints_recorded: int
    setpoints_replayed: int
    setpoints_compared: int  # steps where both runs gave a setpoint
    setpoints_identical: int
    setpoint_presence_differs: int
    max_angle_diff_rad: float  # largest rotation between the two setpoints' attitudes
    max_thrust_diff: float  # largest |Δ thrust_norm|
    mean_thrust_diff: float  # replayed − recorded, averaged over the compared steps
    apertures: tuple[ApertureDeparture, ...]
    pseudo_distance_compared: int
    pseudo_distance_max_diff_m: float
    pseudo_distance_rms_diff_m: float
    log_duration_s: float  # from the first step to the last
    wall_s: float
    out: str | None  # the replay's log, if written
    messages_not_copied: int = 0  # messages of schemas the recorder does not know, left out of ``out``

    @property
    def setpoints_equal(self) -> bool:
        """Every step gave the same setpoint (or none) in both runs, bit for bit."""
        return self.setpoint_presence_differs == 0 and self.setpoints_identical == self.setpoints_compared

    @property
    def identical(self) -> bool:
        """Every replayed step's output is bit for bit the recorded one."""
        return self.steps > 0 and self.identical_steps == self.steps

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly form (non-finite numbers as strings, as in the log)."""
        return schemas.jsonable({**asdict(self), "identical": self.identical})

    def format(self) -> str:
        """The report ``companion replay`` prints."""
        lines = [
            f"replayed {self.steps} steps ({self.log_duration_s:.1f} s of log) of {self.log} "
            f"in {self.wall_s:.1f} s" + (f" with {', '.join(self.settings)}" if self.settings else ""),
        ]
        if not self.complete:
            lines.append(f"  NOTE: {self.note}")
        lines.append(
            f"  outputs bit-identical in {self.identical_steps} of {self.steps} steps"
            + (" (identical)" if self.identical else "")
        )
        lines.append(
            f"  setpoints: {self.setpoints_recorded} recorded, {self.setpoints_replayed} replayed; "
            f"{self.setpoints_identical} of {self.setpoints_compared} compared identical"
            + (
                f", {self.setpoint_presence_differs} steps with a setpoint in one run only"
                if self.setpoint_presence_differs
                else ""
            )
        )
        if self.setpoints_compared:
            lines.append(
                f"    max attitude difference {math.degrees(self.max_angle_diff_rad):.4g}°, "
                f"max thrust difference {self.max_thrust_diff:.4g} (mean replayed − recorded "
                f"{self.mean_thrust_diff:+.4g})"
            )
        for a in self.apertures:
            lines.append(
                f"  aperture {a.index} flows: {a.compared} compared, max ‖Δw‖ {a.max_diff_1_s:.4g} 1/s, "
                f"RMS {a.rms_diff_1_s:.4g} 1/s"
                + (f", {a.presence_differs} steps with a flow in one run only" if a.presence_differs else "")
            )
        lines.append(
            f"  pseudo-distance: {self.pseudo_distance_compared} compared, max |Δ| "
            f"{self.pseudo_distance_max_diff_m:.4g} m, RMS {self.pseudo_distance_rms_diff_m:.4g} m"
        )
        if self.out:
            lines.append(f"  wrote {self.out} (recorded and replayed outputs; replayed ones on /replay/…)")
            if self.messages_not_copied:
                lines.append(f"    {self.messages_not_copied} messages of unknown schemas not copied")
        return "\n".join(lines)


def quaternion_angle_rad(q_a: np.ndarray, q_b: np.ndarray) -> float:
    """The rotation angle between two unit attitudes (q and −q are the same); exactly 0 for equal ones.

    ``4 atan2(‖a − b‖, ‖a + b‖)`` with ``b`` on ``a``'s side: accurate at small angles, where
    ``2 acos(|a·b|)`` loses half its digits.
    """
    a, b = np.asarray(q_a, dtype=np.float64), np.asarray(q_b, dtype=np.float64)
    if float(np.dot(a, b)) < 0.0:
        b = -b
    return 4.0 * math.atan2(float(np.linalg.norm(a - b)), float(np.linalg.norm(a + b)))


def same_setpoint(a: AttitudeSetpoint, b: AttitudeSetpoint) -> bool:
    """Bit for bit the same setpoint."""
    return (
        np.asarray(a.q_body_to_ned).tolist() == np.asarray(b.q_body_to_ned).tolist()
        and a.thrust_norm == b.thrust_norm
        and a.tilt_limited == b.tilt_limited
        and a.thrust_limited == b.thrust_limited
    )


@dataclass
class _Departure:
    """Running comparison of the replayed steps with the recorded ones."""

    steps: int = 0
    identical: int = 0
    sp_recorded: int = 0
    sp_replayed: int = 0
    sp_compared: int = 0
    sp_identical: int = 0
    sp_presence: int = 0
    max_angle: float = 0.0
    max_thrust: float = 0.0
    sum_thrust: float = 0.0
    flows: dict[int, list[float]] = field(default_factory=dict)  # per aperture: squared ‖Δw‖
    flow_presence: dict[int, int] = field(default_factory=dict)
    pseudo: list[float] = field(default_factory=list)  # Δ pseudo-distance
    first_t_s: float = math.nan
    last_t_s: float = math.nan

    def add(self, recorded: CoreStepRecord, replayed: CoreStepRecord, identical: bool) -> None:
        self.steps += 1
        self.identical += identical
        if self.steps == 1:
            self.first_t_s = recorded.t_s
        self.last_t_s = recorded.t_s
        a, b = recorded.setpoint, replayed.setpoint
        self.sp_recorded += a is not None
        self.sp_replayed += b is not None
        if (a is None) != (b is None):
            self.sp_presence += 1
        elif a is not None and b is not None:
            self.sp_compared += 1
            self.sp_identical += same_setpoint(a, b)
            self.max_angle = max(self.max_angle, quaternion_angle_rad(a.q_body_to_ned, b.q_body_to_ned))
            self.max_thrust = max(self.max_thrust, abs(b.thrust_norm - a.thrust_norm))
            self.sum_thrust += b.thrust_norm - a.thrust_norm
        self._flows(recorded.telemetry, replayed.telemetry)
        pa, pb = recorded.telemetry.pseudo_distance_m, replayed.telemetry.pseudo_distance_m
        if math.isfinite(pa) and math.isfinite(pb):
            self.pseudo.append(pb - pa)

    def _flows(self, a: Telemetry, b: Telemetry) -> None:
        for i, (fa, fb) in enumerate(zip(a.apertures, b.apertures, strict=False)):
            wa, wb = np.array(fa.w_ned_1_s), np.array(fb.w_ned_1_s)
            ok_a, ok_b = bool(np.all(np.isfinite(wa))), bool(np.all(np.isfinite(wb)))
            self.flows.setdefault(i, [])
            self.flow_presence.setdefault(i, 0)
            if ok_a and ok_b:
                self.flows[i].append(float(np.sum((wb - wa) ** 2)))
            elif ok_a != ok_b:
                self.flow_presence[i] += 1

    @property
    def log_duration_s(self) -> float:
        """From the first step replayed to the last."""
        return self.last_t_s - self.first_t_s if self.steps else 0.0

    def summary(
        self,
        log: str,
        note: str,
        settings: tuple[str, ...],
        not_copied: int,
        wall_s: float,
        out: str | None,
    ) -> ReplaySummary:
        apertures = tuple(
            ApertureDeparture(
                i,
                len(d2),
                self.flow_presence[i],
                math.sqrt(max(d2)) if d2 else 0.0,
                math.sqrt(sum(d2) / len(d2)) if d2 else 0.0,
            )
            for i, d2 in sorted(self.flows.items())
        )
        p = self.pseudo
        return ReplaySummary(
            log=log,
            complete=not note,
            note=note,
            settings=settings,
            steps=self.steps,
            identical_steps=self.identical,
            setpoints_recorded=self.sp_recorded,
            setpoints_replayed=self.sp_replayed,
            setpoints_compared=self.sp_compared,
            setpoints_identical=self.sp_identical,
            setpoint_presence_differs=self.sp_presence,
            max_angle_diff_rad=self.max_angle,
            max_thrust_diff=self.max_thrust,
            mean_thrust_diff=self.sum_thrust / self.sp_compared if self.sp_compared else 0.0,
            apertures=apertures,
            pseudo_distance_compared=len(p),
            pseudo_distance_max_diff_m=max((abs(x) for x in p), default=0.0),
            pseudo_distance_rms_diff_m=math.sqrt(sum(x * x for x in p) / len(p)) if p else 0.0,
            log_duration_s=self.log_duration_s,
            wall_s=wall_s,
            out=out,
            messages_not_copied=not_copied,
        )


# ------------------------------------------------------------------------------------ the shell


class _InconsistentLogError(Exception):
    """A step refers to inputs the log does not hold as it says (damaged, or a foreign writer)."""


class _Channel:
    """One input channel's messages in file order, each dropped once a step has taken it."""

    def __init__(self, topic: str) -> None:
        self.topic = topic
        self.items: deque[tuple[int, Any]] = deque()  # (log t_ns of the value's own stamp, value)
        self.base = 0  # the channel position of items[0]

    def add(self, t_ns: int, value: Any) -> None:
        self.items.append((t_ns, value))

    def take(self, first: int, exact_t_s: Sequence[float]) -> list[Any]:
        """Messages ``first`` … on, checked against the step's exact times (earlier ones were dropped)."""
        if first < self.base:
            raise _InconsistentLogError(f"{self.topic} message {first} was taken already")
        for _ in range(min(first - self.base, len(self.items))):
            self.items.popleft()  # drained before the core started: dropped, as the daemon did
        self.base = first
        if len(self.items) < len(exact_t_s):
            raise _InconsistentLogError(
                f"{self.topic} messages {first}…{first + len(exact_t_s) - 1} are not in the log"
            )
        out = []
        for k, t_s in enumerate(exact_t_s):
            t_ns, value = self.items.popleft()
            if t_ns != t_ns_from_s(t_s):
                raise _InconsistentLogError(
                    f"{self.topic} message {first + k} is stamped {t_ns} ns, the step says {t_s!r} s"
                )
            out.append(value)
        self.base = first + len(exact_t_s)
        return out


class _Replayer:
    """One replay: the inputs read so far, the core, the comparison, the output log."""

    def __init__(self, cfg: CompanionConfig, recorder: Recorder | None) -> None:
        self.cfg = cfg
        self.recorder = recorder
        self.pipeline: Pipeline | None = None
        self.imu = _Channel(schemas.IMU.topic)
        self.baro = _Channel(schemas.BARO.topic)
        self.attitude = _Channel(schemas.AUTOPILOT_ATTITUDE.topic)
        self.velocity = _Channel(schemas.AUTOPILOT_VELOCITY.topic)
        self.cameras: dict[int, _Channel] = {}
        self.departure = _Departure()
        self.saw_core = False
        # core records waiting for their frames, in file order: (record, its bytes, log time)
        self.core_queue: deque[tuple[CoreBuildRecord | CoreStepRecord, bytes, int]] = deque()
        self.not_copied = 0  # messages of schemas the recorder does not know
        self.last_t_ns = 0

    def feed(self, message: RawMessage) -> None:
        """One message of the log, in file order: copied, kept as an input, or a step replayed."""
        topic, schema_name, data = message.topic, message.schema_name, message.data
        self.last_t_ns = max(self.last_t_ns, message.log_time_ns)
        if self.recorder is not None and not topic.startswith(schemas.REPLAY_PREFIX + "/"):
            self.not_copied += not self.recorder.write_raw(topic, schema_name, data, message.log_time_ns)
        if topic in _CORE_TOPICS:
            value = schemas.decode_or_none(schema_name, data)
            if isinstance(value, CoreBuildRecord | CoreStepRecord):
                self.saw_core = True
                self.core_queue.append((value, data, message.log_time_ns))
                self.run_core_queue()
            return
        channel = self.input_channel(topic, schema_name)
        if channel is None:
            return
        value = schemas.decode_or_none(schema_name, data)
        if isinstance(value, ImuSample | BaroSample | AttitudeRecord | AutopilotVelocitySample):
            channel.add(t_ns_from_s(value.t_s), value)
        elif isinstance(value, Frame):
            channel.add(t_ns_from_s(value.t_stamp_s), value)
            self.run_core_queue()

    def frames_in(self, record: CoreStepRecord) -> bool:
        """Whether the frames a step took have been read (the daemon writes them after the step's send)."""
        for ref in record.frames:
            channel = self.camera(ref.camera_id)
            if ref.index >= channel.base + len(channel.items):
                return False
        return True

    def run_core_queue(self, at_end: bool = False) -> None:
        """Builds and steps in file order, each step once its frames are in (at the end: regardless)."""
        while self.core_queue:
            value, data, t_ns = self.core_queue[0]
            if isinstance(value, CoreStepRecord):
                if not at_end and not self.frames_in(value):
                    return
                self.core_queue.popleft()
                self.step(value, data, t_ns)
            else:
                self.core_queue.popleft()
                self.build(value)

    def input_channel(self, topic: str, schema_name: str) -> _Channel | None:
        """Where an input message is kept until its step (None: not an input of the core)."""
        if topic == self.imu.topic:
            return self.imu
        if topic == self.baro.topic:
            return self.baro
        if topic == self.attitude.topic:
            return self.attitude
        if topic == self.velocity.topic:
            return self.velocity
        m = _CAMERA_TOPIC.match(topic)
        if m is not None and schema_name == schemas.camera_channel(0).schema_name:
            return self.camera(int(m.group(1)))
        return None

    def camera(self, camera_id: int) -> _Channel:
        channel = self.cameras.get(camera_id)
        if channel is None:
            channel = self.cameras[camera_id] = _Channel(schemas.camera_channel(camera_id).topic)
        return channel

    def build(self, record: CoreBuildRecord) -> None:
        """The core (re)built as the daemon built it, from the replay's config."""
        model = self.cfg.thrust_model(record.thrust_model.autopilot_tilt_compensation)
        hover = self.cfg.hover_estimation
        if hover.enabled and hover.seed_from_autopilot:
            # the daemon seeded the hover throttle with the autopilot's parameter, read at connection:
            # the log's build record holds the model it flew (the config's where none was read)
            model = replace(model, hover_throttle=record.thrust_model.hover_throttle)
        if record.keep_estimator and self.pipeline is not None:
            # as at engagement: a fresh law, what does not depend on the heading kept
            self.pipeline = reengaged_pipeline(self.cfg, model, record.yaw_rad, self.pipeline)
        else:
            self.pipeline = build_pipeline(self.cfg, model, record.yaw_rad, record.in_flight)

    def step(self, record: CoreStepRecord, raw: bytes, t_ns: int) -> None:
        """One recorded step through the core with its own inputs; compared, and written out."""
        if self.pipeline is None:
            raise _InconsistentLogError("a step before the core was built (no /core/build before it)")
        imu: list[ImuSample] = self.imu.take(record.imu.first, record.imu.t_s)
        baro: list[BaroSample] = self.baro.take(record.baro.first, record.baro.t_s)
        attitude: list[AttitudeRecord] = self.attitude.take(record.attitude.first, record.attitude.t_s)
        velocity: list[AutopilotVelocitySample] = self.velocity.take(
            record.velocity.first, record.velocity.t_s
        )
        frames: list[Frame] = []
        for ref in record.frames:
            (frame,) = self.camera(ref.camera_id).take(ref.index, (ref.t_stamp_s,))
            frames.append(Frame(frame.camera_id, ref.t_stamp_s, frame.image, frame.seq))
        inputs = PipelineInputs(
            record.t_s,
            frames,
            [
                ImuSample(t, x.gyro_frd_rad_s, x.accel_frd_m_s2)
                for t, x in zip(record.imu.t_s, imu, strict=True)
            ],
            [
                BaroSample(t, x.pressure_pa, x.temperature_c)
                for t, x in zip(record.baro.t_s, baro, strict=True)
            ],
            velocity=[
                AutopilotVelocitySample(t, x.v_ned_m_s, x.std_m_s, x.aiding)
                for t, x in zip(record.velocity.t_s, velocity, strict=True)
            ],
            setpoint_flown=record.setpoint_flown,
        )
        samples = [(t, a.q_body_to_ned) for t, a in zip(record.attitude.t_s, attitude, strict=True)]
        out = step_core(self.pipeline, samples, inputs, record.at_rest)
        refs = StepRefs(record.imu, record.baro, record.attitude, record.frames, record.velocity)
        replayed = core_step_record(inputs, record.at_rest, refs, out)
        self.departure.add(record, replayed, schemas.encode_core_step(replayed) == raw)
        if self.recorder is not None:
            if replayed.setpoint is not None:
                self.recorder.write_setpoint(replayed.setpoint, t_ns, replayed=True)
            self.recorder.write_telemetry(telemetry_values(replayed.telemetry), t_ns, replayed=True)
            self.recorder.write_core_step(replayed, t_ns, replayed=True)


_CORE_TOPICS = frozenset((schemas.CORE_BUILD.topic, schemas.CORE_STEP.topic))
_CAMERA_TOPIC = re.compile(r"^/camera/(\d+)/image$")
_CONFIG_SEARCH_MESSAGES = 10_000  # a daemon writes its config first: look no further for it


def _recorded_config(messages: Iterator[RawMessage]) -> tuple[str | None, list[RawMessage]]:
    """The log's config text (None if it has none near the start) and the messages read to find it."""
    head: list[RawMessage] = []
    for m in messages:
        head.append(m)
        if m.topic == schemas.CONFIG.topic:
            value = schemas.decode_or_none(m.schema_name, m.data)
            if isinstance(value, ConfigRecord):
                return value.text, head
        if m.topic in _CORE_TOPICS or len(head) >= _CONFIG_SEARCH_MESSAGES:
            break
    return None, head


def replay(
    log_path: str | os.PathLike[str],
    *,
    config_path: str | os.PathLike[str] | None = None,
    settings: Sequence[str] = (),
    out_path: str | os.PathLike[str] | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> ReplaySummary:
    """Replay the log's recorded core inputs with its config (or ``config_path``) and ``settings``.

    ``settings`` are ``KEY=VALUE`` overrides (``law.k_p=12``); ``out_path`` a new MCAP with the
    recorded messages and the replay's outputs; ``progress(steps, log_seconds)`` is called now and
    then. Raises ``ReplayError`` for a log with nothing to replay, ``ConfigError`` for a bad setting.
    """
    log = os.fspath(log_path)
    wall0 = time.perf_counter()
    if out_path is not None and Path(out_path).resolve() == Path(log).resolve():
        raise ReplayError(f"{log}: --out must be a new file, not the log being replayed")
    out = None if out_path is None else os.fspath(out_path)
    labels = tuple(
        ([f"--config {os.fspath(config_path)}"] if config_path is not None else [])
        + [f"--set {s}" for s in settings]
    )
    note = ""
    with contextlib.ExitStack() as stack:
        it = stack.enter_context(LogIterator(log))
        messages = it.raw()
        recorded_text, head = _recorded_config(messages)
        cfg, data = replay_config(recorded_text, config_path, settings, log)
        recorder = None if out is None else stack.enter_context(Recorder(out))
        r = _Replayer(cfg, recorder)
        if recorder is not None:
            t0_ns = head[0].log_time_ns if head else 0
            recorder.write_config(yaml.safe_dump(data, sort_keys=False), t0_ns, replayed=True)
        last_progress = time.perf_counter()
        try:
            for m in itertools.chain(head, messages):
                r.feed(m)
                now = time.perf_counter()
                if progress is not None and now - last_progress >= PROGRESS_PERIOD_S:
                    last_progress = now
                    progress(r.departure.steps, r.departure.log_duration_s)
            r.run_core_queue(at_end=True)
        except _InconsistentLogError as exc:
            note = f"stopped at step {r.departure.steps + 1}: {exc}"
        status = it.status
        if not note and not status.complete and status.stopped_at is not None:
            note = (
                f"the log is cut or damaged at byte {status.stopped_at} ({status.reason}): replayed the "
                f"{r.departure.steps} steps recorded before it"
            )
        if not r.saw_core:
            raise ReplayError(
                f"{log}: no /core/step records to replay (a log from before replay was recorded, or the "
                "core never started)"
            )
        summary = r.departure.summary(log, note, labels, r.not_copied, time.perf_counter() - wall0, out)
        if recorder is not None:
            recorder.write_event("replay", summary.format(), r.last_t_ns, Severity.INFO)
            recorder.close()
            if recorder.state is not RecorderState.CLOSED:
                raise ReplayError(f"{out}: the replay's log stopped: {recorder.status().stop_reason}")
    return summary


def stderr_progress(stream: TextIO = sys.stderr) -> Callable[[int, float], None]:
    """A progress line on ``stream``, rewritten in place."""

    def show(steps: int, log_s: float) -> None:
        stream.write(f"\rreplaying: {steps} steps, {log_s:.1f} s of log")
        stream.flush()

    return show
