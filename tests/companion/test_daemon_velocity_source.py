"""``companion run`` with ``velocity.source: auto`` against ``companion-sitl serve`` (real time).

The served ArduCopter is GPS-aided (``autopilot.velocity_aided``) and loses its aiding for a while
(``aiding_loss``); the daemon asks for LOCAL_POSITION_NED and EKF_STATUS_REPORT, flies on the
autopilot's velocity while aided and on the drag's meanwhile, says each switch (an event in the log
and on the journal), records the samples and the source in use, and its log replays exactly.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import yaml

from companion.measurements import AutopilotVelocitySample
from companion.record import CoreStepRecord, EventRecord, read_log
from companion.replay import replay
from sitl.serving import start_serve, stop_process
from tests.companion.test_daemon_e2e import ROOT, daemon_command, running_daemon, scenario_dict

pytestmark = [pytest.mark.integration, pytest.mark.xdist_group("real_time_flights")]

LOSS_START_S, LOSS_S = 14.0, 4.0  # on the served physics clock, which starts with the serve


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    tmp = tmp_path_factory.mktemp("velocity-source")
    d = scenario_dict("ardupilot")
    d["autopilot"] |= {"velocity_aided": True}
    d["faults"] = [{"kind": "aiding_loss", "start_s": LOSS_START_S, "duration_s": LOSS_S}]
    scenario = tmp / "ramp.yaml"
    scenario.write_text(yaml.safe_dump(d))
    cfg = yaml.safe_load((ROOT / "configs" / "sitl-ardupilot.yaml").read_text())
    cfg["velocity"] = {"source": "auto"}
    cfg["engage"] = {"trigger": "at_start", "rest_s": 2.0}
    sitl = start_serve(scenario, "--frames-port", "0", "--companion", "127.0.0.1:9", frames=True)
    log = tmp / "flight.mcap"
    try:
        for cam in cfg["cameras"]:
            cam["source"] = f"sitl://127.0.0.1:{sitl.frames_port}"
        cfg["autopilot"]["url"] = f"udpout://127.0.0.1:{sitl.udp_port}"
        config = tmp / "companion.yaml"
        config.write_text(yaml.safe_dump(cfg))
        with running_daemon(daemon_command(config, log)) as (_, lines):
            lines.wait_for("engaged: at start")
            lost = lines.wait_for("velocity from drag (was autopilot)")  # the loss
            lines.wait_for("velocity from autopilot (was drag)", since=lost + 1)  # and back
            time.sleep(1.0)  # a second on the autopilot's velocity again
        return log, lines.text()
    finally:
        stop_process(sitl.proc)


def test_that_the_daemon_switches_its_velocity_source_with_the_autopilots_aiding_and_says_why(
    flight: tuple[Path, str],
) -> None:
    log, said = flight
    events = [r.value for r in read_log(log, topics=["/events"]) if isinstance(r.value, EventRecord)]
    switches = [e.message for e in events if e.kind == "velocity_source"]
    assert len(switches) >= 3, switches  # to the autopilot's, to the drag at the loss, back after it
    assert switches[0].startswith("velocity from autopilot (was drag)")
    assert switches[1].startswith("velocity from drag (was autopilot)") and "not aided" in switches[1]
    assert switches[2].startswith("velocity from autopilot (was drag)")
    assert "velocity_source: velocity from drag" in said  # on the journal too


def test_that_the_log_holds_the_samples_and_the_source_in_use_and_replays_exactly(
    flight: tuple[Path, str],
) -> None:
    log, _ = flight
    records = list(read_log(log, topics=["/autopilot/velocity", "/core/step"]))
    samples = [r.value for r in records if isinstance(r.value, AutopilotVelocitySample)]
    steps = [r.value for r in records if isinstance(r.value, CoreStepRecord)]
    assert len(samples) > 100 and any(s.aided for s in samples) and any(not s.aided for s in samples)
    used = {s.telemetry.velocity_source.value for s in steps}
    assert {"autopilot", "drag"} <= used
    assert sum(s.velocity.count for s in steps) > 100
    result = replay(log)
    assert result.identical, result.format()
