"""Engagement: every trigger (at start, mode, RC, GCS command) engages only when healthy, on an edge,
with forward taken at the heading of engagement, and ends control as the config says.

Unit level (fake adapter and link from ``test_daemon_guard``, injected clock), then the
engagement task itself on the event loop; the flight over two real processes with a GCS is in
``test_daemon_e2e.py``.
"""

from __future__ import annotations

import asyncio
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.daemon import Daemon
from companion.io.autopilot import HoldMode
from companion.measurements import Frame
from companion.record import EventRecord, Recorder, read_log
from companion.supervisor import Disengagement
from tests.companion.test_daemon_guard import (
    FakeAdapter,
    FakeLink,
    FakePipeline,
    config,
    daemon,
    disengage,
    engage,
    engaged,
    fresh,
    poll,
    prestream,
    ready,
    run,
    yaw_deg,
)
from tests.sitl.mavlink_clients import Client, free_udp_port

GCS = Client()  # system 255, component 190


def command(param1: float, cmd: int = mav2.MAV_CMD_NAV_GUIDED_ENABLE) -> Any:
    """The GCS's COMMAND_LONG to the companion (system 1, component 191), as the link hands it over."""
    (msg,) = GCS.decode([GCS.frame(GCS.enc.command_long_encode(1, 191, cmd, 0, param1, 0, 0, 0, 0, 0, 0))])
    return msg


def rc_channels(chan7_us: int, chancount: int = 16) -> Any:
    """RC_CHANNELS from the autopilot with channel 7 at ``chan7_us``."""
    values = [1500] * 4 + [1000] * 14
    values[6] = chan7_us
    enc = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    (msg,) = GCS.decode([bytes(enc.rc_channels_encode(0, chancount, *values, 255).pack(enc))])
    return msg


def results(link: FakeLink) -> list[int]:
    return [result for cmd, result in link.acks if cmd == mav2.MAV_CMD_NAV_GUIDED_ENABLE]


# --------------------------------------------------------------------------- mode


def test_that_mode_waits_prestreaming_a_hold_for_px4_and_takes_over_the_offboard_the_pilot_selects() -> None:
    d, clock, px4, link = daemon(
        config(engage={"trigger": "mode"}), control_mode="OFFBOARD", hold_mode="ALTCTL", prestream=True
    )
    fresh(d, clock, yaw_deg=30.0)
    d.start_pipeline_when_healthy()
    assert d.pipeline is not None and math.degrees(d.pipeline.config.yaw_rad) == pytest.approx(30.0)
    for _ in range(3):  # waiting in ALTCTL: a level hold at the current heading, never a mode request
        clock.t += 0.02
        fresh(d, clock, yaw_deg=30.0)
        assert poll(d) is None
        prestream(d)
    assert len(px4.sent) == 3 and not px4.engages
    assert all(
        yaw_deg(sp) == pytest.approx(30.0) and sp.thrust_norm == pytest.approx(0.365) for sp in px4.sent
    )
    clock.t += 0.02
    fresh(d, clock, yaw_deg=50.0)  # the pilot turned, then selects OFFBOARD (PX4 takes it: we stream)
    px4.pilot_selects("OFFBOARD")
    request = poll(d)
    assert request is not None and not request.request_mode
    assert engage(d, request)
    assert px4.engages[-1][1] is False  # took over, asked for nothing
    assert math.degrees(d.pipeline.config.yaw_rad) == pytest.approx(50.0)  # forward: heading at engagement
    assert d.supervisor.hold is not None and yaw_deg(d.supervisor.hold) == pytest.approx(50.0)
    assert any(t.startswith("companion engaged: OFFBOARD selected") for t in link.texts)
    clock.t += 0.02
    fresh(d, clock, yaw_deg=50.0)
    assert run(d.control_step()) is None and px4.sent[-1] is d.state.setpoint
    px4.pilot_selects("POSCTL")  # ... and takes it back: no grace
    ended = run(d.control_step())
    assert ended is not None and ended[0] is Disengagement.MODE_TAKEN
    disengage(d, ended)
    assert px4.releases == [] and any(t.startswith("companion disengaged") for t in link.texts)
    px4.pilot_selects("OFFBOARD")  # selected again straight away: an edge, so it engages again
    clock.t += 0.02
    fresh(d, clock, yaw_deg=50.0)
    assert poll(d) is None  # not seen out of OFFBOARD since: no
    px4.pilot_selects("POSCTL")
    assert poll(d) is None
    px4.pilot_selects("OFFBOARD")
    request = poll(d)
    assert request is not None and engage(d, request)


