"""Camera sources: one contract run against every implementation (SITL stream, MCAP replay, V4L2 via OpenCV).

The contract: frames carry the configured camera index and a 2-D uint8 image of the configured
size, seq strictly increases and stamps never go back per camera, stamps are on the given clock
(no earlier than the source was opened, no later than the frame was received), ``close()``
releases the connection, file or device and is idempotent, and a source that cannot be opened or
read is a ``CameraError`` naming it. The V4L2 class runs here on a small video file through
OpenCV's default backend; the ``v4l2://`` product path (``cv2.CAP_V4L2``) runs on ``/dev/video0``
where this machine has one.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import re
import socket
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import yaml
from hypothesis import given
from hypothesis import strategies as st
from numpy.typing import NDArray

from companion.config import CameraConfig, config_from_dict
from companion.daemon import Daemon
from companion.errors import CompanionError
from companion.io.camera_source import (
    CameraError,
    CameraSource,
    CaptureBackend,
    McapCameraSource,
    SitlCameraSource,
    V4l2CameraSource,
    kernel_stamp_s,
    open_camera_source,
)
from companion.io.frame_stream import FrameStreamServer, StreamFrame
from companion.measurements import Frame, ImuSample
from companion.record import Recorder
from tests.readiness import run

ROOT = Path(__file__).resolve().parents[3]
W, H = 64, 48
FRAME_PERIOD_S = 0.01
LATENCY_S = 0.004  # recorded arrival minus exposure in the test logs
EPS_S = 1e-3


def camera(name: str, width: int = W, height: int = H, rate_hz: float = 50.0) -> CameraConfig:
    """A configured camera (the source URL is not used by the classes themselves)."""
    return CameraConfig(
        name=name, source="test://", width_px=width, height_px=height, hfov_deg=60.0, rate_hz=rate_hz
    )


def pattern(seq: int, camera_id: int = 0, width: int = W, height: int = H) -> NDArray[np.uint8]:
    """A mono8 image that depends on the pixel position, the frame and the camera."""
    y, x = np.mgrid[0:height, 0:width]
    return ((x * 3 + y * 5 + seq * 17 + camera_id * 101) % 256).astype(np.uint8)


def shifted_clock() -> float:
    """A companion clock that is not ``time.monotonic`` (the stamps must follow it)."""
    return time.monotonic() + 10_000.0


def holds_file(path: Path) -> bool:
    """Whether this process has ``path`` open."""
    target = os.path.realpath(path)
    for fd in os.listdir("/proc/self/fd"):
        with contextlib.suppress(OSError):
            if os.readlink(f"/proc/self/fd/{fd}") == target:
                return True
    return False


def free_tcp_port() -> int:
    """A loopback TCP port nobody listens on."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def write_log(
    path: Path, n_frames: int, camera_ids: tuple[int, ...] = (0, 1), **recorder: Any
) -> list[Frame]:
    """A flight log as the daemon records it: frames of each camera, IMU samples between them."""
    written = []
    t0_s = 1000.0
    with Recorder(path, **recorder) as rec:
        for k in range(n_frames):
            t_s = t0_s + k * FRAME_PERIOD_S
            imu = ImuSample(t_s, np.zeros(3), np.array([0.0, 0.0, -9.81]))
            rec.write_imu(imu, round(t_s * 1e9))
            for cid in camera_ids:
                frame = Frame(cid, t_s, pattern(k, cid), k)
                assert rec.write_frame(frame, round((t_s + LATENCY_S) * 1e9))
                written.append(frame)
    return written


