"""GStreamer camera sources (``gst://PIPELINE``): frames from an appsink, stamped from their PTS.

``PIPELINE`` is a ``gst-launch-1.0`` description that produces raw video, e.g. ``libcamerasrc !
video/x-raw,width=640,height=480,framerate=50/1`` (Raspberry Pi) or ``nvarguscamerasrc ! nvvidconv
! video/x-raw,width=640,height=480,framerate=60/1`` (Jetson); the source appends ``videoconvert !
video/x-raw,format=GRAY8 ! appsink`` itself, so the description names no sink. The bindings are
PyGObject (the ``gst`` extra) over the machine's GStreamer and its introspection data (Debian's
``gir1.2-gstreamer-1.0``, ``gir1.2-gst-plugins-base-1.0``, ``gstreamer1.0-plugins-base``).

Stamps: a buffer's PTS is in the stream's running time; the pipeline's clock read at
``base_time + running_time`` is when the buffer was captured (for a live source: when its driver
took it, e.g. v4l2src's kernel timestamp, libcamerasrc's sensor timestamp). That clock time is
mapped onto the companion's clock by the offset between the two clocks, read side by side at each
frame, so the stamp does not carry the delay of the pipeline's queues and of this process. A buffer
without a PTS, or whose mapped stamp is after its arrival or more than ``_MAX_PIPELINE_DELAY_S``
before it (a pipeline whose clock is not the one its source stamped with), is stamped on arrival
(counted in ``arrival_stamped``).

Failure: a pipeline that cannot be built or started, an error on its bus, its end (EOS), a frame
of another size than configured (a renegotiation) and no frame for ``stall_s`` are each a
``CameraError`` naming the pipeline; the daemon then reports ``camera_lost``.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import math
from collections.abc import AsyncIterator, Callable
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.io.camera_source import CameraError, CameraSettings, _check_image, _Ordering, _settle
from companion.measurements import Frame

GST_INSTALL_HINT = (
    "GStreamer through PyGObject is not installed: pip install 'flight-companion[gst]' and the "
    "Debian packages gir1.2-gstreamer-1.0 gir1.2-gst-plugins-base-1.0 gstreamer1.0-plugins-base "
    "(building PyGObject needs libgirepository1.0-dev libcairo2-dev pkg-config gcc); README, Cameras"
)
SINK_NAME = "companion_sink"
# what the source appends to the description: grey frames, the newest two kept, never paced (the
# stamps come from the PTS, so a late pull costs no accuracy)
SINK_TAIL = (
    f"videoconvert ! video/x-raw,format=GRAY8 ! appsink name={SINK_NAME} max-buffers=2 drop=true sync=false"
)
_MAX_PIPELINE_DELAY_S = 1.0  # a PTS stamp more than this before its arrival is not believed
_STALL_FLOOR_S = 0.15  # no frame for this long (or three periods, if longer) is a lost camera
_CLOCK_NONE = 2**64 - 1  # GST_CLOCK_TIME_NONE
_CLOCK_READ_TRIES = 3
_CLOCK_READ_SPREAD_S = 20e-6  # two readings of the companion's clock this close bracket the other well


@functools.cache
def _gst_modules() -> tuple[ModuleType, ModuleType, ModuleType]:
    """``Gst``, ``GstVideo`` and ``GLib``, GStreamer initialised; ImportError or ValueError if absent."""
    import ctypes

    # libgstreamer links libunwind (Debian 12), and GModule loads it into the global symbol scope,
    # where its _Unwind_Resume then answers every C++ exception thrown later (cv2.error, pybind11's
    # errors in matplotlib): unwinding through it aborts the process. GCC's own unwinder, made
    # global first, is found first
    with contextlib.suppress(OSError):
        ctypes.CDLL("libgcc_s.so.1", mode=ctypes.RTLD_GLOBAL)
    import gi

    gi.require_version("Gst", "1.0")
    gi.require_version("GstApp", "1.0")
    gi.require_version("GstVideo", "1.0")
    from gi.repository import GLib, Gst, GstApp, GstVideo  # noqa: F401 (GstApp: appsink's methods)

    Gst.init(None)
    return Gst, GstVideo, GLib


def gstreamer_unavailable() -> str | None:
    """Why ``gst://`` sources cannot work here (missing bindings or elements), or None if they can."""
    try:
        Gst, _, _ = _gst_modules()
    except (ImportError, ValueError) as exc:
        return f"{GST_INSTALL_HINT} ({exc})"
    missing = [e for e in ("videoconvert", "appsink") if Gst.ElementFactory.find(e) is None]
    if missing:
        return f"GStreamer lacks {', '.join(missing)}: install Debian's gstreamer1.0-plugins-base"
    return None


