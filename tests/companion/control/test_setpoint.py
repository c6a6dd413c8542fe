"""Thrust vector → attitude + normalized thrust: round trip, limits, vertical priority."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.control.setpoint import (
    ThrustCurve,
    ThrustModel,
    setpoint_to_thrust_vector,
    thrust_vector_to_setpoint,
)
from companion.geometry import GRAVITY_M_S2, quat_to_rotation, rotation_to_euler

MODELS = [
    ThrustModel(mass_kg=1.5, hover_throttle=0.365),
    ThrustModel(mass_kg=1.5, hover_throttle=0.5, curve=ThrustCurve.QUADRATIC),
    ThrustModel(mass_kg=0.85, hover_throttle=0.39, autopilot_tilt_compensation=True),
]


def test_that_hover_is_level_at_the_hover_throttle() -> None:
    for model in MODELS:
        sp = thrust_vector_to_setpoint([0.0, 0.0, model.mass_kg * GRAVITY_M_S2], 0.3, model)
        roll, pitch, yaw = rotation_to_euler(quat_to_rotation(sp.q_body_to_ned))
        assert abs(roll) < 1e-12 and abs(pitch) < 1e-12 and yaw == pytest.approx(0.3)
        assert sp.thrust_norm == pytest.approx(model.hover_throttle)
        assert not sp.saturated


@settings(max_examples=200, deadline=None)
@given(
    model_index=st.integers(0, len(MODELS) - 1),
    tilt=st.floats(0.0, math.radians(34.0)),
    azimuth=st.floats(-math.pi, math.pi),
    thrust_ratio=st.floats(0.5, 1.6),
    yaw=st.floats(-math.pi, math.pi),
)
def test_that_setpoints_round_trip_within_limits(
    model_index: int, tilt: float, azimuth: float, thrust_ratio: float, yaw: float
) -> None:
    model = MODELS[model_index]
    T = thrust_ratio * model.mass_kg * GRAVITY_M_S2
    u = T * np.array([math.sin(tilt) * math.cos(azimuth), math.sin(tilt) * math.sin(azimuth), math.cos(tilt)])
    sp = thrust_vector_to_setpoint(u, yaw, model)
    assert not sp.saturated
    np.testing.assert_allclose(setpoint_to_thrust_vector(sp, model), u, rtol=1e-9, atol=1e-9)
    # the heading is the commanded yaw: the body y axis is orthogonal to the yaw direction
    R = quat_to_rotation(sp.q_body_to_ned)
    assert abs(R[:, 1] @ np.array([math.cos(yaw), math.sin(yaw), 0.0])) < 1e-9
    assert R[:, 0] @ np.array([math.cos(yaw), math.sin(yaw), 0.0]) > 0.0


def test_that_a_tilt_beyond_the_limit_keeps_the_vertical_part() -> None:
    model = MODELS[0]
    w = model.mass_kg * GRAVITY_M_S2
    sp = thrust_vector_to_setpoint([2.0 * w, 0.0, w], 0.0, model)
    u = setpoint_to_thrust_vector(sp, model)
    assert sp.tilt_limited
    assert u[2] == pytest.approx(w)  # altitude first
    assert math.atan2(math.hypot(u[0], u[1]), u[2]) == pytest.approx(model.tilt_max_rad)
    assert u[0] > 0.0 and abs(u[1]) < 1e-12  # the direction of the horizontal demand is kept


def test_that_thrust_beyond_the_maximum_saturates_vertical_first() -> None:
    model = MODELS[0]
    t_max = model.thrust_n(model.throttle_max)
    sp = thrust_vector_to_setpoint([0.3 * t_max, 0.0, 1.5 * t_max], 0.0, model)
    u = setpoint_to_thrust_vector(sp, model)
    assert sp.thrust_limited
    assert np.linalg.norm(u) == pytest.approx(t_max)
    assert u[2] == pytest.approx(t_max) and abs(u[0]) < 1e-6
    assert sp.thrust_norm == pytest.approx(model.throttle_max)


def test_that_a_demand_to_pull_down_gives_minimum_vertical_thrust() -> None:
    model = MODELS[0]
    sp = thrust_vector_to_setpoint([1.0, 0.0, -5.0], 0.0, model)
    u = setpoint_to_thrust_vector(sp, model)
    assert sp.thrust_limited
    assert u[2] == pytest.approx(model.thrust_n(model.throttle_min))  # still thrusting up, never inverted
    assert u[0] == pytest.approx(1.0)  # the small horizontal demand fits the tilt limit and is kept
    level = thrust_vector_to_setpoint([0.0, 0.0, -5.0], 0.0, model)
    assert level.thrust_norm == pytest.approx(model.throttle_min)


def test_that_angle_boost_is_not_applied_twice() -> None:
    """ArduPilot divides by cos(tilt) itself: a 20° tilt at hover vertical thrust sends hover throttle."""
    model = MODELS[2]
    w = model.mass_kg * GRAVITY_M_S2
    sp = thrust_vector_to_setpoint([w * math.tan(math.radians(20.0)), 0.0, w], 0.0, model)
    assert sp.thrust_norm == pytest.approx(model.hover_throttle)


def test_that_a_non_finite_demand_is_refused() -> None:
    with pytest.raises(ValueError, match="not finite"):
        thrust_vector_to_setpoint([np.nan, 0.0, 10.0], 0.0, MODELS[0])


def test_that_an_impossible_thrust_model_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="hover throttle"):
        ThrustModel(mass_kg=1.0, hover_throttle=1.2)