def write_video(path: Path, n_frames: int, width: int = W, height: int = H) -> None:
    """A small MJPG video (what opencv-python-headless can write without extra codecs)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (width, height))
    assert writer.isOpened()
    for k in range(n_frames):
        writer.write(cv2.cvtColor(pattern(k, 0, width, height), cv2.COLOR_GRAY2BGR))
    writer.release()


# ------------------------------------------------------------------------------------------ the cases

Opened = tuple[CameraSource, Callable[[], bool]]  # the source, and whether it holds its resource


@dataclass
class Case:
    """One implementation under the contract."""

    name: str
    clock: Callable[[], float]
    cameras: list[tuple[int, CameraConfig]]  # (config index, settings) the source serves
    open: Callable[[], AbstractAsyncContextManager[Opened]]
    open_broken: Callable[[], Awaitable[object]]  # opens and reads a source that cannot work
    broken_names: str  # what the error must name


async def first_frame(source: CameraSource) -> Frame:
    """The first frame a source gives."""
    async with contextlib.aclosing(source.frames()) as frames:
        async for frame in frames:
            return frame
    raise AssertionError("the source gave no frame")


async def read_all(source: CameraSource) -> list[Frame]:
    """Every frame until the source ends (or raises)."""
    return [frame async for frame in source.frames()]


def sitl_case() -> Case:
    cameras = [(1, camera("down")), (3, camera("forward", 48, 32))]

    @asynccontextmanager
    async def opened() -> AsyncIterator[Opened]:
        async with FrameStreamServer("127.0.0.1", 0, max_queued_frames=8) as server:
            source = open_camera_source(f"sitl://127.0.0.1:{server.port}", cameras, time.monotonic)

            async def publish() -> None:
                await server.wait_for_clients(1, timeout_s=3.0)
                for k in range(1000):
                    for stream_id, (_, c) in enumerate([*cameras, (9, camera("unconfigured"))]):
                        image = pattern(k, stream_id, c.width_px, c.height_px)
                        server.publish(StreamFrame(stream_id, k, time.monotonic_ns(), image))
                    await asyncio.sleep(FRAME_PERIOD_S)

            async with asyncio.TaskGroup() as tg:
                task = tg.create_task(publish())
                try:
                    yield source, lambda: server.stats.clients > 0
                finally:
                    task.cancel()
                    await source.close()

    async def broken() -> object:
        source = SitlCameraSource("127.0.0.1", free_tcp_port(), cameras, max_silence_s=0.3)
        return await first_frame(source)

    return Case("sitl", time.monotonic, cameras, opened, broken, "sitl://127.0.0.1:")


def mcap_case(tmp_path: Path) -> Case:
    log = tmp_path / "flight.mcap"
    write_log(log, 8, camera_ids=(0, 1, 2))
    cameras = [(0, camera("down")), (1, camera("forward"))]  # camera 2 is recorded, not configured

    @asynccontextmanager
    async def opened() -> AsyncIterator[Opened]:
        source = open_camera_source(f"mcap://{log}", cameras, shifted_clock)
        try:
            yield source, lambda: holds_file(log)
        finally:
            await source.close()

    async def broken() -> object:
        return await first_frame(
            open_camera_source(f"mcap://{tmp_path}/missing.mcap", cameras, time.monotonic)
        )

    return Case("mcap", shifted_clock, cameras, opened, broken, f"{tmp_path}/missing.mcap")


def video_case(tmp_path: Path) -> Case:
    video = tmp_path / "camera.avi"
    write_video(video, 12)
    cameras = [(2, camera("down"))]

    @asynccontextmanager
    async def opened() -> AsyncIterator[Opened]:
        source = V4l2CameraSource(str(video), 2, cameras[0][1], shifted_clock, backend=CaptureBackend.ANY)
        try:
            yield source, lambda: holds_file(video)
        finally:
            await source.close()

    async def broken() -> object:
        missing = str(tmp_path / "unplugged.avi")
        return V4l2CameraSource(missing, 2, cameras[0][1], time.monotonic, backend=CaptureBackend.ANY)

    return Case("v4l2-file", shifted_clock, cameras, opened, broken, str(tmp_path / "unplugged.avi"))


@pytest.fixture(params=["sitl", "mcap", "v4l2-file"])
def case(request: pytest.FixtureRequest, tmp_path: Path) -> Case:
    """Each implementation this machine can run."""
    if request.param == "sitl":
        return sitl_case()
    if request.param == "mcap":
        return mcap_case(tmp_path)
    return video_case(tmp_path)


# ------------------------------------------------------------------------------------------ the contract


def check_frames(
    got: list[tuple[Frame, float]], cameras: list[tuple[int, CameraConfig]], t_open_s: float
) -> None:
    """The contract on frames received at the given clock times."""
    configured = dict(cameras)
    assert {f.camera_id for f, _ in got} == set(configured), "every configured camera, only those"
    last: dict[int, Frame] = {}
    for frame, t_received_s in got:
        c = configured[frame.camera_id]
        assert isinstance(frame.image, np.ndarray)
        assert frame.image.dtype == np.uint8
        assert frame.image.shape == (c.height_px, c.width_px)
        assert t_open_s - EPS_S <= frame.t_stamp_s <= t_received_s + EPS_S, "stamped on the given clock"
        prev = last.get(frame.camera_id)
        if prev is not None:
            assert frame.seq > prev.seq
            assert frame.t_stamp_s >= prev.t_stamp_s
        last[frame.camera_id] = frame


def test_that_frames_follow_the_contract(case: Case) -> None:
    async def scenario() -> tuple[list[tuple[Frame, float]], float]:
        t_open_s = case.clock()
        got: list[tuple[Frame, float]] = []
        async with case.open() as (source, _), contextlib.aclosing(source.frames()) as frames:
            async for frame in frames:
                got.append((frame, case.clock()))
                counts = [sum(f.camera_id == i for f, _ in got) for i, _ in case.cameras]
                if min(counts) >= 4:
                    break
        return got, t_open_s

    got, t_open_s = run(scenario())
    check_frames(got, case.cameras, t_open_s)


def test_that_close_releases_and_is_idempotent(case: Case) -> None:
    async def scenario() -> None:
        async with case.open() as (source, held):
            await first_frame(source)
            assert held()
            await source.close()
            for _ in range(200):  # a peer sees the connection go a moment later
                if not held():
                    break
                await asyncio.sleep(0.01)
            else:
                raise AssertionError("still held 2 s after close()")
            await source.close()
            assert await read_all(source) == [], "a closed source gives no frame"

    run(scenario())


def test_that_a_source_that_cannot_work_says_which(case: Case) -> None:
    with pytest.raises(CameraError, match=re.escape(case.broken_names)):
        run(case.open_broken())


# ------------------------------------------------------------------------------------------ replay


def test_that_replay_keeps_the_recorded_frames_and_spacing_on_the_given_clock(tmp_path: Path) -> None:
    written = write_log(tmp_path / "flight.mcap", 10)
    source = McapCameraSource(
        tmp_path / "flight.mcap", [(0, camera("a")), (1, camera("b"))], lambda: 500.0, realtime=False
    )
    got = run(read_all(source))
    assert [(f.camera_id, f.seq) for f in got] == [(f.camera_id, f.seq) for f in written]
    for frame, recorded in zip(got, written, strict=True):
        np.testing.assert_array_equal(frame.image, recorded.image)
        assert frame.t_stamp_s == pytest.approx(500.0 + recorded.t_stamp_s - 1000.0, abs=1e-9)


def test_that_realtime_replay_delivers_each_frame_at_its_recorded_arrival(tmp_path: Path) -> None:
    write_log(tmp_path / "flight.mcap", 6, camera_ids=(0,))
    source = McapCameraSource(tmp_path / "flight.mcap", [(0, camera("a"))], time.monotonic)

    async def scenario() -> list[tuple[Frame, float]]:
        return [(f, time.monotonic()) async for f in source.frames()]

    t0 = time.monotonic()
    got = run(scenario())
    assert len(got) == 6
    for frame, t_received_s in got:
        assert t_received_s >= frame.t_stamp_s + LATENCY_S - EPS_S
    assert got[-1][1] - t0 >= 5 * FRAME_PERIOD_S + LATENCY_S - EPS_S
    assert got[-1][1] - t0 < 2.0


@pytest.mark.parametrize("damage", ["cut", "flipped", "zeroed"])
def test_that_a_damaged_log_gives_the_frames_before_the_damage_then_a_clear_error(
    tmp_path: Path, damage: str
) -> None:
    log = tmp_path / "flight.mcap"
    written = write_log(log, 40, camera_ids=(0,), chunk_duration_s=0.05)
    data = bytearray(log.read_bytes())
    at = len(data) * 6 // 10
    if damage == "cut":
        data = data[:at]
    elif damage == "flipped":
        data[at : at + 64] = bytes(b ^ 0xFF for b in data[at : at + 64])
    else:
        data[at:] = bytes(len(data) - at)
    log.write_bytes(bytes(data))
    source = McapCameraSource(log, [(0, camera("a"))], time.monotonic, realtime=False)
    got: list[Frame] = []

    async def scenario() -> None:
        async for frame in source.frames():
            got.append(frame)

    with pytest.raises(CameraError, match=rf"{re.escape(str(log))}: log cut or damaged at byte \d+") as err:
        run(scenario())
    assert 0 < len(got) < len(written), "the readable frames before the damage, not more"
    assert [f.seq for f in got] == list(range(len(got)))
    for frame, recorded in zip(got, written, strict=False):
        np.testing.assert_array_equal(frame.image, recorded.image)
    assert f"{len(got)} frames read before it" in str(err.value)
    run(source.close())
    assert not holds_file(log)


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        (b"", "log cut or damaged at byte 0 .*cut inside the magic"),
        (b"not a log at all" * 10, "at byte 0: not an MCAP file"),
        (None, "is a directory"),
    ],
)
def test_that_a_file_that_is_not_a_log_is_a_clear_error(
    tmp_path: Path, content: bytes | None, problem: str
) -> None:
    path = tmp_path / "notes.mcap"
    if content is None:
        path.mkdir()
    else:
        path.write_bytes(content)

    async def scenario() -> list[Frame]:
        source = open_camera_source(f"mcap://{path}", [(0, camera("a"))], time.monotonic, realtime=False)
        try:
            return await read_all(source)
        finally:
            await source.close()

    with pytest.raises(CameraError, match=rf"camera source mcap://{re.escape(str(path))}: {problem}"):
        run(scenario())


def test_that_a_recorded_frame_of_another_size_is_a_clear_error(tmp_path: Path) -> None:
    write_log(tmp_path / "flight.mcap", 3, camera_ids=(0,))
    source = McapCameraSource(tmp_path / "flight.mcap", [(0, camera("down", 80, 60))], time.monotonic)
    with pytest.raises(CameraError, match="'down': frames are 64×48 pixels, the config says 80×60"):
        run(read_all(source))
    run(source.close())


# ------------------------------------------------------------------------------------------ SITL stream


def test_that_a_streamed_frame_of_another_size_is_a_clear_error() -> None:
    async def scenario() -> None:
        async with FrameStreamServer("127.0.0.1", 0) as server:
            source = SitlCameraSource("127.0.0.1", server.port, [(0, camera("down"))])

            async def publish() -> None:
                await server.wait_for_clients(1, timeout_s=3.0)
                server.publish(StreamFrame(0, 0, time.monotonic_ns(), pattern(0, 0, 32, 24)))

            try:
                async with asyncio.TaskGroup() as tg:
                    tg.create_task(publish())
                    await first_frame(source)
            finally:
                await source.close()

    with pytest.raises(ExceptionGroup) as group:
        run(scenario())
    (err,) = group.value.exceptions
    assert isinstance(err, CameraError)
    assert "sitl://127.0.0.1:" in str(err)
    assert "frames are 32×24 pixels, the config says 64×48" in str(err)


def test_that_a_restarted_sender_keeps_seq_increasing_and_a_stale_frame_is_dropped() -> None:
    t0_ns = time.monotonic_ns()
    sent = [(5, 0), (6, 10), (0, 20), (1, 15), (1, 30)]  # (seq, ms after t0): restart, stale, fresh

    async def scenario() -> list[Frame]:
        async with FrameStreamServer("127.0.0.1", 0, max_queued_frames=8) as server:
            source = SitlCameraSource("127.0.0.1", server.port, [(0, camera("down"))])

            async def publish() -> None:
                await server.wait_for_clients(1, timeout_s=3.0)
                for seq, ms in sent:
                    server.publish(StreamFrame(0, seq, t0_ns + ms * 1_000_000, pattern(seq)))

            got: list[Frame] = []
            try:
                async with asyncio.TaskGroup() as tg:
                    tg.create_task(publish())
                    async with contextlib.aclosing(source.frames()) as frames:
                        async for frame in frames:
                            got.append(frame)
                            if len(got) == 4:
                                break
            finally:
                await source.close()
            assert source.dropped == 1
            return got

    got = run(scenario())
    assert [f.seq for f in got] == [5, 6, 7, 8]
    assert [round((f.t_stamp_s * 1e9 - t0_ns) / 1e6) for f in got] == [0, 10, 20, 30]


# ------------------------------------------------------------------------------------------ V4L2


def test_that_a_missing_device_is_a_clear_error() -> None:
    with pytest.raises(CameraError, match=r"v4l2:///dev/video-unplugged: no such device"):
        open_camera_source("v4l2:///dev/video-unplugged", [(0, camera("down"))], time.monotonic)


def test_that_a_device_that_is_not_a_camera_is_a_clear_error() -> None:
    with pytest.raises(CameraError, match=r"v4l2:///dev/null: cannot open it"):
        open_camera_source("v4l2:///dev/null", [(0, camera("down"))], time.monotonic)


def test_that_a_video_of_another_size_is_a_clear_error(tmp_path: Path) -> None:
    write_video(tmp_path / "camera.avi", 3, 32, 24)
    with pytest.raises(CameraError, match="'down': delivers 32×24 pixels, the config says 64×48"):
        V4l2CameraSource(
            str(tmp_path / "camera.avi"), 0, camera("down"), time.monotonic, backend=CaptureBackend.ANY
        )


def test_that_the_end_of_a_video_is_a_clear_error_after_its_frames(tmp_path: Path) -> None:
    write_video(tmp_path / "camera.avi", 5)
    source = V4l2CameraSource(
        str(tmp_path / "camera.avi"), 0, camera("down"), time.monotonic, backend=CaptureBackend.ANY
    )
    got: list[Frame] = []

    async def scenario() -> None:
        try:
            async for frame in source.frames():
                got.append(frame)
        finally:
            await source.close()

    with pytest.raises(CameraError, match="end of the video"):
        run(scenario())
    assert [f.seq for f in got] == [1, 2, 3, 4, 5]
    assert float(np.abs(got[0].image.astype(float) - pattern(0)).mean()) < 8.0, "the picture, in grey"
    assert source.arrival_stamped == 5, "a video's POS_MSEC is a media position, not a kernel timestamp"


@given(
    # below the 1 s bound by more than the rounding of a stamp in milliseconds 10⁶ s after boot
    age_s=st.floats(0.0, 0.99),
    monotonic_s=st.floats(2.0, 1e6),
    clock_offset_s=st.floats(-1e6, 1e6),
)
def test_that_a_kernel_timestamp_is_moved_onto_the_companion_clock_by_its_age(
    age_s: float, monotonic_s: float, clock_offset_s: float
) -> None:
    """A frame the driver stamped ``age_s`` before the hand-over is ``age_s`` before it on any clock."""
    t_handed_s = monotonic_s + clock_offset_s
    pos_msec = (monotonic_s - age_s) * 1e3
    stamp = kernel_stamp_s(pos_msec, t_handed_s, monotonic_s)
    assert stamp is not None
    assert stamp == pytest.approx(t_handed_s - age_s, abs=1e-6 + 1e-12 * abs(t_handed_s))


@pytest.mark.parametrize(
    ("pos_msec", "why"),
    [
        (0.0, "OpenCV's value before the first frame"),
        (float("nan"), "not a number"),
        (101_000.5, "after the hand-over: a clock that is not CLOCK_MONOTONIC"),
        (98_000.0, "2 s old: a driver stamping on another clock, or a stale buffer"),
        (1.7e12, "CLOCK_REALTIME in ms: a driver without V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC"),
    ],
)
def test_that_an_unbelievable_kernel_timestamp_leaves_the_hand_over_stamp(pos_msec: float, why: str) -> None:
    assert kernel_stamp_s(pos_msec, 5.0, 100.0) is None, why


def _device_size(device: str) -> tuple[int, int] | None:
    cap = cv2.VideoCapture(device, cv2.CAP_V4L2)
    try:
        ok, image = cap.read()
        return (int(image.shape[1]), int(image.shape[0])) if ok and image is not None else None
    finally:
        cap.release()


@pytest.mark.skipif(not os.path.exists("/dev/video0"), reason="no V4L2 device /dev/video0 on this machine")
def test_that_a_real_v4l2_device_follows_the_contract() -> None:
    size = _device_size("/dev/video0")
    if size is None:
        pytest.skip("/dev/video0 exists but gives no frame (busy, or not a capture device)")
    cameras = [(0, camera("down", size[0], size[1], rate_hz=30.0))]

    async def scenario() -> tuple[list[tuple[Frame, float]], float]:
        t_open_s = shifted_clock()
        source = open_camera_source("v4l2:///dev/video0", cameras, shifted_clock)
        got: list[tuple[Frame, float]] = []
        try:
            async with contextlib.aclosing(source.frames()) as frames:
                async for frame in frames:
                    got.append((frame, shifted_clock()))
                    if len(got) == 5:
                        break
        finally:
            await source.close()
            await source.close()
        return got, t_open_s

    got, t_open_s = run(scenario(), timeout_s=15.0)
    check_frames(got, cameras, t_open_s)


# ------------------------------------------------------------------------------------------ the factory


@pytest.mark.parametrize(
    "url",
    [
        "",
        "/dev/video0",
        "rtsp://camera.local/stream",
        "sitl://127.0.0.1",
        "sitl://:5600",
        "sitl://127.0.0.1:99999",
        "sitl://127.0.0.1:port",
        "v4l2://dev/video0",
        "mcap://",
    ],
)
def test_that_a_bad_url_is_a_clear_error(url: str) -> None:
    with pytest.raises(CameraError, match=rf"camera source {re.escape(url)}: .*expected") as err:
        open_camera_source(url, [(0, camera("down"))], time.monotonic)
    assert isinstance(err.value, CompanionError)


def test_that_two_cameras_cannot_share_one_v4l2_device() -> None:
    with pytest.raises(CameraError, match="'down', 'forward' all name it"):
        open_camera_source("v4l2:///dev/null", [(0, camera("down")), (1, camera("forward"))], time.monotonic)


def test_that_the_factory_picks_the_source_by_url(tmp_path: Path) -> None:
    write_log(tmp_path / "flight.mcap", 1)
    cams = [(0, camera("down"))]
    sources = [
        open_camera_source("sitl://127.0.0.1:5600", cams, time.monotonic),
        open_camera_source("sitl://[::1]:5600", cams, time.monotonic),
        open_camera_source(f"mcap://{tmp_path}/flight.mcap", cams, time.monotonic),
    ]
    assert [type(s) for s in sources] == [SitlCameraSource, SitlCameraSource, McapCameraSource]
    assert isinstance(sources[1], SitlCameraSource) and sources[1].url == "sitl://[::1]:5600"
    for s in sources:
        run(s.close())


def daemon_with_cameras(tmp_path: Path, sources: list[str]) -> Daemon:
    """A daemon (not run) whose cameras name ``sources``."""
    cfg = yaml.safe_load((ROOT / "configs" / "sitl-px4.yaml").read_text())
    template = cfg["cameras"][0]
    cfg["cameras"] = [{**template, "name": f"cam{i}", "source": s} for i, s in enumerate(sources)]
    cfg["apertures"] = [{**cfg["apertures"][0], "camera": "cam0"}]
    return Daemon(config_from_dict(cfg), "", log_path=tmp_path / "out.mcap")


def test_that_the_daemon_opens_one_source_per_url(tmp_path: Path) -> None:
    log = tmp_path / "flight.mcap"
    write_log(log, 2, camera_ids=(1,))
    daemon = daemon_with_cameras(
        tmp_path, ["sitl://127.0.0.1:5600", f"mcap://{log}", "sitl://127.0.0.1:5600"]
    )
    sources = daemon.open_sources()
    assert [type(s) for s in sources] == [SitlCameraSource, McapCameraSource]
    for s in sources:
        run(s.close())
    with pytest.raises(CameraError, match="usb://0"):
        daemon_with_cameras(tmp_path, ["usb://0"]).open_sources()
