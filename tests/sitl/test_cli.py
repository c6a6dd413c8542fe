"""The ``companion-sitl`` command (and ``companion``) as a user runs them: version, a closed pipe."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from companion import __version__
from companion.cli import main as companion_main
from sitl.cli import main as sitl_main

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(("main", "name"), [(sitl_main, "companion-sitl"), (companion_main, "companion")])
def test_that_both_commands_say_their_version(
    main: object, name: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--version"])  # type: ignore[operator]
    assert exc.value.code == 0
    assert capsys.readouterr().out == f"{name} {__version__}\n"


@pytest.mark.slow  # a process's start: 2-9 s each
@pytest.mark.parametrize(
    "command",
    [
        ["sitl.cli", "list"],
        ["companion.cli", "check-config", str(ROOT / "configs" / "vehicle-ardupilot-example.yaml")],
    ],
    ids=["companion-sitl list", "companion check-config"],
)
def test_that_a_reader_that_went_away_ends_the_output_without_a_traceback(command: list[str]) -> None:
    """``companion-sitl list | head -0``: the pipe is closed before the first line is written."""
    proc = subprocess.Popen(
        [sys.executable, "-m", *command], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT
    )
    assert proc.stdout is not None
    proc.stdout.close()  # the reader is gone before anything was written
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0 and err == b"", err.decode()


def test_that_only_a_pipe_whose_reader_closed_counts_as_the_reader_gone(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A BrokenPipeError with stdout still read (a socket's, mid-command) is a fault, raised as such."""
    import os

    from companion.cli import stdout_reader_gone

    read, write = os.pipe()
    with os.fdopen(write, "w") as out:
        monkeypatch.setattr(sys, "stdout", out)
        assert not stdout_reader_gone()  # read end open: not gone
        os.close(read)
        assert stdout_reader_gone()