def test_that_mode_does_not_prestream_for_ardupilot_or_while_unhealthy() -> None:
    d, clock, ap, _ = daemon(config(engage={"trigger": "mode"}))
    fresh(d, clock)
    d.start_pipeline_when_healthy()
    prestream(d)
    assert not ap.sent  # GUIDED_NOGPS needs no stream first
    d, clock, px4, _ = daemon(config(engage={"trigger": "mode"}), control_mode="OFFBOARD", prestream=True)
    fresh(d, clock)
    d.start_pipeline_when_healthy()
    clock.t += 0.5  # camera and IMU stale: PX4 must refuse OFFBOARD, so no stream
    px4.heartbeat_s = clock.t
    prestream(d)
    assert not px4.sent


def test_that_a_mode_selected_while_unhealthy_is_refused_said_and_handed_back() -> None:
    d, clock, ap, link = daemon(config(engage={"trigger": "mode"}))
    fresh(d, clock)
    d.start_pipeline_when_healthy()
    assert poll(d) is None
    clock.t += 0.5  # the camera stalls
    fresh(d, clock)
    d.state.last_frame_s = clock.t - 0.5
    ap.pilot_selects("GUIDED_NOGPS")
    request = poll(d)
    assert request is not None and not engage(d, request)
    assert not d.state.engaged and not ap.engages
    assert any(t.startswith("companion engage_refused: camera stale") for t in link.texts)
    assert ap.releases == [HoldMode.ALTITUDE_HOLD] and ap.mode == "ALT_HOLD"  # the pilot gets ALT_HOLD back


def test_that_a_companion_mode_already_selected_at_start_is_not_taken_until_selected_again() -> None:
    d, clock, ap, _ = daemon(config(engage={"trigger": "mode"}))
    ap.pilot_selects("GUIDED_NOGPS")  # e.g. the daemon restarted mid-flight
    fresh(d, clock)
    d.start_pipeline_when_healthy()
    for _ in range(3):
        clock.t += 0.02
        fresh(d, clock)
        assert poll(d) is None
    ap.pilot_selects("ALT_HOLD")
    assert poll(d) is None
    ap.pilot_selects("GUIDED_NOGPS")
    assert poll(d) is not None


# --------------------------------------------------------------------------- rc


def test_that_the_rc_switch_engages_on_a_rising_edge_and_hands_back_when_lowered() -> None:
    d, clock, ap, link = daemon(config(engage={"trigger": "rc", "rc_channel": 7, "rc_threshold_us": 1700}))
    fresh(d, clock)
    d.start_pipeline_when_healthy()
    d.on_message(rc_channels(1900))  # up at start: not an edge
    assert poll(d) is None
    d.on_message(rc_channels(1000))
    assert poll(d) is None
    d.on_message(rc_channels(1900))
    request = poll(d)
    assert request is not None and request.request_mode and "1900 µs" in request.source
    assert engage(d, request)
    assert ap.engages[-1][1] is True and ap.mode == "GUIDED_NOGPS"  # the daemon switched the mode itself
    clock.t += 0.02
    fresh(d, clock)
    d.on_message(rc_channels(1900))
    assert run(d.control_step()) is None and ap.sent[-1] is d.state.setpoint
    d.on_message(rc_channels(1100))
    ended = run(d.control_step())
    assert ended is not None and ended[0] is Disengagement.TRIGGER_OFF and "1100 µs" in ended[1]
    disengage(d, ended)
    assert ap.releases == [HoldMode.ALTITUDE_HOLD]
    assert any(t.startswith("companion disengaged: trigger_off") for t in link.texts)


@pytest.mark.parametrize(
    ("reading", "words"),
    [
        (None, "no RC_CHANNELS"),
        (rc_channels(1900, chancount=6), "not received"),
        (rc_channels(0), "not received"),
    ],
)
def test_that_a_silent_or_missing_rc_channel_counts_as_the_switch_down(reading: Any, words: str) -> None:
    d, clock, _ap, _ = daemon(config(engage={"trigger": "rc", "rc_channel": 7}))
    fresh(d, clock)
    d.start_pipeline_when_healthy()
    d.on_message(rc_channels(1000))
    assert poll(d) is None
    d.on_message(rc_channels(1900))
    request = poll(d)
    assert request is not None and engage(d, request)
    clock.t += 1.5
    fresh(d, clock)
    if reading is None:
        d.state.rc_t_s = clock.t - 1.5  # nothing since
    else:
        d.on_message(reading)
    ended = run(d.control_step())
    assert ended is not None and ended[0] is Disengagement.TRIGGER_OFF and words in ended[1]


