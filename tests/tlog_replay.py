"""Recorded autopilot traffic (tlogs) replayed against the product's own code.

A tlog (pymavlink's telemetry log, as MAVProxy and QGroundControl write it) is a sequence of
records: the arrival time as 8 bytes big-endian microseconds since the Unix epoch, then one whole
MAVLink frame as it came off the wire. The files under ``tests/data/autopilots/`` were recorded
from the real PX4 SITL and ArduCopter SITL (see the README there); the helpers here hand their
bytes, unchanged, to what the product reads them with:

- ``LinkReplay``: a ``MavlinkLink`` opened on a real (loopback) socket whose clock is the tlog's
  arrival times, each frame passed to the link's own decoder (``MavlinkLink.feed``) at its
  recorded instant; what the link sends back goes to the socket's far end, nobody listens there.
- ``RecordedAutopilot``: the recording as a UDP peer: its frames sent to a port at the recorded
  spacing divided by ``speed``, and each request that comes back to its socket answered with the
  recorded reply (PARAM_VALUE by name, the COMMAND_ACK of a command, a TIMESYNC answer carrying the
  autopilot's recorded clock moved on by the time elapsed and the request's own ``ts1``, which is all
  a TIMESYNC answer carries of the request), so an adapter's handshake runs against what the real
  autopilot answered. MAVSDK, which owns its socket, and a ``udpin`` MavlinkLink are fed this way.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.io.mavlink_link import PX4_STREAMS, MavlinkLink, StreamMessage, StreamRequest

DATA = Path(__file__).resolve().parent / "data" / "autopilots"
_STAMP = struct.Struct(">Q")
_V2_HEADER, _V1_HEADER, _CRC, _SIGNATURE = 10, 6, 2, 13

# the recorded PX4 traffic answers the link of its day, which asked for HIGHRES_IMU; the link now asks
# for SCALED_IMU (calibrated, without EKF2's bias estimate), which PX4 sends on the same 4 ms samples
# at the same rate: the replays ask as the recording's link asked
RECORDED_PX4_STREAMS = tuple(
    StreamRequest(StreamMessage.HIGHRES_IMU, s.rate_hz) if s.message is StreamMessage.SCALED_IMU else s
    for s in PX4_STREAMS
)


@dataclass(frozen=True)
class Record:
    """One recorded frame: its arrival (Unix seconds) and its bytes as received."""

    t_s: float
    frame: bytes

    @property
    def msg_id(self) -> int:
        """The frame's message id (from its header)."""
        if self.frame[0] == mav2.PROTOCOL_MARKER_V2:
            return self.frame[7] | self.frame[8] << 8 | self.frame[9] << 16
        return self.frame[5]

    @property
    def sender(self) -> tuple[int, int]:
        """(system, component) of the frame's sender."""
        if self.frame[0] == mav2.PROTOCOL_MARKER_V2:
            return self.frame[5], self.frame[6]
        return self.frame[3], self.frame[4]

    def decode(self) -> Any:
        """The frame as a pymavlink message (ValueError if it is not one whole valid frame)."""
        dec = mav2.MAVLink(None)
        dec.robust_parsing = True
        msgs = dec.parse_buffer(self.frame) or []
        if len(msgs) != 1 or msgs[0].get_type() == "BAD_DATA":
            raise ValueError(f"not one valid MAVLink frame: {self.frame[:12].hex()}...")
        return msgs[0]


def _frame_length(buf: bytes, at: int) -> int:
    """The length of the frame starting at ``buf[at]`` (from its header)."""
    marker = buf[at]
    if marker == mav2.PROTOCOL_MARKER_V2:
        signed = buf[at + 2] & mav2.MAVLINK_IFLAG_SIGNED
        return _V2_HEADER + buf[at + 1] + _CRC + (_SIGNATURE if signed else 0)
    if marker == mav2.PROTOCOL_MARKER_V1:
        return _V1_HEADER + buf[at + 1] + _CRC
    raise ValueError(f"offset {at}: byte {marker:#04x} starts no MAVLink frame")


def parse_tlog(data: bytes) -> list[Record]:
    """The records of a tlog's bytes (ValueError naming the offset of anything else)."""
    records, at = [], 0
    while at < len(data):
        if at + _STAMP.size + _V1_HEADER > len(data):
            raise ValueError(f"offset {at}: a truncated record")
        (t_us,) = _STAMP.unpack_from(data, at)
        start = at + _STAMP.size
        end = start + _frame_length(data, start)
        if end > len(data):
            raise ValueError(f"offset {at}: a truncated frame")
        records.append(Record(t_us * 1e-6, data[start:end]))
        at = end
    return records


def read_tlog(name: str | Path) -> list[Record]:
    """The records of a tlog under ``tests/data/autopilots/`` (or at a path)."""
    path = Path(name) if Path(name).is_absolute() else DATA / name
    return parse_tlog(path.read_bytes())


def write_tlog(records: Iterable[Record]) -> bytes:
    """A tlog's bytes (the inverse of ``parse_tlog``)."""
    return b"".join(_STAMP.pack(round(r.t_s * 1e6)) + r.frame for r in records)


def messages(records: Iterable[Record], *names: str) -> list[Any]:
    """The decoded messages of ``records`` whose type is one of ``names`` (all when none)."""
    out = []
    for r in records:
        msg = r.decode()
        if not names or msg.get_type() in names:
            msg._timestamp = r.t_s
            out.append(msg)
    return out


class ReplayClock:
    """A clock that reads what the replay set: the recorded arrival of the frame being fed."""

    def __init__(self, t_s: float = 0.0) -> None:
        self.t_s = t_s

    def __call__(self) -> float:
        return self.t_s


