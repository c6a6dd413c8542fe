"""Waiting for the processes a test starts: on what they say, not on the clock.

A SITL or a daemon comes up in a second or two on an idle machine and in tens of seconds on a
busy one (the interpreter, numpy, OpenCV and numba imports, the kernels' warm-up). A fixed sleep
after ``Popen``, or a tight deadline on the first heartbeat or frame, is a race that the busy
machine loses. So the tests wait for the event itself: the line a process prints once it
listens, a heartbeat, a first frame, a line of the daemon's journal. ``BACKSTOP_S`` bounds those
waits only so that a process hung in silence fails its test with what it said rather than at
pytest-timeout's limit (300 s a test); it is far beyond any start-up, never a figure a test
asserts. How fast something happens once ready, where that is the product's promise, the tests
measure and assert separately.
"""

from __future__ import annotations

import re
import subprocess
import threading
import time
from dataclasses import dataclass
from typing import IO

BACKSTOP_S = 120.0

# what ``companion-sitl serve`` prints once its autopilot listens (and, with --frames-port, its frames)
_SERVE_AUTOPILOT = r"autopilot on udp [\d.]+:(\d+)"
_SERVE_FRAMES = r"camera frames .* on tcp 127\.0\.0\.1:(\d+)"


def _said(proc: subprocess.Popen[str], seen: list[str]) -> str:
    """What ``proc`` said, for a failure message: the lines read so far and its stderr if it ended."""
    err = ""
    if proc.poll() is not None and proc.stderr is not None and not proc.stderr.closed:
        err = proc.stderr.read()
    return ("".join(seen) + err)[-3000:]


def wait_for_line(proc: subprocess.Popen[str], pattern: str, timeout_s: float = BACKSTOP_S) -> re.Match[str]:
    """Read ``proc``'s stdout line by line until one matches ``pattern``; the match.

    Fails with what the process said if its stdout ends (it exited) or ``timeout_s`` passes first
    (then it is killed: a failed start leaves nothing running). The lines are read in a thread so
    that the backstop holds while the process says nothing.
    """
    assert proc.stdout is not None, "start the process with stdout=subprocess.PIPE"
    stream: IO[str] = proc.stdout
    seen: list[str] = []
    found: list[re.Match[str]] = []
    done = threading.Event()

    def read() -> None:
        for line in iter(stream.readline, ""):
            seen.append(line)
            if m := re.search(pattern, line):
                found.append(m)
                break
        done.set()

    threading.Thread(target=read, daemon=True).start()
    if not done.wait(timeout_s):
        proc.kill()
        said = "".join(seen)[-3000:]
        raise AssertionError(f"{proc.args} said nothing matching {pattern!r} in {timeout_s:g} s:\n{said}")
    if not found:
        proc.wait(timeout=10.0)
        said = _said(proc, seen)
        raise AssertionError(f"{proc.args} exited ({proc.returncode}) before saying {pattern!r}:\n{said}")
    return found[0]


@dataclass(frozen=True)
class Serving:
    """Where a ``companion-sitl serve`` that is ready listens."""

    udp_port: int
    frames_port: int | None


def wait_until_serving(proc: subprocess.Popen[str], frames: bool = False) -> Serving:
    """Wait until ``serve`` (started with stdout piped) says that its autopilot and, if ``frames``,
    its frame stream listen. Its physics clock (t = 0 of its faults and ``--duration``) has started.
    """
    udp = int(wait_for_line(proc, _SERVE_AUTOPILOT).group(1))
    frames_port = int(wait_for_line(proc, _SERVE_FRAMES).group(1)) if frames else None
    return Serving(udp, frames_port)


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
