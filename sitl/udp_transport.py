"""A small non-blocking UDP endpoint for the emulated autopilot's MAVLink bytes.

It binds one local address and sends to a fixed remote if given (as PX4 SITL always sends to
14540 and ArduPilot's ``--out`` does) and to every peer that has spoken to it, up to ``MAX_PEERS``
most recent (a daemon, MAVSDK and a camera renderer, say: real SITLs have several outputs). It packs
outgoing frames into datagrams of at most ``max_datagram_bytes`` and never blocks or raises on a
dead peer: send errors are counted. ``pump`` moves one round of bytes between a socket and an autopilot;
a shell that changes the datagrams on the way (``companion-sitl serve`` with faults) uses ``receive``,
``pack`` and ``send_datagrams`` instead, and a second endpoint can send to the first one's ``peers``.
"""

from __future__ import annotations

import selectors
import socket
from collections.abc import Iterable
from types import TracebackType
from typing import Any

from companion.errors import ConfigError
from companion.measurements import BaroSample, ImuSample
from sitl.interfaces import TruthState
from sitl.mavlink_autopilot import MavlinkAutopilot

Address = tuple[str, int]
SAFE_DATAGRAM_BYTES = 1400  # below the usual path MTU; loopback would take far more
MAX_PEERS = 4


class UdpEndpoint:
    """A bound, non-blocking UDP socket that remembers its last peer."""

    def __init__(
        self,
        local: Address = ("127.0.0.1", 0),
        remote: Address | None = None,
        *,
        max_datagram_bytes: int = SAFE_DATAGRAM_BYTES,
    ) -> None:
        if max_datagram_bytes < 280:  # the longest MAVLink 2 frame
            raise ConfigError("UdpEndpoint", "max_datagram_bytes", f"must be ≥ 280, got {max_datagram_bytes}")
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setblocking(False)
            self._sock.bind(local)
        except OSError as exc:
            self._sock.close()
            raise ConfigError("UdpEndpoint", "local", f"cannot bind {local[0]}:{local[1]}: {exc}") from exc
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._sock, selectors.EVENT_READ)
        self._remote = remote  # always sent to, as a SITL's configured output is
        self._peers: list[Address] = []  # those heard from, most recent last
        self._max_datagram_bytes = max_datagram_bytes
        self.datagrams_received = 0
        self.datagrams_sent = 0
        self.send_errors = 0

    @property
    def local_address(self) -> Address:
        """The bound ``(host, port)`` (the real port when bound to 0)."""
        host, port = self._sock.getsockname()[:2]
        return str(host), int(port)

    @property
    def peer(self) -> Address | None:
        """The last sender, or the fixed remote before anyone spoke."""
        return self._peers[-1] if self._peers else self._remote

    @property
    def peers(self) -> tuple[Address, ...]:
        """Where ``send`` goes: the fixed remote (if any) and the most recent senders."""
        fixed = () if self._remote is None or self._remote in self._peers else (self._remote,)
        return fixed + tuple(self._peers)

    def fileno(self) -> int:
        """The socket's descriptor (for an event loop's reader)."""
        return self._sock.fileno()

    def wait_readable(self, timeout_s: float) -> bool:
        """Block at most ``timeout_s`` until a datagram waits; True if one does."""
        return bool(self._selector.select(max(timeout_s, 0.0)))

    def receive(self, max_datagrams: int = 256) -> list[bytes]:
        """Every datagram waiting now (up to ``max_datagrams``); remembers the last sender."""
        out: list[bytes] = []
        while len(out) < max_datagrams:
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ECONNREFUSED reported for an earlier send; the rest next time
                self.send_errors += 1
                break
            self._remember((str(addr[0]), int(addr[1])))
            self.datagrams_received += 1
            out.append(data)
        return out

    def _remember(self, addr: Address) -> None:
        """Make ``addr`` the most recent peer."""
        if self._peers and self._peers[-1] == addr:
            return
        if addr in self._peers:
            self._peers.remove(addr)
        self._peers.append(addr)
        del self._peers[:-MAX_PEERS]

    def pack(self, frames: Iterable[bytes]) -> list[bytes]:
        """``frames`` packed in order into datagrams of at most ``max_datagram_bytes`` (longer: alone)."""
        out: list[bytes] = []
        chunk = bytearray()
        for frame in frames:
            if chunk and len(chunk) + len(frame) > self._max_datagram_bytes:
                out.append(bytes(chunk))
                chunk.clear()
            chunk += frame
        if chunk:
            out.append(bytes(chunk))
        return out

    def send(self, frames: Iterable[bytes], to: Iterable[Address] | None = None) -> int:
        """Send ``frames``, packed, to every peer (or to ``to``); the number of datagrams sent."""
        return self.send_datagrams(self.pack(frames), to)

    def send_datagrams(self, datagrams: Iterable[bytes], to: Iterable[Address] | None = None) -> int:
        """Send each of ``datagrams`` as it is to every peer (or to ``to``); the number that went."""
        peers = self.peers if to is None else tuple(to)
        return sum(self._send_datagram(d, peers) for d in datagrams) if peers else 0

    def _send_datagram(self, data: bytes, peers: tuple[Address, ...]) -> int:
        """One sendto to each of ``peers``; the number that went (a failure is counted, never raised)."""
        sent = 0
        for peer in peers:
            try:
                self._sock.sendto(data, peer)
            except OSError:  # no listener yet, buffer full: UDP drops, and so do we
                self.send_errors += 1
                continue
            self.datagrams_sent += 1
            sent += 1
        return sent

    def pump(
        self,
        autopilot: MavlinkAutopilot[Any],
        t_s: float,
        truth: TruthState,
        imu: ImuSample | None = None,
        baro: BaroSample | None = None,
    ) -> int:
        """Feed waiting datagrams to ``autopilot``, then send what it has at ``t_s``; frames sent."""
        for data in self.receive():
            autopilot.receive(data, t_s)
        frames = autopilot.outgoing(t_s, truth, imu, baro)
        self.send(frames)
        return len(frames)

    def close(self) -> None:
        """Release the socket."""
        self._selector.close()
        self._sock.close()

    def __enter__(self) -> UdpEndpoint:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
