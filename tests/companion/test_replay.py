"""``companion replay``: a real daemon flight's log through the same core again.

One SITL flight of the daemon (``companion-sitl serve`` and ``companion run`` over loopback, as in
``test_daemon_e2e.py``, ~16 s) is recorded once for the module; then: replayed with its own
settings every step's output is bit for bit the recorded one; a larger ``d*`` asks, at every
step, for exactly ``kP·v*·(1/d*₀ − 1/d*)`` more thrust along β and leaves the estimation alone
(replay is open loop: the same inputs); a log cut at a random byte replays up to the cut and
says so; a bad ``--set`` is one clear error. In process, a core rebuilt at engagement (keeping
its estimator) replays bit for bit too.
"""

from __future__ import annotations

import json
import math
import random
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import yaml

from companion.cli import main
from companion.geometry import GRAVITY_M_S2, euler_to_quat
from companion.measurements import Frame, ImuSample
from companion.record import (
    ConfigRecord,
    CoreBuildReason,
    CoreBuildRecord,
    CoreStepRecord,
    Recorder,
    read_log,
)
from companion.replay import ReplaySummary, replay
from companion.supervisor import EngageRequest
from tests.companion.test_daemon_e2e import fly_engaged, sitl_running
from tests.companion.test_daemon_guard import CONFIGS, config, daemon, engage, fresh

pytestmark = pytest.mark.xdist_group("real_time_flights")  # see tests/conftest.py

ENGAGED_S = 12.0  # terrain following, from the engagement on (after ~2 s to connect and 2 s rest)


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The log of a real-time SITL flight of ``companion run`` (ArduPilot, angle boost on)."""
    tmp = tmp_path_factory.mktemp("replay-flight")
    with sitl_running(tmp, "ardupilot", rest_s=2.0) as rig:
        fly_engaged(rig, ENGAGED_S)
    return rig.log


def step_pairs(out: Path) -> list[tuple[CoreStepRecord, CoreStepRecord]]:
    """(recorded, replayed) for every step of a replay's output log."""
    recorded: list[CoreStepRecord] = []
    replayed: list[CoreStepRecord] = []
    for r in read_log(out):
        if isinstance(r.value, CoreStepRecord):
            (replayed if r.topic == "/replay/core/step" else recorded).append(r.value)
    assert len(recorded) == len(replayed)
    return list(zip(recorded, replayed, strict=True))


@pytest.mark.integration
def test_that_replay_with_the_recorded_settings_gives_the_recorded_setpoints_exactly(
    flight: Path, tmp_path: Path
) -> None:
    out = tmp_path / "replayed.mcap"
    summary = replay(flight, out_path=out)
    print(summary.format())
    assert summary.complete and summary.identical and summary.setpoints_equal
    assert summary.steps > 100 and summary.setpoints_compared > 80  # it flew on the core's setpoints
    assert summary.apertures[0].compared > 80  # flows measured on the recorded frames
    assert summary.max_angle_diff_rad == 0.0 and summary.max_thrust_diff == 0.0
    pairs = step_pairs(out)
    assert len(pairs) == summary.steps
    with_setpoint = 0
    for recorded, replayed in pairs:
        assert (recorded.setpoint is None) == (replayed.setpoint is None)
        if recorded.setpoint is not None and replayed.setpoint is not None:
            with_setpoint += 1
            assert replayed.setpoint.q_body_to_ned.tolist() == recorded.setpoint.q_body_to_ned.tolist()
            assert replayed.setpoint.thrust_norm == recorded.setpoint.thrust_norm
        assert replayed.u_ned_n == recorded.u_ned_n
        assert replayed.telemetry.pseudo_distance_m == recorded.telemetry.pseudo_distance_m or (
            math.isnan(replayed.telemetry.pseudo_distance_m)
            and math.isnan(recorded.telemetry.pseudo_distance_m)
        )
    assert with_setpoint == summary.setpoints_compared
    topics = {r.topic for r in read_log(out)}
    assert {
        "/imu",
        "/camera/0/image",
        "/setpoint",
        "/telemetry",
        "/replay/setpoint",
        "/replay/telemetry",
    } <= topics


