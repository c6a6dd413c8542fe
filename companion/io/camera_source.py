"""Camera sources: frames of one or more cameras, stamped on the companion's clock, behind one contract.

Four implementations, picked by the camera's ``source`` URL (``open_camera_source``):

===================== ======================= ===================================================
URL                   class                   frames from
===================== ======================= ===================================================
``v4l2:///dev/videoN`` ``V4l2CameraSource``   a V4L2 device through OpenCV (``cv2.CAP_V4L2``)
``gst://PIPELINE``    ``GstCameraSource``     a GStreamer pipeline's appsink (``companion.io.gstreamer``)
``sitl://HOST:PORT``  ``SitlCameraSource``    the SITL's loopback frame stream (several cameras)
``mcap://PATH.mcap``  ``McapCameraSource``    the frames recorded in a flight log (replay)
===================== ======================= ===================================================

The contract (``CameraSource``; one test runs it against every implementation): ``frames()`` yields
``Frame`` s with the configured camera index, a 2-D ``uint8`` greyscale image of the configured size,
a sequence number strictly increasing per camera and a timestamp on the companion's clock that never
goes back per camera; ``close()`` releases the device, connection or file and may be called twice.
A source that cannot be opened or read raises ``CameraError`` (a ``CompanionError``) naming it.

Timestamps and latency: a frame's ``t_stamp_s`` is its *stamp*. The SITL stream and a replayed
log carry exposure instants; a V4L2 frame carries the kernel's buffer timestamp (when the driver
took the frame: ``kernel_stamp_s``), or its hand-over by OpenCV where the backend gives none; a
GStreamer frame its PTS on the pipeline's clock (``companion.io.gstreamer``). The camera's
configured ``latency_s`` (stamp minus exposure) is applied in one place only, the core
(``Pipeline`` through ``CameraModel.exposure_time_s``), so no source subtracts it.
"""

from __future__ import annotations

import asyncio
import enum
import math
import os
import time
from collections.abc import AsyncIterator, Callable, Sequence
from typing import Any, Protocol
from urllib.parse import urlsplit

import numpy as np
from numpy.typing import NDArray

from companion.errors import CompanionError
from companion.measurements import Frame

URL_FORMS = "v4l2:///dev/videoN, gst://PIPELINE, sitl://HOST:PORT or mcap://PATH.mcap"
_CLOSE_WAIT_S = 2.0  # how long close() waits for a read still running in a worker thread
_MAX_DELIVERY_S = 1.0  # a recorded log time later than this after the exposure is not a delivery time
_READ_STALL_S = 30.0  # reading the next frame of a log taking longer than this is an error
_MAX_KERNEL_AGE_S = 1.0  # a kernel timestamp older than this at the hand-over is not believed
_KERNEL_RESOLUTION_S = 1e-6  # a V4L2 timestamp is a timeval: in µs


class CameraError(CompanionError):
    """A camera source cannot be opened or read; names the source (URL, device or file)."""

    def __init__(self, source: str, problem: str) -> None:
        self.source = source
        self.problem = problem
        super().__init__(f"camera source {source}: {problem}")


class CameraSettings(Protocol):
    """What a source needs of a camera's configuration (``companion.config.CameraConfig`` has it)."""

    @property
    def name(self) -> str: ...

    @property
    def width_px(self) -> int: ...

    @property
    def height_px(self) -> int: ...

    @property
    def rate_hz(self) -> float: ...


class CameraSource(Protocol):
    """Frames of one or more cameras, stamped on the companion's clock."""

    def frames(self) -> AsyncIterator[Frame]:
        """Frames as they arrive; ``CameraError`` when the source cannot be opened or read."""
        ...

    async def close(self) -> None:
        """Release the device, connection or file (idempotent); ``frames()`` then yields nothing."""
        ...


