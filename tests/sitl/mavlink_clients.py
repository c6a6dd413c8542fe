"""MAVLink test clients shared by the PX4 and ArduPilot tests: lockstep and real-time drivers."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.geometry import GRAVITY_M_S2, euler_to_quat
from companion.measurements import BaroSample, ImuSample
from sitl.interfaces import ControlDemand, TruthState
from sitl.mavlink_autopilot import MavlinkAutopilot
from sitl.udp_transport import UdpEndpoint
from tests.readiness import BACKSTOP_S

YAW0 = 0.3


HOVER = TruthState(
    0.0,
    np.array([0.0, 0.0, -10.0]),
    np.zeros(3),
    euler_to_quat(0.0, 0.0, YAW0),
    np.zeros(3),
    np.array([0.0, 0.0, -GRAVITY_M_S2]),
)

Q_SP = euler_to_quat(math.radians(5.0), 0.0, math.radians(30.0))


class Client:
    """A MAVLink 2 client (system 255, component 190) that encodes frames and decodes replies."""

    def __init__(self) -> None:
        self.enc = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.dec = mav2.MAVLink(None, srcSystem=255, srcComponent=190)

    def frame(self, msg: Any) -> bytes:
        """One frame of ``msg``."""
        out = bytes(msg.pack(self.enc))
        self.enc.seq = (self.enc.seq + 1) % 256
        return out

    def command(self, command: int, *params: float) -> bytes:
        """A COMMAND_LONG to system 1, component 1 (missing params NaN, as MAVSDK sends them)."""
        p = list(params) + [math.nan] * (7 - len(params))
        return self.frame(self.enc.command_long_encode(1, 1, command, 0, *p))

    def setpoint(self, q: np.ndarray = Q_SP, thrust: float = 0.6, type_mask: int = 7) -> bytes:
        """SET_ATTITUDE_TARGET as MAVSDK sends it (body rates ignored)."""
        return self.frame(
            self.enc.set_attitude_target_encode(0, 1, 1, type_mask, list(q), 0.0, 0.0, 0.0, thrust)
        )

    def decode(self, frames: list[bytes]) -> list[Any]:
        """Every message in ``frames``."""
        out: list[Any] = []
        for f in frames:
            out += self.dec.parse_buffer(f) or []
        return out


def step(ap: MavlinkAutopilot[Any], client: Client, t_s: float) -> list[Any]:
    """What the autopilot sends at ``t_s`` with the hover truth, decoded."""
    return client.decode(ap.outgoing(t_s, HOVER, None, None))


def acks(msgs: list[Any], command: int) -> list[int]:
    """Results of the COMMAND_ACKs of ``command`` among ``msgs``."""
    return [m.result for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == command]


class RealTimeDriver:
    """Runs an autopilot in real time on a UDP endpoint in a thread (hover truth, 1 kHz loop)."""

    def __init__(self, ap: MavlinkAutopilot[Any], endpoint: UdpEndpoint) -> None:
        self.ap = ap
        self.endpoint = endpoint
        self.lock = threading.Lock()
        self.t0 = time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def now(self) -> float:
        """The autopilot's clock."""
        return time.monotonic() - self.t0

    def _run(self) -> None:
        while not self._stop.is_set():
            t = self.now()
            imu = ImuSample(t, HOVER.omega_frd_rad_s, HOVER.specific_force_frd_m_s2)
            truth = dataclasses.replace(HOVER, t_s=t)  # its stamps advance, as a real autopilot's do
            with self.lock:
                self.endpoint.pump(self.ap, t, truth, imu, BaroSample(t, 101000.0, 20.0))
                self.ap.demand(t)
            self.endpoint.wait_readable(0.001)

    def demand(self) -> ControlDemand:
        """The demand now."""
        with self.lock:
            return self.ap.demand(self.now())

    def stop(self) -> None:
        """Stop the loop and close the socket."""
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.endpoint.close()


def gcs_connection(address: str) -> Any:
    """A pymavlink connection at ``address`` (``udpin:h:p``, ``udpout:h:p``) as a GCS (255, 190)."""
    return mavutil.mavlink_connection(
        address, source_system=255, source_component=190, dialect="ardupilotmega"
    )


@contextlib.contextmanager
def heard(driver: RealTimeDriver, conn: Any) -> Iterator[tuple[RealTimeDriver, Any]]:
    """``driver`` and a pymavlink ``conn`` that has heard its HEARTBEAT; both stopped and closed after."""
    try:
        assert conn.wait_heartbeat(timeout=BACKSTOP_S) is not None, "no HEARTBEAT"
        yield driver, conn
    finally:
        driver.stop()
        conn.close()


def free_udp_port() -> int:
    """A loopback UDP port free now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def collect(conn: Any, duration_s: float) -> list[tuple[float, Any]]:
    """Every message received for ``duration_s``, with its arrival time (monotonic)."""
    out: list[tuple[float, Any]] = []
    deadline = time.monotonic() + duration_s
    while (left := deadline - time.monotonic()) > 0:
        msg = conn.recv_match(blocking=True, timeout=min(left, 0.1))
        if msg is not None:
            out.append((time.monotonic(), msg))
    return out


def wait_for(conn: Any, predicate: Any, timeout_s: float = 2.0) -> Any:
    """The first message satisfying ``predicate`` within ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        msg = conn.recv_match(blocking=True, timeout=min(left, 0.1))
        if msg is not None and predicate(msg):
            return msg
    raise AssertionError("no matching message in time")


def wait_ack(conn: Any, command: int, timeout_s: float = 2.0) -> int:
    """The result of the next COMMAND_ACK of ``command``."""
    return int(
        wait_for(conn, lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, timeout_s).result
    )


def timesync_round_trip(conn: Any) -> tuple[Any, float, float]:
    """A TIMESYNC request and the autopilot's answer: (the answer, the round trip in s, the
    ``time.monotonic`` instant it was sent)."""
    ts1 = time.monotonic_ns()
    sent = time.monotonic()
    conn.mav.timesync_send(0, ts1)
    reply = wait_for(conn, lambda m: m.get_type() == "TIMESYNC" and m.ts1 == ts1 and m.tc1 != 0)
    return reply, time.monotonic() - sent, sent


def rate_hz(samples: list[tuple[float, Any]], mtype: str) -> float:
    """Mean arrival rate of ``mtype`` over the sample window."""
    times = [t for t, m in samples if m.get_type() == mtype]
    assert len(times) >= 3, mtype
    return (len(times) - 1) / (times[-1] - times[0])
