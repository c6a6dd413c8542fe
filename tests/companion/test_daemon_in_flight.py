"""The daemon started in the air: the autopilot's velocity and landed state reach the core's start,
the start is logged, and replay starts its core the same way (bit-identical outputs)."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import yaml
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.geometry import GRAVITY_M_S2, euler_to_quat
from companion.measurements import Frame, ImuSample
from companion.record import CoreBuildRecord, Recorder, read_log
from companion.replay import replay
from tests.companion.test_daemon_guard import config, daemon, fresh


def local_position_ned(vx: float, vy: float, vz: float) -> mav2.MAVLink_message:
    return mav2.MAVLink_local_position_ned_message(1000, 0.0, 0.0, -1.5, vx, vy, vz)


def global_position_int(vx_cm_s: int, vy_cm_s: int, vz_cm_s: int) -> mav2.MAVLink_message:
    return mav2.MAVLink_global_position_int_message(1000, 0, 0, 0, 1500, vx_cm_s, vy_cm_s, vz_cm_s, 0)


def extended_sys_state(landed: int) -> mav2.MAVLink_message:
    return mav2.MAVLink_extended_sys_state_message(0, landed)


@pytest.mark.parametrize(
    ("messages", "v"),
    [
        ([local_position_ned(0.44, -0.02, 0.01)], (0.44, -0.02, 0.01)),
        ([global_position_int(44, -2, 1)], (0.44, -0.02, 0.01)),
        (
            [extended_sys_state(mav2.MAV_LANDED_STATE_IN_AIR), local_position_ned(0.44, 0.0, 0.0)],
            (0.44, 0.0, 0.0),
        ),
    ],
)
def test_that_the_core_started_in_the_air_starts_from_the_autopilots_velocity(
    messages: list[mav2.MAVLink_message], v: tuple[float, float, float]
) -> None:
    d, clock, _, _ = daemon(config(engage={"rest_s": 2.0}))
    d.pipeline_factory = None  # the real core
    for m in messages:
        d.on_message(m)
    fresh(d, clock, yaw_deg=20.0)
    d.start_pipeline_when_healthy()
    assert d.pipeline is not None and d.pipeline.in_flight is not None
    np.testing.assert_allclose(d.pipeline.in_flight.v_ned_m_s, v)
    np.testing.assert_allclose(
        d.pipeline.in_flight.q_body_to_ned, euler_to_quat(0.0, 0.0, math.radians(20.0))
    )
    assert not d.supervisor.at_rest(clock.t)  # moving: no rest


def test_that_said_landed_the_core_starts_on_the_ground_and_rests() -> None:
    d, clock, _, _ = daemon(config(engage={"rest_s": 2.0}))
    d.pipeline_factory = None
    d.on_message(extended_sys_state(mav2.MAV_LANDED_STATE_ON_GROUND))
    d.on_message(local_position_ned(0.0, 0.0, 0.0))
    fresh(d, clock)
    d.start_pipeline_when_healthy()
    assert d.pipeline is not None and d.pipeline.in_flight is None and d.supervisor.at_rest(clock.t + 1.9)


def test_that_an_in_flight_start_is_logged_and_replays_bit_identical(tmp_path: Path) -> None:
    cfg = config(engage={"trigger": "command"})
    d, clock, _, _ = daemon(cfg)
    d.pipeline_factory = None
    log = tmp_path / "in-flight.mcap"
    d.recorder = Recorder(log)
    d.recorder.write_config(yaml.safe_dump(cfg.model_dump(mode="json")), d.t_ns())
    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.integers(0, 256, (160, 320), dtype=np.uint8), (5, 5), 1.5)
    d.on_message(local_position_ned(0.3, 0.0, 0.0))
    for k in range(25):
        t0 = clock.t
        clock.t += 0.04
        for j in range(8):
            d.on_sample(ImuSample(t0 + 0.005 * (j + 1), np.zeros(3), np.array([-0.12, 0.0, -GRAVITY_M_S2])))
        d.on_sample(SimpleNamespace(t_s=clock.t, q_body_to_ned=euler_to_quat(0.0, -0.012, 0.0)))
        for camera in (0, 1):
            d.on_frame(Frame(camera, clock.t - 0.01, np.ascontiguousarray(texture[20:140, k : k + 160]), k))
        d.on_message(local_position_ned(0.3, 0.0, 0.0))
        d.start_pipeline_when_healthy()
        d.pipeline_step()
    d.recorder.close()
    (build,) = [r.value for r in read_log(log) if isinstance(r.value, CoreBuildRecord)]
    assert build.in_flight is not None and build.in_flight.v_ned_m_s == (0.3, 0.0, 0.0)
    summary = replay(log)
    assert summary.complete and summary.identical and summary.steps == 25, summary.format()
