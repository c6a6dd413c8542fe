"""The systemd unit: systemd-analyze accepts it, and it is as locked down as the service allows."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[2] / "systemd" / "companion.service"


def test_that_systemd_analyze_verifies_the_unit(tmp_path: Path) -> None:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.fail("systemd-analyze is missing: `make test` installs it (make systemd-tools)")
    # the unit points at the installed venv; here, at this checkout's own
    exe = str(Path(sys.executable).with_name("companion"))
    unit = tmp_path / "companion.service"
    unit.write_text(UNIT.read_text().replace("/opt/companion/.venv/bin/companion", exe))
    result = subprocess.run(
        [analyze, "verify", str(unit)], capture_output=True, text=True, timeout=60, check=False
    )
    problems = [line for line in result.stderr.splitlines() if "companion.service" in line]
    assert result.returncode == 0 and not problems, result.stderr


def test_that_the_unit_is_hardened_and_notifies() -> None:
    text = UNIT.read_text()
    for line in (
        "Type=notify",
        "WatchdogSec=",
        "NoNewPrivileges=yes",
        "ProtectSystem=strict",
        "PrivateTmp=yes",
        "DevicePolicy=closed",
        "User=companion",
        "CapabilityBoundingSet=\n",
        "Restart=on-failure",
    ):
        assert line in text, line
