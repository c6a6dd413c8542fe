"""End to end: ``companion-sitl serve`` and ``companion run`` as two processes over loopback.

Per flavour (PX4 through MAVSDK, ArduPilot through pymavlink): the daemon engages, follows the
25 % ramp for over 30 s of real time, is stopped with SIGTERM, hands control back and exits 0; the
vehicle never touches the ramp, settles near the lockstep flight of the same scenario (see below),
the setpoints arrive at ≥ 30 Hz, and the log is complete and readable. Then engagement by ``mode``
from a ground station (a pymavlink connection to the SITL, whose emulated ArduCopter routes
between it and the daemon): the GCS selects GUIDED_NOGPS, the daemon takes over, and the GCS's
ALT_HOLD mid-flight ends control at once.
"""

from __future__ import annotations

import contextlib
import json
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import pytest
import yaml
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.record import EventRecord, log_info, read_log
from sitl.perception import fly_rendered
from sitl.scenario import scenario_from_dict
from sitl.serving import start_serve, stop_process
from tests.companion.test_supervisor_engagement import fresh_law_tilt_bound_deg, tilt_deg
from tests.readiness import BACKSTOP_S, Lines, spare_cores

pytestmark = [pytest.mark.integration, pytest.mark.xdist_group("real_time_flights")]  # see tests/conftest.py

ROOT = Path(__file__).resolve().parents[2]
RAMP_X0_M = 1.5  # the ramp starts 1.5 m ahead (the scenario has 6 m: 15 s more of flat floor)
FLIGHT_S = 47.0  # ~2 s to connect, 5 s rest, ~6 s to the ramp, then over 30 s on it
ENGAGED_S = FLIGHT_S - 7.0  # the served flights count from the daemon's engagement, whenever that is


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def scenario_dict(flavour: str) -> dict:
    d = yaml.safe_load((ROOT / "configs" / "scenarios" / "exp-ramp-25.yaml").read_text())
    d["name"] = f"e2e-ramp-{flavour}"
    d["initial"]["v_ned_m_s"] = [0.0, 0.0, 0.0]  # hovering still when the companion starts
    d["autopilot"] = {"flavour": flavour}
    d["world"]["shapes"][0]["x0_m"] = RAMP_X0_M
    return d


SPARE_CORES_FOR_BOTH = 1.2  # idle cores for the two ramp flights at once (they take ~2/3 of one)
SETTLED_WINDOW_S = 5.0  # the settled clearance: its mean over the last 5 s of terrain following


@cache
def lockstep_settled_clearance(flavour: str) -> float:
    """The lockstep flight's mean clearance over its last ``SETTLED_WINDOW_S`` (it follows to the end)."""
    d = scenario_dict(flavour)
    d["duration_s"] = FLIGHT_S - 5.0
    log = fly_rendered(scenario_from_dict(d)).log
    t_end = log.t_s[-1]
    window = [c for t, c in zip(log.t_s, log.clearance_m, strict=True) if t > t_end - SETTLED_WINDOW_S]
    return sum(window) / len(window)


def settled_clearance(report: dict, hold_mode: str) -> float:
    """The served flight's mean clearance over the ``SETTLED_WINDOW_S`` before control was handed back.

    After the hand-back the autopilot's hold mode levels off while the vehicle coasts on up the
    ramp, so the clearance at the end of the run is not the terrain follower's.
    """
    t_back = max(e["t_s"] for e in report["events"] if e.get("mode") == hold_mode) - report["t0_wall_s"]
    window = [p[4] for p in report["trajectory"] if t_back - SETTLED_WINDOW_S <= p[0] < t_back]
    assert len(window) >= 0.8 * 5.0 * SETTLED_WINDOW_S, len(window)  # the trajectory is at 5 Hz
    return sum(window) / len(window)


@dataclass(frozen=True)
class Rig:
    """A running SITL and the files of one flight."""

    config: Path
    report: Path
    log: Path
    sitl_port: int


