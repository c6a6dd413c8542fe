"""The daemon in flight: end-to-end latency, the highest sustained frame rate, RSS growth over an hour.

Run ``python -m benchmarks.bench_daemon`` (or through ``python -m benchmarks``). Not a test: it
prints figures only. A real ``Daemon`` (its ``run()``: real ``MavlinkLink`` + ``ArduPilotAdapter``,
the recorder on, the real core built from ``configs/sitl-ardupilot.yaml``, ``at_start``) talks over
loopback UDP to the SITL's emulated ArduCopter, pumped in a process of its own that timestamps
every datagram it receives (``time.monotonic``: the daemon's clock, and one clock for the
machine's processes). The cameras are one fake source of two 640×480 cameras (down, forward): a
random texture sliding one pixel a frame, on deadlines at the rate under test. At 50 Hz the
latency is also measured with two 160×120 and two 320×240 cameras (``e2e_ms_50hz_by_size``).

- ``e2e_ms``: from a frame's arrival (``Daemon.on_frame``) to the first SET_ATTITUDE_TARGET sent
  after the core step that consumed it reaching the peer's socket; broken down into the wait for
  the step (pipeline schedule), the core step, the wait for the setpoint loop (``Daemon.send``
  called) and the send (``Daemon.send`` called → datagram received). Per frame of both cameras.
- ``e2e_ms_max_50hz``: the slowest of those at 50 Hz; ``gc_pause_ms_max_50hz``: the longest garbage
  collection of the process while engaged at 50 Hz (``gc.callbacks``), and ``gc_collections_50hz``
  how many of each generation (the daemon freezes its start's objects out of them: ``companion.heap``).
- ``max_rate_hz``: the highest of 25…200 Hz at which every frame is consumed by a step within one
  period of its arrival and the core steps at the frame rate within 2 %.
- ``rss_growth_1h``: VmRSS growth of this process from 300 s to 3600 s of a lockstep oracle flight.
- ``record_write_ms_50hz``: what the recorder's writes cost the daemon's loop (each ``write_*`` call
  as its caller sees it, median and p99; all writes and the frames alone) in the 50 Hz flight.

``python -m benchmarks.bench_daemon --recorder`` measures the recorder alone, inline
(``background=False``) against the daemon's writer thread (``background=True``), in one process,
rounds alternating: each write's cost to its caller in a paced 50 Hz loop of two 640×480 cameras,
IMU at 200 Hz (``recorder_write_cost``), and the daemon's 50 Hz flight with either recorder, with
``frame_taken_late_ms`` besides e2e: a frame's deadline at its source to ``Daemon.on_frame`` (e2e
starts at ``on_frame``, after whatever stalled the loop while the camera had the frame ready).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import copy
import gc
import math
import multiprocessing
import socket
import struct
import tempfile
import time
import unittest.mock
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from companion import daemon as daemon_module
from companion.config import config_from_dict
from companion.control.setpoint import AttitudeSetpoint
from companion.daemon import Daemon
from companion.geometry import GRAVITY_M_S2, euler_to_quat
from companion.measurements import BaroSample, Frame, ImuSample
from companion.record import Direction, Recorder
from sitl.ardupilot import ArduPilotCopter, CopterMode
from sitl.interfaces import TruthState
from sitl.lockstep import fly
from sitl.scenario import scenario_from_dict
from sitl.udp_transport import UdpEndpoint

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "configs" / "sitl-ardupilot.yaml"
SCENARIO = ROOT / "configs" / "scenarios" / "exp-flat-floor.yaml"
E2E_RATES_HZ = (25.0, 50.0, 100.0)
SUSTAIN_RATES_HZ = (25.0, 50.0, 100.0, 150.0, 200.0)
WIDTH_PX, HEIGHT_PX = 640, 480  # the headline figures
E2E_SIZES = ((160, 120), (320, 240))  # also measured at 50 Hz, for the smaller cameras a vehicle may fly
SET_ATTITUDE_TARGET = 82
RECORDER_WRITES = (
    "write_imu",
    "write_baro",
    "write_frame",
    "write_autopilot_state",
    "write_setpoint",
    "write_attitude",
    "write_core_build",
    "write_core_step",
    "write_mavlink",
    "write_telemetry",
    "write_event",
    "write_config",
)
MEASURE_S = 3.0  # measured window per rate, after engagement and a settling second
HOVER = TruthState(
    0.0,
    np.array([0.0, 0.0, -1.5]),
    np.zeros(3),
    euler_to_quat(0.0, 0.0, 0.0),
    np.zeros(3),
    np.array([0.0, 0.0, -GRAVITY_M_S2]),
)


def _setpoint_key(thrust: float, q: Any) -> tuple[float, ...]:
    """A setpoint as the wire carries it (float32), to match a datagram to its send."""
    return tuple(float(np.float32(x)) for x in (thrust, *q))


def _pump_peer(remote: tuple[str, int], conn: Connection) -> None:
    """The peer process: the emulated ArduCopter on a loopback socket until told to stop."""
    ap = ArduPilotCopter(
        boot_t_s=0.0, ekf_settle_s=0.0, mode=CopterMode.ALT_HOLD, armed=True, params={"GUID_OPTIONS": 8}
    )
    endpoint = UdpEndpoint(remote=remote)
    t0 = time.monotonic()
    received: list[tuple[float, tuple[float, ...]]] = []
    conn.send("ready")
    while not conn.poll():
        for data in endpoint.receive():
            t_rx = time.monotonic()
            # MAVLink 2: 0xFD, len, incompat, compat, seq, sys, comp, msgid (24 bit LE), payload
            if (
                len(data) > 10
                and data[0] == 0xFD
                and int.from_bytes(data[7:10], "little") == SET_ATTITUDE_TARGET
            ):
                payload = data[10 : 10 + data[1]].ljust(39, b"\0")
                # SET_ATTITUDE_TARGET wire order: time_boot_ms, q[4], body rates[3], thrust, ...
                values = struct.unpack_from("<I4f3ff", payload)
                received.append((t_rx, _setpoint_key(values[8], values[1:5])))
            ap.receive(data, time.monotonic() - t0)
        t = time.monotonic() - t0
        imu = ImuSample(t, np.zeros(3), np.array([0.0, 0.0, -GRAVITY_M_S2]))
        endpoint.send(ap.outgoing(t, HOVER, imu, BaroSample(t, 101000.0, 20.0)))
        ap.demand(t)
        endpoint.wait_readable(0.001)
    endpoint.close()
    conn.send(received)


class Peer:
    """The SITL's emulated ArduCopter on a loopback UDP socket, in a process of its own (1 kHz at most).

    Every SET_ATTITUDE_TARGET datagram is timestamped (``time.monotonic``, one clock for every
    process of the machine) as soon as the peer's socket yields it: the bytes have crossed the
    wire. In a thread of the daemon's process the stamp would wait for the GIL instead.
    """

    def __init__(self, remote: tuple[str, int]) -> None:
        self._conn, child = multiprocessing.get_context("spawn").Pipe()
        self._process = multiprocessing.get_context("spawn").Process(
            target=_pump_peer, args=(remote, child), daemon=True
        )
        self._process.start()
        if not self._conn.poll(30.0) or self._conn.recv() != "ready":
            raise RuntimeError("the peer process did not start")
        self.received: list[tuple[float, tuple[float, ...]]] = []

    def stop(self) -> None:
        """Stop the peer and collect what it received."""
        if self._process.is_alive():
            self._conn.send("stop")
            if self._conn.poll(10.0):
                self.received = self._conn.recv()
        self._process.join(timeout=5.0)


class SlidingTextureSource:
    """Two cameras' frames on deadlines at ``rate_hz``: a random texture sliding a pixel a frame."""

    def __init__(
        self,
        rate_hz: float,
        cameras: int,
        stop: asyncio.Event,
        size: tuple[int, int] = (WIDTH_PX, HEIGHT_PX),
        deadlines: dict[tuple[int, int], float] | None = None,
    ) -> None:
        rng = np.random.default_rng(7)
        width, height = size
        small = rng.integers(0, 256, size=(height // 4 + 1, (width + 1024) // 4 + 1), dtype=np.uint8)
        self.texture = np.kron(small, np.ones((4, 4), dtype=np.uint8))[:height]
        self.width = width
        self.rate_hz, self.cameras, self.stop = rate_hz, cameras, stop
        self.closed = False
        self.deadlines = deadlines if deadlines is not None else {}  # (camera, seq) → when it was due

    async def frames(self) -> AsyncIterator[Frame]:
        """Frames as they are due."""
        period = 1.0 / self.rate_hz
        next_s = time.monotonic()
        seq = 0
        while not self.closed and not self.stop.is_set():
            await asyncio.sleep(max(next_s - time.monotonic(), 0.0))
            x = seq % 1024
            for cam in range(self.cameras):
                image = np.ascontiguousarray(self.texture[:, x + 8 * cam : x + 8 * cam + self.width])
                self.deadlines[(cam, seq)] = next_s
                yield Frame(cam, time.monotonic(), image, seq)
            seq += 1
            next_s += period

    async def close(self) -> None:
        """Nothing to release."""
        self.closed = True


@dataclass
class Trace:
    """What the wrappers saw, on the daemon's clock."""

    arrivals: dict[tuple[int, int], float] = field(default_factory=dict)  # (camera, seq) → on_frame
    # steps of the running core: (start, end, frames consumed)
    steps: list[tuple[float, float, list[tuple[int, int]]]] = field(default_factory=list)
    sends: list[tuple[float, tuple[float, ...]]] = field(default_factory=list)  # (Daemon.send called, key)
    writes: list[tuple[float, str, float]] = field(default_factory=list)  # (called, Recorder.write_*, ms)
    deadlines: dict[tuple[int, int], float] = field(default_factory=dict)  # (camera, seq) → when it was due
    collections: list[tuple[float, int, float]] = field(default_factory=list)  # (start, generation, ms)


def timed_recorder(
    background: bool | None, writes: list[tuple[float, str, float]]
) -> Callable[..., Recorder]:
    """A ``Recorder`` factory whose ``write_*`` calls append (called, name, ms); ``background`` forced
    unless None."""

    def make(*args: Any, **kwargs: Any) -> Recorder:
        rec = Recorder(*args, **(kwargs if background is None else {**kwargs, "background": background}))
        for name in RECORDER_WRITES:
            method = getattr(rec, name)

            def timed(*a: Any, _method: Any = method, _name: str = name, **k: Any) -> Any:
                t0 = time.monotonic()
                try:
                    return _method(*a, **k)
                finally:
                    writes.append((t0, _name, (time.monotonic() - t0) * 1e3))

            setattr(rec, name, timed)
        return rec

    return make


def _instrument(d: Daemon, rate_hz: float, trace: Trace, size: tuple[int, int]) -> None:
    """Wrap ``on_frame``, ``pipeline_step``, ``send`` and ``open_sources`` of this daemon."""
    on_frame, pipeline_step, send = d.on_frame, d.pipeline_step, d.send

    def timed_on_frame(frame: Frame) -> None:
        trace.arrivals[(frame.camera_id, frame.seq)] = time.monotonic()
        on_frame(frame)

    def timed_step(record_now: bool = True) -> None:
        consumed = [(f.camera_id, f.seq) for f in d.state.frames]
        running = d.pipeline is not None
        t0 = time.monotonic()
        pipeline_step(record_now)
        if running:
            trace.steps.append((t0, time.monotonic(), consumed))

    async def timed_send(sp: AttitudeSetpoint) -> bool:
        trace.sends.append((time.monotonic(), _setpoint_key(sp.thrust_norm, sp.q_body_to_ned)))
        return await send(sp)

    d.on_frame = timed_on_frame  # type: ignore[method-assign]
    d.pipeline_step = timed_step  # type: ignore[method-assign]
    d.send = timed_send  # type: ignore[method-assign]
    d.open_sources = lambda: [SlidingTextureSource(rate_hz, 2, d.stop, size, trace.deadlines)]  # type: ignore[method-assign]


def _config(rate_hz: float, url: str, log_dir: str, size: tuple[int, int]) -> Any:
    raw = copy.deepcopy(yaml.safe_load(CONFIG.read_text()))
    for c in raw["cameras"]:
        c.update(width_px=size[0], height_px=size[1], rate_hz=rate_hz, source="sitl://127.0.0.1:1")
    raw["autopilot"]["url"] = url
    raw["record"] = {"directory": log_dir}
    # measure, whatever the core makes of a sliding texture: no clearance floor, no hand-back
    raw.setdefault("guard", {}).update(hand_back_after_s=60.0, min_clearance_m=0.0)
    return config_from_dict(raw)


@dataclass(frozen=True)
class RateResult:
    """One rate's figures."""

    rate_hz: float
    e2e_ms: list[float]
    wait_step_ms: list[float]
    step_ms: list[float]
    wait_send_ms: list[float]
    send_ms: list[float]
    step_rate_hz: float
    late_frames: int
    unconsumed_frames: int
    frames: int
    exit_code: int
    write_ms: list[float] = field(default_factory=list)  # each Recorder.write_* call, as its caller saw it
    frame_write_ms: list[float] = field(default_factory=list)  # the write_frame calls alone
    # a frame's deadline at its source → Daemon.on_frame: how long a frame a camera has ready waits
    # for the loop (e2e starts at on_frame, after any stall of the loop)
    frame_late_ms: list[float] = field(default_factory=list)
    gc_ms: list[tuple[int, float]] = field(default_factory=list)  # each garbage collection: generation, ms

    @property
    def sustained(self) -> bool:
        """Every frame consumed within a period, steps at the frame rate within 2 %."""
        return (
            self.frames > 0
            and self.late_frames == 0
            and self.unconsumed_frames == 0
            and abs(self.step_rate_hz - self.rate_hz) <= 0.02 * self.rate_hz
        )


def _analyse(
    rate_hz: float,
    trace: Trace,
    received: list[tuple[float, tuple[float, ...]]],
    t_from: float,
    t_to: float,
    exit_code: int,
    t_engaged: float | None = None,
) -> RateResult:
    t_engaged = t_from if t_engaged is None else t_engaged
    # each send → its datagram's arrival (the first unmatched datagram with the same content)
    rx_by_key: dict[tuple[float, ...], list[float]] = {}
    for t_rx, key in received:
        rx_by_key.setdefault(key, []).append(t_rx)
    sends: list[tuple[float, float]] = []
    for t_send, key in trace.sends:
        queue = rx_by_key.get(key, [])
        while queue and queue[0] < t_send:
            queue.pop(0)
        if queue:
            sends.append((t_send, queue.pop(0)))
    send_starts = np.array([s for s, _ in sends])
    period = 1.0 / rate_hz
    e2e, wait_step, step, wait_send, send = [], [], [], [], []
    consumed_at: dict[tuple[int, int], float] = {}
    steps_in = [s for s in trace.steps if t_from <= s[0] < t_to]
    for t0, t1, frames in steps_in:
        i = int(np.searchsorted(send_starts, t1))
        for ref in frames:
            arrived = trace.arrivals.get(ref)
            if arrived is None:
                continue
            consumed_at[ref] = t0
            if i < len(sends):
                t_send, t_rx = sends[i]
                e2e.append((t_rx - arrived) * 1e3)
                wait_step.append((t0 - arrived) * 1e3)
                step.append((t1 - t0) * 1e3)
                wait_send.append((t_send - t1) * 1e3)
                send.append((t_rx - t_send) * 1e3)
    arrived_in = [ref for ref, t in trace.arrivals.items() if t_from <= t < t_to - period]
    late = sum(
        1 for ref in arrived_in if ref in consumed_at and consumed_at[ref] - trace.arrivals[ref] > period
    )
    unconsumed = sum(1 for ref in arrived_in if ref not in consumed_at)
    step_rate = len(steps_in) / (t_to - t_from)
    writes_in = [(name, ms) for t, name, ms in trace.writes if t_from <= t < t_to]
    late_ms = [
        (trace.arrivals[ref] - due) * 1e3
        for ref, due in trace.deadlines.items()
        if t_from <= due < t_to and ref in trace.arrivals
    ]
    return RateResult(
        rate_hz,
        e2e,
        wait_step,
        step,
        wait_send,
        send,
        step_rate,
        late,
        unconsumed,
        len(arrived_in),
        exit_code,
        [ms for _, ms in writes_in],
        [ms for name, ms in writes_in if name == "write_frame"],
        late_ms,
        [(gen, ms) for t, gen, ms in trace.collections if t_engaged <= t < t_to],
    )


@contextlib.contextmanager
def timed_collections(out: list[tuple[float, int, float]]) -> Iterator[None]:
    """Append (start, generation, ms) for each garbage collection of this process while inside."""
    started: list[float] = []

    def callback(phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            started.append(time.monotonic())
        elif started:
            t0 = started.pop()
            out.append((t0, info["generation"], (time.monotonic() - t0) * 1e3))

    gc.callbacks.append(callback)
    try:
        yield
    finally:
        gc.callbacks.remove(callback)


def run_rate(
    rate_hz: float,
    measure_s: float = MEASURE_S,
    size: tuple[int, int] = (WIDTH_PX, HEIGHT_PX),
    recorder_background: bool | None = None,
) -> RateResult:
    """The daemon at ``rate_hz`` for two cameras of ``size``, recorder on, engaged on its core.

    ``recorder_background``: force the daemon's recorder inline (False) or threaded (True); None:
    as the daemon builds it. Either way its writes are timed.
    """
    trace = Trace()
    with (
        unittest.mock.patch.object(
            daemon_module, "Recorder", timed_recorder(recorder_background, trace.writes)
        ),
        timed_collections(trace.collections),
    ):
        return _run_rate(rate_hz, measure_s, size, trace)


def _run_rate(rate_hz: float, measure_s: float, size: tuple[int, int], trace: Trace) -> RateResult:
    async def body() -> RateResult:
        # the daemon binds first (udpin on a free port), the peer sends to it
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            port = int(s.getsockname()[1])
        with tempfile.TemporaryDirectory() as tmp:
            cfg = _config(rate_hz, f"udpin://127.0.0.1:{port}", tmp, size)
            d = Daemon(cfg, CONFIG.read_text(), log_path=Path(tmp) / "bench.mcap")
            _instrument(d, rate_hz, trace, size)
            peer = Peer(("127.0.0.1", port))
            try:
                task = asyncio.create_task(d.run())
                for _ in range(400):  # 20 s at most to connect, start the core and engage
                    if d.state.engaged or task.done():
                        break
                    await asyncio.sleep(0.05)
                if not d.state.engaged:
                    d.stop.set()
                    code = await asyncio.wait_for(task, 10.0)
                    print(f"  {rate_hz:g} Hz: not engaged ({d.state.exit_reason or 'timeout'})")
                    return _analyse(rate_hz, Trace(), [], 0.0, 1.0, code)
                t_engaged = time.monotonic()
                await asyncio.sleep(1.0)
                t_from = time.monotonic()
                await asyncio.sleep(measure_s)
                t_to = time.monotonic()
                await asyncio.sleep(0.1)  # the last sends reach the peer
                d.stop.set()
                code = await asyncio.wait_for(task, 10.0)
            finally:
                peer.stop()
        return _analyse(rate_hz, trace, peer.received, t_from, t_to, code, t_engaged)

    return asyncio.run(body())


def rss_kb() -> int:
    """This process's resident set (VmRSS), kB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def rss_growth_1h() -> tuple[float, int, int]:
    """(growth, RSS at 300 s, RSS at 3600 s, kB) of a one-hour lockstep oracle flight."""
    d = yaml.safe_load(SCENARIO.read_text())
    d["duration_s"] = 3600.0
    samples: dict[str, int] = {}

    def progress(fraction: float) -> None:
        t_s = fraction * 3600.0
        if t_s >= 300.0 and "300" not in samples:
            samples["300"] = rss_kb()
        samples["last"] = rss_kb()

    fly(scenario_from_dict(d), progress=progress)
    at_end = samples.get("last", rss_kb())
    at_300 = samples.get("300", at_end)
    return (at_end - at_300) / at_300, at_300, at_end


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q)) if xs else math.nan


def _p50_p99(xs: list[float]) -> dict[str, float]:
    return {"median": _pct(xs, 50), "p99": _pct(xs, 99)}


def recorder_write_cost(background: bool, seconds: float = 4.0) -> dict[str, list[float]]:
    """Each write's cost to its caller (ms, by method): the daemon's stream, paced in real time.

    Two 640×480 cameras (the sliding texture) at 50 Hz, IMU at 200 Hz, a setpoint, a MAVLink
    message and the telemetry at 50 Hz, a flush a second, ``Recorder(background=...)`` at its
    defaults (ZSTD, 0.5 s chunks). Between writes the loop sleeps to the next 5 ms tick.
    """
    source = SlidingTextureSource(50.0, 2, asyncio.Event())
    imu = ImuSample(0.0, np.array([0.01, -0.02, 0.03]), np.array([0.1, 0.0, -GRAVITY_M_S2]))
    setpoint = AttitudeSetpoint(euler_to_quat(0.01, -0.02, 0.3), 0.52, False, False)
    heartbeat = bytes.fromhex("fd0900000001bf000000000000001208000403aec6")
    telemetry = {"beta": 0.25, "flows": np.arange(12.0).reshape(4, 3), "reason": "", "d_m": 1.5}
    costs: dict[str, list[float]] = {}

    def timed(call: Callable[..., object], *args: object) -> None:
        t0 = time.perf_counter()
        call(*args)
        costs.setdefault(call.__name__, []).append((time.perf_counter() - t0) * 1e3)

    with tempfile.TemporaryDirectory() as tmp:
        rec = Recorder(Path(tmp) / "cost.mcap", background=background)
        start = time.monotonic()
        for k in range(round(seconds * 200)):
            delay = start + k * 0.005 - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            t_ns = time.monotonic_ns()
            timed(rec.write_imu, imu, t_ns)
            if k % 4 == 0:
                seq = k // 4
                x = seq % 1024
                for cam in range(2):
                    image = np.ascontiguousarray(source.texture[:, x + 8 * cam : x + 8 * cam + source.width])
                    timed(rec.write_frame, Frame(cam, t_ns / 1e9, image, seq), t_ns)
                timed(rec.write_setpoint, setpoint, t_ns)
                timed(rec.write_mavlink, Direction.SENT, heartbeat, t_ns)
                timed(rec.write_telemetry, telemetry, t_ns)
            if k % 200 == 199:
                timed(rec.flush)
        t0 = time.perf_counter()
        rec.close()
        costs["close"] = [(time.perf_counter() - t0) * 1e3]
        costs["dropped"] = [float(rec.status().dropped)]
    return costs


def compare_recorders(rounds: int = 2, daemon_flights: bool = True) -> dict[str, object]:
    """Inline against background, rounds alternating in this process: write costs and the daemon's e2e."""
    by_mode: dict[str, dict[str, list[float]]] = {"inline": {}, "background": {}}
    flights: dict[str, list[RateResult]] = {"inline": [], "background": []}
    for r in range(rounds):
        for mode in ("inline", "background") if r % 2 == 0 else ("background", "inline"):
            for name, xs in recorder_write_cost(mode == "background").items():
                by_mode[mode].setdefault(name, []).extend(xs)
            if daemon_flights:
                flights[mode].append(run_rate(50.0, recorder_background=mode == "background"))
    out: dict[str, object] = {}
    for mode, costs in by_mode.items():
        every = [ms for name, xs in costs.items() if name.startswith("write_") for ms in xs]
        out[f"record_write_ms_{mode}"] = {
            "all_writes": _p50_p99(every),
            **{name: _p50_p99(xs) for name, xs in sorted(costs.items()) if name.startswith("write_")},
            "flush": _p50_p99(costs.get("flush", [])),
            "close_ms": max(costs.get("close", [math.nan])),
            "dropped": sum(costs.get("dropped", [])),
        }
        if daemon_flights:
            rs = flights[mode]
            out[f"daemon_50hz_{mode}"] = {
                "e2e_ms": _p50_p99([x for r in rs for x in r.e2e_ms]),
                "frame_taken_late_ms": _p50_p99([x for r in rs for x in r.frame_late_ms]),
                "wait_for_step_ms": _p50_p99([x for r in rs for x in r.wait_step_ms]),
                "core_step_ms": _p50_p99([x for r in rs for x in r.step_ms]),
                "wait_for_setpoint_loop_ms": _p50_p99([x for r in rs for x in r.wait_send_ms]),
                "send_ms": _p50_p99([x for r in rs for x in r.send_ms]),
                "write_ms": _p50_p99([x for r in rs for x in r.write_ms]),
                "write_frame_ms": _p50_p99([x for r in rs for x in r.frame_write_ms]),
                "sustained": all(r.sustained for r in rs),
            }
    return out


def run(verbose: bool = False) -> dict[str, object]:
    """Every figure, as the JSON results carry them."""
    results: dict[float, RateResult] = {}
    for rate in SUSTAIN_RATES_HZ:
        r = run_rate(rate)
        results[rate] = r
        if verbose:
            _print_rate(r)
        if not r.sustained and rate not in E2E_RATES_HZ:
            break
    sustained = [rate for rate, r in results.items() if r.sustained]
    by_size = {f"{w}x{h}": run_rate(50.0, size=(w, h)) for w, h in E2E_SIZES}
    if verbose:
        for name, r in by_size.items():
            print(f"  {name}:", end="")
            _print_rate(r)
    growth, at_300, at_end = rss_growth_1h()
    by_rate = {f"{rate:g}": _pct(results[rate].e2e_ms, 50) for rate in E2E_RATES_HZ if rate in results}
    by_rate_p99 = {f"{rate:g}": _pct(results[rate].e2e_ms, 99) for rate in E2E_RATES_HZ if rate in results}
    at50 = results[50.0]
    return {
        "e2e_ms": _pct(at50.e2e_ms, 50),
        "e2e_ms_p99": _pct(at50.e2e_ms, 99),
        "e2e_ms_max_50hz": max(at50.e2e_ms, default=math.nan),
        "gc_pause_ms_max_50hz": max((ms for _, ms in at50.gc_ms), default=0.0),
        "gc_collections_50hz": {f"gen{g}": sum(1 for gen, _ in at50.gc_ms if gen == g) for g in range(3)},
        "e2e_ms_by_rate": by_rate,
        "e2e_ms_p99_by_rate": by_rate_p99,
        "e2e_breakdown_ms_50hz": {
            "wait_for_step": _pct(at50.wait_step_ms, 50),
            "core_step": _pct(at50.step_ms, 50),
            "wait_for_setpoint_loop": _pct(at50.wait_send_ms, 50),
            "send": _pct(at50.send_ms, 50),
        },
        "e2e_ms_50hz_by_size": {
            **{name: _pct(r.e2e_ms, 50) for name, r in by_size.items()},
            f"{WIDTH_PX}x{HEIGHT_PX}": _pct(at50.e2e_ms, 50),
        },
        "e2e_ms_p99_50hz_by_size": {
            **{name: _pct(r.e2e_ms, 99) for name, r in by_size.items()},
            f"{WIDTH_PX}x{HEIGHT_PX}": _pct(at50.e2e_ms, 99),
        },
        "step_rate_hz_by_rate": {f"{rate:g}": r.step_rate_hz for rate, r in results.items()},
        "max_rate_hz": max(sustained) if sustained else 0.0,
        "record_write_ms_50hz": {
            "all_writes": _p50_p99(at50.write_ms),
            "write_frame": _p50_p99(at50.frame_write_ms),
        },
        "rss_growth_1h": growth,
        "rss_300s_kb": at_300,
        "rss_3600s_kb": at_end,
    }


def _print_rate(r: RateResult) -> None:
    print(
        f"{r.rate_hz:5.0f} Hz  e2e {_pct(r.e2e_ms, 50):7.2f} / {_pct(r.e2e_ms, 99):7.2f} ms  "
        f"[wait step {_pct(r.wait_step_ms, 50):6.2f}  step {_pct(r.step_ms, 50):6.2f} "
        f"(p99 {_pct(r.step_ms, 99):6.2f})  wait loop {_pct(r.wait_send_ms, 50):6.2f}  "
        f"send {_pct(r.send_ms, 50):5.2f}]  steps {r.step_rate_hz:6.1f} Hz  "
        f"late {r.late_frames}/{r.frames} unconsumed {r.unconsumed_frames}  "
        f"writes {_pct(r.write_ms, 50):.3f} / {_pct(r.write_ms, 99):.3f} ms "
        f"(frames {_pct(r.frame_write_ms, 50):.3f} / {_pct(r.frame_write_ms, 99):.3f})  "
        f"e2e max {max(r.e2e_ms, default=math.nan):.2f} ms, gc {len(r.gc_ms)} "
        f"(max {max((ms for _, ms in r.gc_ms), default=0.0):.2f} ms)  "
        f"{'sustained' if r.sustained else 'NOT sustained'}",
        flush=True,
    )


def main() -> None:
    """Print the figures (``--recorder``: the recorder inline against background only)."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_daemon", description=__doc__)
    parser.add_argument("--recorder", action="store_true", help="compare the recorder inline / background")
    parser.add_argument("--rounds", type=int, default=2, help="alternating rounds of --recorder")
    parser.add_argument("--no-flights", action="store_true", help="--recorder without the daemon flights")
    args = parser.parse_args()
    if args.recorder:
        result = compare_recorders(args.rounds, daemon_flights=not args.no_flights)
        for key, value in result.items():
            print(f"{key}:")
            for name, figure in value.items():  # type: ignore[attr-defined]
                print(f"  {name:24s} {figure}")
        return
    print("rate     e2e median / p99   [medians of: wait for step, core step, wait for setpoint loop, send]")
    out = run(verbose=True)
    for key in (
        "e2e_ms",
        "e2e_ms_p99",
        "e2e_ms_max_50hz",
        "gc_pause_ms_max_50hz",
        "max_rate_hz",
        "rss_growth_1h",
        "rss_300s_kb",
        "rss_3600s_kb",
    ):
        print(f"{key:32s} {out[key]}")
    print(f"{'e2e_ms_by_rate':32s} {out['e2e_ms_by_rate']}")
    print(f"{'e2e_breakdown_ms_50hz':32s} {out['e2e_breakdown_ms_50hz']}")
    print("issue 7 targets: e2e ≤ 3 ms median, ≤ 8 ms p99 at 50 Hz; max rate ≥ 100 Hz")


if __name__ == "__main__":
    main()
