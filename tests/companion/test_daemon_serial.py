"""``companion run`` on a serial URL: a pseudo-terminal at 921600 baud to ``companion-sitl serve``.

The daemon opens ``serial:///dev/pts/N:921600`` through pyserial as it opens a vehicle's UART; a
relay (``tests/serial_relay.py``) bridges the pty's master to serve's emulated ArduCopter, whole
frames per datagram, paced at 921600 baud 8N1 both ways. The daemon connects, engages, and its
setpoints reach the autopilot over the pty; SIGTERM hands control back.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest
import yaml

from sitl.serving import start_serve, stop_process
from tests.companion.test_daemon_e2e import ROOT, daemon_command, running_daemon, scenario_dict
from tests.readiness import BACKSTOP_S, Lines
from tests.serial_relay import BITS_PER_BYTE, PtyUdpRelay

pytestmark = [pytest.mark.integration, pytest.mark.xdist_group("real_time_flights")]  # see tests/conftest.py

BAUD = 921600
SET_ATTITUDE_TARGET = 82
SETPOINTS_FLOWN = 150  # over the pty before the stop: a few seconds of control


@dataclass(frozen=True)
class SerialFlight:
    """What one flight over the pty left: serve's report, the daemon's stderr, the relay's counts."""

    report: dict
    err: str
    returncode: int
    setpoints_over_pty: int
    downlink_load: float  # the autopilot's bytes to the companion over the UART's capacity, engaged
    dropped_bytes: int
    device: str


def wait_until(condition: Callable[[], bool], what: str, lines: Lines, relay: PtyUdpRelay) -> None:
    deadline = time.monotonic() + BACKSTOP_S
    while not condition():
        said = "".join(lines.lines[-40:])
        assert time.monotonic() < deadline, (
            f"never: {what}; relayed {dict(relay.to_autopilot)}; daemon: {said}"
        )
        time.sleep(0.05)


@pytest.fixture(scope="module")
def serial_flight(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SerialFlight]:
    tmp = tmp_path_factory.mktemp("serial")
    scenario = tmp / "ramp.yaml"
    flight = scenario_dict("ardupilot")
    flight["cameras"] = [{"name": "down", "mount": "down"}]  # the one the law uses: the link is on test
    scenario.write_text(yaml.safe_dump(flight))
    report = tmp / "sitl.json"
    sitl = start_serve(
        scenario, "--frames-port", "0", "--companion", "127.0.0.1:9", "--report", str(report), frames=True
    )
    relay = PtyUdpRelay(sitl.udp_port, baud=BAUD)
    try:
        cfg = yaml.safe_load((ROOT / "configs" / "sitl-ardupilot.yaml").read_text())
        cfg["cameras"] = [dict(cfg["cameras"][0], source=f"sitl://127.0.0.1:{sitl.frames_port}")]
        cfg["autopilot"]["url"] = f"serial://{relay.device}:{BAUD}"
        cfg["engage"] = {"trigger": "at_start", "rest_s": 1.0}
        config = tmp / "companion.yaml"
        config.write_text(yaml.safe_dump(cfg))
        with running_daemon(daemon_command(config, tmp / "flight.mcap")) as (daemon, lines):
            lines.wait_for("engaged: at start")
            t0, bytes0 = time.monotonic(), relay.to_companion_bytes
            wait_until(
                lambda: relay.to_autopilot[SET_ATTITUDE_TARGET] >= SETPOINTS_FLOWN,
                f"{SETPOINTS_FLOWN} setpoints over the pty",
                lines,
                relay,
            )
            load = (relay.to_companion_bytes - bytes0) / ((time.monotonic() - t0) * BAUD / BITS_PER_BYTE)
        err = lines.text()
        setpoints = relay.to_autopilot[SET_ATTITUDE_TARGET]
    finally:
        stop_process(sitl.proc)
        relay.close()
    yield SerialFlight(
        json.loads(report.read_text()),
        err,
        daemon.returncode,
        setpoints,
        load,
        relay.dropped_bytes,
        relay.device,
    )


def test_that_the_daemon_flies_over_a_serial_port_and_hands_back(serial_flight: SerialFlight) -> None:
    f = serial_flight
    print(
        f"{f.setpoints_over_pty} setpoints over {f.device} at {BAUD} baud; the autopilot's streams "
        f"took {f.downlink_load:.0%} of the UART; {f.dropped_bytes} bytes dropped"
    )
    assert f.returncode == 0 and "Traceback" not in f.err, f.err[-3000:]
    assert f"ardupilot on serial://{f.device}:{BAUD}" in f.err  # the connected event names the port
    assert "released: control handed back" in f.err
    modes = [(e.get("mode"), e.get("source")) for e in f.report["events"] if e.get("kind") == "mode_change"]
    assert ("GUIDED_NOGPS", "gcs") in modes and modes[-1] == ("ALT_HOLD", "gcs"), modes
    assert not f.report["collided"]
    assert f.setpoints_over_pty >= SETPOINTS_FLOWN


def test_that_the_autopilot_streams_fit_in_921600_baud(serial_flight: SerialFlight) -> None:
    """The paced UART carried the streams with room to spare: the relay never had to queue them."""
    assert 0.0 < serial_flight.downlink_load < 0.8, serial_flight.downlink_load