@contextmanager
def sitl_running(
    tmp_path: Path, flavour: str, rest_s: float, trigger: str = "at_start", **autopilot: object
) -> Iterator[Rig]:
    """The ramp scenario served in real time, and a companion config pointing at it."""
    scenario = tmp_path / "ramp.yaml"
    scenario.write_text(yaml.safe_dump(scenario_dict(flavour)))
    cfg = yaml.safe_load((ROOT / "configs" / f"sitl-{flavour}.yaml").read_text())
    companion = "127.0.0.1:9"  # nobody listens: the daemon's link is heard as a peer
    if flavour == "px4":  # MAVSDK listens where PX4 SITL sends
        mavsdk = free_port(socket.SOCK_DGRAM)
        cfg["autopilot"]["mavsdk_url"] = f"udpin://127.0.0.1:{mavsdk}"
        companion = f"127.0.0.1:{mavsdk}"
    report = tmp_path / "sitl.json"
    sitl = start_serve(
        scenario, "--frames-port", "0", "--companion", companion, "--report", str(report), frames=True
    )
    try:
        for cam in cfg["cameras"]:
            cam["source"] = f"sitl://127.0.0.1:{sitl.frames_port}"
        cfg["autopilot"]["url"] = f"udpout://127.0.0.1:{sitl.udp_port}"
        cfg["autopilot"].update(autopilot)
        cfg["engage"] = {"trigger": trigger, "rest_s": rest_s}
        rig = Rig(tmp_path / "companion.yaml", report, tmp_path / "flight.mcap", sitl.udp_port)
        rig.config.write_text(yaml.safe_dump(cfg))
        yield rig
    finally:
        stop_process(sitl.proc)


def daemon_command(config: Path, log: Path) -> list[str]:
    """``companion run`` on ``config``, logging to ``log``."""
    return [sys.executable, "-m", "companion.cli", "run", "--config", str(config), "--log", str(log)]


@contextmanager
def running_daemon(
    command: list[str], cwd: Path | None = None
) -> Iterator[tuple[subprocess.Popen[str], Lines]]:
    """``companion run`` (``command``), its stderr read line by line; stopped with SIGTERM at the end
    of the block if it still runs, as systemd stops it (killed only if it hangs there)."""
    daemon = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=cwd)
    lines = Lines(daemon)
    try:
        yield daemon, lines
    finally:
        if daemon.poll() is None:
            daemon.send_signal(signal.SIGTERM)
            try:
                daemon.wait(timeout=30.0)
            except subprocess.TimeoutExpired:
                daemon.kill()
                daemon.wait(timeout=10.0)


def fly_engaged(rig: Rig, engaged_s: float) -> str:
    """The daemon flying the rig until ``engaged_s`` after it engaged, then SIGTERM; what it said."""
    with running_daemon(daemon_command(rig.config, rig.log)) as (daemon, lines):
        lines.wait_for("engaged: at start")
        time.sleep(engaged_s)
    err = lines.text()
    assert daemon.returncode == 0, err
    return err


def fly_daemon(tmp_path: Path, flavour: str) -> tuple[dict, Path, str]:
    with sitl_running(tmp_path, flavour, rest_s=5.0) as rig:
        err = fly_engaged(rig, ENGAGED_S)
        time.sleep(1.5)  # the autopilot flies on in its hold mode
    return json.loads(rig.report.read_text()), rig.log, err


@pytest.fixture(scope="module")
def ramp_flights(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[dict, Path, str]]:
    """Both flavours' flights, at once when the machine has a core to spare for them: each waits on
    the clock for 47 s, and the SITL and the daemon of one take about a third of a core. On a machine
    whose other core is busy the two at once would starve each other of real time, and the test would
    measure the starvation, so they fly one after the other. The spare cores are measured as the
    flights start (``spare_cores``; the load average still counts the tier that ran before): a busy
    core leaves at most one, so both fly at once only with more than ``SPARE_CORES_FOR_BOTH``, seen
    in the best of four half-second looks (a process of the other worker starting is a burst)."""
    flavours = ("ardupilot", "px4")
    if max(spare_cores(0.5) for _ in range(4)) < SPARE_CORES_FOR_BOTH:
        return {f: fly_daemon(tmp_path_factory.mktemp(f), f) for f in flavours}
    with ThreadPoolExecutor(2) as pool:
        flights = {f: pool.submit(fly_daemon, tmp_path_factory.mktemp(f), f) for f in flavours}
        return {f: flight.result() for f, flight in flights.items()}


