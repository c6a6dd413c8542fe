"""``gst://`` camera sources on this machine's GStreamer, with ``videotestsrc`` as the camera.

Skipped, with the reason, where GStreamer or PyGObject is missing (``make gstreamer`` installs
them; ``make test`` and ``make check`` run it first).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from companion.io.camera_source import CameraError, open_camera_source
from companion.io.gstreamer import GstCameraSource, _gst_modules, gstreamer_unavailable, stall_limit_s
from companion.measurements import Frame
from companion.pipeline import PipelineConfig
from tests.companion.io.test_camera_source import camera, check_frames, daemon_with_cameras, run

_WHY = gstreamer_unavailable()
needs_gstreamer = pytest.mark.skipif(_WHY is not None, reason=_WHY or "")

RATE_HZ = 50.0


def live(width: int = 64, height: int = 48) -> str:
    """A live test camera at ``RATE_HZ``: frames come when their time comes on the pipeline's clock."""
    caps = f"video/x-raw,width={width},height={height},framerate={RATE_HZ:g}/1"
    return f"videotestsrc is-live=true pattern=ball ! {caps}"


LIVE = live()


def offset_clock() -> float:
    """A companion clock that is not GStreamer's (CLOCK_MONOTONIC): the stamps must follow it."""
    return time.monotonic() + 1000.0


async def frames_with_arrival(
    source: GstCameraSource, n: int, delays_s: list[float] | None = None
) -> list[tuple[Frame, float]]:
    """``n`` frames, each with the companion clock's reading when it was handed over; ``delays_s``
    gets each one's arrival at the appsink minus its stamp."""
    got: list[tuple[Frame, float]] = []
    async with contextlib.aclosing(source.frames()) as frames:
        async for frame in frames:
            got.append((frame, offset_clock()))
            if delays_s is not None:
                delays_s.append(source.delay_s)
            if len(got) == n:
                break
    return got


@needs_gstreamer
def test_that_a_live_source_gives_frames_at_its_rate_stamped_from_their_pts() -> None:
    delays_s: list[float] = []

    async def scenario() -> tuple[list[tuple[Frame, float]], float, int]:
        t_open_s = offset_clock()
        source = open_camera_source(f"gst://{LIVE}", [(2, camera("down"))], offset_clock)
        assert isinstance(source, GstCameraSource)
        try:
            return await frames_with_arrival(source, 40, delays_s), t_open_s, source.arrival_stamped
        finally:
            await source.close()

    got, t_open_s, arrival_stamped = run(scenario())
    check_frames(got, [(2, camera("down"))], t_open_s)
    stamps = np.array([f.t_stamp_s for f, _ in got])
    arrivals = np.array([t for _, t in got])
    late_ms = np.array(delays_s) * 1e3
    assert arrival_stamped == 0
    # PTS-derived: the stamps are the source's frame clock, a whole number of periods apart (one; two
    # where the appsink dropped a frame the reader was too late for), untouched by the hand-over's
    # jitter; and the frames come at that rate
    periods = np.diff(stamps) * RATE_HZ
    assert np.all(np.abs(periods - np.round(periods)) / RATE_HZ < 50e-6), periods  # measured ±5 µs
    assert np.all(np.round(periods) >= 1), periods
    assert np.round(periods).sum() <= len(periods) * 1.1, periods  # at most one in ten dropped
    assert (arrivals[-1] - arrivals[0]) == pytest.approx(stamps[-1] - stamps[0], abs=0.1)
    # a live videotestsrc pushes each frame when the clock reaches its PTS, so a frame's arrival at
    # the appsink is its stamp plus the scheduling delay of two threads, never less: no stamp is
    # after its arrival, and the promptest frame arrives within 2 ms of its stamp (an offset in the
    # clock mapping would move them all; measured 0.1-0.2 ms). Not every frame: on this machine,
    # shared by other jobs, a wake-up is late by 2-4 ms typically and up to ~20 ms now and then
    assert all(f.t_stamp_s <= t for f, t in got)
    assert late_ms.min() >= 0.0
    assert late_ms.min() <= 2.0, sorted(late_ms)
    assert statistics.median(late_ms) <= 20.0, sorted(late_ms)


