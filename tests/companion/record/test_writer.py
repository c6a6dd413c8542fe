"""The recorder: every record type round-trips, images are foxglove.RawImage, no failure stops the flight."""

from __future__ import annotations

import base64
import errno
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import IO, Any

import numpy as np
import pytest
from mcap.reader import make_reader

from companion.control.setpoint import AttitudeSetpoint
from companion.io.autopilot import AutopilotState
from companion.measurements import BaroSample, Frame, ImuSample
from companion.record import (
    ConfigRecord,
    Direction,
    EventRecord,
    LogRecord,
    MavlinkRecord,
    Recorder,
    RecorderState,
    Severity,
    TelemetryRecord,
    log_info,
    read_log,
)

HEARTBEAT_V2 = bytes.fromhex("fd0900000001bf000000000000001208000403aec6")
REPO = Path(__file__).resolve().parents[3]


def _same(a: Any, b: Any) -> bool:
    """Deep equality that treats numpy arrays by value and NaN as equal to NaN."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if hasattr(a, "__dataclass_fields__") and type(a) is type(b):
        return all(_same(getattr(a, f), getattr(b, f)) for f in a.__dataclass_fields__)
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b)


def _textured(height: int, width: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (height, width), dtype=np.uint8)


@pytest.mark.parametrize("background", [False, True], ids=["inline", "background"])
def test_that_every_record_type_round_trips(tmp_path: Path, background: bool) -> None:
    path = tmp_path / "all.mcap"
    ns = 1_000_000_000
    imu = ImuSample(1.000000001, np.array([0.1, -0.2, 1e-9]), np.array([0.0, 0.5, -9.80665]))
    imu_nan = ImuSample(1.5, np.array([math.nan, math.inf, -math.inf]), np.array([1.0, 2.0, 3.0]))
    baro = BaroSample(1.25, 101_325.125, 21.5)
    frame0 = Frame(0, 1.1, _textured(48, 64, 1), seq=7)
    frame1 = Frame(1, 1.1, _textured(30, 41, 2), seq=8)
    state = AutopilotState(1.3, True, True, "OFFBOARD", True, 1.2)
    state_none = AutopilotState(1.31, False, False, "", False, None)
    setpoint = AttitudeSetpoint(np.array([0.99, 0.01, -0.1, 0.05]), 0.55, True, False)
    telemetry = {
        "beta": 0.25,
        "flows": np.array([[1.0, 2.0], [3.0, 4.0]]),
        "ok": True,
        "name": "x",
        "nested": {"d": None},
    }
    with Recorder(path, background=background) as rec:
        assert rec.write_config("law:\n  d_star_m: 2.0\n", 0)
        assert not rec.write_config("second config is ignored", 1)
        assert rec.write_imu(imu, 1 * ns)
        assert rec.write_imu(imu_nan, 1 * ns + 1)
        assert rec.write_baro(baro, 1 * ns + 2)
        assert rec.write_frame(frame0, 1 * ns + 3)
        assert rec.write_frame(frame1, 1 * ns + 4)
        assert rec.write_autopilot_state(state, 1 * ns + 5)
        assert rec.write_autopilot_state(state_none, 1 * ns + 6)
        assert rec.write_setpoint(setpoint, 1 * ns + 7)
        assert rec.write_mavlink(Direction.SENT, HEARTBEAT_V2, 1 * ns + 8)
        assert rec.write_mavlink(Direction.RECEIVED, b"\x01\x02", 1 * ns + 9, msg_type="GARBAGE")
        assert rec.write_telemetry(telemetry, 1 * ns + 10)
        assert rec.write_event("engaged", "terrain following engaged", 1 * ns + 11, Severity.WARNING)
    expected = [
        LogRecord("/config", 0, ConfigRecord("law:\n  d_star_m: 2.0\n")),
        LogRecord("/imu", ns, imu),
        LogRecord("/imu", ns + 1, imu_nan),
        LogRecord("/baro", ns + 2, baro),
        LogRecord("/camera/0/image", ns + 3, frame0),
        LogRecord("/camera/1/image", ns + 4, frame1),
        LogRecord("/autopilot/state", ns + 5, state),
        LogRecord("/autopilot/state", ns + 6, state_none),
        LogRecord("/setpoint", ns + 7, setpoint),
        LogRecord("/mavlink/sent", ns + 8, MavlinkRecord(Direction.SENT, HEARTBEAT_V2, "HEARTBEAT", 0)),
        LogRecord(
            "/mavlink/received", ns + 9, MavlinkRecord(Direction.RECEIVED, b"\x01\x02", "GARBAGE", None)
        ),
        LogRecord(
            "/telemetry",
            ns + 10,
            TelemetryRecord(
                {
                    "beta": 0.25,
                    "flows": [[1.0, 2.0], [3.0, 4.0]],
                    "ok": True,
                    "name": "x",
                    "nested": {"d": None},
                }
            ),
        ),
        LogRecord("/events", ns + 11, EventRecord("engaged", "terrain following engaged", Severity.WARNING)),
    ]
    log = read_log(path)
    got = list(log)
    assert log.status.complete and log.status.undecodable == 0
    assert len(got) == len(expected)
    for g, e in zip(got, expected, strict=True):
        assert _same(g, e), (g, e)


@pytest.mark.parametrize("background", [False, True], ids=["inline", "background"])
def test_that_images_open_as_foxglove_raw_image(tmp_path: Path, background: bool) -> None:
    path = tmp_path / "img.mcap"
    image = _textured(48, 64, 3)
    with Recorder(path, background=background) as rec:
        rec.write_frame(Frame(2, 12.5, image, seq=3), 12_500_000_000)
    with path.open("rb") as f:
        reader = make_reader(f)
        messages = list(reader.iter_messages(topics=["/camera/2/image"]))
    assert len(messages) == 1
    schema, channel, message = messages[0]
    assert schema is not None
    assert schema.name == "foxglove.RawImage"  # the exact name Foxglove's Image panel looks for
    assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
    props = json.loads(schema.data)["properties"]
    for name in ("timestamp", "frame_id", "width", "height", "encoding", "step", "data"):
        assert name in props
    assert props["data"]["contentEncoding"] == "base64"
    body = json.loads(message.data)
    assert body["timestamp"] == {"sec": 12, "nsec": 500_000_000}
    assert (body["width"], body["height"], body["step"], body["encoding"]) == (64, 48, 64, "mono8")
    assert isinstance(body["frame_id"], str)
    assert base64.b64decode(body["data"]) == image.tobytes()


@pytest.mark.parametrize("background", [False, True], ids=["inline", "background"])
def test_that_events_are_foxglove_log_messages(tmp_path: Path, background: bool) -> None:
    path = tmp_path / "ev.mcap"
    with Recorder(path, background=background) as rec:
        rec.write_event("guard", "clearance below floor", 3_000_000_001, Severity.ERROR)
    with path.open("rb") as f:
        schema, _, message = next(iter(make_reader(f).iter_messages(topics=["/events"])))
    assert schema is not None and schema.name == "foxglove.Log"
    body = json.loads(message.data)
    assert body == {
        "timestamp": {"sec": 3, "nsec": 1},
        "level": 4,
        "message": "clearance below floor",
        "name": "guard",
        "file": "",
        "line": 0,
    }


def test_that_the_size_cap_stops_recording_with_an_event_and_no_exception(tmp_path: Path) -> None:
    path = tmp_path / "cap.mcap"
    max_bytes = 400_000
    stops: list[RecorderState] = []
    image = _textured(48, 64, 4)
    rec = Recorder(path, max_bytes=max_bytes, on_stop=lambda s: stops.append(s.state))
    accepted = 0
    for k in range(2000):
        t_ns = k * 5_000_000
        ok = rec.write_frame(Frame(0, t_ns / 1e9, image, k), t_ns)
        ok = rec.write_imu(ImuSample(t_ns / 1e9, np.zeros(3), np.zeros(3)), t_ns) and ok
        accepted += ok
        if not rec.recording:
            break
    assert rec.state is RecorderState.STOPPED_SIZE_CAP and stops == [RecorderState.STOPPED_SIZE_CAP]
    assert "size cap" in rec.status().stop_reason
    assert not rec.write_imu(ImuSample(99.0, np.zeros(3), np.zeros(3)), 99 * 10**9)  # a no-op now
    rec.close()  # still no exception
    assert 0 < accepted < 2000
    assert path.stat().st_size <= max_bytes
    info = log_info(path)
    assert info.complete  # the recorder finished the file properly when it stopped
    assert info.events[-1].event.kind == "recording_stopped"
    assert info.events[-1].event.severity is Severity.ERROR


class FillingDisk:
    """A file object that accepts ``capacity`` bytes (None: any) and then fails like a full disk
    (simulated ENOSPC), or raises ``error``; a real disk takes what fits."""

    def __init__(self, path: str, capacity: int | None, error: BaseException | None = None) -> None:
        self._f: IO[bytes] = open(path, "wb")  # noqa: SIM115 - closed by close()
        self._capacity = capacity
        self._error = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)) if error is None else error
        self._written = 0

    def write(self, data: bytes) -> int:
        if self._capacity is not None and self._written + len(data) > self._capacity:
            self._f.write(bytes(data[: max(self._capacity - self._written, 0)]))
            self._written = self._capacity
            raise self._error
        self._written += len(data)
        return self._f.write(data)

    def tell(self) -> int:
        return self._written

    def flush(self) -> None:
        self._f.flush()

    def fileno(self) -> int:
        return self._f.fileno()

    def close(self) -> None:
        self._f.close()


def test_that_a_full_disk_stops_recording_without_raising_simulated_enospc(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    rec = Recorder(path, chunk_duration_s=0.1, opener=lambda p: FillingDisk(p, 150_000))  # type: ignore[arg-type,return-value]
    image = _textured(48, 64, 5)
    last_ok_ns = 0
    for k in range(1000):
        t_ns = k * 20_000_000
        ok = rec.write_frame(Frame(0, t_ns / 1e9, image, k), t_ns)
        if ok:
            last_ok_ns = t_ns
        if not rec.recording:
            break
    assert rec.state is RecorderState.STOPPED_DISK_FULL
    assert "disk full" in rec.status().stop_reason
    assert not rec.write_event("x", "y", 10**12)
    rec.close()
    log = read_log(path)
    frames = list(log)
    assert log.status.recovered and log.status.stopped_at is not None
    assert frames, "the chunks written before the disk filled are recovered"
    assert frames[-1].log_time_ns >= last_ok_ns - 200_000_000  # lost at most ~ one chunk (0.1 s) + a write


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_that_a_real_enospc_from_dev_full_stops_recording_without_raising() -> None:
    rec = Recorder("/dev/full")  # the kernel answers every write with ENOSPC
    rec.write_imu(ImuSample(0.0, np.zeros(3), np.zeros(3)), 0)
    rec.flush()
    rec.close()
    assert rec.state is RecorderState.STOPPED_DISK_FULL


# a throughput against the wall clock: in the tier that never runs beside a CPU-bound test (Makefile)
@pytest.mark.integration
@pytest.mark.parametrize("background", [False, True], ids=["inline", "background"])
def test_that_recording_keeps_up_with_two_vga_cameras_at_50_hz_and_imu_at_200_hz(
    tmp_path: Path, background: bool
) -> None:
    path = tmp_path / "rate.mcap"
    # worst case for compression: every frame different, uniformly random pixels
    pool = np.random.default_rng(6).integers(0, 256, 480 * 640 * 100, dtype=np.uint8)
    images = [pool[i * 480 * 640 : (i + 1) * 480 * 640].reshape(480, 640) for i in range(100)]
    imu = ImuSample(0.0, np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.0, -9.81]))
    duration_s = 1.0
    t0 = time.perf_counter()
    # background: an unbounded queue, the figure is the writer thread's throughput (close drains it)
    options = {"background": True, "max_queue_s": 1e9, "max_queue_bytes": 1 << 40} if background else {}
    with Recorder(path, **options) as rec:  # type: ignore[arg-type]
        for k in range(round(200 * duration_s)):
            t_ns = k * 5_000_000
            rec.write_imu(imu, t_ns)
            if k % 4 == 0:
                rec.write_frame(Frame(0, t_ns / 1e9, images[(k // 2) % 100], k), t_ns)
                rec.write_frame(Frame(1, t_ns / 1e9, images[(k // 2 + 1) % 100], k), t_ns)
    elapsed = time.perf_counter() - t0
    factor = duration_s / elapsed
    print(
        f"\nrecording 2x640x480 @ 50 Hz + IMU @ 200 Hz ({'background' if background else 'inline'}): "
        f"{factor:.2f}x real time "
        f"({elapsed * 1000:.0f} ms per second of flight, {path.stat().st_size / 1e6:.1f} MB/s)"
    )
    assert rec.state is RecorderState.CLOSED and rec.status().dropped == 0
    assert factor > 1.0


KILL_CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from companion.measurements import Frame, ImuSample
    from companion.record import Recorder
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (480, 640), dtype=np.uint8) for _ in range(2)]
    rec = Recorder(sys.argv[1], chunk_duration_s=0.5, background=sys.argv[2] == "background")
    print("ready", flush=True)
    k = 0
    start = time.monotonic_ns()
    while True:
        t_ns = time.monotonic_ns()
        rec.write_imu(ImuSample(t_ns / 1e9, np.zeros(3), np.zeros(3)), t_ns)
        if k % 4 == 0:
            rec.write_frame(Frame(0, t_ns / 1e9, images[0], k), t_ns)
            rec.write_frame(Frame(1, t_ns / 1e9, images[1], k), t_ns)
        k += 1
        next_ns = start + k * 5_000_000
        delay = (next_ns - time.monotonic_ns()) / 1e9
        if delay > 0:
            time.sleep(delay)
    """
)