@pytest.mark.parametrize(
    ("flavour", "engaged_mode", "hold_mode"),
    [("ardupilot", "GUIDED_NOGPS", "ALT_HOLD"), ("px4", "OFFBOARD", "ALTCTL")],
)
def test_that_the_daemon_follows_the_ramp_and_hands_back(
    ramp_flights: dict[str, tuple[dict, Path, str]], flavour: str, engaged_mode: str, hold_mode: str
) -> None:
    report, flight_log, err = ramp_flights[flavour]
    assert not report["collided"], report["events"]
    modes = [(e.get("mode"), e.get("source")) for e in report["events"] if e.get("kind") == "mode_change"]
    assert (engaged_mode, "gcs") in modes and modes[-1] == (hold_mode, "gcs"), modes
    assert not [e for e in report["events"] if e.get("kind") == "failsafe"], report["events"]
    x_final = report["final_p_ned_m"][0]
    assert x_final > RAMP_X0_M + 0.3 * 30.0  # over 30 s at v* on the ramp
    expected = lockstep_settled_clearance(flavour)
    settled = settled_clearance(report, hold_mode)
    assert abs(settled - expected) <= 0.05 * expected, (settled, expected)
    info = log_info(str(flight_log))
    assert info.complete
    rates = {c.topic: c.rate_hz for c in info.channels}
    assert rates["/setpoint"] >= 30.0 and rates["/camera/0/image"] > 20.0
    assert "released: control handed back" in err
    # the start's objects were frozen out of the collector before flying (a full collection of them
    # took 60-100 ms in flight: benchmarks/bench_daemon.py)
    frozen = re.search(r"(\d+) objects of the start frozen out of garbage collection", err)
    assert frozen is not None and int(frozen.group(1)) > 10_000, err


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_that_the_log_has_the_parameters_the_daemon_set_and_the_end_by_sigterm(
    ramp_flights: dict[str, tuple[dict, Path, str]], flavour: str
) -> None:
    """Every parameter set on the autopilot and every end of control is an event in the flight log."""
    _, flight_log, _ = ramp_flights[flavour]
    events = [
        (r.value.kind, r.value.message) for r in read_log(flight_log) if isinstance(r.value, EventRecord)
    ]
    kinds = [kind for kind, _ in events]
    ended = [message for kind, message in events if kind == "disengaged"]
    assert len(ended) == 1 and ended[0].startswith("stopped: stopped by a signal"), events
    assert kinds.index("disengaged") < kinds.index("released"), events
    if flavour == "ardupilot":  # the SITL's GUID_OPTIONS is 0: the daemon sets bit 3
        param_sets = [message for kind, message in events if kind == "autopilot_param_set"]
        assert "GUID_OPTIONS 0 -> 8 (allow_set_guid_options)" in param_sets, events


def test_that_kill_9_mid_flight_leaves_the_autopilot_in_charge_and_a_readable_log(tmp_path: Path) -> None:
    """The SITL's GUID_TIMEOUT failsafe takes over, and the log reads back to within 1 s of the kill."""
    with sitl_running(tmp_path, "ardupilot", rest_s=3.0) as rig:
        with running_daemon(daemon_command(rig.config, rig.log)) as (daemon, lines):
            lines.wait_for("engaged: at start")
            time.sleep(10.0)  # flying
            t_kill = time.monotonic()
            daemon.kill()
            daemon.wait(timeout=10.0)
        time.sleep(5.0)  # GUID_TIMEOUT is 3 s
    report, flight_log = rig.report, rig.log
    r = json.loads(report.read_text())
    assert not r["collided"]
    modes = [e.get("mode") for e in r["events"] if e.get("kind") == "mode_change"]
    assert "GUIDED_NOGPS" in modes
    assert any(e.get("kind") == "failsafe" for e in r["events"]), r["events"]
    info = log_info(str(flight_log))
    assert not info.complete  # cut by the kill, recovered
    last_s = max(c.last_ns for c in info.channels if c.messages) * 1e-9
    assert t_kill - last_s < 1.0, t_kill - last_s  # the log's clock is this machine's CLOCK_MONOTONIC


