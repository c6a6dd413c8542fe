"""Physics of the SITL vehicle: hover, free fall, drag, rigid-body rotation, motors, truth export."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from companion.errors import ConfigError
from companion.geometry import GRAVITY_M_S2, euler_to_quat, quat_to_rotation, rotation_to_euler
from sitl.interfaces import TruthState
from sitl.scenario import Scenario, companion_config, scenario_from_dict, vehicle_params
from sitl.vehicle import DEFAULT_DT_S, Vehicle, VehicleParams, VehicleState, preset_params
from sitl.vehicle_presets import VehiclePreset

G = GRAVITY_M_S2


def _steps(seconds: float, dt_s: float = DEFAULT_DT_S) -> int:
    return round(seconds / dt_s)


def test_that_hover_thrust_holds_altitude() -> None:
    params = VehicleParams()
    v = Vehicle(params, VehicleState.hovering(params, (0.0, 0.0, -10.0)))
    for _ in range(_steps(10.0)):
        v.step(params.weight_n, (0.0, 0.0, 0.0))
    # thrust = weight exactly: only rounding can make it move; the brief asks < 1 cm/s
    assert abs(v.vd) < 1e-6
    assert abs(v.pd + 10.0) < 1e-5


def test_that_free_fall_without_drag_is_exactly_g() -> None:
    params = VehicleParams(rotor_drag_1_s=0.0, vertical_drag_1_s=0.0)
    v = Vehicle(params, VehicleState(p_ned_m=(0.0, 0.0, -100.0)))
    t = 2.0
    for _ in range(_steps(t)):
        v.step(0.0, (0.0, 0.0, 0.0))
    # constant acceleration is integrated exactly (p += v dt + a dt²/2)
    assert v.vd == pytest.approx(G * t, rel=1e-9)
    assert v.pd == pytest.approx(-100.0 + 0.5 * G * t * t, rel=1e-9)
    np.testing.assert_allclose(v.specific_force_frd_m_s2(), (0.0, 0.0, 0.0), atol=1e-12)


def test_that_free_fall_with_vertical_damping_follows_the_exponential() -> None:
    params = VehicleParams()
    k = params.vertical_drag_1_s
    v = Vehicle(params, VehicleState())
    t = 3.0
    for _ in range(_steps(t)):
        v.step(0.0, (0.0, 0.0, 0.0))
    expected = G / k * (1.0 - math.exp(-k * t))
    # explicit drag at dt = 2.5 ms: relative error ~ k·dt/2 = 5e-4
    assert v.vd == pytest.approx(expected, rel=1e-3)
    # the accelerometer reads only the drag: −k·v along body z
    assert v.specific_force_frd_m_s2()[2] == pytest.approx(-k * v.vd, rel=1e-9)


@pytest.mark.parametrize("wind_ned_m_s", [(0.0, 0.0, 0.0), (3.0, -2.0, 0.0)])
def test_that_a_constant_tilt_at_constant_altitude_reaches_the_drag_terminal_velocity(
    wind_ned_m_s: tuple[float, float, float],
) -> None:
    params = VehicleParams()
    pitch = math.radians(-10.0)  # nose down: accelerates north
    q = euler_to_quat(0.0, pitch, 0.0)
    v = Vehicle(params, VehicleState(q_body_to_ned=tuple(q), thrust_n=params.weight_n / math.cos(pitch)))
    for _ in range(_steps(25.0)):
        v.step(params.weight_n / math.cos(pitch), (0.0, 0.0, 0.0), wind_ned_m_s)
    air_n = v.vn - wind_ned_m_s[0]
    # measured in ArduCopter SITL: 4.45 m/s (k = g·tan10°/v = 0.39 1/s)
    assert air_n == pytest.approx(4.45, rel=0.2)
    # and the linear law itself: g·tanθ / k, up to the k/kz mixing of a tilted rotor (< 0.5 %)
    assert air_n == pytest.approx(G * math.tan(-pitch) / params.rotor_drag_1_s, rel=0.01)
    assert v.ve == pytest.approx(wind_ned_m_s[1], abs=1e-3)


def test_that_torque_free_rotation_conserves_angular_momentum_and_energy() -> None:
    params = VehicleParams(inertia_kg_m2=(0.023, 0.03, 0.046), rotor_drag_1_s=0.0, vertical_drag_1_s=0.0)
    v = Vehicle(params, VehicleState(omega_frd_rad_s=(1.0, 2.0, 0.5)))
    J = np.diag(params.inertia_kg_m2)

    def momentum_and_energy() -> tuple[np.ndarray, float]:
        w = np.array([v.wx, v.wy, v.wz])
        R = quat_to_rotation([v.qw, v.qx, v.qy, v.qz])
        return R @ J @ w, 0.5 * float(w @ J @ w)

    L0, E0 = momentum_and_energy()
    for _ in range(_steps(10.0)):
        v.step(0.0, (0.0, 0.0, 0.0))
    L1, E1 = momentum_and_energy()
    # second-order (midpoint) Euler equations + exact exponential: ~1e-6 drift over 10 s
    assert np.linalg.norm(L1 - L0) / np.linalg.norm(L0) < 1e-5
    assert abs(E1 - E0) / E0 < 1e-5
    assert math.sqrt(v.qw**2 + v.qx**2 + v.qy**2 + v.qz**2) == pytest.approx(1.0, abs=1e-12)


def test_that_a_constant_yaw_rate_integrates_exactly() -> None:
    params = VehicleParams()
    v = Vehicle(params, VehicleState(omega_frd_rad_s=(0.0, 0.0, 0.7)))
    for _ in range(_steps(2.0)):
        v.step(0.0, (0.0, 0.0, 0.0))
    _, _, yaw = rotation_to_euler(quat_to_rotation([v.qw, v.qx, v.qy, v.qz]))
    assert yaw == pytest.approx(1.4, abs=1e-9)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_that_torque_gives_the_angular_acceleration_of_the_inertia(axis: int) -> None:
    params = VehicleParams(motor_delay_s=0.0, motor_time_constant_s=0.0)
    v = Vehicle(params, VehicleState.hovering(params))
    torque = [0.0, 0.0, 0.0]
    torque[axis] = 0.1
    for _ in range(_steps(0.1)):
        v.step(params.weight_n, (torque[0], torque[1], torque[2]))
    expected = np.zeros(3)
    expected[axis] = 0.1 / params.inertia_kg_m2[axis] * 0.1
    # about one principal axis there is no gyroscopic coupling: ω = τ/J·t exactly
    np.testing.assert_allclose([v.wx, v.wy, v.wz], expected, rtol=1e-12, atol=1e-15)


def test_that_the_motors_follow_after_the_delay_with_the_time_constant() -> None:
    params = VehicleParams()  # delay 5 ms (2 steps), τ = 5 ms
    v = Vehicle(params, VehicleState())
    thrust = []
    for _ in range(8):
        v.step(10.0, (0.0, 0.0, 0.0))
        thrust.append(v.thrust_n)
    n_delay = round(params.motor_delay_s / DEFAULT_DT_S)
    assert thrust[:n_delay] == [0.0] * n_delay
    for k in range(n_delay, 8):
        elapsed = (k + 1 - n_delay) * DEFAULT_DT_S
        assert thrust[k] == pytest.approx(
            10.0 * (1.0 - math.exp(-elapsed / params.motor_time_constant_s)), rel=1e-12
        )


def test_that_thrust_and_torque_saturate_at_the_motor_limits() -> None:
    params = VehicleParams(motor_delay_s=0.0, motor_time_constant_s=0.0)
    v = Vehicle(params, VehicleState())
    v.step(1e6, (1e6, -1e6, 1e6))
    assert v.thrust_n == params.max_thrust_n
    assert (v.tx, v.ty, v.tz) == (
        params.max_torque_frd_nm[0],
        -params.max_torque_frd_nm[1],
        params.max_torque_frd_nm[2],
    )
    v.step(-5.0, (0.0, 0.0, 0.0))
    assert v.thrust_n == 0.0


def test_that_truth_exports_the_state_and_the_accelerometer_reading() -> None:
    params = VehicleParams()
    q = euler_to_quat(math.radians(20.0), 0.0, math.radians(30.0))
    state = VehicleState(
        t_s=1.5,
        p_ned_m=(1.0, 2.0, -3.0),
        v_ned_m_s=(0.0, 0.0, 0.0),
        q_body_to_ned=tuple(q),
        omega_frd_rad_s=(0.1, 0.2, 0.3),
        thrust_n=params.weight_n,
    )
    v = Vehicle(params, state)
    truth = v.truth()
    assert isinstance(truth, TruthState)
    assert truth.t_s == 1.5
    np.testing.assert_allclose(truth.p_ned_m, (1.0, 2.0, -3.0))
    np.testing.assert_allclose(truth.q_body_to_ned, q, atol=1e-12)
    np.testing.assert_allclose(truth.omega_frd_rad_s, (0.1, 0.2, 0.3))
    # at rest the accelerometer reads thrust / m along body −z only (no drag without airspeed)
    np.testing.assert_allclose(truth.specific_force_frd_m_s2, (0.0, 0.0, -G), atol=1e-12)
    snapshot = v.state()
    assert dataclasses.replace(snapshot, q_body_to_ned=state.q_body_to_ned) == state
    np.testing.assert_allclose(snapshot.q_body_to_ned, q, atol=1e-15)


def test_that_the_accelerometer_sees_the_air_relative_rotor_drag() -> None:
    params = VehicleParams()
    v = Vehicle(params, VehicleState(v_ned_m_s=(2.0, 0.0, 0.0), thrust_n=params.weight_n))
    v.step(params.weight_n, (0.0, 0.0, 0.0), (5.0, 0.0, 0.0))
    f = v.specific_force_frd_m_s2()
    air_n = v.vn - 5.0
    assert f[0] == pytest.approx(-params.rotor_drag_1_s * air_n, rel=1e-12)
    assert f[0] > 0.0  # a tail wind pushes forward


def test_that_the_ground_stops_a_falling_vehicle_and_lets_it_take_off() -> None:
    params = VehicleParams()
    v = Vehicle(params, VehicleState(p_ned_m=(0.0, 0.0, -1.0)), ground_down_m=0.0)
    for _ in range(_steps(2.0)):
        v.step(0.0, (0.0, 0.0, 0.0))
    assert v.on_ground
    assert (v.pd, v.vd) == (0.0, 0.0)
    np.testing.assert_allclose(v.specific_force_frd_m_s2(), (0.0, 0.0, -G), atol=1e-12)
    for _ in range(_steps(1.0)):
        v.step(1.5 * params.weight_n, (0.0, 0.0, 0.0))
    assert not v.on_ground
    assert v.pd < -0.5


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"mass_kg": 0.0}, "mass_kg"),
        ({"inertia_kg_m2": (0.1, -1.0, 0.1)}, "inertia_kg_m2[1]"),
        ({"rotor_drag_1_s": float("nan")}, "rotor_drag_1_s"),
        ({"motor_delay_s": -0.001}, "motor_delay_s"),
        ({"rotor_drag_quadratic_1_m": -0.1}, "rotor_drag_quadratic_1_m"),
        ({"vertical_drag_quadratic_1_m": float("inf")}, "vertical_drag_quadratic_1_m"),
    ],
)
def test_that_bad_params_name_the_field(change: dict[str, object], field: str) -> None:
    with pytest.raises(ConfigError) as err:
        VehicleParams(**change)  # type: ignore[arg-type]
    assert err.value.field == field


@pytest.mark.parametrize("dt_s", [0.0, 1.0 / 200.0, float("inf")])
def test_that_the_step_must_be_at_least_250_hz(dt_s: float) -> None:
    with pytest.raises(ConfigError, match="dt_s"):
        Vehicle(VehicleParams(), dt_s=dt_s)


def test_that_the_state_is_read_only_and_truth_is_a_copy() -> None:
    params = VehicleParams()
    v = Vehicle(params, VehicleState.hovering(params, (1.0, 2.0, -3.0)))
    with pytest.raises(AttributeError):
        v.pd = 0.0  # type: ignore[misc]
    truth = v.truth()
    truth.p_ned_m[:] = 0.0
    truth.q_body_to_ned[:] = 0.0
    assert (v.pn, v.pe, v.pd, v.qw) == (1.0, 2.0, -3.0, 1.0)


SHIPPED = Path(__file__).resolve().parents[2] / "configs" / "scenarios" / "exp-flat-floor.yaml"


def _scenario(vehicle: dict[str, object]) -> Scenario:
    """The shipped flat-floor flight with another ``vehicle`` section."""
    d = yaml.safe_load(SHIPPED.read_text())
    return scenario_from_dict(d | {"vehicle": vehicle}, "test")


def test_that_a_scenario_names_the_arducopter_preset_and_overrides_its_fields() -> None:
    default = vehicle_params(_scenario({}))
    assert default == VehicleParams()  # the paper's flights keep their linear drag
    assert default.rotor_drag_quadratic_1_m == 0.0 and default.rotor_drag_1_s == 0.39
    plus = vehicle_params(_scenario({"preset": "arducopter-sitl-plus"}))
    assert plus == preset_params(VehiclePreset.ARDUCOPTER_SITL_PLUS)
    assert plus.rotor_drag_quadratic_1_m > 0.0
    heavier = vehicle_params(_scenario({"preset": "arducopter-sitl-plus", "mass_kg": 3.5}))
    assert heavier == dataclasses.replace(plus, mass_kg=3.5)
    with pytest.raises(ConfigError) as err:
        _scenario({"preset": "iris"})
    assert "vehicle.preset" in str(err.value)


def test_that_the_companion_is_not_told_the_presets_drag() -> None:
    # belief is not truth: the estimator keeps its configured drag, so a preset is a mismatch to fly
    scenario = _scenario({"preset": "arducopter-sitl-plus"})
    told = companion_config(scenario)
    assert told.vehicle.rotor_drag_1_s == companion_config(_scenario({})).vehicle.rotor_drag_1_s
    assert told.vehicle.rotor_drag_1_s != vehicle_params(scenario).rotor_drag_1_s
