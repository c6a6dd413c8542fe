"""The daemon's log lines, on a terminal or in systemd's journal.

Under systemd (stderr is the journal's stream: ``JOURNAL_STREAM`` names its device and inode) each
line starts with the sd-daemon priority prefix ``<N>`` (sd-daemon(3)), so that ``journalctl -p
err`` finds the errors, and carries no timestamp of its own: the journal stamps every entry.
Elsewhere a line is ``TIME LEVEL message``. A message of several lines (a traceback) gets the prefix
on each, since the journal makes each line an entry of its own.
"""

from __future__ import annotations

import enum
import logging
import os
import sys
from typing import TextIO

JOURNAL_STREAM_VARIABLE = "JOURNAL_STREAM"

# syslog(3) priorities, as sd-daemon's <N> prefixes carry them
SYSLOG_PRIORITY = {
    logging.CRITICAL: 2,  # LOG_CRIT
    logging.ERROR: 3,  # LOG_ERR
    logging.WARNING: 4,  # LOG_WARNING
    logging.INFO: 6,  # LOG_INFO
    logging.DEBUG: 7,  # LOG_DEBUG
}

# an event's severity (companion.record.Severity, numbered as foxglove.LogLevel: 1 DEBUG to 5 FATAL)
# as a logging level; by number, so that the command line's parser need not import the recorder
SEVERITY_LEVEL = {
    1: logging.DEBUG,
    2: logging.INFO,
    3: logging.WARNING,
    4: logging.ERROR,
    5: logging.CRITICAL,
}


class LogLevel(enum.Enum):
    """``--log-level``: the least severe line written."""

    DEBUG = "debug"
    INFO = "info"
    WARNING = "warning"
    ERROR = "error"

    @property
    def level(self) -> int:
        """The logging module's number for it."""
        return int(getattr(logging, self.name))


def syslog_priority(levelno: int) -> int:
    """The syslog priority of a logging level (a custom level takes that of the next standard one below)."""
    for level in sorted(SYSLOG_PRIORITY, reverse=True):
        if levelno >= level:
            return SYSLOG_PRIORITY[level]
    return SYSLOG_PRIORITY[logging.DEBUG]


def is_journal_stream(stream: TextIO) -> bool:
    """Whether ``stream`` is the journal's (systemd sets ``JOURNAL_STREAM=DEVICE:INODE`` for it)."""
    device, sep, inode = os.environ.get(JOURNAL_STREAM_VARIABLE, "").partition(":")
    if not sep or not device.isdigit() or not inode.isdigit():
        return False
    try:
        st = os.fstat(stream.fileno())
    except (OSError, ValueError, AttributeError):  # closed, or not a file (a test's StringIO)
        return False
    return st.st_dev == int(device) and st.st_ino == int(inode)


def journal_line(levelno: int, text: str, stream: TextIO | None = None) -> str:
    """``text`` as a line printed to ``stream`` (stderr) outside logging: with the priority prefix
    when that is the journal's stream, as is."""
    out = sys.stderr if stream is None else stream
    return f"<{syslog_priority(levelno)}>{text}" if is_journal_stream(out) else text


class JournalFormatter(logging.Formatter):
    """``<N>logger: message`` on every line, no timestamp (the journal has one)."""

    def __init__(self) -> None:
        super().__init__("%(name)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        prefix = f"<{syslog_priority(record.levelno)}>"
        return "\n".join(prefix + line for line in super().format(record).splitlines() or [""])


TERMINAL_FORMAT = "%(asctime)s %(levelname)s %(message)s"


def configure_logging(level: LogLevel = LogLevel.INFO, stream: TextIO | None = None) -> bool:
    """Send the root logger's lines at ``level`` and above to ``stream`` (stderr), formatted for the
    journal when it is the journal's stream; whether it is."""
    out = sys.stderr if stream is None else stream
    journal = is_journal_stream(out)
    handler = logging.StreamHandler(out)
    handler.setFormatter(JournalFormatter() if journal else logging.Formatter(TERMINAL_FORMAT))
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level.level)
    return journal