@needs_gstreamer
def test_that_rows_are_read_past_their_padding() -> None:
    """61 pixels of GRAY8 are padded to 64 bytes a row; a one-pixel checkerboard (red and green, two
    greys) shows any shear."""
    cam = camera("down", 61, 47)
    source = GstCameraSource(
        "videotestsrc pattern=checkers-1 ! video/x-raw,width=61,height=47", 0, cam, offset_clock
    )

    async def scenario() -> Frame:
        try:
            return (await frames_with_arrival(source, 1))[0][0]
        finally:
            await source.close()

    image = run(scenario()).image
    y, x = np.mgrid[0:47, 0:61]
    even = image[(x + y) % 2 == 0]
    odd = image[(x + y) % 2 == 1]
    assert even.min() == even.max() and odd.min() == odd.max() and abs(int(even[0]) - int(odd[0])) > 30


@needs_gstreamer
def test_that_a_stalled_pipeline_is_camera_lost_within_the_flow_age(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The daemon's camera task reports ``camera_lost`` before the last flow is too old to fly on."""
    daemon = daemon_with_cameras(tmp_path, ["gst://"])  # for the size of the shipped config's camera
    cam = daemon.cfg.cameras[0]
    daemon = daemon_with_cameras(tmp_path, [f"gst://{live(cam.width_px, cam.height_px)} ! valve name=stall"])
    [source] = daemon.open_sources()
    assert isinstance(source, GstCameraSource)
    assert source.stall_s == stall_limit_s(daemon.cfg.cameras[0].rate_hz)

    async def scenario() -> float:
        task = asyncio.create_task(daemon.camera_task(source))
        for _ in range(1000):  # until five frames are in (or the task ended early: fails below)
            if len(daemon.state.frames) >= 5 or task.done():
                break
            await asyncio.sleep(0.005)
        source.pipeline.get_by_name("stall").set_property("drop", True)
        t_stall_s = time.monotonic()
        await task
        return time.monotonic() - t_stall_s

    with caplog.at_level(logging.INFO, logger="companion"):
        lost_after_s = run(scenario())
    assert lost_after_s <= PipelineConfig.max_flow_age_s, lost_after_s
    [lost] = [r.getMessage() for r in caplog.records if r.getMessage().startswith("camera_lost")]
    assert "stalled" in lost and "valve name=stall" in lost


@needs_gstreamer
def test_that_a_pipeline_that_changes_size_is_a_clear_error() -> None:
    source = GstCameraSource(
        "videotestsrc is-live=true ! capsfilter name=size caps=video/x-raw,width=64,height=48,framerate=50/1",
        0,
        camera("down"),
        offset_clock,
    )

    async def scenario() -> int:
        n = 0
        try:
            async for _ in source.frames():
                n += 1
                if n == 3:
                    caps = "video/x-raw,width=80,height=60,framerate=50/1"
                    source.pipeline.get_by_name("size").set_property(
                        "caps", source._Gst.Caps.from_string(caps)
                    )
        finally:
            await source.close()
        return n

    with pytest.raises(
        CameraError, match=r"gst://videotestsrc.*frames are 80×60 pixels, the config says 64×48"
    ):
        run(scenario())


def frames_until_the_end(source: GstCameraSource) -> tuple[list[Frame], CameraError]:
    """Every frame of a source that ends, and the error it ends with."""
    got: list[Frame] = []

    async def scenario() -> None:
        try:
            async for frame in source.frames():
                got.append(frame)
        finally:
            await source.close()

    with pytest.raises(CameraError) as err:
        run(scenario())
    return got, err.value


@needs_gstreamer
def test_that_the_end_of_a_pipeline_is_a_clear_error_after_its_frames() -> None:
    source = GstCameraSource(
        f"{LIVE.replace('is-live=true', 'is-live=true num-buffers=3')}", 0, camera("down"), offset_clock
    )
    got, err = frames_until_the_end(source)
    assert [f.seq for f in got] == [1, 2, 3]
    assert "end of stream" in str(err) and source.arrival_stamped == 0


@needs_gstreamer
def test_that_a_source_ahead_of_the_clock_is_stamped_on_arrival() -> None:
    """A non-live source runs as fast as it can: its PTS are ahead of the clock, not capture instants."""
    source = GstCameraSource(
        "videotestsrc num-buffers=20 ! video/x-raw,width=64,height=48", 0, camera("down"), offset_clock
    )
    got, err = frames_until_the_end(source)
    assert got and source.arrival_stamped == len(got)
    assert "end of stream" in str(err)


@needs_gstreamer
@pytest.mark.parametrize(
    ("description", "problem"),
    [
        ("nosuchsrc", r"cannot build the pipeline: no element \"nosuchsrc\""),
        ("filesrc location=/nonexistent", r"cannot start the pipeline: filesrc0: .*/nonexistent"),
        ("  ", "expected gst://PIPELINE"),
    ],
)
def test_that_a_pipeline_that_cannot_work_says_why(description: str, problem: str) -> None:
    with pytest.raises(CameraError, match=rf"camera source gst://{description}: {problem}"):
        open_camera_source(f"gst://{description}", [(0, camera("down"))], offset_clock)


def test_that_two_cameras_cannot_share_one_pipeline() -> None:
    with pytest.raises(CameraError, match="'down', 'forward' all name it"):
        open_camera_source(f"gst://{LIVE}", [(0, camera("down")), (1, camera("forward"))], offset_clock)


@needs_gstreamer
def test_that_close_ends_a_waiting_pull_at_once_and_is_idempotent() -> None:
    source = GstCameraSource(f"{LIVE} ! valve name=stall drop=true", 0, camera("down"), offset_clock)

    async def scenario() -> float:
        reader = asyncio.create_task(frames_with_arrival(source, 1))
        await asyncio.sleep(0.3)  # the first pull waits (up to 5 s) on a pipeline that gives nothing
        t0 = time.monotonic()
        await source.close()
        assert await reader == []
        await source.close()
        return time.monotonic() - t0

    assert run(scenario()) < 0.5


def test_that_a_machine_without_the_bindings_gets_the_install_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    """Where PyGObject is missing, opening a ``gst://`` camera names what to install (no traceback)."""
    _gst_modules.cache_clear()
    monkeypatch.setitem(sys.modules, "gi", None)  # what `import gi` meets where it is not installed
    try:
        assert "pip install 'flight-companion[gst]'" in (gstreamer_unavailable() or "")
        with pytest.raises(
            CameraError, match=r"camera source gst://videotestsrc: GStreamer .* not installed"
        ):
            open_camera_source("gst://videotestsrc", [(0, camera("down"))], offset_clock)
    finally:
        _gst_modules.cache_clear()


@needs_gstreamer
def test_that_cpp_exceptions_still_unwind_once_gstreamer_is_loaded() -> None:
    """GStreamer's libunwind must not take over C++ unwinding: a cv2.error raised after it is loaded
    is an exception, not an abort (matplotlib's ft2font throws one on import, too)."""
    code = (
        "from companion.io.gstreamer import gstreamer_unavailable\n"
        "assert gstreamer_unavailable() is None\n"
        "import cv2, numpy as np\n"
        "try:\n"
        "    cv2.cvtColor(np.zeros((4, 4, 2), np.uint8), cv2.COLOR_BGR2GRAY)\n"
        "except cv2.error:\n"
        "    print('cv2.error caught')\n"
        "import matplotlib.ft2font\n"
        "print('ft2font imported')\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split("\n")[:2] == ["cv2.error caught", "ft2font imported"]
