"""The companion's MAVLink link: pymavlink transports chosen by URL, driven by asyncio.

``MavlinkLink(url)`` opens ``udpin://HOST:PORT`` (listen; answer whoever speaks),
``udpout://HOST:PORT`` (send there), ``tcp://HOST:PORT`` or ``serial:///dev/ttyX:BAUD`` (needs
pyserial) with pymavlink's transports, and encodes and parses MAVLink 2 itself (the
``ardupilotmega`` dialect), so nothing depends on pymavlink's global dialect. While open it sends
a HEARTBEAT at 1 Hz as MAV_TYPE_ONBOARD_CONTROLLER, TIMESYNC requests at ``timesync_rate_hz``
(and answers the autopilot's own), and asks for each configured stream with
MAV_CMD_SET_MESSAGE_INTERVAL once the link has a peer (at once on ``udpout``/``tcp``/``serial``; on
``udpin`` when the autopilot's first frame arrives, since before that pymavlink has no address to send
to and a request would go nowhere). It asks again while a stream does not arrive, and (at most
``SLOW_STREAM_REQUESTS_MAX`` times, logged) while one runs below ``SLOW_STREAM_FRACTION`` of its
rate over a window of arrivals after the last request; a stream the autopilot refuses (ArduPilot's
STATUSTEXT "No ap_message for mavlink id (N)") is logged once and never asked for again. Only frames from the
configured autopilot system/component pass; others are counted and dropped, as are malformed
frames and (with a signing key) unsigned or badly signed ones, with one exception: a COMMAND_LONG
or COMMAND_INT addressed to the companion's own system and component (a GCS's, routed by the
autopilot) goes to the ``on_command`` callbacks, to be answered with ``ack_command``. RC_CHANNELS
can be requested like a stream (it carries no sample; ``subscribe`` sees it). The streams are decoded into
``ImuSample``/``BaroSample``/``AttitudeSample`` stamped on the companion's clock through TIMESYNC
(samples arriving before the first TIMESYNC round trip are dropped and counted).

Senders not on ``allowed_senders`` (``companion.io.signing``; by default the autopilot's system and
the GCS's 255) are dropped before any of that, commands included. Unsigned, badly signed or
replayed frames (signing on) and frames of senders not allowed are reported to the
``on_rejection`` callbacks (else logged), per reason: the first at once, naming its sender, then at
most one report every ``REJECTION_REPORT_PERIOD_S`` with the count and the senders since (and a
last one when the link closes). The reports name senders and message types, never key material.

Reading never blocks the event loop: a reader on the transport's file descriptor drains what is
waiting. Units assumed for RAW_IMU/SCALED_IMU are ArduPilot's and PX4's (mG, mrad/s), for HIGHRES_IMU SI.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import hashlib
import hmac
import logging
import math
import re
import struct
import time
from collections import deque
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass, field, fields
from types import TracebackType
from typing import Any, TypeVar
from urllib.parse import urlsplit

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.errors import CompanionError, ConfigError
from companion.geometry import GRAVITY_M_S2, euler_to_quat
from companion.io.mavlink.messages import COMPANION_HEARTBEAT
from companion.io.mavlink.velocity import VelocityDecoder, decode_velocity
from companion.io.signing import AllowedSender, default_senders
from companion.io.timesync import NS_PER_S, TimesyncConfig, TimesyncEstimator, TimesyncStats
from companion.measurements import AutopilotVelocitySample, BaroSample, ImuSample

log = logging.getLogger(__name__)

Msg = Any  # a pymavlink message object (the dialect is untyped)
T = TypeVar("T")
Clock = Callable[[], float]

COMPANION_COMPONENT_ID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
HEARTBEAT_PERIOD_S = 1.0
STREAM_CHECK_PERIOD_S = 0.5
SLOW_STREAM_FRACTION = 0.8  # a stream below this share of its requested rate is asked for again
STREAM_RATE_WINDOW_S = 2.0  # arrivals over (at least) this long after a request measure its rate
STREAM_RATE_WINDOW_SAMPLES = 10  # ... and over at least this many intervals for slow streams
SLOW_STREAM_REQUESTS_MAX = 5  # re-requests of a slow stream before it is left at the rate it runs
# ArduPilot (SITL builds) answers SET_MESSAGE_INTERVAL for a message it has no ap_message for with
# this text and a MAV_RESULT_DENIED ack; the ack does not say which message, the text does.
_REFUSAL_TEXT = re.compile(r"No ap_message for mavlink id \((\d+)\)")
SIGNING_EPOCH_UNIX_S = 1420070400  # MAVLink 2 signing timestamps count 10 µs since 2015-01-01
REJECTION_REPORT_PERIOD_S = 5.0  # at most one rejection report per reason this often
REJECTION_SENDERS_SHOWN = 4
_REJECTION_SENDERS_KEPT = 256  # distinct senders counted per report (a spoofer may vary its ids)
_MAX_READS_PER_WAKE = 256
_READ_BYTES = 65535
_ENCODE_ERRORS = (struct.error, mav2.MAVError, TypeError, ValueError, OverflowError)


class LinkError(CompanionError):
    """The link cannot be opened, or a message cannot be sent or was not answered in time."""


class LinkTimeoutError(LinkError, TimeoutError):
    """An awaited message did not arrive in time."""


class TransportKind(enum.Enum):
    """How the link reaches the autopilot."""

    UDP_IN = "udpin"
    UDP_OUT = "udpout"
    TCP = "tcp"
    SERIAL = "serial"


@dataclass(frozen=True)
class LinkUrl:
    """A parsed link URL: ``host``/``port`` for the network kinds, ``device``/``baud`` for serial."""

    kind: TransportKind
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    @property
    def is_datagram(self) -> bool:
        """Whether each read is one whole datagram (UDP) rather than a byte stream."""
        return self.kind in (TransportKind.UDP_IN, TransportKind.UDP_OUT)


def parse_link_url(url: str) -> LinkUrl:
    """``udpin://H:P``, ``udpout://H:P``, ``tcp://H:P`` or ``serial:///dev/X:BAUD``; ConfigError otherwise."""
    scheme, sep, rest = url.partition("://")
    try:
        kind = TransportKind(scheme)
    except ValueError:
        kind = None
    if not sep or kind is None:
        raise ConfigError("link url", url, "expected udpin://, udpout://, tcp:// or serial://")
    if kind is TransportKind.SERIAL:
        device, _, baud = rest.rpartition(":")
        if not device.startswith("/") or not baud.isdigit() or int(baud) <= 0:
            raise ConfigError("link url", url, "expected serial:///dev/DEVICE:BAUD")
        return LinkUrl(kind, device=device, baud=int(baud))
    try:
        parts = urlsplit(f"//{rest}")
        host, port = parts.hostname, parts.port
    except ValueError as exc:
        raise ConfigError("link url", url, f"bad host:port ({exc})") from exc
    if not host or port is None or parts.path or (port == 0 and kind is not TransportKind.UDP_IN):
        raise ConfigError("link url", url, f"expected {scheme}://HOST:PORT")
    return LinkUrl(kind, host=host, port=port)


