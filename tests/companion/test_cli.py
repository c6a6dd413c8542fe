"""The ``companion`` command as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from companion.cli import main


def test_that_help_lists_the_commands(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    assert "demo" in capsys.readouterr().out


@pytest.mark.integration
def test_that_the_demo_flies_and_writes_its_report_and_plot(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "companion.cli", "demo", "--lockstep", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert "exact flows" in result.stdout  # it says what it is
    report = json.loads((tmp_path / "demo-report.json").read_text())
    assert not report["collided"]
    assert abs(report["final_d_m"] - report["lemma1_chi_d_star_m"]) < 0.02 * report["d_star_m"]
    assert (tmp_path / "demo-flight.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