@pytest.mark.integration
def test_that_a_larger_d_star_asks_for_exactly_kp_times_the_drop_in_omega_star_more_thrust(
    flight: Path, tmp_path: Path
) -> None:
    """``u⊥ = kP(‖w∥‖ − ω*) + …`` (eq 35), ``ω* = v*/d*``: the same flows, more thrust along β."""
    out = tmp_path / "d-star-2.mcap"
    summary = replay(flight, settings=["law.d_star_m=2.0"], out_path=out)
    print(summary.format())
    cfg = yaml.safe_load(next(r.value.text for r in read_log(flight) if isinstance(r.value, ConfigRecord)))
    k_p, v_star, d_star = cfg["law"]["k_p"], cfg["law"]["v_star_m_s"], cfg["law"]["d_star_m"]
    assert d_star == 1.5
    build = next(r.value for r in read_log(flight) if isinstance(r.value, CoreBuildRecord))
    model = build.thrust_model
    assert model.autopilot_tilt_compensation  # ArduPilot's angle boost: throttle ∝ the vertical thrust
    extra_n = k_p * v_star * (1.0 / d_star - 1.0 / 2.0)  # 1.125 N more along β
    # estimation does not depend on the law: flows and pseudo-distance as recorded
    assert summary.apertures[0].max_diff_1_s == 0.0 and summary.pseudo_distance_max_diff_m == 0.0
    assert summary.setpoints_identical == 0 and summary.mean_thrust_diff > 0.0
    compared = 0
    for recorded, replayed in step_pairs(out):
        if recorded.u_ned_n is None:
            assert replayed.u_ned_n is None
            continue
        assert replayed.u_ned_n is not None and recorded.telemetry.beta_ned is not None
        beta = np.array(recorded.telemetry.beta_ned)
        du = np.array(replayed.u_ned_n) - np.array(recorded.u_ned_n)
        np.testing.assert_allclose(du, extra_n * beta, rtol=0.0, atol=1e-9)
        a, b = recorded.setpoint, replayed.setpoint
        assert a is not None and b is not None
        if not (a.thrust_limited or b.thrust_limited):
            compared += 1
            # the throttle is the hover throttle the law flew at that step (learnt in flight, so the
            # replay's own, which its larger thrusts taught) times the vertical thrust over m g
            h_a, h_b = recorded.telemetry.hover_throttle, replayed.telemetry.hover_throttle
            assert math.isfinite(h_a) and math.isfinite(h_b)
            weight = model.mass_kg * GRAVITY_M_S2
            expected = h_b * (a.thrust_norm / h_a + extra_n * beta[2] / weight)
            assert b.thrust_norm == pytest.approx(expected, rel=1e-9)
            assert b.thrust_norm > a.thrust_norm
    assert compared > 80