class Rejection(enum.Enum):
    """Why a frame was dropped as a security matter."""

    UNSIGNED = "unsigned"  # signing is on and the frame carries no signature (or is MAVLink 1)
    BAD_SIGNATURE = "bad_signature"  # signed with another key, altered after signing, or replayed
    NOT_ALLOWED = "not_allowed"  # a sender not on allowed_senders


_REJECTION_TEXT = {
    Rejection.UNSIGNED: "unsigned (signing is on)",
    Rejection.BAD_SIGNATURE: "bad or replayed signature",
    Rejection.NOT_ALLOWED: "sender not on allowed_senders",
}


@dataclass(frozen=True)
class RejectionReport:
    """Frames dropped for one reason since the last report of it."""

    reason: Rejection
    frames: int
    senders: tuple[tuple[int, int], ...]  # (system, component), the first few seen
    other_senders: int  # distinct senders beyond those (counted up to a cap)
    window_s: float  # since the previous report of this reason (0: the first frame, at once)
    last_message: str  # the last dropped frame's message name (MSG_ID when unknown)

    def describe(self) -> str:
        """One line for the journal, the log and a STATUSTEXT (it holds no key material)."""
        who = ", ".join(f"{s}/{c}" for s, c in self.senders) or "?"
        if self.other_senders:
            who += f" and {self.other_senders} other(s)"
        when = f" in {self.window_s:.1f} s" if self.window_s > 0.0 else ""
        why = _REJECTION_TEXT[self.reason]
        return f"dropped {self.frames} frame(s){when} from {who}: {why}; last {self.last_message}"


@dataclass
class _Rejections:
    """What was dropped for one reason since its last report."""

    frames: int = 0
    senders: dict[tuple[int, int], None] = field(default_factory=dict)
    last_message: str = ""
    last_report_s: float = -math.inf


def _frame_header(data: bytes) -> tuple[int, int, str, bool] | None:
    """(system, component, message name, signed) from a raw frame's header, None if it has none."""
    if len(data) >= 10 and data[0] == mav2.PROTOCOL_MARKER_V2:
        msg_id, signed = data[7] | data[8] << 8 | data[9] << 16, bool(data[2] & mav2.MAVLINK_IFLAG_SIGNED)
        system, component = data[5], data[6]
    elif len(data) >= 6 and data[0] == mav2.PROTOCOL_MARKER_V1:
        msg_id, signed, system, component = data[5], False, data[3], data[4]
    else:
        return None
    cls = mav2.mavlink_map.get(msg_id)
    return system, component, cls.msgname if cls is not None else f"MSG_{msg_id}", signed


class StreamMessage(enum.IntEnum):
    """Messages the link can ask for at an interval and decode (MAVLink message ids)."""

    SCALED_IMU = mav2.MAVLINK_MSG_ID_SCALED_IMU
    RAW_IMU = mav2.MAVLINK_MSG_ID_RAW_IMU
    SCALED_PRESSURE = mav2.MAVLINK_MSG_ID_SCALED_PRESSURE
    ATTITUDE = mav2.MAVLINK_MSG_ID_ATTITUDE
    ATTITUDE_QUATERNION = mav2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
    HIGHRES_IMU = mav2.MAVLINK_MSG_ID_HIGHRES_IMU
    RC_CHANNELS = mav2.MAVLINK_MSG_ID_RC_CHANNELS  # the pilot's switches (no sample is decoded)
    # the autopilot's velocity estimate and its estimator's status (``companion.io.mavlink.velocity``)
    LOCAL_POSITION_NED = mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    ODOMETRY = mav2.MAVLINK_MSG_ID_ODOMETRY
    EKF_STATUS_REPORT = mav2.MAVLINK_MSG_ID_EKF_STATUS_REPORT  # ArduPilot (no sample: the aiding)
    ESTIMATOR_STATUS = mav2.MAVLINK_MSG_ID_ESTIMATOR_STATUS  # PX4 (no sample: the aiding)
    GPS_RAW_INT = mav2.MAVLINK_MSG_ID_GPS_RAW_INT  # the GPS's fix (no sample: a lost fix ends the aiding)


@dataclass(frozen=True)
class StreamRequest:
    """One stream to request with MAV_CMD_SET_MESSAGE_INTERVAL."""

    message: StreamMessage
    rate_hz: float

    def __post_init__(self) -> None:
        """Reject rates the autopilot cannot be asked for."""
        if not (math.isfinite(self.rate_hz) and 0.0 < self.rate_hz <= 1000.0):
            raise ConfigError("StreamRequest", "rate_hz", f"must be in (0, 1000], got {self.rate_hz!r}")


# ArduPilot caps HIGHRES_IMU near 50 Hz: its IMU at ≥ 100 Hz comes as RAW_IMU (or SCALED_IMU).
ARDUPILOT_STREAMS = (
    StreamRequest(StreamMessage.RAW_IMU, 200.0),
    StreamRequest(StreamMessage.ATTITUDE_QUATERNION, 100.0),
    StreamRequest(StreamMessage.SCALED_PRESSURE, 20.0),
)
# PX4's HIGHRES_IMU is its IMU minus EKF2's bias estimate (mavlink/streams/HIGHRES_IMU.hpp), a bias
# that moves as EKF2 learns it, and without GPS learns it wrong (SIH, which has no accelerometer
# bias: 0.1-0.5 m/s², i.e. 0.1-0.5 m/s of drag velocity): the companion's estimator, which learns a
# bias of its own, takes the IMU as calibrated, SCALED_IMU (vehicle_imu, in mG and mrad/s as ArduPilot's).
PX4_STREAMS = (
    StreamRequest(StreamMessage.SCALED_IMU, 200.0),
    StreamRequest(StreamMessage.ATTITUDE_QUATERNION, 100.0),
    StreamRequest(StreamMessage.SCALED_PRESSURE, 20.0),
)