# --------------------------------------------------------------------------- command


def test_that_the_gcs_command_engages_with_in_progress_then_accepted_and_0_hands_back() -> None:
    d, clock, ap, link = daemon(config(engage={"trigger": "command"}))
    fresh(d, clock)
    d.start_pipeline_when_healthy()
    d.on_command(command(1.0))
    request = poll(d)
    assert request is not None and request.command is not None and "255/190" in request.source
    assert results(link) == [mav2.MAV_RESULT_IN_PROGRESS]
    assert engage(d, request)
    assert results(link) == [mav2.MAV_RESULT_IN_PROGRESS, mav2.MAV_RESULT_ACCEPTED]
    assert ap.engages[-1][1] is True and ap.mode == "GUIDED_NOGPS"
    clock.t += 0.02
    fresh(d, clock)
    d.on_command(command(1.0))  # a repeat while engaged: accepted, nothing changes
    assert run(d.control_step()) is None and results(link)[-1] == mav2.MAV_RESULT_ACCEPTED
    d.on_command(command(0.0))
    ended = run(d.control_step())
    assert ended is not None and ended[0] is Disengagement.TRIGGER_OFF and "255/190" in ended[1]
    disengage(d, ended)
    assert ap.releases == [HoldMode.ALTITUDE_HOLD]
    assert results(link)[-2:] == [mav2.MAV_RESULT_IN_PROGRESS, mav2.MAV_RESULT_ACCEPTED]


def test_that_an_engage_command_is_denied_with_the_reason_when_unhealthy() -> None:
    d, clock, ap, link = daemon(config(engage={"trigger": "command"}))
    fresh(d, clock)
    d.start_pipeline_when_healthy()
    clock.t += 0.2  # the IMU is stale
    d.state.last_frame_s = clock.t
    d.on_command(command(1.0))
    assert poll(d) is None
    assert results(link) == [mav2.MAV_RESULT_DENIED] and not ap.engages
    assert any(t.startswith("companion engage_refused: IMU stale") for t in link.texts)


def test_that_an_engage_command_the_autopilot_refuses_is_acked_failed() -> None:
    d, clock, ap, link = daemon(config(engage={"trigger": "command"}))
    fresh(d, clock)
    d.start_pipeline_when_healthy()
    ap.refusal = "refusing to engage: GUID_OPTIONS is 0"
    d.on_command(command(1.0))
    request = poll(d)
    assert request is not None and not engage(d, request)
    assert results(link) == [mav2.MAV_RESULT_IN_PROGRESS, mav2.MAV_RESULT_FAILED]
    assert any("GUID_OPTIONS" in t for t in link.texts)


@pytest.mark.parametrize("trigger", ["mode", "rc"])
def test_that_commands_are_checked_and_engage_only_under_the_command_trigger(trigger: str) -> None:
    d, clock, ap, link = daemon(config(engage={"trigger": trigger, "rc_channel": 7}))
    fresh(d, clock)
    d.start_pipeline_when_healthy()
    for msg in (command(1.0), command(0.0), command(7.0), command(math.nan)):
        d.on_command(msg)
        assert poll(d) is None
    d.on_command(command(1.0, cmd=mav2.MAV_CMD_USER_1))
    assert results(link) == [mav2.MAV_RESULT_DENIED, mav2.MAV_RESULT_ACCEPTED] + [mav2.MAV_RESULT_DENIED] * 2
    assert link.acks[-1] == (mav2.MAV_CMD_USER_1, mav2.MAV_RESULT_UNSUPPORTED)
    assert any(t.startswith(f"companion engage_refused: the engage trigger is {trigger}") for t in link.texts)
    assert not ap.engages


# --------------------------------------------------------------------------- forward, at_start