@pytest.mark.parametrize(
    ("flavour", "refusal", "reason"),
    [
        ("ardupilot", {"allow_set_guid_options": False}, "GUID_OPTIONS"),
        ("px4", {"allow_set_setpoint_timeout": False}, "COM_OF_LOSS_T is 1 s"),
    ],
    ids=["ardupilot-without-guid-options", "px4-holding-a-lost-setpoint-1-s"],
)
@pytest.mark.xdist_group("daemon_refusals")  # no flight: the daemon exits before control, beside one
def test_that_an_autopilot_it_cannot_fly_safely_is_refused_clearly(
    tmp_path: Path, flavour: str, refusal: dict[str, bool], reason: str
) -> None:
    """Refuse, say why, exit 3, before taking control. ArduPilot reads thrust as a climb rate without
    GUID_OPTIONS bit 3; PX4's default COM_OF_LOSS_T (1 s) is too long for a link loss near a face."""
    with sitl_running(tmp_path, flavour, rest_s=1.0, **refusal) as rig:
        daemon = subprocess.run(
            daemon_command(rig.config, rig.log),
            capture_output=True,
            text=True,
            timeout=BACKSTOP_S,
            check=False,
        )
    assert daemon.returncode == 3, daemon.stderr
    assert reason in daemon.stderr and "Traceback" not in daemon.stderr
    r = json.loads(rig.report.read_text())
    assert not [e for e in r["events"] if e.get("kind") == "mode_change"]  # never took control


def gcs_set_mode(gcs: mavutil.mavfile, mode: int) -> int:
    """DO_SET_MODE from the GCS to the autopilot; the result of its COMMAND_ACK.

    The SITL sends the GCS everything (the daemon's 300 Hz of streams too), faster than pymavlink
    parses it: what queued up is dropped first, so that the answer is not behind seconds of it.
    """
    with contextlib.suppress(BlockingIOError):
        while gcs.port.recv(65535):
            pass
    gcs.mav.command_long_send(
        1, 1, mav2.MAV_CMD_DO_SET_MODE, 0, mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode, 0, 0, 0, 0, 0
    )
    ack = gcs.recv_match(
        type="COMMAND_ACK", condition="COMMAND_ACK.command==176", blocking=True, timeout=BACKSTOP_S
    )
    assert ack is not None, "no COMMAND_ACK from the autopilot"
    return int(ack.result)