# the autopilot's velocity and the status that says whether it is aided, asked for when the config
# fuses it (``velocity.source`` autopilot or auto): ArduPilot's LOCAL_POSITION_NED (it has no
# ODOMETRY stream) and EKF_STATUS_REPORT; PX4's ODOMETRY (it carries EKF2's velocity variance) and
# ESTIMATOR_STATUS (1 Hz by default on the onboard link: asked faster, a loss is seen sooner); both
# GPS_RAW_INT, whose lost fix ends the aiding before the estimators' GPS timeouts do
ARDUPILOT_VELOCITY_STREAMS = (
    StreamRequest(StreamMessage.LOCAL_POSITION_NED, 30.0),
    StreamRequest(StreamMessage.EKF_STATUS_REPORT, 5.0),
    StreamRequest(StreamMessage.GPS_RAW_INT, 5.0),
)
PX4_VELOCITY_STREAMS = (
    StreamRequest(StreamMessage.ODOMETRY, 30.0),
    StreamRequest(StreamMessage.ESTIMATOR_STATUS, 5.0),
    StreamRequest(StreamMessage.GPS_RAW_INT, 5.0),
)


@dataclass(frozen=True)
class AttitudeSample:
    """The autopilot's attitude estimate (body → NED, w x y z) and body rates (FRD)."""

    t_s: float
    q_body_to_ned: NDArray[np.float64]
    omega_frd_rad_s: NDArray[np.float64]


Sample = ImuSample | BaroSample | AttitudeSample | AutopilotVelocitySample


@dataclass(frozen=True)
class StreamStats:
    """What arrived of one requested stream."""

    message: str
    requested_hz: float
    received: int
    rate_hz: float  # over the last couple of seconds; 0 when nothing arrived lately
    requests: int  # SET_MESSAGE_INTERVAL sent (the first and every re-request)
    last_ack_result: int | None
    slow_requests: int = 0  # re-requests in a row while it ran below SLOW_STREAM_FRACTION of its rate
    refused: bool = False  # the autopilot said it cannot send it: not asked for again


@dataclass(frozen=True)
class LinkCounters:
    """Counters of the link's traffic."""

    frames_received: int  # every decoded frame, before filtering
    frames_accepted: int  # from the autopilot, passed on
    frames_malformed: int
    frames_unknown: int  # valid frames of message ids the dialect does not know
    frames_foreign: int  # from an allowed sender other than the autopilot
    frames_bad_signature: int  # unsigned or badly signed while signing is on
    frames_not_allowed: int  # from a sender not on allowed_senders, dropped before any handler
    commands_received: int  # COMMAND_LONG/INT addressed to the companion, from any allowed sender
    frames_sent: int
    send_errors: int
    heartbeats_sent: int
    samples_unsynced: int  # decoded before any TIMESYNC estimate, dropped
    samples_invalid: int  # non-finite values, dropped
    samples_stale: int  # autopilot time not newer than the stream's previous sample, dropped
    samples_overflowed: int  # oldest dropped from a full sample queue
    callback_errors: int


@dataclass(frozen=True)
class LinkStats(LinkCounters):
    """The link's counters, its streams and its clock offset."""

    streams: tuple[StreamStats, ...]
    timesync: TimesyncStats
    timesync_offset_s: float | None


@dataclass
class _Stream:
    """Book-keeping of one requested stream."""

    request: StreamRequest
    received: int = 0
    requests: int = 0
    last_request_s: float = -math.inf
    last_arrival_s: float = -math.inf
    last_ack: int | None = None
    last_stamp_s: float = -math.inf  # the autopilot time of the last sample decoded from it
    arrivals: deque[float] = field(default_factory=lambda: deque(maxlen=2000))
    # (arrival on the companion's clock, stamp on the autopilot's) of each sample newer than the last
    stamps: deque[tuple[float, float]] = field(default_factory=lambda: deque(maxlen=2000))
    slow_requests: int = 0  # since it last ran at its rate
    left_slow: bool = False  # SLOW_STREAM_REQUESTS_MAX reached (and logged) while it stays slow
    refused: bool = False

    @property
    def rate_window_s(self) -> float:
        """How long after a request its arrivals are counted to judge whether it runs slow."""
        return max(STREAM_RATE_WINDOW_S, STREAM_RATE_WINDOW_SAMPLES / self.request.rate_hz)

    def rate_hz(self, now_s: float, window_s: float) -> float:
        """Arrivals per second over the last ``window_s`` (0 with fewer than 3 or all at one instant)."""
        recent = [t for t in self.arrivals if t >= now_s - window_s]
        span_s = recent[-1] - recent[0] if len(recent) >= 3 else 0.0
        return (len(recent) - 1) / span_s if span_s > 0.0 else 0.0

    def measured_rate_hz(self, now_s: float) -> float | None:
        """The rate the autopilot sends at, None until a whole window of arrivals followed the request.

        Counted on the autopilot's own stamps: a SITL slower than real time, or a companion whose
        reading stalled, does not make a stream look slow (asking again would not change either).
        The window starts after the request, so a rate the autopilot has just changed is not judged
        by samples from before; they must span at least half of it, so a stream that has only just
        started is not judged either.
        """
        window_s = self.rate_window_s
        if now_s - self.last_request_s < window_s:
            return None
        recent = [(t_arrival, t_ap) for t_arrival, t_ap in self.stamps if t_arrival >= now_s - window_s]
        if len(recent) < 3 or recent[-1][0] - recent[0][0] < 0.5 * window_s:
            return None
        span_ap_s = recent[-1][1] - recent[0][1]
        return (len(recent) - 1) / span_ap_s if span_ap_s > 0.0 else None