def _check_image(source: str, camera: CameraSettings, image: Any) -> None:
    """``CameraError`` unless ``image`` is a mono8 image of the camera's configured size."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 2:
        what = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
        raise CameraError(source, f"camera {camera.name!r}: a frame is not a 2-D uint8 image ({what})")
    height, width = image.shape
    if (width, height) != (camera.width_px, camera.height_px):
        raise CameraError(
            source,
            f"camera {camera.name!r}: frames are {width}×{height} pixels, "
            f"the config says {camera.width_px}×{camera.height_px}",
        )


class _Ordering:
    """Per camera: drops frames older than the last one, renumbers a sequence that goes back."""

    def __init__(self) -> None:
        self._last: dict[int, tuple[int, float]] = {}
        self.dropped = 0

    def admit(self, frame: Frame) -> Frame | None:
        """``frame`` (renumbered if its seq went back, e.g. a restarted sender), or None to drop it."""
        t = frame.t_stamp_s
        last = self._last.get(frame.camera_id)
        if not math.isfinite(t) or (last is not None and not t >= last[1]):
            self.dropped += 1
            return None
        seq = frame.seq if last is None or frame.seq > last[0] else last[0] + 1
        self._last[frame.camera_id] = (seq, t)
        return frame if seq == frame.seq else Frame(frame.camera_id, t, frame.image, seq)


async def _settle(pending: asyncio.Future[Any] | None, release: Callable[[], None]) -> None:
    """Run ``release`` once a read still running in a worker thread is over (never concurrently)."""
    if pending is None or pending.done():
        release()
        return
    await asyncio.wait({pending}, timeout=_CLOSE_WAIT_S)
    if pending.done():
        release()
    else:  # a read stuck in the driver: release when it returns rather than under its feet
        pending.add_done_callback(lambda _: release())


# ------------------------------------------------------------------------------------------ SITL


class SitlCameraSource:
    """The SITL's loopback frame stream (``sitl://HOST:PORT``): stream camera ``k`` is ``cameras[k]``.

    The stream's stamps are exposure instants on ``CLOCK_MONOTONIC`` (the SITL's real-time mode),
    which is the daemon's clock; ``stream_clock`` converts them otherwise. The client reconnects by
    itself; ``max_silence_s`` without a frame is a ``CameraError``. Frames of stream cameras with no
    configured camera are dropped.
    """

    def __init__(
        self,
        host: str,
        port: int,
        cameras: Sequence[tuple[int, CameraSettings]],
        *,
        max_silence_s: float | None = 10.0,
        read_timeout_s: float = 2.0,
        connect_timeout_s: float = 1.0,
        stream_clock: Callable[[int], float] | None = None,
    ) -> None:
        from companion.io.frame_stream import FrameStreamClient, ns_to_s

        self.url = f"sitl://[{host}]:{port}" if ":" in host else f"sitl://{host}:{port}"
        self._cameras = list(cameras)  # stream camera id → (config index, settings)
        if not self._cameras:
            raise CameraError(self.url, "no camera uses it")
        self._max_silence_s = max_silence_s
        self._client = FrameStreamClient(
            host,
            port,
            connect_timeout_s=connect_timeout_s,
            read_timeout_s=read_timeout_s,
            max_silence_s=max_silence_s,
            clock=stream_clock or ns_to_s,
        )
        self._ordering = _Ordering()

    @property
    def dropped(self) -> int:
        """Frames dropped because they were older than one already delivered."""
        return self._ordering.dropped

    async def frames(self) -> AsyncIterator[Frame]:
        """The stream's frames, re-numbered to the config's cameras."""
        from companion.io.frame_stream import FrameStreamError, FrameStreamTimeoutError

        try:
            async for got in self._client:
                if not 0 <= got.camera_id < len(self._cameras):
                    continue
                index, camera = self._cameras[got.camera_id]
                _check_image(self.url, camera, got.image)
                frame = self._ordering.admit(Frame(index, got.t_stamp_s, got.image, got.seq))
                if frame is not None:
                    yield frame
        except FrameStreamTimeoutError as exc:
            raise CameraError(
                self.url, f"no frame within {exc.waited_s:g} s (is the SITL serving frames on that port?)"
            ) from exc
        except FrameStreamError as exc:
            raise CameraError(self.url, str(exc)) from exc

    async def close(self) -> None:
        """Close the connection."""
        await self._client.aclose()


# ------------------------------------------------------------------------------------------ V4L2


class CaptureBackend(enum.Enum):
    """Which OpenCV capture backend opens the target."""

    V4L2 = "v4l2"  # cv2.CAP_V4L2: the product path, ``v4l2:///dev/videoN``
    ANY = "any"  # cv2.CAP_ANY: OpenCV picks (e.g. a video file through FFmpeg, to test without a device)


def kernel_stamp_s(pos_msec: float, t_handed_s: float, monotonic_handed_s: float) -> float | None:
    """A V4L2 frame's kernel timestamp on the companion's clock, or None where it is not believable.

    OpenCV's V4L2 backend gives the dequeued buffer's ``timestamp`` as ``CAP_PROP_POS_MSEC`` (0
    before the first frame). Drivers stamp it on ``CLOCK_MONOTONIC`` (``V4L2_BUF_FLAG_TIMESTAMP_
    MONOTONIC``: uvcvideo, the Pi's unicam, Tegra's VI), so its age at the hand-over is
    ``monotonic_handed_s`` (``time.monotonic()`` then) minus it, and the stamp is ``t_handed_s``
    (the companion's clock then) minus that age. A zero, future or more than 1 s old timestamp
    (a driver on another clock) gives None: the caller stamps the hand-over instead.
    """
    if not math.isfinite(pos_msec) or pos_msec <= 0.0:
        return None
    age_s = monotonic_handed_s - pos_msec / 1e3
    if not -_KERNEL_RESOLUTION_S <= age_s <= _MAX_KERNEL_AGE_S:
        return None
    return t_handed_s - max(age_s, 0.0)


class V4l2CameraSource:
    """One camera through OpenCV's ``VideoCapture``; each read runs off the event loop, bounded in time.

    ``target`` is a V4L2 device (``/dev/video0``, with ``CaptureBackend.V4L2``, what ``v4l2://``
    opens) or anything OpenCV can capture from with ``CaptureBackend.ANY`` (a video file). A V4L2
    frame is stamped with its kernel buffer timestamp mapped onto ``clock`` (``kernel_stamp_s``);
    where there is none (another backend, a driver on another clock) with ``clock()`` read in the
    reading thread as soon as OpenCV returns it (counted in ``arrival_stamped``). The camera's
    ``latency_s`` maps the stamp to the exposure in the core. Colour images are converted to grey.
    A device that cannot deliver the configured size is a ``CameraError``.
    """

    def __init__(
        self,
        target: str | int,
        index: int,
        camera: CameraSettings,
        clock: Callable[[], float],
        *,
        backend: CaptureBackend = CaptureBackend.V4L2,
        first_read_timeout_s: float = 3.0,
    ) -> None:
        import cv2

        self.url = f"v4l2://{target}" if backend is CaptureBackend.V4L2 else str(target)
        self._index, self._camera, self._clock = index, camera, clock
        self._period_s = 1.0 / camera.rate_hz
        self._first_read_timeout_s = first_read_timeout_s
        self._seq = 0
        self._closed = False
        self._pending: asyncio.Future[tuple[float, NDArray[np.uint8]]] | None = None
        self._kernel_stamps = backend is CaptureBackend.V4L2  # elsewhere POS_MSEC is a media position
        self.arrival_stamped = 0  # frames stamped at the hand-over, for want of a kernel timestamp
        if isinstance(target, str) and not os.path.exists(target):
            raise CameraError(self.url, "no such device or file (is the camera connected?)")
        api = cv2.CAP_V4L2 if backend is CaptureBackend.V4L2 else cv2.CAP_ANY
        try:
            self._cap = cv2.VideoCapture(target, api)
        except cv2.error as exc:
            raise CameraError(self.url, f"OpenCV cannot open it ({exc})") from exc
        if not self._cap.isOpened():
            self._cap.release()
            raise CameraError(self.url, "cannot open it (is it a camera, and readable by this user?)")
        self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, camera.width_px)
        self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, camera.height_px)
        self._cap.set(cv2.CAP_PROP_FPS, camera.rate_hz)
        width = int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if width and height and (width, height) != (camera.width_px, camera.height_px):
            self._cap.release()
            raise CameraError(
                self.url,
                f"camera {camera.name!r}: delivers {width}×{height} pixels, "
                f"the config says {camera.width_px}×{camera.height_px}",
            )

    def _read(self) -> tuple[float, NDArray[np.uint8]]:
        """One frame, in a worker thread: (stamp, grey image); ``CameraError`` if the read fails."""
        import cv2

        try:
            ok, image = self._cap.read()
        except cv2.error as exc:
            raise CameraError(self.url, f"read failed ({exc})") from exc
        t = self._clock()
        monotonic_t = time.monotonic()
        if not ok or image is None:
            raise CameraError(self.url, "read failed (camera unplugged or stopped, or end of the video)")
        kernel_t = None
        if self._kernel_stamps:
            kernel_t = kernel_stamp_s(self._cap.get(cv2.CAP_PROP_POS_MSEC), t, monotonic_t)
        if kernel_t is None:
            self.arrival_stamped += 1
        else:
            t = kernel_t
        if image.ndim == 3 and image.shape[2] == 1:
            image = image[:, :, 0]
        elif image.ndim == 3 and image.shape[2] in (3, 4):
            code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
            image = cv2.cvtColor(image, code)
        return t, np.ascontiguousarray(image, dtype=np.uint8)

    async def frames(self) -> AsyncIterator[Frame]:
        """Frames until the device fails; a read slower than 5 periods (the first: 3 s) is an error."""
        loop = asyncio.get_running_loop()
        timeout_s = max(self._first_read_timeout_s, 5 * self._period_s + 0.5)
        while not self._closed:
            self._pending = loop.run_in_executor(None, self._read)
            done, _ = await asyncio.wait({self._pending}, timeout=timeout_s)
            if not done:
                raise CameraError(self.url, f"no frame within {timeout_s:.3g} s")
            t, image = self._pending.result()
            self._pending = None
            _check_image(self.url, self._camera, image)
            self._seq += 1
            yield Frame(self._index, t, image, self._seq)
            timeout_s = 5 * self._period_s + 0.5

    async def close(self) -> None:
        """Release the device (once any read in progress has returned)."""
        if self._closed:
            return
        self._closed = True
        await _settle(self._pending, self._cap.release)


# ------------------------------------------------------------------------------------------ MCAP


class McapCameraSource:
    """The frames of a flight log (``mcap://PATH.mcap``), replayed on the companion's clock.

    Recorded camera ``i`` (the log's ``/camera/i/image``, stamped by the daemon with its config
    index) is the configured camera with index ``i``; frames of other cameras are skipped. The
    stamps are shifted onto ``clock``: the first frame's stamp becomes ``clock()`` when it is read,
    every later stamp moves by the same offset. With ``realtime`` (the daemon) each frame comes out
    when its time comes on ``clock`` — at its recorded arrival (log time) shifted the same way, so
    the flight's delivery latency is kept — which needs a clock running at real speed; without,
    frames come out as fast as they are read (tests and replay tools). A cut or damaged log yields
    every frame before the damage, then ``CameraError`` naming the file and the byte offset.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        cameras: Sequence[tuple[int, CameraSettings]],
        clock: Callable[[], float],
        *,
        realtime: bool = True,
    ) -> None:
        from companion.record import read_log
        from companion.record.schemas import LogError

        self.path = os.fspath(path)
        self.url = f"mcap://{self.path}"
        self._cameras = dict(cameras)
        self._clock = clock
        self._realtime = realtime
        self._ordering = _Ordering()
        self._closed = False
        self._pending: asyncio.Future[tuple[int, Frame] | None] | None = None
        self.frames_read = 0
        if os.path.isdir(self.path):
            raise CameraError(self.url, "is a directory, not a log file")
        try:
            self._log = read_log(self.path)
        except LogError as exc:
            raise CameraError(self.url, f"at byte {exc.offset}: {exc.problem}") from exc

    @property
    def dropped(self) -> int:
        """Frames dropped because they were older than one already delivered."""
        return self._ordering.dropped

    def _next(self) -> tuple[int, Frame] | None:
        """The next recorded frame with its log time, in a worker thread; None at a clean end."""
        try:
            for record in self._log:
                if isinstance(record.value, Frame):
                    return record.log_time_ns, record.value
        except CompanionError as exc:
            raise CameraError(self.url, str(exc)) from exc
        except Exception as exc:  # whatever the mcap library or a decoder raises on hostile bytes
            raise CameraError(self.url, f"unreadable ({type(exc).__name__}: {exc})") from exc
        status = self._log.status
        if status.stopped_at is not None:
            raise CameraError(
                self.url,
                f"log cut or damaged at byte {status.stopped_at} ({status.reason}); "
                f"{self.frames_read} frames read before it",
            )
        return None

    async def _sleep_until(self, t_s: float) -> None:
        wait_s = t_s - self._clock()
        if wait_s > 0.0:
            await asyncio.sleep(wait_s)

    async def frames(self) -> AsyncIterator[Frame]:
        """The recorded frames of the configured cameras, in file order, paced if ``realtime``."""
        loop = asyncio.get_running_loop()
        offset_s: float | None = None
        while not self._closed:
            self._pending = loop.run_in_executor(None, self._next)
            done, _ = await asyncio.wait({self._pending}, timeout=_READ_STALL_S)
            if not done:
                raise CameraError(self.url, f"reading the log stalled for {_READ_STALL_S:g} s")
            got = self._pending.result()
            self._pending = None
            if got is None or self._closed:
                return
            self.frames_read += 1
            log_time_ns, recorded = got
            camera = self._cameras.get(recorded.camera_id)
            if camera is None or not math.isfinite(recorded.t_stamp_s):
                continue
            _check_image(self.url, camera, recorded.image)
            if offset_s is None:
                offset_s = self._clock() - recorded.t_stamp_s
            frame = self._ordering.admit(
                Frame(recorded.camera_id, recorded.t_stamp_s + offset_s, recorded.image, recorded.seq)
            )
            if frame is None:
                continue
            if self._realtime:
                delivery_s = log_time_ns / 1e9 - recorded.t_stamp_s
                await self._sleep_until(
                    frame.t_stamp_s + (delivery_s if 0.0 <= delivery_s <= _MAX_DELIVERY_S else 0.0)
                )
            yield frame

    async def close(self) -> None:
        """Close the log file (once a read in progress has returned)."""
        if self._closed:
            return
        self._closed = True
        await _settle(self._pending, self._log.close)


# ------------------------------------------------------------------------------------------ factory


def open_camera_source(
    url: str,
    cameras: Sequence[tuple[int, CameraSettings]],
    clock: Callable[[], float],
    *,
    realtime: bool = True,
) -> CameraSource:
    """The source of ``cameras`` (their config index and settings), all of which name ``url``.

    ``sitl://HOST:PORT`` carries several cameras (stream camera ``k`` is ``cameras[k]``);
    ``v4l2:///dev/videoN`` and ``gst://PIPELINE`` one; ``mcap://PATH`` (relative to the working directory, or
    ``mcap:///abs/path``) the recorded ones, paced on ``clock`` unless ``realtime`` is false.
    """
    cameras = list(cameras)
    if not cameras:
        raise CameraError(url, "no camera uses it")
    scheme, sep, rest = url.partition("://")
    if scheme == "sitl" and sep:
        try:
            parts = urlsplit(url)
            host, port = parts.hostname, parts.port
        except ValueError as exc:
            raise CameraError(url, f"bad address ({exc}); expected sitl://HOST:PORT") from exc
        if not host or port is None or parts.path not in ("", "/") or parts.query:
            raise CameraError(url, "expected sitl://HOST:PORT")
        return SitlCameraSource(host, port, cameras)
    if scheme == "v4l2" and sep:
        if not rest.startswith("/") or "?" in rest or "#" in rest:
            raise CameraError(url, "expected v4l2:///dev/videoN (an absolute device path)")
        if len(cameras) > 1:
            names = ", ".join(repr(c.name) for _, c in cameras)
            raise CameraError(url, f"a V4L2 device is one camera, but cameras {names} all name it")
        index, camera = cameras[0]
        return V4l2CameraSource(rest, index, camera, clock)
    if scheme == "gst" and sep:
        from companion.io.gstreamer import GstCameraSource

        if len(cameras) > 1:
            names = ", ".join(repr(c.name) for _, c in cameras)
            raise CameraError(url, f"a GStreamer pipeline is one camera, but cameras {names} all name it")
        index, camera = cameras[0]
        return GstCameraSource(rest, index, camera, clock)
    if scheme == "mcap" and sep:
        if not rest:
            raise CameraError(url, "expected mcap://PATH.mcap")
        return McapCameraSource(rest, cameras, clock, realtime=realtime)
    raise CameraError(url, f"unknown kind of source; expected {URL_FORMS}")
