"""The setpoint timeout and the hover throttle read over a real link against the SITL's ArduPilot and
PX4 processes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from companion.config import AutopilotFlavour
from companion.io.autopilot import AutopilotError
from companion.io.mavlink_link import MavlinkLink
from companion.io.params import ensure_setpoint_timeout, read_hover_throttle, read_param
from tests.companion.io.test_mavlink_link import ROOT, SCENARIO, run
from tests.readiness import BACKSTOP_S

pytestmark = pytest.mark.integration


def serve(tmp_path: Path, port: int, flavour: str, params: str = "", more: str = "") -> subprocess.Popen[str]:
    """``companion-sitl serve`` of ``flavour`` (with autopilot ``params`` and ``more`` of its fields)
    sending to ``127.0.0.1:port``."""
    scenario = tmp_path / f"{flavour}.yaml"
    extra = (f", params: {{{params}}}" if params else "") + (f", {more}" if more else "")
    scenario.write_text(SCENARIO.read_text() + f"autopilot: {{flavour: {flavour}{extra}}}\n")
    cmd = [sys.executable, "-m", "sitl.cli", "serve", str(scenario), "--companion", f"127.0.0.1:{port}"]
    cmd += ["--duration", "6", "--quiet"]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)


@pytest.mark.parametrize(
    ("flavour", "name", "default_s"),
    [(AutopilotFlavour.ARDUPILOT, "GUID_TIMEOUT", 3.0), (AutopilotFlavour.PX4, "COM_OF_LOSS_T", 1.0)],
)
def test_that_a_long_setpoint_timeout_is_refused_with_what_to_set_or_lowered_when_allowed(
    tmp_path: Path, flavour: AutopilotFlavour, name: str, default_s: float
) -> None:
    async def body() -> tuple[str, tuple[float, float | None], float]:
        async with MavlinkLink("udpin://127.0.0.1:0", target_system=1, target_component=1) as link:
            assert link.local_address is not None
            proc = serve(tmp_path, link.local_address[1], flavour.value)
            try:
                await link.wait_for(lambda m: m.get_type() == "HEARTBEAT", BACKSTOP_S, "HEARTBEAT")
                with pytest.raises(AutopilotError) as refused:
                    await ensure_setpoint_timeout(link, flavour, 0.3, allow_set=False, timeout_s=3.0)
                lowered = await ensure_setpoint_timeout(link, flavour, 0.3, allow_set=True, timeout_s=3.0)
                now = await read_param(link, name, 3.0)
            finally:
                proc.terminate()
                proc.communicate(timeout=10.0)
            return str(refused.value), lowered, now

    message, lowered, now = run(body())
    assert f"{name} is {default_s:g} s" in message and f"Set {name} to 0.3 or less" in message
    assert "allow_set_setpoint_timeout: true" in message
    assert lowered == (pytest.approx(0.3), default_s)
    assert now == pytest.approx(0.3)  # the autopilot keeps it: the next read says so


def test_that_a_short_enough_setpoint_timeout_is_left_alone(tmp_path: Path) -> None:
    async def body() -> tuple[float, float | None]:
        async with MavlinkLink("udpin://127.0.0.1:0", target_system=1, target_component=1) as link:
            assert link.local_address is not None
            proc = serve(tmp_path, link.local_address[1], "ardupilot", params="GUID_TIMEOUT: 0.2")
            try:
                await link.wait_for(lambda m: m.get_type() == "HEARTBEAT", BACKSTOP_S, "HEARTBEAT")
                return await ensure_setpoint_timeout(
                    link, AutopilotFlavour.ARDUPILOT, 0.3, allow_set=False, timeout_s=3.0
                )
            finally:
                proc.terminate()
                proc.communicate(timeout=10.0)

    assert run(body()) == (pytest.approx(0.2), None)


@pytest.mark.parametrize(
    ("flavour", "more", "params", "expected"),
    [
        # ArduCopter's MOT_THST_HOVER as learnt in flight: the true one
        (AutopilotFlavour.ARDUPILOT, "true_hover_throttle: 0.3", "", 0.3),
        (AutopilotFlavour.PX4, "", "", 0.5),  # MPC_THR_HOVER: the emulated PX4's true hover
        (AutopilotFlavour.ARDUPILOT, "", "MOT_THST_HOVER: 1.5", "not a hover throttle in (0, 1)"),
    ],
)
def test_that_the_hover_throttle_is_read_as_the_emulated_autopilot_answers_it(
    tmp_path: Path, flavour: AutopilotFlavour, more: str, params: str, expected: float | str
) -> None:
    async def body() -> float | str:
        async with MavlinkLink("udpin://127.0.0.1:0", target_system=1, target_component=1) as link:
            assert link.local_address is not None
            proc = serve(tmp_path, link.local_address[1], flavour.value, params=params, more=more)
            try:
                await link.wait_for(lambda m: m.get_type() == "HEARTBEAT", BACKSTOP_S, "HEARTBEAT")
                try:
                    return await read_hover_throttle(link, flavour, timeout_s=3.0)
                except AutopilotError as exc:
                    return str(exc)
            finally:
                proc.terminate()
                proc.communicate(timeout=10.0)

    got = run(body())
    if isinstance(expected, str):
        assert isinstance(got, str) and expected in got
    else:
        assert got == pytest.approx(expected, abs=1e-6)
