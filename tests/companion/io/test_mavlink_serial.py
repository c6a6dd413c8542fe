"""The link on a serial port, in process: a pseudo-terminal stands for the UART.

Frames written at the pty's master arrive whole at the link; the link's HEARTBEAT comes out at the
master; a UART that stops draining bounds each send instead of holding the event loop; a device
that goes away is no longer read, and says so.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import select
import termios
import time
import tty
from collections.abc import Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.io.mavlink_link import SERIAL_WRITE_TIMEOUT_S, MavlinkLink
from tests.readiness import BACKSTOP_S
from tests.serial_relay import message_id, split_frames


class _Master:
    """The autopilot's end of the pty: an encoder writing there."""

    def __init__(self, fd: int) -> None:
        self.fd = fd

    def write(self, data: bytes) -> None:
        os.write(self.fd, data)


@pytest.fixture
def pty() -> Iterator[tuple[int, str]]:
    """(master fd, slave device path); the slave kept open so that the master reads no EIO."""
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        yield master, os.ttyname(slave)
    finally:
        with contextlib.suppress(OSError):
            os.close(master)
        os.close(slave)


def read_frames(master: int, until: Any, timeout_s: float = BACKSTOP_S) -> list[bytes]:
    """Frames read at the master until ``until(frames)`` holds."""
    frames: list[bytes] = []
    pending = bytearray()
    deadline = time.monotonic() + timeout_s
    while not until(frames):
        assert time.monotonic() < deadline, [message_id(f) for f in frames]
        if select.select([master], [], [], 0.05)[0]:
            pending += os.read(master, 65535)
            frames += split_frames(pending)
    return frames


def test_that_frames_cross_the_serial_port_both_ways(pty: tuple[int, str]) -> None:
    master, device = pty
    autopilot = mav2.MAVLink(_Master(master), srcSystem=1, srcComponent=1)

    async def fly() -> tuple[list[str], Any, list[bytes]]:
        got: list[str] = []
        all_in = asyncio.Event()

        def heard(msg: Any) -> None:
            got.append(msg.get_type())
            if len(got) >= 200:
                all_in.set()

        async with MavlinkLink(f"serial_flowcontrol://{device}:921600") as link:
            link.subscribe(heard)
            attrs = termios.tcgetattr(link._conn.port.fd)
            for i in range(100):
                autopilot.heartbeat_send(mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0)
                autopilot.raw_imu_send(i * 5000, 1, 2, 3, 4, 5, 6, 7, 8, 9)
                await asyncio.sleep(0.002)
            await all_in.wait()
            out = await asyncio.to_thread(
                read_frames, master, lambda fs: mav2.MAVLINK_MSG_ID_HEARTBEAT in map(message_id, fs)
            )
            return got, (attrs, link.stats), out

    got, (attrs, stats), heard = asyncio.run(asyncio.wait_for(fly(), BACKSTOP_S))
    assert got.count("HEARTBEAT") == 100 and got.count("RAW_IMU") == 100
    assert stats.frames_malformed == 0
    assert attrs[2] & termios.CRTSCTS  # serial_flowcontrol:// set RTS/CTS on the port
    assert attrs[4] == termios.B921600 and attrs[5] == termios.B921600
    assert mav2.MAVLINK_MSG_ID_HEARTBEAT in map(message_id, heard)


def test_that_a_port_that_does_not_drain_drops_frames_without_holding_the_loop(pty: tuple[int, str]) -> None:
    """Nobody reads the master (CTS held, a radio gone): once the pty's buffer is full each frame is
    dropped and counted at once; no send waits longer than SERIAL_WRITE_TIMEOUT_S."""
    _, device = pty

    async def fill() -> tuple[list[float], Any]:
        took = []
        async with MavlinkLink(f"serial://{device}:921600") as link:
            msg = link.mav.statustext_encode(mav2.MAV_SEVERITY_INFO, b"x" * 50)
            for _ in range(3000):  # 3000 × 62 bytes: beyond the pty's buffer
                t = time.monotonic()
                link.send(msg)
                took.append(time.monotonic() - t)
            return took, link.stats

    took, stats = asyncio.run(asyncio.wait_for(fill(), BACKSTOP_S))
    print(
        f"{stats.frames_sent} frames sent, {stats.send_errors} dropped; "
        f"the longest send {max(took) * 1e3:.1f} ms"
    )
    assert stats.send_errors > 1000 and stats.frames_sent > 0  # the buffer filled, then frames were dropped
    assert max(took) < SERIAL_WRITE_TIMEOUT_S + 0.1, max(took)
    assert sum(took[-1000:]) < 1.0  # dropping is immediate, not a timeout each time


def test_that_a_device_that_goes_away_is_no_longer_read(
    pty: tuple[int, str], caplog: pytest.LogCaptureFixture
) -> None:
    master, device = pty

    async def unplug() -> int | None:
        async with MavlinkLink(f"serial://{device}:921600") as link:
            os.close(master)  # the far end gone: the port reads EIO, for ever readable
            for _ in range(int(BACKSTOP_S / 0.01)):
                if link._fd is None:
                    break
                await asyncio.sleep(0.01)
            return link._fd

    with caplog.at_level(logging.ERROR, logger="companion.io.mavlink_link"):
        fd = asyncio.run(asyncio.wait_for(unplug(), BACKSTOP_S))
    assert fd is None
    assert "the serial device failed" in caplog.text and "no longer reading it" in caplog.text
