"""The daemon's guard: each reaction is triggered and does what the config says.

The guard is driven directly with an injected clock; the end-to-end flights are in
``test_daemon_e2e.py``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from companion.config import GuardReaction, load_config
from companion.control.setpoint import thrust_vector_to_setpoint
from companion.daemon import Daemon
from companion.geometry import E3, GRAVITY_M_S2, quat_to_rotation
from companion.measurements import ImuSample

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "sitl-ardupilot.yaml"


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def daemon(**guard: object) -> tuple[Daemon, Clock]:
    cfg = load_config(CONFIG)
    if guard:
        cfg = cfg.model_copy(update={"guard": cfg.guard.model_copy(update=guard)})
    clock = Clock()
    d = Daemon(cfg, "", clock=clock)
    d.thrust_model = cfg.thrust_model(autopilot_tilt_compensation=True)
    d.hold = thrust_vector_to_setpoint(d.thrust_model.mass_kg * GRAVITY_M_S2 * E3, 0.0, d.thrust_model)
    return d, clock


def flying(d: Daemon, clock: Clock) -> None:
    """Fresh IMU and camera, and a fresh setpoint from the core (tilted, so it differs from the hold)."""
    d.on_sample(ImuSample(clock.t, np.zeros(3), np.array([0.0, 0.0, -GRAVITY_M_S2])))
    d.state.last_frame_s = clock.t
    assert d.thrust_model is not None
    d.state.setpoint = thrust_vector_to_setpoint([5.0, 0.0, 29.0], 0.0, d.thrust_model)
    d.state.setpoint_t_s = clock.t
    d.state.pseudo_distance_m = 1.5


def tilt_deg(sp: object) -> float:
    R = quat_to_rotation(sp.q_body_to_ned)  # type: ignore[attr-defined]
    return math.degrees(math.acos(R[2, 2]))


def test_that_fresh_inputs_fly_the_cores_setpoint() -> None:
    d, clock = daemon()
    flying(d, clock)
    assert d.choose_setpoint() is d.state.setpoint and d.state.guard_since_s is None


def test_that_a_stale_imu_holds_level_and_is_an_event() -> None:
    d, clock = daemon(stale_input=GuardReaction.HOLD)
    flying(d, clock)
    clock.t += 0.2  # IMU older than guard.stale_imu_s = 0.1 s
    d.state.last_frame_s = clock.t
    sp = d.choose_setpoint()
    assert sp is d.hold and tilt_deg(sp) < 1e-6
    assert d.state.guard_since_s == clock.t and "IMU stale" in d.state.guard_reason


def test_that_a_stale_camera_never_sends_the_old_setpoint() -> None:
    d, clock = daemon()
    flying(d, clock)
    clock.t += 0.5  # camera and setpoint older than guard.stale_camera_s = 0.3 s
    d.on_sample(ImuSample(clock.t, np.zeros(3), np.array([0.0, 0.0, -GRAVITY_M_S2])))
    assert d.choose_setpoint() is not d.state.setpoint
    assert "camera stale" in d.state.guard_reason


def test_that_no_flow_holds_as_configured() -> None:
    d, clock = daemon(no_flow=GuardReaction.HOLD)
    flying(d, clock)
    d.state.setpoint_t_s = clock.t - 1.0  # the core has had no setpoint for a second
    assert d.choose_setpoint() is d.hold
    assert "no fresh setpoint" in d.state.guard_reason


def test_that_a_low_estimated_clearance_climbs() -> None:
    d, clock = daemon(low_clearance=GuardReaction.CLIMB, min_clearance_m=0.3, climb_rate_m_s=0.5)
    flying(d, clock)
    d.state.pseudo_distance_m = 0.2
    sp = d.choose_setpoint()
    assert d.thrust_model is not None and d.hold is not None
    assert sp.thrust_norm > d.hold.thrust_norm and tilt_deg(sp) < 1e-6  # level, more thrust: climbing
    assert "below the floor" in d.state.guard_reason


def test_that_the_guard_clears_when_inputs_return() -> None:
    d, clock = daemon()
    flying(d, clock)
    clock.t += 0.2
    d.choose_setpoint()
    flying(d, clock)
    assert d.choose_setpoint() is d.state.setpoint and d.state.guard_since_s is None


@pytest.mark.parametrize("reaction", [GuardReaction.HOLD, GuardReaction.CLIMB])
def test_that_every_reaction_sends_a_safe_level_setpoint(reaction: GuardReaction) -> None:
    d, clock = daemon(stale_input=reaction)
    flying(d, clock)
    clock.t += 1.0
    sp = d.choose_setpoint()
    assert tilt_deg(sp) < 1e-6 and 0.0 < sp.thrust_norm < 1.0