def stall_limit_s(rate_hz: float) -> float:
    """How long without a frame a camera at ``rate_hz`` is lost: three periods, at least 0.15 s.

    Below the core's ``max_flow_age_s`` (0.25 s) from 20 Hz up, so that a stalled camera is
    reported lost before its last flow is too old to fly on.
    """
    return max(_STALL_FLOOR_S, 3.0 / rate_hz)


class GstCameraSource:
    """One camera through a GStreamer pipeline ending in an appsink; pulls run off the event loop.

    ``clock`` is the companion's clock (seconds); stamps are the buffers' capture instants on it
    (the module's docstring says how). ``first_frame_s`` bounds the wait for the first frame (a
    camera stack takes a while to start), ``stall_s`` every later one.
    """

    def __init__(
        self,
        description: str,
        index: int,
        camera: CameraSettings,
        clock: Callable[[], float],
        *,
        first_frame_s: float = 5.0,
        stall_s: float | None = None,
    ) -> None:
        self.url = f"gst://{description}"
        self._index, self._camera, self._clock = index, camera, clock
        self._first_frame_s = first_frame_s
        self.stall_s = stall_limit_s(camera.rate_hz) if stall_s is None else stall_s
        self._seq = 0
        self._closed = False
        self._ordering = _Ordering()
        self._pending: asyncio.Future[tuple[float, NDArray[np.uint8]]] | None = None
        self.arrival_stamped = 0  # frames stamped on arrival for want of a believable PTS
        self.delay_s = math.nan  # the last frame's arrival at the appsink minus its stamp
        if not description.strip():
            raise CameraError(self.url, "expected gst://PIPELINE (a gst-launch-1.0 description)")
        why = gstreamer_unavailable()
        if why is not None:
            raise CameraError(self.url, why)
        Gst, self._GstVideo, GLib = _gst_modules()
        self._Gst = Gst
        try:
            self.pipeline: Any = Gst.parse_launch(f"{description} ! {SINK_TAIL}")
        except GLib.Error as exc:
            raise CameraError(self.url, f"cannot build the pipeline: {exc.message}") from None
        self._sink = self.pipeline.get_by_name(SINK_NAME)
        self._bus = self.pipeline.get_bus()
        if self.pipeline.set_state(Gst.State.PLAYING) == Gst.StateChangeReturn.FAILURE:
            problem = self._bus_problem() or "it refused to start"
            self.pipeline.set_state(Gst.State.NULL)
            raise CameraError(self.url, f"cannot start the pipeline: {problem}")

    def _bus_problem(self) -> str | None:
        """The first error or end-of-stream the pipeline posted, as text; None if none."""
        Gst = self._Gst
        msg = self._bus.pop_filtered(Gst.MessageType.ERROR | Gst.MessageType.EOS)
        if msg is None:
            return None
        if msg.type == Gst.MessageType.EOS:
            return "the pipeline ended (end of stream)"
        err, debug = msg.parse_error()
        where = msg.src.get_name() if msg.src is not None else "?"
        detail = (
            debug.strip().splitlines()[-1] if debug and debug.strip() else ""
        )  # the last: what, not where
        return f"{where}: {err.message}" + (f" ({detail})" if detail else "")

    def _clock_offset_s(self, pipeline_clock: Any) -> float:
        """The companion's clock minus the pipeline's, from readings side by side: of up to three
        tries the one least spread (a thread pre-empted between its readings would skew it)."""
        best_spread_s, offset_s = math.inf, 0.0
        for _ in range(_CLOCK_READ_TRIES):
            before = self._clock()
            now_ns = pipeline_clock.get_time()
            after = self._clock()
            if after - before < best_spread_s:
                best_spread_s, offset_s = after - before, 0.5 * (before + after) - now_ns / 1e9
            if best_spread_s < _CLOCK_READ_SPREAD_S:
                break
        return offset_s

    def _capture_time_s(self, sample: Any, t_arrival_s: float) -> float:
        """The buffer's capture instant on the companion's clock (its arrival if no PTS is believable)."""
        Gst = self._Gst
        buffer = sample.get_buffer()
        pipeline_clock = self.pipeline.get_clock()
        segment = sample.get_segment()
        if buffer.pts != _CLOCK_NONE and pipeline_clock is not None and segment.format == Gst.Format.TIME:
            running_ns = segment.to_running_time(Gst.Format.TIME, buffer.pts)
            if running_ns != _CLOCK_NONE:
                offset_s = self._clock_offset_s(pipeline_clock)
                t_s = (self.pipeline.get_base_time() + running_ns) / 1e9 + offset_s
                if t_arrival_s - _MAX_PIPELINE_DELAY_S <= t_s <= t_arrival_s:
                    return t_s
        self.arrival_stamped += 1
        return t_arrival_s

    def _image(self, sample: Any) -> NDArray[np.uint8]:
        """The sample's GRAY8 frame as a (height, width) array, its row padding dropped."""
        info = self._GstVideo.VideoInfo.new_from_caps(sample.get_caps())
        if info is None:
            raise CameraError(self.url, "a frame without video caps")
        width, height, stride = info.width, info.height, info.stride[0]
        buffer = sample.get_buffer()
        data = buffer.extract_dup(0, buffer.get_size())
        if stride < width or len(data) < stride * height:
            raise CameraError(self.url, f"a {width}×{height} frame of only {len(data)} bytes")
        rows = np.frombuffer(data, dtype=np.uint8, count=stride * height).reshape(height, stride)
        return np.ascontiguousarray(rows[:, :width])

    def _pull(self, timeout_s: float) -> tuple[float, NDArray[np.uint8]]:
        """The next frame, in a worker thread: (stamp, image); ``CameraError`` on a stall or failure."""
        sample = self._sink.try_pull_sample(round(timeout_s * 1e9))
        t_arrival_s = self._clock()
        if sample is None:
            if self._closed:
                raise CameraError(self.url, "closed")
            problem = self._bus_problem()
            if problem is None and self._sink.is_eos():
                problem = "the pipeline ended (end of stream)"
            raise CameraError(self.url, problem or f"no frame within {timeout_s:.3g} s (stalled)")
        t_s = self._capture_time_s(sample, t_arrival_s)
        self.delay_s = t_arrival_s - t_s
        return t_s, self._image(sample)

    async def frames(self) -> AsyncIterator[Frame]:
        """Frames until the pipeline fails, ends, stalls or changes size."""
        loop = asyncio.get_running_loop()
        timeout_s = self._first_frame_s
        while not self._closed:
            self._pending = loop.run_in_executor(None, self._pull, timeout_s)
            try:
                t_s, image = await self._pending
            except CameraError:
                if self._closed:
                    return
                raise
            finally:
                self._pending = None
            if self._closed:
                return
            _check_image(self.url, self._camera, image)
            if not math.isfinite(t_s):
                continue
            self._seq += 1
            frame = self._ordering.admit(Frame(self._index, t_s, image, self._seq))
            if frame is not None:
                yield frame
            timeout_s = self.stall_s

    async def close(self) -> None:
        """Stop the pipeline (once a pull in progress has returned; stopping ends it at once)."""
        if self._closed:
            return
        self._closed = True
        pending = self._pending
        if pending is not None:  # NULL state flushes the appsink, which ends a pull waiting on it
            self.pipeline.set_state(self._Gst.State.NULL)
        await _settle(pending, lambda: self.pipeline.set_state(self._Gst.State.NULL))