class StreamAsk(enum.Enum):
    """Why the link asks for a stream (again)."""

    FIRST = "first request"
    SILENT = "not arriving"
    SLOW = "below its rate"


class _MAVLink(mav2.MAVLink):
    """pymavlink's MAVLink 2 codec, checking a signature before it trusts the frame's timestamp.

    pymavlink records a stream's timestamp before comparing signatures, so one forged frame with a
    future timestamp would make every genuine frame of that stream look replayed; here a frame
    whose signature does not match changes nothing.
    """

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        """Signature first, then the replay check of pymavlink (timestamps must increase per stream)."""
        signing = self.signing
        h = hashlib.sha256()
        h.update(signing.secret_key)
        h.update(msgbuf[:-6])
        if not hmac.compare_digest(h.digest()[:6], bytes(msgbuf[-6:])):
            return False
        tlow, thigh = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
        timestamp = tlow + (thigh << 32)
        stream_key = (msgbuf[-13], srcSystem, srcComponent)
        last = signing.stream_timestamps.get(stream_key)
        if last is not None and timestamp <= last:
            return False  # replayed
        if last is None and timestamp + 6000 * 1000 < signing.timestamp:
            return False  # a new stream more than a minute old
        signing.stream_timestamps[stream_key] = timestamp
        signing.timestamp = max(signing.timestamp, timestamp)
        return True


def _bad_signature(msg: Msg) -> bool:
    """Whether a BAD_DATA message is a signing rejection."""
    return "signature" in str(getattr(msg, "reason", "")).lower()


def _registered(callbacks: list[Callable[[T], None]], callback: Callable[[T], None]) -> Callable[[], None]:
    """Add ``callback`` to ``callbacks``; the function that removes it again."""
    callbacks.append(callback)

    def unsubscribe() -> None:
        if callback in callbacks:
            callbacks.remove(callback)

    return unsubscribe


def _finite(*values: float) -> bool:
    """All finite."""
    return all(math.isfinite(v) for v in values)


