"""The systemd unit: systemd-analyze accepts it, and it is as locked down as the service allows."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[2] / "systemd" / "companion.service"


MAX_EXPOSURE = 1.3  # systemd-analyze security, systemd 252: 1.8 before IPAddressDeny, PrivateMounts, …


def analyze() -> str:
    """The systemd-analyze binary (the test fails without it: it is part of ``make test``)."""
    found = shutil.which("systemd-analyze")
    if found is None:
        pytest.fail("systemd-analyze is missing: `make test` installs it (make systemd-tools)")
    return found


def local_unit(tmp_path: Path) -> Path:
    """The unit, pointing at this checkout's venv instead of the installed one."""
    exe = str(Path(sys.executable).with_name("companion"))
    unit = tmp_path / "companion.service"
    unit.write_text(UNIT.read_text().replace("/opt/companion/.venv/bin/companion", exe))
    return unit


def test_that_systemd_analyze_verifies_the_unit(tmp_path: Path) -> None:
    analyze_bin, unit = analyze(), local_unit(tmp_path)
    result = subprocess.run(
        [analyze_bin, "verify", str(unit)], capture_output=True, text=True, timeout=60, check=False
    )
    problems = [line for line in result.stderr.splitlines() if "companion.service" in line]
    assert result.returncode == 0 and not problems, result.stderr


def test_that_the_exposure_stays_at_or_below_its_recorded_figure(tmp_path: Path) -> None:
    result = subprocess.run(
        [analyze(), "security", "--offline=yes", str(local_unit(tmp_path))],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    found = re.search(r"Overall exposure level for companion\.service: (\d+\.\d+)", result.stdout)
    assert found is not None, result.stdout + result.stderr
    exposure = float(found.group(1))
    print(f"systemd-analyze security: exposure {exposure}")
    assert exposure <= MAX_EXPOSURE, result.stdout


# what the unit must say, by why it says it
REQUIRED_LINES = {
    "hardened-and-notifies": (
        "Type=notify",
        "WatchdogSec=",
        "NoNewPrivileges=yes",
        "ProtectSystem=strict",
        "PrivateTmp=yes",
        "DevicePolicy=closed",
        "User=companion",
        "CapabilityBoundingSet=\n",
        "Restart=on-failure",
    ),
    "key-a-credential-network-loopback-only": (
        "LoadCredential=signing-key:/etc/companion/mavlink.key\n",
        "IPAddressDeny=any\n",
        "IPAddressAllow=localhost\n",
        "RestrictAddressFamilies=AF_UNIX AF_INET\n",
        "PrivateMounts=yes\n",
        "RestrictRealtime=yes\n",
        "RemoveIPC=yes\n",
        "UMask=0077\n",
    ),
    # what the service needs stays open: the cameras, the UART, the notify socket, the state dir
    "what-it-needs-stays-open": (
        "DeviceAllow=char-video4linux rw",
        "DeviceAllow=char-ttyAMA rw",
        "DeviceAllow=char-ttyTHS rw",
        "DeviceAllow=char-ttyACM rw",
        "NotifyAccess=main",
        "StateDirectory=companion",
        "SupplementaryGroups=video dialout",
    ),
}


@pytest.mark.parametrize("lines", REQUIRED_LINES.values(), ids=REQUIRED_LINES)
def test_that_the_unit_says(lines: tuple[str, ...]) -> None:
    text = UNIT.read_text()
    missing = [line for line in lines if line not in text]
    assert not missing


ENV_FILE = UNIT.with_name("companion.env")


def env_settings() -> dict[str, str]:
    """The variables systemd/companion.env sets (systemd's EnvironmentFile syntax: KEY=VALUE lines)."""
    lines = [line for line in ENV_FILE.read_text().splitlines() if line and not line.startswith("#")]
    return dict(line.split("=", 1) for line in lines)


def test_that_the_environment_file_sets_what_the_commands_read() -> None:
    from companion.journal import LogLevel

    text = UNIT.read_text()
    assert "EnvironmentFile=-/etc/companion/companion.env\n" in text
    settings = env_settings()
    for name in ("COMPANION_CONFIG", "COMPANION_LOG_LEVEL"):
        assert f"${{{name}}}" in text and name in settings  # read whole (${X}), never split ($X)
    assert LogLevel(settings["COMPANION_LOG_LEVEL"])
    assert settings["COMPANION_CONFIG"] == "/etc/companion/companion.yaml"
    assert "check-config --on-vehicle ${COMPANION_CONFIG}" in text


def test_that_each_documented_uart_parses_and_the_unit_allows_its_kind() -> None:
    """The env file's URLs for a Pi, a Jetson and a USB flight controller: each a URL the link takes,
    on a device whose /proc/devices group the unit's DeviceAllow lets the service open."""
    from companion.io.mavlink_link import parse_link_url

    urls = re.findall(r'url: "(serial[^"]*)"', ENV_FILE.read_text())
    devices = [parse_link_url(url).device for url in urls]
    assert devices == ["/dev/ttyAMA0", "/dev/ttyTHS1", "/dev/ttyACM0"]
    allowed = set(re.findall(r"^DeviceAllow=char-(\S+) rw$", UNIT.read_text(), re.MULTILINE))
    for device in devices:
        group = re.sub(r"\d+$", "", Path(device).name)
        assert group in allowed, (device, allowed)
