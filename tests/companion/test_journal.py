"""The daemon's lines in systemd's journal: a priority per severity, no second timestamp, --log-level."""

from __future__ import annotations

import logging
import os
import re
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TextIO

import pytest
import yaml

from companion.cli import main
from companion.journal import (
    JOURNAL_STREAM_VARIABLE,
    SEVERITY_LEVEL,
    LogLevel,
    configure_logging,
    is_journal_stream,
    syslog_priority,
)
from companion.record import Severity

ROOT = Path(__file__).resolve().parents[2]
TIMESTAMP = re.compile(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d")


@pytest.fixture
def root_logger() -> Iterator[None]:
    """The root logger's handlers and level put back after the test (configure_logging replaces them)."""
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for h in list(root.handlers):
        root.removeHandler(h)
    for h in handlers:
        root.addHandler(h)
    root.setLevel(level)


def as_journal(monkeypatch: pytest.MonkeyPatch, stream: TextIO) -> None:
    """Make ``stream`` the journal's, as systemd does: JOURNAL_STREAM=DEVICE:INODE of its file."""
    st = os.fstat(stream.fileno())
    monkeypatch.setenv(JOURNAL_STREAM_VARIABLE, f"{st.st_dev}:{st.st_ino}")


def test_that_the_journal_stream_is_recognised_by_its_device_and_inode(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with (tmp_path / "journal").open("w") as journal, (tmp_path / "other").open("w") as other:
        monkeypatch.delenv(JOURNAL_STREAM_VARIABLE, raising=False)
        assert not is_journal_stream(journal)
        as_journal(monkeypatch, journal)
        assert is_journal_stream(journal)
        assert not is_journal_stream(other)  # systemd's variable, inherited by a child writing elsewhere
        monkeypatch.setenv(JOURNAL_STREAM_VARIABLE, "garbage")
        assert not is_journal_stream(journal)


def test_that_each_level_has_its_syslog_priority() -> None:
    got = [syslog_priority(level) for level in (50, 40, 30, 20, 10, 5, 45)]
    assert got == [2, 3, 4, 6, 7, 7, 3]  # crit, err, warning, info, debug; below and between


def test_that_every_event_severity_maps_to_the_logging_level_of_its_name() -> None:
    names = {Severity.FATAL: "CRITICAL"}
    assert set(SEVERITY_LEVEL) == {int(s) for s in Severity}
    for s in Severity:
        assert SEVERITY_LEVEL[int(s)] == getattr(logging, names.get(s, s.name))


def test_that_under_journald_lines_carry_priorities_and_no_timestamp(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, root_logger: None
) -> None:
    path = tmp_path / "journal"
    with path.open("w") as stream:
        as_journal(monkeypatch, stream)
        assert configure_logging(LogLevel.DEBUG, stream)
        log = logging.getLogger("companion")
        log.debug("a detail")
        log.info("connected")
        log.warning("link_rejected: dropped 3 frame(s)")
        log.error("not_ready: IMU stale")
        try:
            raise RuntimeError("boom")
        except RuntimeError:
            log.exception("crashed")
    lines = path.read_text().splitlines()
    assert lines[:4] == [
        "<7>companion: a detail",
        "<6>companion: connected",
        "<4>companion: link_rejected: dropped 3 frame(s)",
        "<3>companion: not_ready: IMU stale",
    ]
    traceback = lines[4:]
    assert traceback[0] == "<3>companion: crashed" and len(traceback) > 3
    assert all(line.startswith("<3>") for line in traceback)  # each line is an entry: each is an error
    assert not [line for line in lines if TIMESTAMP.search(line)]


def test_that_on_a_terminal_lines_carry_a_timestamp_and_the_level_filters(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, root_logger: None
) -> None:
    monkeypatch.delenv(JOURNAL_STREAM_VARIABLE, raising=False)
    path = tmp_path / "stderr"
    with path.open("w") as stream:
        assert not configure_logging(LogLevel.WARNING, stream)
        logging.getLogger("companion").info("connected")
        logging.getLogger("companion").warning("hold: no flow")
    (line,) = path.read_text().splitlines()
    assert TIMESTAMP.match(line) and line.endswith(" WARNING hold: no flow"), line


def test_that_run_under_journald_reports_its_end_as_an_error_without_a_timestamp(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, root_logger: None
) -> None:
    """``companion run`` whose autopilot refuses the connection: the one line says so at priority 3."""
    cfg = yaml.safe_load((ROOT / "configs" / "sitl-ardupilot.yaml").read_text())
    cfg["autopilot"]["url"] = "tcp://127.0.0.1:1"  # nobody listens on port 1: refused at once
    cfg["record"] = {"directory": str(tmp_path / "logs")}
    config = tmp_path / "companion.yaml"
    config.write_text(yaml.safe_dump(cfg))
    path = tmp_path / "journal"
    with path.open("w") as stream:
        as_journal(monkeypatch, stream)
        monkeypatch.setattr(sys, "stderr", stream)
        code = main(["run", "--config", str(config), "--log-level", "debug"])
    lines = path.read_text().splitlines()
    assert code == 2
    assert lines[-1] == "<3>companion: error: tcp://127.0.0.1:1: cannot open: [Errno 111] Connection refused"
    assert all(re.match(r"<[2-7]>", line) for line in lines) and not [
        ln for ln in lines if TIMESTAMP.search(ln)
    ]


def test_that_an_unknown_log_level_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["run", "--config", "x.yaml", "--log-level", "loud"])
    assert exc.value.code == 2
    assert "--log-level: invalid choice: 'loud'" in capsys.readouterr().err