@pytest.mark.integration
@pytest.mark.parametrize("mode", ["inline", "background"])
def test_that_a_log_killed_with_sigkill_reads_back_to_within_a_second(tmp_path: Path, mode: str) -> None:
    """Background: the queue (0.5 s at most) and the open chunk (0.5 s) are what a kill may take."""
    path = tmp_path / "killed.mcap"
    child = subprocess.Popen(
        [sys.executable, "-c", KILL_CHILD, str(path), mode],
        stdout=subprocess.PIPE,
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == b"ready"
        time.sleep(3.0)
        kill_ns = time.monotonic_ns()  # CLOCK_MONOTONIC is shared by both processes
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=10)
    assert child.returncode == -signal.SIGKILL
    log = read_log(path)
    records = list(log)
    assert log.status.recovered
    last_ns = max(r.log_time_ns for r in records)
    first_ns = min(r.log_time_ns for r in records)
    lost_s = (kill_ns - last_ns) / 1e9
    print(
        f"\n{mode}: kill -9 after {(kill_ns - first_ns) / 1e9:.2f} s of recording: {len(records)} records "
        f"read back, last one {lost_s:.3f} s before the kill; reader stopped: {log.status.reason}"
    )
    assert lost_s < 1.0
    assert sum(r.topic == "/imu" for r in records) > 200 * 1.5  # most of the ~3 s of IMU is there