def test_that_forward_is_the_configured_yaw_when_given() -> None:
    d, clock, _ap, _ = daemon(config(engage={"trigger": "command", "forward": 90.0}))
    fresh(d, clock, yaw_deg=10.0)
    d.start_pipeline_when_healthy()
    assert d.pipeline is not None and math.degrees(d.pipeline.config.yaw_rad) == pytest.approx(90.0)
    d.on_command(command(1.0))
    request = poll(d)
    assert request is not None and engage(d, request)
    assert math.degrees(d.pipeline.config.yaw_rad) == pytest.approx(90.0)
    assert d.supervisor.hold is not None and yaw_deg(d.supervisor.hold) == pytest.approx(90.0)


def test_that_engaging_is_refused_until_the_core_has_a_fresh_setpoint_and_the_vehicle_is_armed() -> None:
    d, clock, ap, _ = daemon(config(engage={"trigger": "command"}))
    fresh(d, clock)
    assert ready(d) == (False, "the core has not started (no attitude from the autopilot yet)")
    d.start_pipeline_when_healthy()
    assert ready(d)[0]
    d.state.setpoint = None
    d.state.pipeline_reason = "no fresh flow in any aperture"
    assert ready(d) == (False, "no setpoint from the core: no fresh flow in any aperture")
    fresh(d, clock)
    ap.armed = False
    assert not ready(d)[0] and "not armed" in ready(d)[1]
    ap.armed = True
    d.state.pseudo_distance_m = 0.1
    assert "below the floor" in ready(d)[1]


class Feeder:
    """Fresh inputs and heartbeats on the real clock, as the link and the cameras give them."""

    def __init__(self, d: Daemon, adapter: FakeAdapter) -> None:
        self.d, self.adapter, self.stalled = d, adapter, False

    async def run(self) -> None:
        while True:
            if not self.stalled:
                fresh(self.d, self.adapter.clock)  # type: ignore[arg-type]
            await asyncio.sleep(0.005)


class RealClock:
    def __call__(self) -> float:
        return time.monotonic()

    @property
    def t(self) -> float:
        return time.monotonic()


def task_daemon(engage: dict[str, Any]) -> tuple[Daemon, FakeAdapter, FakeLink, Feeder]:
    clock = RealClock()
    cfg = config(engage=engage)
    d = Daemon(cfg, "", clock=clock)
    d.supervisor.thrust_model = cfg.thrust_model(autopilot_tilt_compensation=True)
    d.adapter = adapter = FakeAdapter(clock)  # type: ignore[arg-type]
    d.link = link = FakeLink()
    d.pipeline_factory = FakePipeline  # type: ignore[assignment]
    return d, adapter, link, Feeder(d, adapter)


async def until(predicate: Any, timeout_s: float = 3.0) -> None:
    """Poll the daemon's state (it has no event to wait on) until ``predicate``."""
    async with asyncio.timeout(timeout_s):
        while not predicate():  # noqa: ASYNC110
            await asyncio.sleep(0.01)


def test_that_the_engagement_task_at_start_engages_once_healthy_and_stops_when_the_mode_is_taken() -> None:
    d, ap, _link, feeder = task_daemon({"trigger": "at_start"})

    async def main() -> None:
        async with asyncio.TaskGroup() as tg:
            feed = tg.create_task(feeder.run())
            task = tg.create_task(d.engagement_task())
            await until(lambda: d.state.engaged)
            await until(lambda: d.state.setpoints_sent > 10)
            ap.pilot_selects("LOITER")
            await asyncio.wait_for(task, 3.0)
            feed.cancel()

    asyncio.run(main())
    assert d.stop.is_set() and not d.state.failed and d.state.exit_reason.startswith("mode_taken")
    assert ap.engages[0][1] is True and ap.releases == []


def test_that_the_engagement_task_at_start_fails_when_the_inputs_never_become_healthy() -> None:
    d, _, link, _ = task_daemon({"trigger": "at_start"})

    async def main() -> None:
        await asyncio.wait_for(d.engagement_task(), 2.0)

    import companion.supervisor as supervisor_module

    old, supervisor_module.START_TIMEOUT_S = supervisor_module.START_TIMEOUT_S, 0.2
    try:
        asyncio.run(main())
    finally:
        supervisor_module.START_TIMEOUT_S = old
    assert d.state.failed and "inputs never became healthy" in d.state.exit_reason
    assert any(t.startswith("companion not_ready") for t in link.texts)