def test_that_a_gcs_engages_by_mode_and_its_mode_change_mid_flight_disengages_at_once(tmp_path: Path) -> None:
    """ArduPilot, trigger ``mode``: nothing is sent until the GCS selects GUIDED_NOGPS; ALT_HOLD ends it."""
    with sitl_running(tmp_path, "ardupilot", rest_s=2.0, trigger="mode") as rig:
        gcs = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{rig.sitl_port}",
            source_system=255,
            source_component=190,
            dialect="ardupilotmega",
        )
        with contextlib.closing(gcs), running_daemon(daemon_command(rig.config, rig.log)) as (daemon, lines):
            gcs.mav.heartbeat_send(mav2.MAV_TYPE_GCS, mav2.MAV_AUTOPILOT_INVALID, 0, 0, 0)  # a peer now
            lines.wait_for("ready: trigger mode")
            time.sleep(1.0)  # ready, waiting: nothing goes out
            t_select = time.monotonic()
            assert gcs_set_mode(gcs, 20) == mav2.MAV_RESULT_ACCEPTED  # GUIDED_NOGPS
            t_engaged = lines.when("engaged: GUIDED_NOGPS selected")
            time.sleep(6.0)
            t_mode = time.monotonic()
            assert gcs_set_mode(gcs, 2) == mav2.MAV_RESULT_ACCEPTED  # ALT_HOLD
            t_disengaged = lines.when("disengaged: mode_taken")
            time.sleep(1.0)
        err = lines.text()
    print(
        f"engaged {t_engaged - t_select:.2f} s after GUIDED_NOGPS, disengaged {t_disengaged - t_mode:.2f} s "
        "after ALT_HOLD (the autopilot's HEARTBEAT is 1 Hz)"
    )
    assert daemon.returncode == 0 and "Traceback" not in err, err[-3000:]
    assert t_engaged - t_select < 2.0 and t_disengaged - t_mode < 2.0  # the next HEARTBEAT, no grace
    assert "released" not in err  # the GCS has it: not fought, not handed back again
    report = json.loads(rig.report.read_text())
    assert not report["collided"]
    modes = [(e["mode"], e["source"]) for e in report["events"] if e.get("kind") == "mode_change"]
    assert modes == [("GUIDED_NOGPS", "gcs"), ("ALT_HOLD", "gcs")], modes  # the GCS's two, none by the daemon
    setpoints, events = [], {}
    for record in read_log(rig.log):
        if record.topic == "/setpoint":
            setpoints.append(record.log_time_ns * 1e-9)
        elif isinstance(record.value, EventRecord):
            events.setdefault(record.value.kind, record.log_time_ns * 1e-9)
    assert {"ready", "engaged", "disengaged"} <= set(events), events
    assert events["ready"] < setpoints[0]  # nothing before the GCS selected the mode
    assert setpoints[0] >= events["engaged"] - 0.1 and setpoints[-1] <= events["disengaged"]
    rate = len(setpoints) / (setpoints[-1] - setpoints[0])
    assert rate >= 30.0 and setpoints[-1] - setpoints[0] > 5.0, rate
    x0, x_final = scenario_dict("ardupilot")["initial"]["p_ned_m"][0], report["final_p_ned_m"][0]
    assert x_final - x0 > 1.0  # it flew forward while engaged


@pytest.mark.parametrize(
    "flavour",
    [
        "ardupilot",
        pytest.param(
            "px4",
            marks=pytest.mark.xfail(
                strict=True,
                reason="known miss (issue 19): against the emulated PX4 the first setpoints after "
                "engagement tilt 12.4-12.9 degrees where the fresh law's bound is 9.2; not yet explained",
            ),
        ),
    ],
)
def test_that_engagement_raises_no_guard_reaction_and_its_first_setpoints_are_near_level(
    ramp_flights: dict[str, tuple[dict, Path, str]], flavour: str
) -> None:
    """The core rebuilt with a fresh law at engagement: no guard event in the 2 s after it, and the
    setpoints of its first 0.4 s within the fresh law's tilt at hover
    (``test_supervisor_engagement.fresh_law_tilt_bound_deg``) and 1° for the flow and velocity the
    vehicle hovering in the SITL has."""
    _, flight_log, _ = ramp_flights[flavour]
    records = list(read_log(flight_log))
    (engaged_ns,) = [
        r.log_time_ns for r in records if isinstance(r.value, EventRecord) and r.value.kind == "engaged"
    ]
    guard = [
        r.value.message
        for r in records
        if isinstance(r.value, EventRecord)
        and r.value.kind == "guard"
        and 0 <= r.log_time_ns - engaged_ns < 2_000_000_000
    ]
    assert not guard, guard
    first = [
        r.value for r in records if r.topic == "/setpoint" and 0 <= r.log_time_ns - engaged_ns < 400_000_000
    ]
    assert len(first) >= 5, len(first)
    tilts = [tilt_deg(sp) for sp in first]  # type: ignore[arg-type]
    assert max(tilts) <= fresh_law_tilt_bound_deg(0.4) + 1.0, tilts