class MavlinkLink:
    """An async MAVLink 2 link to one autopilot (``async with MavlinkLink(url) as link``)."""

    def __init__(
        self,
        url: str,
        *,
        source_system: int = 1,
        source_component: int = COMPANION_COMPONENT_ID,
        target_system: int = 1,
        target_component: int = 1,
        streams: Sequence[StreamRequest] = ARDUPILOT_STREAMS,
        signing_key: bytes | None = None,
        signing_link_id: int = 0,
        allowed_senders: Sequence[AllowedSender] | None = None,
        clock: Clock = time.monotonic,
        timesync_rate_hz: float = 10.0,
        timesync: TimesyncConfig | None = None,
        sample_queue_size: int = 4096,
        open_timeout_s: float = 5.0,
    ) -> None:
        self.url = parse_link_url(url)
        for name, value in (
            ("source_system", source_system),
            ("source_component", source_component),
            ("target_system", target_system),
            ("target_component", target_component),
        ):
            if not 1 <= value <= 255:
                raise ConfigError("MavlinkLink", name, f"must be in 1..255, got {value}")
        if signing_key is not None and len(signing_key) != 32:
            raise ConfigError("MavlinkLink", "signing_key", f"must be 32 bytes, got {len(signing_key)}")
        senders = tuple(default_senders(target_system) if allowed_senders is None else allowed_senders)
        if not any(s.matches(target_system, target_component) for s in senders):
            raise ConfigError(
                "MavlinkLink",
                "allowed_senders",
                f"must include the autopilot {target_system}/{target_component}, got "
                f"{[str(s) for s in senders]}",
            )
        if not 1.0 <= timesync_rate_hz <= 10.0:
            raise ConfigError(
                "MavlinkLink", "timesync_rate_hz", f"must be in [1, 10], got {timesync_rate_hz}"
            )
        self.source_system = source_system
        self.source_component = source_component
        self.target_system = target_system
        self.target_component = target_component
        self._clock = clock
        self._timesync_period_s = 1.0 / timesync_rate_hz
        self._open_timeout_s = open_timeout_s
        self._signing_key = signing_key
        self._signing_link_id = signing_link_id
        self.allowed_senders = senders
        self._rejections = {reason: _Rejections() for reason in Rejection}
        self._rejection_callbacks: list[Callable[[RejectionReport], None]] = []
        self.timesync = TimesyncEstimator(timesync)
        self._streams = {int(r.message): _Stream(r) for r in streams}
        self.velocity = VelocityDecoder()  # the estimator's status: whether its velocity is aided
        self._peer_known = False  # whether a request would reach the autopilot (see open)
        self._queue: asyncio.Queue[Sample] = asyncio.Queue(maxsize=sample_queue_size)
        self._sample_callbacks: list[Callable[[Sample], None]] = []
        self._msg_callbacks: list[Callable[[Msg], None]] = []
        self._command_callbacks: list[Callable[[Msg], None]] = []
        self._waiters: list[tuple[Callable[[Msg], bool], asyncio.Future[Msg]]] = []
        self._conn: Any = None
        self._mav: Any = None
        self._fd: int | None = None
        self._runner: asyncio.Task[None] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.last_heartbeat: Msg | None = None
        self.last_heartbeat_s: float | None = None
        self._n = dict.fromkeys((f.name for f in fields(LinkCounters)), 0)

    # ------------------------------------------------------------------ lifecycle

    async def __aenter__(self) -> MavlinkLink:
        await self.open()
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.close()

    async def open(self) -> None:
        """Open the transport, start reading and the periodic senders."""
        if self._conn is not None:
            return
        self._loop = asyncio.get_running_loop()
        try:
            self._conn = await asyncio.wait_for(asyncio.to_thread(self._open_transport), self._open_timeout_s)
        except TimeoutError as exc:
            raise LinkError(f"{self._url_text()}: not open after {self._open_timeout_s:g} s") from exc
        except (OSError, ValueError, ImportError) as exc:
            raise LinkError(f"{self._url_text()}: cannot open: {exc}") from exc
        self._mav = _MAVLink(self._conn, srcSystem=self.source_system, srcComponent=self.source_component)
        self._mav.robust_parsing = True
        if self._signing_key is not None:
            s = self._mav.signing
            s.secret_key = self._signing_key
            s.sign_outgoing = True
            s.allow_unsigned_callback = None  # every unsigned frame is rejected
            s.link_id = self._signing_link_id
            s.timestamp = int(max(time.time() - SIGNING_EPOCH_UNIX_S, 0.0) * 100_000)
        fd = getattr(self._conn, "fd", None)
        if fd is None:
            self._conn.close()
            self._conn = None
            raise LinkError(f"{self._url_text()}: the transport has no file descriptor to watch")
        self._fd = int(fd)
        # a udpin socket learns where the autopilot is from its first datagram: until then pymavlink
        # drops whatever is sent, so the streams are asked for when that frame arrives
        self._peer_known = self.url.kind is not TransportKind.UDP_IN
        self._loop.add_reader(self._fd, self._on_readable)
        self._runner = asyncio.create_task(self._run(), name=f"mavlink-link {self._url_text()}")

    async def close(self) -> None:
        """Report the rejections not yet reported, stop the senders and the reader, close; idempotent."""
        if self._mav is not None:
            self.flush_rejections(now=True)
        runner, self._runner = self._runner, None
        if runner is not None:
            runner.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await asyncio.wait_for(runner, timeout=2.0)
        if self._fd is not None and self._loop is not None:
            self._loop.remove_reader(self._fd)
            self._fd = None
        for _, fut in self._waiters:
            if not fut.done():
                fut.set_exception(LinkError("link closed"))
        self._waiters.clear()
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.close()
            self._conn = None

    def _url_text(self) -> str:
        """The URL for messages."""
        u = self.url
        where = f"{u.device}:{u.baud}" if u.kind is TransportKind.SERIAL else f"{u.host}:{u.port}"
        return f"{u.kind.value}://{where}"

    def _open_transport(self) -> Any:
        """pymavlink's transport for the URL (blocking: runs in a thread)."""
        from pymavlink import mavutil

        u, sys_id, comp = self.url, self.source_system, self.source_component
        if u.is_datagram:
            listen = u.kind is TransportKind.UDP_IN
            return mavutil.mavudp(
                f"{u.host}:{u.port}", input=listen, source_system=sys_id, source_component=comp
            )
        if u.kind is TransportKind.TCP:
            return mavutil.mavtcp(
                f"{u.host}:{u.port}", source_system=sys_id, source_component=comp, retries=0
            )
        return mavutil.mavserial(u.device, baud=u.baud, source_system=sys_id, source_component=comp)

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The bound ``(host, port)`` of a network transport (the real port when bound to 0)."""
        port = getattr(self._conn, "port", None)
        try:
            host, number = port.getsockname()[:2]  # type: ignore[union-attr]
        except (AttributeError, OSError):
            return None
        return str(host), int(number)

    @property
    def mav(self) -> Any:
        """The MAVLink 2 encoder (``link.mav.heartbeat_encode(...)`` builds messages to ``send``)."""
        if self._mav is None:
            raise LinkError("link not open")
        return self._mav

    def now_s(self) -> float:
        """The companion's clock."""
        return self._clock()

    # ------------------------------------------------------------------ sending

    def send(self, msg: Msg) -> None:
        """Encode and send one message (signed when a key is set); transport errors are counted."""
        if self._mav is None:
            raise LinkError("link not open")
        try:
            self._mav.send(msg)
        except _ENCODE_ERRORS as exc:
            raise LinkError(f"cannot encode {msg.get_type()}: {exc}") from exc
        except OSError:
            self._n["send_errors"] += 1
            return
        self._n["frames_sent"] += 1

    def ack_command(self, command_msg: Msg, result: int, progress: int = 0, result_param2: int = 0) -> None:
        """COMMAND_ACK of ``command_msg`` (from ``on_command``) to whoever sent it."""
        self.send(
            self.mav.command_ack_encode(
                command_msg.command,
                result,
                progress,
                result_param2,
                command_msg.get_srcSystem(),
                command_msg.get_srcComponent(),
            )
        )

    def command_long(self, command: int, *params: float, confirmation: int = 0) -> None:
        """Send a COMMAND_LONG to the autopilot (missing parameters 0)."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.send(
            self.mav.command_long_encode(self.target_system, self.target_component, command, confirmation, *p)
        )

    # ------------------------------------------------------------------ waiting for messages

    async def wait_for(self, predicate: Callable[[Msg], bool], timeout_s: float, what: str = "") -> Msg:
        """The first accepted message from the autopilot satisfying ``predicate`` within ``timeout_s``."""
        fut = self._expect(predicate)
        try:
            return await asyncio.wait_for(fut, timeout_s)
        except TimeoutError as exc:
            raise LinkTimeoutError(f"no {what or 'matching message'} within {timeout_s:g} s") from exc
        finally:
            self._forget(fut)

    async def request(
        self,
        msg: Msg | Callable[[int], Msg],
        reply: Callable[[Msg], bool],
        timeout_s: float,
        attempts: int = 3,
        what: str = "",
    ) -> Msg:
        """Send ``msg`` (or ``msg(attempt)``) until a reply satisfies ``reply``; ``timeout_s`` in all."""
        per_attempt_s = timeout_s / max(attempts, 1)
        for attempt in range(max(attempts, 1)):
            fut = self._expect(reply)
            try:
                self.send(msg(attempt) if callable(msg) else msg)
                return await asyncio.wait_for(fut, per_attempt_s)
            except TimeoutError:
                continue
            finally:
                self._forget(fut)
        raise LinkTimeoutError(f"no {what or 'reply'} within {timeout_s:g} s ({attempts} attempts)")

    def _expect(self, predicate: Callable[[Msg], bool]) -> asyncio.Future[Msg]:
        """Register a waiter before sending what it answers."""
        if self._loop is None:
            raise LinkError("link not open")
        fut: asyncio.Future[Msg] = self._loop.create_future()
        self._waiters.append((predicate, fut))
        return fut

    def _forget(self, fut: asyncio.Future[Msg]) -> None:
        """Drop a waiter."""
        self._waiters = [(p, f) for p, f in self._waiters if f is not fut]

    def subscribe(self, callback: Callable[[Msg], None]) -> Callable[[], None]:
        """Call ``callback`` with every accepted message; returns the unsubscribe function."""
        return _registered(self._msg_callbacks, callback)

    def on_command(self, callback: Callable[[Msg], None]) -> Callable[[], None]:
        """Call ``callback`` with every COMMAND_LONG/COMMAND_INT addressed to this system and component.

        From any allowed sender (a GCS's command reaches the companion routed by the autopilot); broadcast
        commands (target component 0) are not passed: the autopilot answers those.
        """
        return _registered(self._command_callbacks, callback)

    def on_rejection(self, callback: Callable[[RejectionReport], None]) -> Callable[[], None]:
        """Call ``callback`` with each rejection report (without any, reports are logged as warnings)."""
        return _registered(self._rejection_callbacks, callback)

    def on_sample(self, callback: Callable[[Sample], None]) -> Callable[[], None]:
        """Call ``callback`` with every decoded sample; returns the unsubscribe function."""
        return _registered(self._sample_callbacks, callback)

    async def samples(self, timeout_s: float = 1.0) -> AsyncIterator[Sample]:
        """Decoded samples in arrival order; raises LinkTimeoutError after ``timeout_s`` of silence."""
        while True:
            try:
                yield await asyncio.wait_for(self._queue.get(), timeout_s)
            except TimeoutError as exc:
                raise LinkTimeoutError(f"no sample within {timeout_s:g} s") from exc

    # ------------------------------------------------------------------ stats

    @property
    def stats(self) -> LinkStats:
        """Counters and stream rates now."""
        now = self._clock()
        offset = self.timesync.offset_ns
        return LinkStats(
            **self._n,
            streams=tuple(self._stream_stats(s, now) for s in self._streams.values()),
            timesync=self.timesync.stats,
            timesync_offset_s=None if offset is None else offset / NS_PER_S,
        )

    @staticmethod
    def _stream_stats(s: _Stream, now_s: float, window_s: float = STREAM_RATE_WINDOW_S) -> StreamStats:
        """One stream's figures; the rate over the arrivals of the last ``window_s``."""
        return StreamStats(
            s.request.message.name,
            s.request.rate_hz,
            s.received,
            s.rate_hz(now_s, window_s),
            s.requests,
            s.last_ack,
            s.slow_requests,
            s.refused,
        )

    @property
    def has_peer(self) -> bool:
        """Whether what the link sends reaches the autopilot (udpin: once the autopilot has spoken)."""
        return self._peer_known

    # ------------------------------------------------------------------ periodic senders

    async def _run(self) -> None:
        """The heartbeat, TIMESYNC and stream-supervision loops."""
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._every(HEARTBEAT_PERIOD_S, self._send_heartbeat))
            tg.create_task(self._every(self._timesync_period_s, self._send_timesync_request))
            tg.create_task(self._every(STREAM_CHECK_PERIOD_S, self.check_streams))
            tg.create_task(self._every(1.0, self.flush_rejections))

    async def _every(self, period_s: float, action: Callable[[], None]) -> None:
        """Run ``action`` now and every ``period_s`` (a failing action is logged, never fatal)."""
        while True:
            try:
                action()
            except LinkError as exc:
                log.warning("%s: %s", self._url_text(), exc)
            await asyncio.sleep(period_s)

    def _send_heartbeat(self) -> None:
        """HEARTBEAT as an onboard controller."""
        self.send(COMPANION_HEARTBEAT.encode(self.mav))
        self._n["heartbeats_sent"] += 1

    def _send_timesync_request(self) -> None:
        """A TIMESYNC request: tc1 = 0, ts1 = companion time in ns."""
        ts1 = round(self._clock() * NS_PER_S)
        self.timesync.on_request_sent(ts1)
        self.send(self.mav.timesync_encode(0, ts1))

    def check_streams(self) -> None:
        """Ask for each stream that needs it (the link does this every ``STREAM_CHECK_PERIOD_S``).

        Nothing before the link has a peer; never a stream the autopilot refused. A stream is asked
        for at first, while silent for 3 intervals (≥ 1.5 s), and while it runs below
        ``SLOW_STREAM_FRACTION`` of its rate (at most ``SLOW_STREAM_REQUESTS_MAX`` times in a row).
        """
        if not self._peer_known:
            return
        now = self._clock()
        for s in self._streams.values():
            ask = self._stream_ask(s, now)
            if ask is not None:
                self._request_stream(s, ask, now)

    def _stream_ask(self, s: _Stream, now_s: float) -> StreamAsk | None:
        """Why ``s`` must be asked for now, None if it need not (or must not) be."""
        if s.refused:
            return None
        if s.requests == 0:
            return StreamAsk.FIRST
        patience_s = max(3.0 / s.request.rate_hz, 1.5)
        if now_s - max(s.last_arrival_s, s.last_request_s) >= patience_s:
            return StreamAsk.SILENT
        rate_hz = s.measured_rate_hz(now_s)
        if rate_hz is None:
            return None
        if rate_hz >= SLOW_STREAM_FRACTION * s.request.rate_hz:
            s.slow_requests, s.left_slow = 0, False  # at its rate: a later slow-down is asked about anew
            return None
        if s.slow_requests < SLOW_STREAM_REQUESTS_MAX:
            return StreamAsk.SLOW
        if not s.left_slow:
            s.left_slow = True
            log.warning(
                "%s: %s stays at %.1f Hz of the %g Hz asked after %d re-requests; not asking again",
                self._url_text(),
                s.request.message.name,
                rate_hz,
                s.request.rate_hz,
                s.slow_requests,
            )
        return None

    def _request_stream(self, s: _Stream, ask: StreamAsk, now_s: float) -> None:
        """Send one SET_MESSAGE_INTERVAL for ``s`` (a slow stream's re-request is logged)."""
        if ask is StreamAsk.SLOW:
            s.slow_requests += 1
            log.info(
                "%s: %s at %.1f Hz of the %g Hz asked: asking again (%d/%d)",
                self._url_text(),
                s.request.message.name,
                s.rate_hz(now_s, s.rate_window_s),
                s.request.rate_hz,
                s.slow_requests,
                SLOW_STREAM_REQUESTS_MAX,
            )
        interval_us = 1e6 / s.request.rate_hz
        self.command_long(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, float(s.request.message), interval_us)
        s.requests += 1
        s.last_request_s = now_s

    def _on_statustext(self, msg: Msg) -> None:
        """A refusal of one of our streams marks it refused (logged once); other texts are not ours."""
        match = _REFUSAL_TEXT.search(str(msg.text))
        if match is None:
            return
        stream = self._streams.get(int(match.group(1)))
        if stream is None or stream.refused:
            return
        stream.refused = True
        log.warning(
            "%s: the autopilot cannot send %s (%r): not asking for it again",
            self._url_text(),
            stream.request.message.name,
            match.group(0),
        )

    # ------------------------------------------------------------------ rejections

    def _reject(self, reason: Rejection, sender: tuple[int, int] | None, message: str) -> None:
        """Count a dropped frame for its report; the first one since a quiet period is reported at once."""
        r = self._rejections[reason]
        r.frames += 1
        r.last_message = message
        if sender is not None and (sender in r.senders or len(r.senders) < _REJECTION_SENDERS_KEPT):
            r.senders[sender] = None
        if r.frames == 1 and self._clock() - r.last_report_s >= REJECTION_REPORT_PERIOD_S:
            self._report(reason)

    def flush_rejections(self, *, now: bool = False) -> None:
        """Report what each reason dropped since its last report, once the period has passed (or ``now``)."""
        t_s = self._clock()
        for reason, r in self._rejections.items():
            if r.frames and (now or t_s - r.last_report_s >= REJECTION_REPORT_PERIOD_S):
                self._report(reason)

    def _report(self, reason: Rejection) -> None:
        """Hand one report to the callbacks (or the log) and start counting afresh."""
        r, now = self._rejections[reason], self._clock()
        senders = tuple(r.senders)
        report = RejectionReport(
            reason,
            r.frames,
            senders[:REJECTION_SENDERS_SHOWN],
            max(len(senders) - REJECTION_SENDERS_SHOWN, 0),
            now - r.last_report_s if math.isfinite(r.last_report_s) else 0.0,
            r.last_message,
        )
        self._rejections[reason] = _Rejections(last_report_s=now)
        if not self._rejection_callbacks:
            log.warning("%s: %s", self._url_text(), report.describe())
        self._call_each(self._rejection_callbacks, report, "rejection")

    # ------------------------------------------------------------------ receiving

    def _on_readable(self) -> None:
        """Drain what the transport holds now (runs on the event loop; never raises)."""
        for _ in range(_MAX_READS_PER_WAKE):
            conn = self._conn
            if conn is None:
                return
            try:
                data = conn.recv(_READ_BYTES)
            except Exception as exc:  # a transport failing on hostile or vanished peers
                self._n["send_errors"] += 1
                log.debug("%s: read failed: %s", self._url_text(), exc)
                return
            if not data:
                return
            self.feed(bytes(data) if not isinstance(data, str) else data.encode("latin-1"))

    def feed(self, data: bytes) -> None:
        """Parse bytes read from the transport (one datagram for UDP); bad frames are counted."""
        mav = self._mav
        if mav is None:
            return
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception:  # pymavlink on hostile bytes: anything but a message is a bad frame
            self._n["frames_malformed"] += 1
            self._reset_parser()
            return
        if self.url.is_datagram and mav.buf_len() > 0:  # a frame cut at the end of the datagram
            self._n["frames_malformed"] += 1
            self._reset_parser()
        for msg in msgs:
            try:
                self._handle(msg)
            except Exception:  # a well-formed frame with values our decoding cannot take
                self._n["frames_malformed"] += 1
                log.debug("%s: dropped a frame", self._url_text(), exc_info=True)

    def _reset_parser(self) -> None:
        """Forget partly parsed bytes (the signing state stays)."""
        mav = self._mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mav2.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def _handle(self, msg: Msg) -> None:
        """Filter one parsed message, then answer, decode and dispatch it."""
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            if not _bad_signature(msg):
                self._n["frames_malformed"] += 1
                return
            self._n["frames_bad_signature"] += 1
            header = _frame_header(bytes(msg.data))
            signed = header is not None and header[3]
            self._reject(
                Rejection.BAD_SIGNATURE if signed else Rejection.UNSIGNED,
                None if header is None else header[:2],
                "?" if header is None else header[2],
            )
            return
        self._n["frames_received"] += 1
        if mtype.startswith("UNKNOWN_"):
            self._n["frames_unknown"] += 1
            return
        sender = (msg.get_srcSystem(), msg.get_srcComponent())
        if not any(s.matches(*sender) for s in self.allowed_senders):
            self._n["frames_not_allowed"] += 1
            self._reject(Rejection.NOT_ALLOWED, sender, mtype)
            return
        if mtype in ("COMMAND_LONG", "COMMAND_INT") and (msg.target_system, msg.target_component) == (
            self.source_system,
            self.source_component,
        ):
            self._n["commands_received"] += 1
            self._call_each(self._command_callbacks, msg, "command")
            return
        if sender != (self.target_system, self.target_component):
            self._n["frames_foreign"] += 1
            return
        self._n["frames_accepted"] += 1
        if not self._peer_known:  # the autopilot's first frame: now a request reaches it
            self._peer_known = True
            self.check_streams()
        now = self._clock()
        msg_id = msg.get_msgId()
        stream = self._streams.get(msg_id)
        if stream is not None:
            stream.received += 1
            stream.last_arrival_s = now
            stream.arrivals.append(now)
            sample = self._decode(msg) if self._advances(stream, msg) else None
            if sample is not None:
                self._deliver(sample)
        if mtype == "HEARTBEAT":
            self.last_heartbeat, self.last_heartbeat_s = msg, now
        elif mtype == "TIMESYNC":
            self._on_timesync(msg, now)
        elif mtype == "COMMAND_ACK" and msg.command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._on_interval_ack(msg)
        elif mtype == "STATUSTEXT":
            self._on_statustext(msg)
        elif mtype in ("EKF_STATUS_REPORT", "ESTIMATOR_STATUS"):
            self.velocity.status(msg, now)
        elif mtype == "GPS_RAW_INT":
            self.velocity.gps(msg, now)
        for predicate, fut in list(self._waiters):
            if not fut.done() and self._matches(predicate, msg):
                fut.set_result(msg)
        self._call_each(self._msg_callbacks, msg, "message")

    def _call_each(self, callbacks: list[Callable[[T], None]], arg: T, what: str) -> None:
        """Hand ``arg`` to every callback; one that raises is counted and logged, never fatal."""
        for callback in list(callbacks):
            try:
                callback(arg)
            except Exception:
                self._n["callback_errors"] += 1
                log.exception("%s callback failed", what)

    def _matches(self, predicate: Callable[[Msg], bool], msg: Msg) -> bool:
        """A waiter's predicate, false when it cannot judge the message."""
        try:
            return bool(predicate(msg))
        except (AttributeError, TypeError, ValueError):
            return False

    def _on_timesync(self, msg: Msg, now_s: float) -> None:
        """Answer the autopilot's request; feed answers to ours to the estimator."""
        now_ns = round(now_s * NS_PER_S)
        if msg.tc1 == 0:
            self.send(self.mav.timesync_encode(now_ns, msg.ts1))
        else:
            self.timesync.on_response(int(msg.ts1), int(msg.tc1), now_ns)

    def _on_interval_ack(self, msg: Msg) -> None:
        """Record the result of a SET_MESSAGE_INTERVAL (ArduPilot does not say which message)."""
        for s in self._streams.values():
            if s.requests > 0:
                s.last_ack = int(msg.result)

    def _advances(self, stream: _Stream, msg: Msg) -> bool:
        """Whether the stamp is newer than the stream's last (a jump back > 1 s, a reboot, is taken)."""
        if hasattr(msg, "time_usec"):
            t_ap_s = msg.time_usec * 1e-6
        elif hasattr(msg, "time_boot_ms"):
            t_ap_s = msg.time_boot_ms * 1e-3
        else:  # no stamp (EKF_STATUS_REPORT): counted on its arrivals
            now = self._clock()
            stream.stamps.append((now, now))
            return True
        if stream.last_stamp_s - 1.0 < t_ap_s <= stream.last_stamp_s:
            self._n["samples_stale"] += 1
            return False
        if t_ap_s < stream.last_stamp_s:
            stream.stamps.clear()  # a reboot: the rate is counted afresh on the new time base
        stream.last_stamp_s = t_ap_s
        stream.stamps.append((self._clock(), t_ap_s))
        return True

    def _decode(self, msg: Msg) -> Sample | None:
        """A stream message as a sample on the companion's clock (None: not stamped or not finite)."""
        mtype = msg.get_type()
        if mtype in ("RAW_IMU", "SCALED_IMU"):
            t_ap_s = msg.time_usec * 1e-6 if mtype == "RAW_IMU" else msg.time_boot_ms * 1e-3
            accel = np.array([msg.xacc, msg.yacc, msg.zacc], dtype=np.float64) * (GRAVITY_M_S2 / 1000.0)
            gyro = np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=np.float64) * 1e-3
            return self._imu(t_ap_s, gyro, accel)
        if mtype == "HIGHRES_IMU":
            accel = np.array([msg.xacc, msg.yacc, msg.zacc], dtype=np.float64)
            gyro = np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=np.float64)
            return self._imu(msg.time_usec * 1e-6, gyro, accel)
        if mtype == "SCALED_PRESSURE":
            pressure_pa, temp_c = float(msg.press_abs) * 100.0, float(msg.temperature) / 100.0
            if not (_finite(pressure_pa, temp_c) and pressure_pa > 0.0):
                self._n["samples_invalid"] += 1
                return None
            t = self._stamp(msg.time_boot_ms * 1e-3)
            return None if t is None else BaroSample(t, pressure_pa, temp_c)
        if mtype == "ATTITUDE_QUATERNION":
            q = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=np.float64)
            omega = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=np.float64)
            return self._attitude(msg.time_boot_ms * 1e-3, q, omega)
        if mtype == "ATTITUDE":
            if not _finite(msg.roll, msg.pitch, msg.yaw):
                self._n["samples_invalid"] += 1
                return None
            q = euler_to_quat(float(msg.roll), float(msg.pitch), float(msg.yaw))
            omega = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=np.float64)
            return self._attitude(msg.time_boot_ms * 1e-3, q, omega)
        if mtype in ("LOCAL_POSITION_NED", "ODOMETRY"):
            decoded = decode_velocity(msg)
            if decoded is None:
                self._n["samples_invalid"] += 1
                return None
            t = self._stamp(decoded.t_autopilot_s)
            return None if t is None else self.velocity.sample(decoded, t, self._clock())
        return None

    def _stamp(self, t_autopilot_s: float) -> float | None:
        """An autopilot time on the companion's clock, None (counted) before any TIMESYNC estimate."""
        if not self.timesync.has_estimate:
            self._n["samples_unsynced"] += 1
            return None
        return self.timesync.autopilot_to_companion_s(t_autopilot_s)

    def _imu(self, t_ap_s: float, gyro: NDArray[np.float64], accel: NDArray[np.float64]) -> ImuSample | None:
        """An ImuSample if the values are finite and the time can be stamped."""
        if not (np.all(np.isfinite(gyro)) and np.all(np.isfinite(accel))):
            self._n["samples_invalid"] += 1
            return None
        t = self._stamp(t_ap_s)
        return None if t is None else ImuSample(t, gyro, accel)

    def _attitude(
        self, t_ap_s: float, q: NDArray[np.float64], omega: NDArray[np.float64]
    ) -> AttitudeSample | None:
        """An AttitudeSample if the quaternion is finite and near unit length and the time stamps."""
        norm = float(np.linalg.norm(q))
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(omega)) and abs(norm - 1.0) < 0.01):
            self._n["samples_invalid"] += 1
            return None
        t = self._stamp(t_ap_s)
        return None if t is None else AttitudeSample(t, q / norm, omega)

    def _deliver(self, sample: Sample) -> None:
        """Queue a sample (dropping the oldest when full) and call the sample callbacks."""
        if self._queue.full():
            self._queue.get_nowait()
            self._n["samples_overflowed"] += 1
        self._queue.put_nowait(sample)
        self._call_each(self._sample_callbacks, sample, "sample")
