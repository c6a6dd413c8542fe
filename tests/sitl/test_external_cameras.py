"""``companion-sitl cameras`` against our SITL standing in for PX4 / ArduPilot SITL."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.errors import CompanionError
from companion.io.frame_stream import FrameStreamClient
from sitl.external_cameras import pymavlink_address
from sitl.serving import start_serve
from tests.readiness import BACKSTOP_S, wait_for_line

SCENARIOS = Path(__file__).resolve().parents[2] / "configs" / "scenarios"


def test_that_pose_urls_are_parsed_or_refused_clearly() -> None:
    assert pymavlink_address("udpout://127.0.0.1:14550") == "udpout:127.0.0.1:14550"
    assert pymavlink_address("tcp://localhost:5760") == "tcp:localhost:5760"
    with pytest.raises(CompanionError, match="expected udpin://HOST:PORT"):
        pymavlink_address("serial:/dev/ttyS0")


@pytest.mark.integration
@pytest.mark.parametrize(
    ("flavour", "extra"),
    [("ardupilot", ["--home=-35.363262,149.165237,584"]), ("px4", [])],
)
def test_that_the_cameras_follow_the_external_pose_and_stream(
    tmp_path: Path, flavour: str, extra: list[str]
) -> None:
    scenario = tmp_path / "hover.yaml"
    scenario.write_text(
        (SCENARIOS / "exp-flat-floor.yaml").read_text() + f"autopilot: {{flavour: {flavour}}}\n"
    )
    serving = start_serve(scenario, "--companion", "127.0.0.1:9")
    serve, port = serving.proc, serving.udp_port  # its pose flows from now on, until the SIGINT at the end
    report = tmp_path / "cams.json"
    cams = subprocess.Popen(
        [
            sys.executable,
            "-u",
            "-m",
            "sitl.cli",
            "cameras",
            str(scenario),
            "--pose",
            f"udpout://127.0.0.1:{port}",
            "--duration",
            "8",
            "--report",
            str(report),
            "--quiet",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        m = wait_for_line(cams, r"on tcp 127\.0\.0\.1:(\d+)")

        async def receive() -> list[int]:
            got: list[int] = []
            async with FrameStreamClient("127.0.0.1", int(m.group(1)), read_timeout_s=5.0) as client:
                end = time.monotonic() + 3.0
                async for frame in client:
                    got.append(frame.camera_id)
                    if time.monotonic() > end:
                        break
            return got

        cameras_seen = asyncio.run(asyncio.wait_for(receive(), timeout=BACKSTOP_S))
        _, err = cams.communicate(timeout=BACKSTOP_S)
        assert cams.returncode == 0, err
    finally:
        serve.send_signal(signal.SIGINT)  # done with it
        serve.wait(timeout=30.0)
    r = json.loads(report.read_text())
    # the SITL hovers at (0, 0, -1) over the floor at 0: the tool must see exactly that
    assert r["last_p_ned_m"] == pytest.approx([0.0, 0.0, -1.0], abs=0.05)
    assert r["last_clearance_m"] == pytest.approx(1.0, abs=0.05)
    assert r["poses"] > 100
    assert cameras_seen.count(0) > 40 and cameras_seen.count(1) > 40  # 25 Hz each over ~3 s
