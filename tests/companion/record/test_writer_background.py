"""The recorder's writer thread: the inline bytes, in call order, bounded; no failure stops the flight."""

from __future__ import annotations

import errno
import itertools
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np
import pytest

from companion.control.setpoint import AttitudeSetpoint
from companion.io.autopilot import AutopilotState
from companion.measurements import BaroSample, Frame, ImuSample
from companion.record import (
    Direction,
    Recorder,
    RecorderState,
    RecorderStatus,
    Severity,
    log_info,
    read_log,
    schemas,
)
from companion.record.background import FrameEncoder
from tests.companion.record.test_writer import FillingDisk

HEARTBEAT_V2 = bytes.fromhex("fd0900000001bf000000000000001208000403aec6")
UNBOUNDED = {"max_queue_s": 1e9, "max_queue_bytes": 1 << 40}  # a queue that never drops


def _eventually(what: Callable[[], bool], timeout_s: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not what():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def _writes(seed: int, n: int = 400) -> list[Callable[[Recorder], object]]:
    """A seeded mix of every kind of write, refused ones and flushes included, at irregular times."""
    rng = np.random.default_rng(seed)
    images = [
        rng.integers(0, 256, (rng.integers(1, 120), rng.integers(1, 160)), dtype=np.uint8) for _ in range(6)
    ]
    big = rng.integers(0, 256, (480, 640), dtype=np.uint8)
    ops: list[Callable[[Recorder], object]] = [lambda r: r.write_config("law:\n  d_star_m: 2.0\n", 0)]
    t_ns = 0
    for k in range(n):
        t_ns += int(rng.integers(0, 30_000_000))
        t = t_ns
        kind = int(rng.integers(0, 14))
        if kind == 0:
            ops.append(lambda r, t=t, k=k: r.write_frame(Frame(k % 2, t / 1e9, images[k % 6], k), t))
        elif kind == 1:
            ops.append(lambda r, t=t, k=k: r.write_frame(Frame(0, t / 1e9, big, k), t))
        elif kind == 2:  # refused by the encoder (3-D): a record_dropped event, in order
            ops.append(lambda r, t=t: r.write_frame(Frame(3, t / 1e9, np.zeros((2, 2, 3), np.uint8)), t))
        elif kind == 3:
            sample = ImuSample(t / 1e9, rng.normal(size=3), rng.normal(size=3))
            ops.append(lambda r, t=t, s=sample: r.write_imu(s, t))
        elif kind == 4:
            ops.append(lambda r, t=t: r.write_baro(BaroSample(t / 1e9, 101_325.0 + t % 7, 20.5), t))
        elif kind == 5:
            state = AutopilotState(t / 1e9, True, bool(t % 2), "GUIDED_NOGPS", True, t / 1e9)
            ops.append(lambda r, t=t, s=state: r.write_autopilot_state(s, t))
        elif kind == 6:
            sp = AttitudeSetpoint(np.array([1.0, 0.0, 0.0, 0.0]), 0.5 + 1e-9 * (t % 1000), False, True)
            ops.append(lambda r, t=t, sp=sp: r.write_setpoint(sp, t))
        elif kind == 7:
            ops.append(lambda r, t=t: r.write_mavlink(Direction.SENT, HEARTBEAT_V2, t))
        elif kind == 8:
            ops.append(lambda r, t=t: r.write_mavlink(Direction.RECEIVED, b"\x01\x02", t, msg_type="X"))
        elif kind == 9:
            ops.append(lambda r, t=t: r.write_telemetry({"beta": t / 1e9, "flows": [[1.0, 2.0]]}, t))
        elif kind == 10:  # refused by its encoder on the caller's side (a record_dropped event, in order)
            bad = ImuSample(t / 1e9, "not a vector", np.zeros(3))  # type: ignore[arg-type]
            ops.append(lambda r, t=t, s=bad: r.write_imu(s, t))
        elif kind == 11:
            ops.append(lambda r, t=t, k=k: r.write_event("guard", f"step {k}", t, Severity.WARNING))
        elif kind == 12:
            ops.append(lambda r, t=t: r.write_raw("/copied", "foxglove.Log", b'{"x":1}', t))
        else:
            ops.append(lambda r: r.flush())
    return ops


@pytest.mark.parametrize(
    ("seed", "options"),
    [
        (0, {}),
        (1, {"chunk_duration_s": 0.05}),
        (2, {"chunk_size_bytes": 200_000}),
        (3, {"max_bytes": 3_000_000}),
    ],
)
def test_that_the_background_recorder_writes_the_inline_recorders_bytes(
    tmp_path: Path, seed: int, options: dict[str, Any]
) -> None:
    results = {}
    for background in (False, True):
        path = tmp_path / f"{background}.mcap"
        extra = {"background": True, **UNBOUNDED} if background else {}
        with Recorder(path, **options, **extra) as rec:
            for op in _writes(seed):
                op(rec)
        results[background] = (path.read_bytes(), rec.status())
    (inline_bytes, inline_status), (bg_bytes, bg_status) = results[False], results[True]
    assert bg_bytes == inline_bytes
    assert bg_status.state is inline_status.state
    assert (bg_status.messages, bg_status.dropped, bg_status.chunks, bg_status.bytes_written) == (
        inline_status.messages,
        inline_status.dropped,
        inline_status.chunks,
        inline_status.bytes_written,
    )
    if "max_bytes" in options:
        assert inline_status.state is RecorderState.STOPPED_SIZE_CAP  # the cap was exercised
    else:
        assert inline_status.state is RecorderState.CLOSED and inline_status.dropped > 0


def test_that_records_come_back_in_call_order_whatever_their_times(tmp_path: Path) -> None:
    path = tmp_path / "order.mcap"
    rng = np.random.default_rng(4)
    image = rng.integers(0, 256, (48, 64), dtype=np.uint8)
    expected: list[tuple[str, int]] = []
    with Recorder(path, background=True, **UNBOUNDED) as rec:
        for k in range(500):
            t_ns = int(rng.integers(0, 10**9))  # log times out of order on purpose
            if k % 3 == 0:
                assert rec.write_frame(Frame(k % 2, t_ns / 1e9, image, k), t_ns)
                expected.append((f"/camera/{k % 2}/image", t_ns))
            else:
                assert rec.write_event("e", str(k), t_ns)
                expected.append(("/events", t_ns))
    got = [(r.topic, r.log_time_ns) for r in read_log(path)]
    assert got == expected


class _File(FillingDisk):
    """``FillingDisk`` behind hooks: ``gate`` stalls every write (a slow or hung disk), ``delay_s``
    slows it, ``fail_after`` bytes raise ``error``; which threads wrote is kept."""

    def __init__(self, path: str, fail_after: int | None = None, error: BaseException | None = None) -> None:
        super().__init__(path, fail_after, error)
        self.gate = threading.Event()
        self.gate.set()
        self.delay_s = 0.0
        self.writer_threads: set[int] = set()

    def write(self, data: bytes) -> int:
        self.writer_threads.add(threading.get_ident())
        assert self.gate.wait(60.0)
        if self.delay_s:
            time.sleep(self.delay_s)
        return super().write(data)


def _opener(holder: list[_File], **kwargs: Any) -> Callable[[str], IO[bytes]]:
    def open_(path: str) -> IO[bytes]:
        holder.append(_File(path, **kwargs))
        return holder[-1]  # type: ignore[return-value]

    return open_


def test_that_the_file_work_runs_on_the_writer_thread(tmp_path: Path) -> None:
    files: list[_File] = []
    rec = Recorder(tmp_path / "t.mcap", background=True, opener=_opener(files))
    started_with = set(files[0].writer_threads)  # the header and channels, written at construction
    image = np.zeros((480, 640), np.uint8)
    for k in range(60):
        rec.write_frame(Frame(0, k * 0.02, image, k), k * 20_000_000)
    rec.close()
    assert started_with == {threading.get_ident()}
    assert files[0].writer_threads - started_with, "chunks are written by another thread"
    assert rec.state is RecorderState.CLOSED


def test_that_close_drains_the_queue_and_finishes_the_log(tmp_path: Path) -> None:
    path = tmp_path / "drain.mcap"
    files: list[_File] = []
    rec = Recorder(path, background=True, chunk_duration_s=0.1, opener=_opener(files), **UNBOUNDED)
    files[0].delay_s = 0.02  # a slow disk: the queue is long when close() is called
    image = np.random.default_rng(5).integers(0, 256, (120, 160), dtype=np.uint8)
    accepted = 0
    for k in range(300):
        t_ns = k * 5_000_000
        accepted += rec.write_imu(ImuSample(t_ns / 1e9, np.zeros(3), np.zeros(3)), t_ns)
        if k % 4 == 0:
            accepted += rec.write_frame(Frame(0, t_ns / 1e9, image, k), t_ns)
    assert rec.status().queued > 0  # the writer is behind: close has something to drain
    rec.close()
    status = rec.status()
    assert status.state is RecorderState.CLOSED and status.queued == 0 and status.dropped == 0
    assert status.messages == accepted  # every accepted write is in the log
    info = log_info(path)
    assert info.complete  # summary and footer written
    assert sum(c.messages for c in info.channels) == accepted
    assert not rec.write_imu(ImuSample(9.0, np.zeros(3), np.zeros(3)), 9 * 10**9)  # closed: a no-op
    rec.close()  # idempotent


def test_that_a_full_queue_drops_with_an_event_instead_of_blocking_or_growing(tmp_path: Path) -> None:
    path = tmp_path / "stalled.mcap"
    files: list[_File] = []
    max_queue_bytes = 3 * 640 * 480  # three frames
    rec = Recorder(
        path, background=True, opener=_opener(files), max_queue_s=0.2, max_queue_bytes=max_queue_bytes
    )
    files[0].gate.clear()  # the disk hangs
    image = np.zeros((480, 640), np.uint8)
    results: list[bool] = []
    slowest_s = 0.0
    for k in range(100):  # 2 s of log time at 50 Hz, while nothing reaches the disk
        t_ns = k * 20_000_000
        t0 = time.perf_counter()
        results.append(rec.write_frame(Frame(0, t_ns / 1e9, image, k), t_ns))
        slowest_s = max(slowest_s, time.perf_counter() - t0)
        assert not rec.write_imu(ImuSample(0.0, "?", np.zeros(3)), t_ns)  # type: ignore[arg-type]  # refused
        rec.flush()  # the health task's, every second: one waits in the queue, not one a call
        assert rec.status().queued_bytes <= max_queue_bytes  # bounded (frames, refusals, flushes)
    status = rec.status()
    assert rec.recording and status.state is RecorderState.RECORDING  # dropping is not stopping
    assert slowest_s < 0.5  # never waits for the disk (a generous bound: the disk is hung for good)
    assert results.count(False) > 50
    # the thread took the first frame, the first refusal (counted, reported) and the first flush,
    # and waits in its write; the queue's drops are counted at once, the later refusals once taken
    assert _eventually(lambda: rec.status().messages == 2)
    assert rec.status().dropped == results.count(False) + 1
    files[0].gate.set()  # the disk is back
    assert _eventually(lambda: rec.status().queued == 0)  # drained in a moment
    assert rec.status().dropped == results.count(False) + 100  # and the 100 refused samples
    assert rec.write_event("after", "the disk came back", 3 * 10**9)
    rec.close()
    log = list(read_log(path))
    frames = [r for r in log if r.topic == "/camera/0/image"]
    assert len(frames) == results.count(True)
    reports = [
        r
        for r in log
        if r.topic == "/events" and r.value.kind == "record_dropped" and "fell behind" in r.value.message
    ]
    assert reports, "the drops are in the log"
    counts = [int(r.value.message.split(" messages dropped")[0]) for r in reports]
    assert sum(counts) == results.count(False)  # every drop told, none twice
    assert all(b.log_time_ns - a.log_time_ns >= 10**9 for a, b in itertools.pairwise(reports))
    assert all("/camera/0/image" in r.value.message and r.value.severity is Severity.WARNING for r in reports)
    assert log[-1].topic == "/events" and log[-1].value.kind == "after"  # the report comes before


def test_that_the_queue_is_bounded_in_time_by_its_clock_not_by_log_time(tmp_path: Path) -> None:
    """A writer stalled past ``max_queue_s`` drops what comes; a gap in the inputs drops nothing."""
    files: list[_File] = []
    now = [0.0]
    rec = Recorder(
        tmp_path / "clock.mcap",
        background=True,
        opener=_opener(files),
        max_queue_s=0.5,
        queue_clock=lambda: now[0],
    )
    imu = ImuSample(0.0, np.zeros(3), np.zeros(3))
    assert rec.write_imu(imu, 0)
    assert rec.write_imu(imu, 3_600 * 10**9)  # an hour later in log time, at once on the clock: kept
    assert _eventually(lambda: rec.status().queued == 0)
    files[0].gate.clear()
    rec.flush()  # the writer blocks in this flush's write, with the queue empty behind it
    assert _eventually(lambda: rec.status().queued == 0)
    assert rec.write_imu(imu, 3_601 * 10**9)  # the queue's oldest record, put at 0.0 s
    now[0] = 0.4
    assert rec.write_imu(imu, 3_602 * 10**9)  # the oldest waits 0.4 s: within the bound
    now[0] = 0.6
    assert not rec.write_imu(imu, 3_603 * 10**9)  # 0.6 s: dropped
    assert rec.status().dropped == 1
    files[0].gate.set()
    assert _eventually(lambda: rec.status().queued == 0)
    assert rec.write_imu(imu, 3_604 * 10**9)  # room again (and the drop reported first)
    rec.close()
    got = [(r.topic, r.log_time_ns) for r in read_log(rec.path)]
    assert [t for topic, t in got if topic == "/imu"] == [
        0,
        3_600 * 10**9,
        3_601 * 10**9,
        3_602 * 10**9,
        3_604 * 10**9,
    ]
    assert ("/events", 3_604 * 10**9) in got


def test_that_a_frame_is_recorded_as_it_was_at_the_call(tmp_path: Path) -> None:
    path = tmp_path / "copy.mcap"
    files: list[_File] = []
    rec = Recorder(path, background=True, opener=_opener(files))
    files[0].gate.clear()  # nothing is encoded or written before the buffer is reused
    image = np.full((48, 64), 7, np.uint8)
    assert rec.write_frame(Frame(0, 1.0, image, 1), 10**9)
    image[:] = 99  # the camera reuses its buffer
    files[0].gate.set()
    rec.close()
    (record,) = [r for r in read_log(path) if r.topic == "/camera/0/image"]
    assert np.array_equal(record.value.image, np.full((48, 64), 7, np.uint8))


def _stop_recorder(
    tmp_path: Path, opener: Callable[[str], IO[bytes]] | None = None, **options: Any
) -> tuple[Recorder, list[tuple[RecorderStatus, int]], int]:
    """A background recorder fed frames until it stops: (it, its on_stop calls with their thread, last ok)."""
    stops: list[tuple[RecorderStatus, int]] = []
    rec = Recorder(
        tmp_path / "stop.mcap",
        background=True,
        chunk_duration_s=0.1,
        on_stop=lambda s: stops.append((s, threading.get_ident())),
        **({"opener": opener} if opener is not None else {}),
        **options,
    )
    image = np.random.default_rng(6).integers(0, 256, (48, 64), dtype=np.uint8)
    last_ok_ns = 0
    for k in range(3000):
        t_ns = k * 20_000_000
        if rec.write_frame(Frame(0, t_ns / 1e9, image, k), t_ns):
            last_ok_ns = t_ns
        if not rec.recording:
            break
        time.sleep(0.001)  # let the writer keep up: nothing dropped
    assert _eventually(lambda: rec.state is not RecorderState.RECORDING)
    return rec, stops, last_ok_ns


def test_that_a_full_disk_stops_background_recording_without_raising(tmp_path: Path) -> None:
    files: list[_File] = []
    enospc = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    rec, stops, last_ok_ns = _stop_recorder(tmp_path, _opener(files, fail_after=150_000, error=enospc))
    assert rec.state is RecorderState.STOPPED_DISK_FULL and not rec.recording
    assert "disk full" in rec.status().stop_reason
    assert not rec.write_event("x", "y", 10**12)  # a no-op now; on_stop is told here at the latest
    assert [s.state for s, _ in stops] == [RecorderState.STOPPED_DISK_FULL]
    assert stops[0][1] == threading.get_ident()  # on the caller's thread, not the writer's
    rec.flush()
    rec.close()  # still no exception
    assert rec.state is RecorderState.STOPPED_DISK_FULL
    log = read_log(rec.path)
    frames = list(log)
    assert log.status.recovered and frames
    # lost at most the open chunk (0.1 s) and the queue (max_queue_s, 0.5 s), and a frame or two
    assert frames[-1].log_time_ns >= last_ok_ns - 700_000_000


def test_that_any_other_oserror_stops_background_recording_and_says_so(tmp_path: Path) -> None:
    files: list[_File] = []
    eio = OSError(errno.EIO, os.strerror(errno.EIO))
    rec, stops, _ = _stop_recorder(tmp_path, _opener(files, fail_after=100_000, error=eio))
    rec.flush()
    assert rec.state is RecorderState.STOPPED_IO_ERROR
    assert "write failed" in rec.status().stop_reason and "Input/output error" in rec.status().stop_reason
    assert [s.state for s, _ in stops] == [RecorderState.STOPPED_IO_ERROR]
    rec.close()
    assert list(read_log(rec.path)), "what reached the file reads back"


def test_that_an_unexpected_error_in_the_writer_thread_stops_recording_not_the_caller(tmp_path: Path) -> None:
    files: list[_File] = []
    rec, stops, _ = _stop_recorder(tmp_path, _opener(files, fail_after=100_000, error=RuntimeError("bug")))
    rec.close()
    assert rec.state is RecorderState.STOPPED_IO_ERROR
    assert "writer failed" in rec.status().stop_reason and "bug" in rec.status().stop_reason
    assert [s.state for s, _ in stops] == [RecorderState.STOPPED_IO_ERROR]


def test_that_the_size_cap_stops_background_recording_with_an_event(tmp_path: Path) -> None:
    max_bytes = 400_000
    rec, stops, _ = _stop_recorder(tmp_path, max_bytes=max_bytes)
    assert rec.state is RecorderState.STOPPED_SIZE_CAP and "size cap" in rec.status().stop_reason
    rec.close()
    assert [s.state for s, _ in stops] == [RecorderState.STOPPED_SIZE_CAP]
    assert Path(rec.path).stat().st_size <= max_bytes
    info = log_info(rec.path)
    assert info.complete
    assert info.events[-1].event.kind == "recording_stopped"


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_that_a_real_enospc_from_dev_full_stops_background_recording() -> None:
    rec = Recorder("/dev/full", background=True)  # the kernel answers every write with ENOSPC
    rec.write_imu(ImuSample(0.0, np.zeros(3), np.zeros(3)), 0)
    rec.flush()
    rec.close()
    assert rec.state is RecorderState.STOPPED_DISK_FULL


def test_that_a_flush_reaches_the_file_while_recording(tmp_path: Path) -> None:
    path = tmp_path / "flushed.mcap"
    rec = Recorder(path, background=True, chunk_duration_s=5.0)
    for k in range(10):
        assert rec.write_imu(ImuSample(k * 0.005, np.zeros(3), np.zeros(3)), k * 5_000_000)
    rec.flush()  # inputs fell silent: the open chunk goes to the OS, no close
    assert _eventually(lambda: rec.status().queued == 0 and rec.status().chunks == 1)
    log = read_log(path)  # read by another reader while the recorder is open: the recovery path
    assert sum(r.topic == "/imu" for r in log) == 10
    rec.close()


@pytest.mark.parametrize(
    "image",
    [
        np.zeros((0, 0), np.uint8),
        np.zeros((1, 1), np.uint8),
        np.arange(2 * 5, dtype=np.uint8).reshape(2, 5),  # 10 bytes: not a multiple of 3
        np.random.default_rng(7).integers(0, 256, (480, 640), dtype=np.uint8),
        np.random.default_rng(8).integers(0, 256, (97, 131), dtype=np.uint8),
        np.random.default_rng(9).integers(0, 256, (64, 80), dtype=np.uint8)[:, ::2],  # not contiguous
        np.random.default_rng(10).integers(0, 256, (30, 40)).astype(np.float64),  # cast like the schema
    ],
)
def test_that_the_sliced_frame_encoder_writes_schemas_bytes(image: np.ndarray) -> None:
    pauses: list[int] = []
    encode = FrameEncoder(lambda: pauses.append(1), slice_bytes=3 * 1024)
    for k, t_s in enumerate((0.0, 1.5, 1234.000000001)):
        frame = Frame(k, t_s, image, seq=k + 10)
        assert encode(frame) == schemas.encode_frame(frame)
    if image.dtype == np.uint8 and image.flags.c_contiguous:
        assert len(pauses) >= 3 * (image.size // (3 * 1024))  # a pause after every slice


def test_that_the_sliced_frame_encoder_defers_to_the_schema_if_they_ever_differ(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    def changed(frame: Frame) -> bytes:
        return b'{"a new layout":1}'

    monkeypatch.setattr(schemas, "encode_frame", changed)
    encode = FrameEncoder(lambda: None)
    image = np.zeros((4, 4), np.uint8)
    assert encode(Frame(0, 0.0, image)) == changed(Frame(0, 0.0, image))
    assert encode(Frame(0, 1.0, image)) == changed(Frame(0, 1.0, image))


def test_that_bad_queue_bounds_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="queue"):
        Recorder(tmp_path / "a.mcap", background=True, max_queue_s=0.0)
    with pytest.raises(ValueError, match="queue"):
        Recorder(tmp_path / "b.mcap", background=True, max_queue_bytes=0)
