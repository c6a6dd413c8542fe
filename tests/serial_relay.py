"""A UART for the tests: a pseudo-terminal whose far end is bridged to a UDP autopilot.

The companion opens the pty's slave (``/dev/pts/N``) as it opens ``/dev/ttyAMA0``: through
pyserial, at a baud. The relay holds the master: each datagram from the autopilot (``companion-sitl
serve``) is written to it, and the bytes the companion writes are cut into whole MAVLink frames and
sent to the autopilot one datagram each, as mavlink-router does between a UART and UDP. Both ways
the bytes are paced at the baud's 8N1 rate (10 bits a byte), so that a link that would not fit in
921600 baud does not pass here either; what a direction cannot take (its pty buffer full, as a UART
overrun) is dropped and counted.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import socket
import threading
import time
import tty
from collections import Counter

BITS_PER_BYTE = 10  # 8N1: a start bit, 8 data bits, a stop bit
_V2, _V1 = 0xFD, 0xFE
_V2_HEADER, _V1_HEADER, _CRC, _SIGNATURE = 10, 6, 2, 13


def split_frames(buffer: bytearray) -> list[bytes]:
    """Whole MAVLink 1/2 frames taken from the front of ``buffer`` (bytes before a start marker
    are skipped; an unfinished frame stays in it)."""
    frames = []
    while buffer:
        start = next((i for i, b in enumerate(buffer) if b in (_V1, _V2)), len(buffer))
        del buffer[:start]
        if len(buffer) < 3:
            break
        if buffer[0] == _V2:
            size = _V2_HEADER + buffer[1] + _CRC + (_SIGNATURE if buffer[2] & 0x01 else 0)
        else:
            size = _V1_HEADER + buffer[1] + _CRC
        if len(buffer) < size:
            break
        frames.append(bytes(buffer[:size]))
        del buffer[:size]
    return frames


def message_id(frame: bytes) -> int:
    """The message id of a whole frame."""
    if frame[0] == _V2:
        return frame[7] | frame[8] << 8 | frame[9] << 16
    return frame[5]


class _Pace:
    """Holds a direction to ``baud``: after ``n`` bytes the next may start ``n·10/baud`` s later."""

    def __init__(self, baud: int) -> None:
        self._bytes_per_s = baud / BITS_PER_BYTE
        self._free_s = 0.0

    def wait(self, n: int) -> None:
        now = time.monotonic()
        if self._free_s > now:
            time.sleep(self._free_s - now)
        self._free_s = max(self._free_s, now) + n / self._bytes_per_s


class PtyUdpRelay:
    """A pty (``device``) bridged to the UDP autopilot at ``127.0.0.1:udp_port``, paced at ``baud``."""

    def __init__(self, udp_port: int, baud: int = 921600) -> None:
        self.baud = baud
        self._master, self._slave = os.openpty()
        tty.setraw(
            self._slave
        )  # no echo or line editing before the companion opens it (pyserial sets it raw too)
        os.set_blocking(self._master, False)
        self.device = os.ttyname(self._slave)
        self._autopilot = ("127.0.0.1", udp_port)
        self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._udp.bind(("127.0.0.1", 0))
        self._udp.settimeout(0.2)
        self.to_autopilot: Counter[int] = Counter()  # frames by message id
        self.to_companion_bytes = 0
        self.dropped_bytes = 0
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._downlink, daemon=True, name="relay udp->pty"),
            threading.Thread(target=self._uplink, daemon=True, name="relay pty->udp"),
        ]
        for t in self._threads:
            t.start()

    def _downlink(self) -> None:
        pace = _Pace(self.baud)
        while not self._stop.is_set():
            try:
                data = self._udp.recv(65535)
            except (TimeoutError, BlockingIOError):
                continue
            except OSError:
                return
            pace.wait(len(data))
            try:
                written = os.write(self._master, data)
            except OSError as exc:
                if exc.errno not in (errno.EAGAIN, errno.EIO):
                    return
                written = 0
            self.to_companion_bytes += written
            self.dropped_bytes += len(data) - written

    def _uplink(self) -> None:
        pace, pending = _Pace(self.baud), bytearray()
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.2)
            if not ready:
                continue
            try:
                pending += os.read(self._master, 65535)
            except BlockingIOError:
                continue
            except OSError:  # EIO: no process has the slave open (it holds it, so only at close)
                time.sleep(0.01)
                continue
            for frame in split_frames(pending):
                pace.wait(len(frame))
                self.to_autopilot[message_id(frame)] += 1
                with contextlib.suppress(OSError):
                    self._udp.sendto(frame, self._autopilot)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5.0)
        self._udp.close()
        os.close(self._master)
        os.close(self._slave)