@pytest.mark.integration
def test_that_a_log_cut_at_a_random_byte_replays_up_to_the_cut_and_says_so(
    flight: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = flight.read_bytes()
    cut_at = random.Random(20261213).randrange(len(data) // 4, len(data) * 3 // 4)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:cut_at])
    report = tmp_path / "summary.json"
    assert main(["replay", str(cut), "--json", str(report)]) == 0  # what is there is still bit-identical
    text = capsys.readouterr().out
    assert "NOTE: the log is cut or damaged" in text and "replayed the" in text, text
    summary = json.loads(report.read_text())
    readable = sum(isinstance(r.value, CoreStepRecord) for r in read_log(cut))
    full = sum(isinstance(r.value, CoreStepRecord) for r in read_log(flight))
    assert 0 < summary["steps"] == readable < full
    assert summary["identical"] and not summary["complete"]


@pytest.mark.integration
@pytest.mark.parametrize(
    ("setting", "words"),
    [
        ("law.k_p=fast", ["--set law.k_p=fast", "law.k_p", "number"]),
        ("law.kp=30", ["--set law.kp=30", "law.kp", "Extra inputs are not permitted"]),
        ("law.d_star_m=-1", ["law.d_star_m", "greater than 0"]),
        ("cameras[5].latency_s=0.02", ["cameras[5].latency_s: cameras[5]: no such item (there are 2)"]),
        ("law.k_p", ["--set law.k_p", "expected KEY=VALUE"]),
    ],
)
def test_that_a_bad_set_is_one_clear_error_naming_it(
    flight: Path, capsys: pytest.CaptureFixture[str], setting: str, words: list[str]
) -> None:
    assert main(["replay", str(flight), "--set", setting]) == 2
    err = capsys.readouterr().err
    assert err.startswith("companion: error: ") and err.count("\n") == 1, err
    for w in words:
        assert w in err, err


def test_that_a_log_without_core_steps_is_refused_clearly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    old = tmp_path / "old.mcap"
    with Recorder(old) as rec:  # a log as recorded before the core's steps were
        rec.write_config((CONFIGS / "sitl-ardupilot.yaml").read_text(), 0)
        rec.write_imu(ImuSample(1.0, np.zeros(3), np.array([0.0, 0.0, -GRAVITY_M_S2])), 1)
    assert main(["replay", str(old)]) == 2
    err = capsys.readouterr().err
    assert f"{old}: no /core/step records to replay" in err and "Traceback" not in err, err
    bare = tmp_path / "bare.mcap"
    with Recorder(bare) as rec:
        rec.write_imu(ImuSample(1.0, np.zeros(3), np.array([0.0, 0.0, -GRAVITY_M_S2])), 1)
    assert main(["replay", str(bare)]) == 2
    assert "no recorded configuration (/config); give one with --config" in capsys.readouterr().err


@pytest.mark.slow
def test_that_a_core_rebuilt_at_engagement_replays_bit_identical_keeping_its_estimator(
    tmp_path: Path,
) -> None:
    """The daemon in process (fake autopilot, textured frames): the core built at 0°, rebuilt at 30°."""
    cfg = config(engage={"trigger": "command"})
    d, clock, adapter, _ = daemon(cfg)
    d.pipeline_factory = None  # the real core
    clock.t = 4321.123_456_789_012  # not whole nanoseconds: the log must keep the exact times
    log = tmp_path / "engaged.mcap"
    d.recorder = Recorder(log)
    d.recorder.write_config(yaml.safe_dump(cfg.model_dump(mode="json")), d.t_ns())
    rng = np.random.default_rng(7)
    texture = cv2.GaussianBlur(rng.integers(0, 256, (160, 320), dtype=np.uint8), (5, 5), 1.5)

    def period(k: int, yaw_deg: float) -> None:
        t0 = clock.t
        clock.t += 0.04
        for j in range(8):  # 200 Hz IMU, hovering
            d.on_sample(ImuSample(t0 + 0.005 * (j + 1), np.zeros(3), np.array([0.0, 0.0, -GRAVITY_M_S2])))
        d.on_sample(
            SimpleNamespace(t_s=clock.t, q_body_to_ned=euler_to_quat(0.0, 0.0, math.radians(yaw_deg)))
        )
        for camera in (0, 1):  # the texture slides under the cameras
            d.on_frame(Frame(camera, clock.t - 0.01, np.ascontiguousarray(texture[20:140, k : k + 160]), k))
        adapter.heartbeat_s = clock.t
        d.start_pipeline_when_healthy()
        d.pipeline_step()

    for k in range(30):
        period(k, 0.0)
    fresh(d, clock, yaw_deg=30.0)  # the pilot turned; the GCS engages
    assert engage(d, EngageRequest("test", True))
    assert d.pipeline is not None and math.degrees(d.pipeline.config.yaw_rad) == pytest.approx(30.0)
    for k in range(30, 60):
        period(k, 30.0)
    d.recorder.close()
    builds = [r.value for r in read_log(log) if isinstance(r.value, CoreBuildRecord)]
    assert [(b.reason, b.keep_estimator) for b in builds] == [
        (CoreBuildReason.START, False),
        (CoreBuildReason.ENGAGE, True),
    ]
    assert builds[0].yaw_rad == 0.0 and math.degrees(builds[1].yaw_rad) == pytest.approx(30.0)
    summary: ReplaySummary = replay(log)
    # the 60 periods' steps and the rebuilt core's own, at once at engagement
    assert summary.complete and summary.identical and summary.steps == 61, summary.format()
    assert summary.setpoints_compared > 0 and summary.apertures[0].compared > 0, summary.format()
    stiffer = replay(log, settings=["law.k_p=45"])  # the setting reaches both cores, flows as recorded
    assert stiffer.setpoints_identical == 0 and stiffer.setpoints_compared == summary.setpoints_compared
    assert stiffer.apertures[0].max_diff_1_s == 0.0, stiffer.format()
