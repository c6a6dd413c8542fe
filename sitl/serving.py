"""``companion-sitl serve`` as a child process, started and waited for until it listens.

The two-process demo and the tests start serve this way. Serve prints where it listens once its
kernels are warm and its clock has started, which takes a second or two on an idle machine and
tens of seconds on a busy one; that line, not a sleep, says it is ready. ``BACKSTOP_S`` bounds
the wait only so that a process hung in silence fails with what it said; it is far beyond any
start-up.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from companion.errors import CompanionError

BACKSTOP_S = 120.0

# what serve prints once its autopilot listens (and, with --frames-port, its frames)
_AUTOPILOT = r"autopilot on udp [\d.]+:(\d+)"
_FRAMES = r"camera frames .* on tcp 127\.0\.0\.1:(\d+)"


class NotReadyError(CompanionError):
    """A child process ended, or said nothing for ``BACKSTOP_S``, before saying it was ready."""


def wait_for_line(proc: subprocess.Popen[str], pattern: str, timeout_s: float = BACKSTOP_S) -> re.Match[str]:
    """Read ``proc``'s stdout line by line until one matches ``pattern``; the match.

    Raises NotReadyError with what the process said if its stdout ends (it exited) or
    ``timeout_s`` passes first (then it is killed: a failed start leaves nothing running). The
    lines are read in a thread so that the backstop holds while the process says nothing.
    """
    assert proc.stdout is not None, "start the process with stdout=subprocess.PIPE"
    stream: IO[str] = proc.stdout
    seen: list[str] = []
    found: list[re.Match[str]] = []

    def read() -> None:
        for line in iter(stream.readline, ""):
            seen.append(line)
            if m := re.search(pattern, line):
                found.append(m)
                return

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    reader.join(timeout_s)
    if reader.is_alive():
        proc.kill()
        said = "".join(seen)[-3000:]
        raise NotReadyError(f"{proc.args!r} said nothing matching {pattern!r} in {timeout_s:g} s:\n{said}")
    if not found:
        proc.wait(timeout=10.0)
        said = ("".join(seen) + (proc.stderr.read() if proc.stderr is not None else ""))[-3000:]
        raise NotReadyError(f"{proc.args!r} exited ({proc.returncode}) before saying {pattern!r}:\n{said}")
    return found[0]


def stop_process(proc: subprocess.Popen[str], timeout_s: float = 30.0) -> str:
    """SIGINT ``proc`` (as a person's Ctrl-C) and wait for it to end; what it wrote on stderr.

    A process that has not ended after ``timeout_s`` is killed, so that nothing is left running
    to load the machine for what comes next, and ``subprocess.TimeoutExpired`` is raised.
    """
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate(timeout=10.0)
        raise
    return err or ""


@dataclass(frozen=True)
class Serving:
    """A ``companion-sitl serve`` that is ready, and where it listens."""

    proc: subprocess.Popen[str]
    udp_port: int
    frames_port: int | None


def start_serve(scenario: Path, *options: str, frames: bool = False, cwd: Path | None = None) -> Serving:
    """Start ``companion-sitl serve SCENARIO OPTIONS --quiet`` and wait until its autopilot and,
    if ``frames`` (``--frames-port`` among the options), its frame stream listen. Its physics clock
    (t = 0 of its faults and ``--duration``) has started.

    Quiet, because nobody reads its stdout once it is ready: the status lines would fill the pipe
    and stall it. Its stderr is piped for the caller to read when it ends.
    """
    proc = subprocess.Popen(
        [sys.executable, "-u", "-m", "sitl.cli", "serve", str(scenario), *options, "--quiet"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=cwd,
    )
    udp_port = int(wait_for_line(proc, _AUTOPILOT).group(1))
    frames_port = int(wait_for_line(proc, _FRAMES).group(1)) if frames else None
    return Serving(proc, udp_port, frames_port)
