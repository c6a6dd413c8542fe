"""Waiting for the processes a test starts: on what they say, not on the clock.

A SITL or a daemon comes up in a second or two on an idle machine and in tens of seconds on a
busy one (the interpreter, numpy, OpenCV and numba imports, the kernels' warm-up). A fixed sleep
after ``Popen``, or a tight deadline on the first heartbeat or frame, is a race that the busy
machine loses. So the tests wait for the event itself: the line a process prints once it
listens (``sitl.serving``, which starts serve for the tests and the demo alike), a heartbeat, a
first frame, a line of the daemon's journal. ``BACKSTOP_S`` bounds those waits only so that a
process hung in silence fails its test with what it said rather than at pytest-timeout's limit
(300 s a test); it is far beyond any start-up, never a figure a test asserts. How fast something
happens once ready, where that is the product's promise, the tests measure and assert separately.
"""

from __future__ import annotations

import asyncio
import os
import subprocess
import threading
import time
from collections.abc import Coroutine
from typing import Any, TypeVar

from sitl.serving import BACKSTOP_S, wait_for_line

__all__ = ["BACKSTOP_S", "Lines", "run", "spare_cores", "wait_for_line"]

T = TypeVar("T")


def run(coro: Coroutine[Any, Any, T], timeout_s: float = BACKSTOP_S) -> T:
    """Run a test's coroutine to its end in a fresh event loop; still running after ``timeout_s``, it
    hangs, and fails with ``TimeoutError`` (a bound on a hang, not a figure the test asserts)."""

    async def bounded() -> T:
        async with asyncio.timeout(timeout_s):
            return await coro

    return asyncio.run(bounded())


class Lines:
    """A process's stderr, read line by line in a thread (the test waits for what the daemon says)."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stderr is not None
        self._stream, self.lines, self._lock = proc.stderr, [], threading.Lock()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in self._stream:
            with self._lock:
                self.lines.append(line)

    def wait_for(self, words: str, timeout_s: float = BACKSTOP_S, since: int = 0) -> int:
        """Wait until a line from ``since`` on holds ``words``; its index."""
        deadline = time.monotonic() + timeout_s
        while True:
            reading = self._thread.is_alive()  # before the scan: a finished reader has every line
            with self._lock:
                for i in range(since, len(self.lines)):
                    if words in self.lines[i]:
                        return i
            if not reading or time.monotonic() > deadline:  # the process ended, or hangs
                break
            time.sleep(0.02)
        with self._lock:
            said = "".join(self.lines)[-3000:]
        raise AssertionError(f"the daemon never said {words!r}: {said}")

    def when(self, words: str, timeout_s: float = BACKSTOP_S) -> float:
        """Wait until a line holds ``words``; the time it was seen (``time.monotonic``)."""
        self.wait_for(words, timeout_s)
        return time.monotonic()

    def text(self) -> str:
        self._thread.join(timeout=10.0)
        return "".join(self.lines)


def _cpu_ticks() -> tuple[int, int] | None:
    """(idle, total) jiffies of all cores since boot, from ``/proc/stat`` (None where there is none)."""
    try:
        with open("/proc/stat", encoding="ascii") as f:
            fields = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    return fields[3] + fields[4], sum(fields[:8])  # idle + iowait; user … steal (guests are in user)


def spare_cores(sample_s: float = 1.0) -> float:
    """How many cores stood idle over the next ``sample_s`` (whoever was busy, niced or not).

    What the machine has to spare now, not the one-minute load average, which still counts the work
    that ended a minute ago (the tier that ran before). Where ``/proc/stat`` is missing: the cores
    the load average leaves.
    """
    cores = os.cpu_count() or 1
    before = _cpu_ticks()
    if before is None:
        return max(cores - os.getloadavg()[0], 0.0)
    time.sleep(sample_s)
    after = _cpu_ticks()
    assert after is not None
    idle, total = after[0] - before[0], after[1] - before[1]
    return cores * idle / total if total > 0 else 0.0