def test_that_the_engagement_task_under_mode_engages_disengages_and_waits_again() -> None:
    d, ap, link, feeder = task_daemon({"trigger": "mode"})

    async def main() -> None:
        async with asyncio.TaskGroup() as tg:
            feed = tg.create_task(feeder.run())
            task = tg.create_task(d.engagement_task())
            await until(lambda: any(t.startswith("companion ready: trigger mode") for t in link.texts))
            await asyncio.sleep(0.2)
            assert not d.state.engaged and not ap.sent  # waits, sends nothing
            ap.pilot_selects("GUIDED_NOGPS")
            await until(lambda: d.state.engaged)
            await until(lambda: d.state.setpoints_sent > 5)
            ap.pilot_selects("ALT_HOLD")
            await until(lambda: not d.state.engaged)
            n = len(ap.sent)
            await asyncio.sleep(0.3)
            assert len(ap.sent) == n and not task.done()  # disengaged, waiting for the trigger again
            ap.pilot_selects("GUIDED_NOGPS")
            await until(lambda: d.state.engaged)
            d.stop.set()
            await asyncio.wait_for(task, 3.0)
            feed.cancel()

    asyncio.run(main())
    assert [request_mode for _, request_mode in ap.engages] == [False, False]
    assert sum(t.startswith("companion disengaged: mode_taken") for t in link.texts) == 1
    assert not d.state.failed


@pytest.mark.parametrize(
    ("section", "edit", "field", "words"),
    [
        ("engage", {"trigger": "rc"}, "engage", "trigger rc needs rc_channel"),
        ("engage", {"trigger": "rc", "rc_channel": 19}, "engage.rc_channel", "less than or equal to 18"),
        (
            "engage",
            {"trigger": "rc", "rc_channel": 7, "rc_threshold_us": 2500},
            "engage.rc_threshold_us",
            "2000",
        ),
        ("engage", {"trigger": "gcs"}, "engage.trigger", "'command'"),
        ("guard", {"link_loss_s": 0.5}, "guard.link_loss_s", "1.5"),
        ("guard", {"non_finite": "ignore"}, "guard.non_finite", "'hand_back'"),
        ("guard", {"link_loss": "land"}, "guard.link_loss", "'climb'"),
    ],
)
def test_that_a_bad_engage_or_guard_field_is_named(
    section: str, edit: dict[str, Any], field: str, words: str
) -> None:
    import yaml

    from companion.config import config_from_dict
    from companion.errors import ConfigError
    from tests.companion.test_daemon_guard import CONFIG

    d = yaml.safe_load(CONFIG.read_text())
    d.setdefault(section, {}).update(edit)
    with pytest.raises(ConfigError) as exc:
        config_from_dict(d, "test.yaml")
    assert exc.value.field == field and words in str(exc.value), str(exc.value)


@pytest.mark.integration  # steps within 2 ms of the frames, on the wall clock: not beside a CPU-bound test
def test_that_the_core_steps_when_each_frame_set_arrives_whatever_a_step_costs() -> None:
    """25 Hz cameras give 25 steps a second with a 15 ms step, each within 2 ms of its frames."""
    cfg = config()
    d = Daemon(cfg, "", clock=time.monotonic)
    steps: list[float] = []
    arrivals: list[float] = []
    rate_hz = max(c.rate_hz for c in cfg.cameras)

    def slow_step(record_now: bool = True) -> None:
        steps.append(time.monotonic())
        d.state.frames.clear()
        time.sleep(0.015)

    d.pipeline_step = slow_step  # type: ignore[method-assign]
    image = np.zeros((cfg.cameras[0].height_px, cfg.cameras[0].width_px), dtype=np.uint8)

    async def cameras() -> None:
        next_s = time.monotonic()
        for seq in range(round(rate_hz)):
            next_s += 1.0 / rate_hz
            await asyncio.sleep(max(next_s - time.monotonic(), 0.0))
            arrivals.append(time.monotonic())
            for camera in range(len(cfg.cameras)):
                d.on_frame(Frame(camera, time.monotonic(), image, seq))

    async def for_a_second() -> None:
        task = asyncio.create_task(d.pipeline_task())
        await cameras()
        await asyncio.sleep(0.01)
        d.stop.set()
        await asyncio.wait_for(task, timeout=1.0)

    run(for_a_second())
    on_arrival = [s for s in steps if any(0.0 <= s - a < 0.002 for a in arrivals)]
    assert len(on_arrival) >= len(arrivals) - 2, (len(on_arrival), len(arrivals))
    assert abs(len(steps) - rate_hz) <= 2, len(steps)  # a sleep after each step gave 18