class LinkReplay:
    """A MavlinkLink on a loopback UDP socket, fed the records at their recorded instants."""

    def __init__(
        self,
        records: Sequence[Record],
        *,
        streams: Sequence[StreamRequest] = (),
        target_system: int | None = None,
    ) -> None:
        self.records = list(records)
        self._next = 0  # the first record not fed yet
        self.clock = ReplayClock(self.records[0].t_s)
        # udpout to a port nobody reads: the link has a peer at once, what it sends is dropped
        self._sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sink.bind(("127.0.0.1", 0))
        system = target_system if target_system is not None else autopilot_system(self.records)
        self.link = MavlinkLink(
            f"udpout://127.0.0.1:{self._sink.getsockname()[1]}",
            streams=streams,
            target_system=system,
            clock=self.clock,
        )

    async def __aenter__(self) -> LinkReplay:
        await self.link.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.link.close()
        self._sink.close()

    def feed_until(self, t_s: float) -> None:
        """Feed every record not yet fed that arrived before ``t_s`` (the stream checks run as they
        would, between arrivals)."""
        while self._next < len(self.records) and self.records[self._next].t_s < t_s:
            r = self.records[self._next]
            self.clock.t_s = r.t_s
            self.link.feed(r.frame)
            self.link.check_streams()
            self._next += 1
        self.clock.t_s = max(self.clock.t_s, t_s)

    def feed_all(self) -> None:
        """Feed the whole recording."""
        self.feed_until(self.records[-1].t_s + 1e-6)


def autopilot_system(records: Iterable[Record]) -> int:
    """The system id of the first HEARTBEAT's sender (PX4 SITL instance N is system N + 1)."""
    for r in records:
        if r.msg_id == mav2.MAVLINK_MSG_ID_HEARTBEAT:
            return r.sender[0]
    raise ValueError("the recording holds no HEARTBEAT")


class RecordedAutopilot:
    """The recording as a UDP peer: sends the records to ``127.0.0.1:port`` spaced as recorded
    ÷ ``speed`` (from one socket, in a thread) and answers what arrives at that socket with the
    recorded reply (see the module text); requests the recording holds no reply to go unanswered."""

    def __init__(self, records: Sequence[Record], port: int, *, speed: float = 1.0) -> None:
        self.records = list(records)
        self.port = port
        self.speed = speed
        self.sent = 0
        self.answered: list[str] = []
        self.received: list[Any] = []
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", 0))
        self._sock.settimeout(0.05)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._finished = threading.Event()
        self._system = autopilot_system(self.records)
        self._enc = mav2.MAVLink(None, srcSystem=self._system, srcComponent=1)
        self._tc1_ns = _recorded_autopilot_time_ns(self.records)
        self._start = 0.0
        self._decoded = [(r, r.decode()) for r in self.records]
        self._threads = [threading.Thread(target=f, daemon=True) for f in (self._send_records, self._answer)]

    def __enter__(self) -> RecordedAutopilot:
        self._start = time.monotonic()
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5.0)
        self._sock.close()

    def _sendto(self, frame: bytes, to: tuple[str, int]) -> None:
        with self._lock:
            self._sock.sendto(frame, to)

    def _send_records(self) -> None:
        t0 = self.records[0].t_s
        for r in self.records:
            wait_s = self._start + (r.t_s - t0) / self.speed - time.monotonic()
            if wait_s > 0.0 and self._stop.wait(wait_s):
                return
            self._sendto(r.frame, ("127.0.0.1", self.port))
            self.sent += 1
        self._finished.set()

    def wait_done(self, timeout_s: float) -> bool:
        """Block until every record was sent (or ``timeout_s``); whether they were."""
        return self._finished.wait(timeout_s)

    def _answer(self) -> None:
        dec = mav2.MAVLink(None)
        dec.robust_parsing = True
        while not self._stop.is_set():
            try:
                data, peer = self._sock.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            for msg in dec.parse_buffer(data) or []:
                self.received.append(msg)
                reply = self.reply_to(msg)
                if reply is not None:
                    self.answered.append(msg.get_type())
                    self._sendto(reply, peer)

    def recorded(self, mtype: str, **fields: Any) -> Record | None:
        """The first recorded frame of ``mtype`` whose fields have these values."""
        for r, msg in self._decoded:
            if msg.get_type() == mtype and all(getattr(msg, k) == v for k, v in fields.items()):
                return r
        return None

    def reply_to(self, msg: Any) -> bytes | None:
        """The recorded reply to ``msg`` (None when the recording has none)."""
        mtype = msg.get_type()
        if mtype == "PARAM_REQUEST_READ":
            r = self.recorded("PARAM_VALUE", param_id=msg.param_id)
        elif mtype == "COMMAND_LONG":
            r = self.recorded("COMMAND_ACK", command=msg.command)
        elif mtype == "TIMESYNC" and msg.tc1 == 0:
            elapsed_ns = round((time.monotonic() - self._start) * self.speed * 1e9)
            reply = self._enc.timesync_encode(self._tc1_ns + elapsed_ns, msg.ts1)
            return bytes(reply.pack(self._enc))
        else:
            r = None
        return None if r is None else r.frame


def _recorded_autopilot_time_ns(records: Iterable[Record]) -> int:
    """The autopilot's clock in its first recorded TIMESYNC answer (1 s if there is none)."""
    for msg in messages(records, "TIMESYNC"):
        if msg.tc1 != 0:
            return int(msg.tc1)
    return 1_000_000_000