def test_that_a_steps_setpoint_goes_out_before_the_step_and_its_frames_are_recorded(tmp_path: Path) -> None:
    """The setpoint loop is woken first; the log gets the step's telemetry, record and frames after."""
    cfg = config()
    d = Daemon(cfg, "", clock=time.monotonic)
    d.supervisor.thrust_model = cfg.thrust_model(autopilot_tilt_compensation=True)
    d.pipeline = d.make_pipeline(0.0)  # the real core (no IMU yet: it says it is initialising)
    d.recorder = recorder = Recorder(tmp_path / "order.mcap")
    calls: list[str] = []
    for name in ("write_telemetry", "write_core_step", "write_frame"):
        write = getattr(recorder, name)
        setattr(recorder, name, lambda *a, _w=write, _n=name, **k: (calls.append(_n), _w(*a, **k))[1])
    image = np.zeros((cfg.cameras[0].height_px, cfg.cameras[0].width_px), dtype=np.uint8)

    async def setpoint_loop() -> None:
        while not d.stop.is_set():
            await d.core_stepped.wait()
            d.core_stepped.clear()
            calls.append("send")

    async def three_frame_sets() -> None:
        loop = asyncio.create_task(setpoint_loop())
        task = asyncio.create_task(d.pipeline_task())
        for seq in range(3):
            for camera in range(len(cfg.cameras)):
                d.on_frame(Frame(camera, time.monotonic(), image, seq))
            await asyncio.sleep(0.01)
        d.stop.set()
        await asyncio.wait_for(task, timeout=1.0)
        loop.cancel()

    run(three_frame_sets())
    recorder.close()
    step = ["send", "write_telemetry", "write_core_step"]
    with_frames = [*step, *["write_frame"] * len(cfg.cameras)]
    n = 3 * len(with_frames)
    assert calls[:n] == with_frames * 3, calls
    assert calls[n:] == step * (len(calls[n:]) // 3), calls  # the steps on the IMU alone, before the stop


@pytest.mark.integration  # counts steps against the wall clock: not beside a CPU-bound test
def test_that_without_frames_the_core_still_steps_on_the_imu() -> None:
    """A camera out: the core steps every 1.5 frame periods, so the estimator and the guard run on."""
    cfg = config()
    d = Daemon(cfg, "", clock=time.monotonic)
    steps: list[float] = []
    d.pipeline_step = lambda record_now=True: steps.append(time.monotonic())  # type: ignore[method-assign]

    async def for_a_second() -> None:
        task = asyncio.create_task(d.pipeline_task())
        await asyncio.sleep(1.0)
        d.stop.set()
        await asyncio.wait_for(task, timeout=1.0)

    run(for_a_second())
    rate_hz = max(c.rate_hz for c in cfg.cameras)
    assert abs(len(steps) - rate_hz / 1.5) <= 2, len(steps)


# --------------------------------------------------------------------------- stopped by a signal


def test_that_a_stop_while_engaged_logs_disengaged_before_the_hand_back_and_the_log_closes(
    tmp_path: Path,
) -> None:
    """SIGTERM/SIGINT set ``stop``: the log gets ``disengaged`` (why: stopped), then ``released``."""
    port = free_udp_port()
    cfg = config()
    cameras = [c.model_copy(update={"source": f"sitl://127.0.0.1:{port}"}) for c in cfg.cameras]
    d, _clock, adapter, link = engaged(cfg.model_copy(update={"cameras": cameras}))
    d.recorder = Recorder(tmp_path / "stopped.mcap")

    async def fly_until_stopped() -> None:
        flying = asyncio.create_task(d.fly(link))
        await until(lambda: len(adapter.sent) >= 3, 5.0)  # flying engaged: the setpoint loop runs
        d.stop.set()  # what the signal handler does
        await asyncio.wait_for(flying, timeout=5.0)

    run(fly_until_stopped())
    d.recorder.close()
    events = [
        (r.value.kind, r.value.message)
        for r in read_log(tmp_path / "stopped.mcap")
        if isinstance(r.value, EventRecord)
    ]
    kinds = [kind for kind, _ in events]
    assert adapter.releases == [HoldMode.ALTITUDE_HOLD] and not d.state.engaged
    assert kinds[-2:] == ["disengaged", "released"], events
    assert events[-2][1].startswith("stopped: stopped by a signal"), events
    assert any(t.startswith("companion disengaged: stopped") for t in link.texts)
