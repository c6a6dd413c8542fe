"""The emulated inner loop against the figures measured on real ArduCopter SITL (issue 3).

Step figures are read off the simulated response as the real measurement read them: the demand
goes out at ``t0``; *first visible change* is when the angle has moved by 0.05° (our reading of
"visible" in an ATTITUDE stream above SITL's sensor noise — the real threshold was not recorded);
*rise* is 10 → 90 % of the step, *overshoot* the peak beyond the final value, *settling* the last
time the response is outside ±2 % of the step, all from ``t0``. Crossing times are interpolated
linearly between 400 Hz samples. Each figure must be within 20 % of the measured one.
The last tests check that ``FlightController.advance`` (many steps in one compiled call, as the
lockstep runner flies) is the same plant, bit for bit, as stepping it one step at a time.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml

from companion.errors import ConfigError
from companion.geometry import GRAVITY_M_S2, euler_to_quat
from sitl.ardupilot import ArduPilotCopter, CopterMode, HoverDrift
from sitl.flight_controller import (
    FlightController,
    FlightControllerParams,
    ThrustCurve,
)
from sitl.interfaces import ControlDemand, DemandKind
from sitl.lockstep import fly
from sitl.scenario import scenario_from_dict
from sitl.vehicle import Vehicle, VehicleParams, VehicleState, preset_params
from sitl.vehicle_presets import VehiclePreset
from sitl.wind import Wind, WindParams
from tests import arducopter_sitl

G = GRAVITY_M_S2
VISIBLE_RAD = math.radians(0.05)
AP_TRUE_HOVER = 0.365


def _euler(v: Vehicle) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of the vehicle's attitude."""
    qw, qx, qy, qz = v.qw, v.qx, v.qy, v.qz
    roll = math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (qw * qy - qz * qx))))
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return roll, pitch, yaw


@dataclass
class Flight:
    """The result of ``_fly``: samples of ``record`` after each step, and the final objects."""

    t_s: list[float]
    values: list[float]
    vehicle: Vehicle
    fc: FlightController


def _fly(
    params: FlightControllerParams,
    demands: Sequence[tuple[float, ControlDemand]],
    duration_s: float,
    record: Callable[[Vehicle, FlightController], float] = lambda v, fc: 0.0,
    vehicle_params: VehicleParams | None = None,
    state: VehicleState | None = None,
    ground_down_m: float | None = None,
    wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0),
    seed: int = 0,
    start_throttle: float | None = None,
) -> Flight:
    """Fly the demands (each sent at its time; one at t = 0 already in force) from a hover 50 m up."""
    vp = VehicleParams() if vehicle_params is None else vehicle_params
    v = Vehicle(
        vp,
        VehicleState.hovering(vp, (0.0, 0.0, -50.0)) if state is None else state,
        ground_down_m=ground_down_m,
    )
    fc = FlightController(params, vp, np.random.default_rng(seed))
    queue = sorted(demands, key=lambda d: d[0])
    i = 0
    if queue and queue[0][0] <= 0.0:
        fc.reset(queue[0][1], v, start_throttle)  # already flying it: the test starts in the air
        i = 1
    t_s: list[float] = []
    values: list[float] = []
    while v.t_s < duration_s - 1e-9:
        while i < len(queue) and queue[i][0] <= v.t_s + 1e-9:
            fc.command(queue[i][1], queue[i][0])
            i += 1
        thrust, torque = fc.step(v)
        v.step(thrust, torque, wind_ned_m_s)
        t_s.append(v.t_s)
        values.append(record(v, fc))
    return Flight(t_s, values, v, fc)


@dataclass(frozen=True)
class StepFigures:
    """The figures of one step response (times in s from the demand)."""

    first_change_s: float
    rise_s: float
    overshoot_pct: float
    settling_s: float


def _crossing(t: Sequence[float], y: Sequence[float], level: float, start: int) -> float:
    """The interpolated time at which ``y`` first reaches ``level`` from below, at or after ``start``."""
    for k in range(max(start, 1), len(t)):
        if y[k] >= level:
            return t[k - 1] + (level - y[k - 1]) / (y[k] - y[k - 1]) * (t[k] - t[k - 1])
    raise AssertionError(f"never reached {level}")


def _step_figures(t: Sequence[float], y: Sequence[float], t0: float, y0: float, y1: float) -> StepFigures:
    """Figures of the response ``y`` to a step from ``y0`` to ``y1`` demanded at ``t0``."""
    amp = y1 - y0
    n = [(yy - y0) / amp for yy in y]
    start = next(k for k, tt in enumerate(t) if tt >= t0)
    first = _crossing(t, n, VISIBLE_RAD / abs(amp), start) - t0
    rise = _crossing(t, n, 0.9, start) - _crossing(t, n, 0.1, start)
    peak = max(n[start:])
    last_out = max((t[k] for k in range(start, len(t)) if abs(n[k] - 1.0) > 0.02), default=t0)
    return StepFigures(first, rise, max(0.0, peak - 1.0) * 100.0, last_out - t0)


def _attitude_step(
    params: FlightControllerParams, axis: int, amount_rad: float, back: bool = False
) -> StepFigures:
    """Step roll (0), pitch (1) or yaw (2) in throttle mode at the true hover, as measured."""
    hover = params.thrust_curve.true_hover_throttle
    level = ControlDemand(DemandKind.ATTITUDE_THROTTLE, throttle=hover)
    angles = [0.0, 0.0, 0.0]
    angles[axis] = amount_rad
    tilted = ControlDemand(DemandKind.ATTITUDE_THROTTLE, q_body_to_ned=euler_to_quat(*angles), throttle=hover)
    t0 = 1.0
    demands = [(0.0, tilted), (t0, level)] if back else [(0.0, level), (t0, tilted)]
    flight = _fly(params, demands, t0 + 3.5, record=lambda v, fc: _euler(v)[axis])
    y0, y1 = (amount_rad, 0.0) if back else (0.0, amount_rad)
    return _step_figures(flight.t_s, flight.values, t0, y0, y1)


def _ap_as_measured() -> FlightControllerParams:
    """The ArduPilot flavour as the step measurement ran it: GUID_OPTIONS = 8, ATC_ANGLE_BOOST = 0."""
    return dataclasses.replace(FlightControllerParams.ardupilot(), angle_boost=False)


def _within(value: float, low: float, high: float, tolerance: float = 0.2) -> bool:
    """``value`` inside [low, high] widened by ``tolerance`` (the measured range ± 20 %)."""
    return low * (1.0 - tolerance) <= value <= high * (1.0 + tolerance)


@pytest.mark.parametrize(("axis", "back"), [(0, False), (1, False), (0, True)])
def test_that_ardupilot_roll_and_pitch_steps_match_the_measured_sitl(axis: int, back: bool) -> None:
    fig = _attitude_step(_ap_as_measured(), axis, math.radians(10.0), back)
    print(f"ArduPilot {'roll' if axis == 0 else 'pitch'} 10° {'back' if back else 'step'}: {fig}")
    # measured: first change 21–26 ms, rise 0.30 s, overshoot < 1.1 %, 2 % settling 0.52 s
    assert _within(fig.first_change_s, 0.021, 0.026)
    assert _within(fig.rise_s, 0.30, 0.30)
    assert fig.overshoot_pct < 1.1 * 1.2
    assert _within(fig.settling_s, 0.52, 0.52)


def test_that_ardupilot_yaw_step_matches_the_measured_sitl() -> None:
    fig = _attitude_step(_ap_as_measured(), 2, math.radians(30.0))
    print(f"ArduPilot yaw 30° step: {fig}")
    # measured: first change 105–110 ms, rise 0.41 s, overshoot 12 %, 2 % settling 1.45 s
    assert _within(fig.first_change_s, 0.105, 0.110)
    assert _within(fig.rise_s, 0.41, 0.41)
    assert _within(fig.overshoot_pct, 12.0, 12.0)
    assert _within(fig.settling_s, 1.45, 1.45)


def test_that_px4_step_figures_are_documented() -> None:
    params = FlightControllerParams.px4()
    roll = _attitude_step(params, 0, math.radians(10.0))
    yaw = _attitude_step(params, 2, math.radians(30.0))
    print(f"PX4 roll 10° step: {roll}")
    print(f"PX4 yaw 30° step: {yaw}")
    # no input shaping and P = 6.5: faster than ArduPilot, yet well damped (the docstring's figures)
    assert roll.first_change_s < 0.021
    assert roll.rise_s < 0.30
    assert roll.overshoot_pct < 2.0
    assert roll.settling_s < 0.6
    assert yaw.overshoot_pct < 5.0
    assert yaw.settling_s < 1.2


def _throttle_step(
    params: FlightControllerParams, delta: float, seconds: float = 0.1
) -> tuple[list[float], list[float]]:
    """Vertical acceleration (up, from the accelerometer) after a throttle step at t = 0.5 s."""
    hover = params.thrust_curve.true_hover_throttle
    demands = [
        (0.0, ControlDemand(DemandKind.ATTITUDE_THROTTLE, throttle=hover)),
        (0.5, ControlDemand(DemandKind.ATTITUDE_THROTTLE, throttle=hover + delta)),
    ]
    flight = _fly(params, demands, 0.5 + seconds, record=lambda v, fc: -v.specific_force_frd_m_s2()[2] - G)
    return flight.t_s, flight.values


@pytest.mark.parametrize("delta", [0.05, -0.05])
def test_that_the_thrust_response_matches_the_measured_sitl(delta: float) -> None:
    t, a_up = _throttle_step(_ap_as_measured(), delta)
    t0 = 0.5
    start = next(k for k, tt in enumerate(t) if tt >= t0)
    settled = next(k for k, tt in enumerate(t) if tt >= t0 + 0.03)
    a0 = a_up[start - 1]
    n = [(a - a0) / (a_up[settled] - a0) for a in a_up]
    # fit a delay D and a first-order lag τ through the 10 % and 63.2 % crossings
    t10 = _crossing(t, n, 0.1, start)
    t63 = _crossing(t, n, 1.0 - math.exp(-1.0), start)
    tau = (t63 - t10) / math.log(0.9 / math.exp(-1.0))
    delay = t63 - tau - t0
    slope = (a_up[settled] - a0) / delta
    print(f"throttle step {delta:+}: delay {delay * 1e3:.2f} ms, τ {tau * 1e3:.2f} ms, {slope:.2f} m/s²/unit")
    # measured: follows after 7–10 ms with τ ≈ 5 ms; a_up ≈ 26.5 m/s² per unit throttle
    assert _within(delay, 0.007, 0.010)
    assert _within(tau, 0.005, 0.005)
    assert _within(slope, 26.5, 26.5)
    # and our own curve: the slope at 30 ms is the curve's secant less ~1 % of drag
    curve = _ap_as_measured().thrust_curve
    secant = (curve.fraction(AP_TRUE_HOVER + delta) - curve.fraction(AP_TRUE_HOVER)) / delta
    assert slope == pytest.approx(G * secant / curve.fraction(AP_TRUE_HOVER), rel=0.02)


def test_that_the_vertical_damping_matches_the_measured_sitl() -> None:
    params = _ap_as_measured()
    delta = 0.02
    demands = [(0.0, ControlDemand(DemandKind.ATTITUDE_THROTTLE, throttle=AP_TRUE_HOVER + delta))]
    flight = _fly(params, demands, 25.0, record=lambda v, fc: -v.vd)
    curve = params.thrust_curve
    a_step = G * (curve.fraction(AP_TRUE_HOVER + delta) / curve.fraction(AP_TRUE_HOVER) - 1.0)
    # terminal climb rate a/k after 25 s = 9 time constants
    damping = a_step / flight.values[-1]
    print(f"vertical damping {damping:.3f} 1/s")
    assert _within(damping, 0.36, 0.36)
    assert damping == pytest.approx(VehicleParams().vertical_drag_1_s, rel=1e-3)


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_that_the_true_hover_throttle_holds_altitude(flavour: str) -> None:
    params = getattr(FlightControllerParams, flavour)()
    hover = params.thrust_curve.true_hover_throttle
    demands = [(0.0, ControlDemand(DemandKind.ATTITUDE_THROTTLE, throttle=hover))]
    flight = _fly(params, demands, 10.0, record=lambda v, fc: -v.vd)
    assert max(abs(x) for x in flight.values) < 0.01
    assert abs(flight.vehicle.pd + 50.0) < 0.01


def test_that_a_companion_sending_the_believed_hover_throttle_climbs() -> None:
    params = FlightControllerParams.ardupilot()  # MOT_THST_HOVER 0.39, true hover 0.365
    demands = [(0.0, ControlDemand(DemandKind.ATTITUDE_THROTTLE, throttle=params.believed_hover_throttle))]
    flight = _fly(params, demands, 0.5, record=lambda v, fc: -v.specific_force_frd_m_s2()[2] - G)
    curve = params.thrust_curve
    expected = G * (curve.fraction(0.39) / curve.fraction(0.365) - 1.0)
    assert expected == pytest.approx(0.025 * 26.5, rel=0.03)
    # 0.5 s in, the vertical damping takes k·v of it (v ≈ 0.3 m/s)
    climb = -flight.vehicle.vd
    assert climb > 0.25
    assert flight.values[-1] == pytest.approx(expected - VehicleParams().vertical_drag_1_s * climb, rel=1e-3)


def test_that_ardupilot_angle_boost_holds_altitude_at_a_tilt_and_px4_does_not() -> None:
    # isotropic drag, so that only the thrust tilt changes the vertical balance
    vp = VehicleParams(vertical_drag_1_s=0.39)
    tilt = euler_to_quat(math.radians(20.0), 0.0, 0.0)
    results = {}
    for name, params in (
        ("ardupilot", FlightControllerParams.ardupilot()),
        ("px4", FlightControllerParams.px4()),
    ):
        hover = params.thrust_curve.true_hover_throttle  # the level hover throttle
        demands = [(0.0, ControlDemand(DemandKind.ATTITUDE_THROTTLE, q_body_to_ned=tilt, throttle=hover))]
        flight = _fly(params, demands, 10.0, record=lambda v, fc: -v.vd, vehicle_params=vp)
        results[name] = (flight.values[-1], flight.vehicle.pd + 50.0)
    print(f"climb rate, altitude loss after 10 s at 20° with the level hover throttle: {results}")
    # ArduPilot divides the throttle by cos 20° once more: thrust·cos 20° ≈ weight (the curve's
    # expo leaves 0.1 % of weight: a terminal 0.025 m/s)
    assert abs(results["ardupilot"][0]) < 0.05
    assert abs(results["ardupilot"][1]) < 0.3
    # PX4 takes the thrust as given: a = −g(1 − cos 20°) → terminal −1.5 m/s
    px4_terminal = -G * (1.0 - math.cos(math.radians(20.0))) / 0.39
    assert results["px4"][0] == pytest.approx(px4_terminal, rel=0.05)


# ArduCopter's climb rates for SET_ATTITUDE_TARGET thrusts 0.5, 0.7, 0.9, 0.3, 0.1 (WPNAV_SPEED_UP/DN 2.5/1.5)
@pytest.mark.parametrize("rate", [0.0, 1.0, 2.0, -0.6, -1.2])
def test_that_the_climb_rate_mode_climbs_and_descends_as_arducopter(rate: float) -> None:
    params = FlightControllerParams.ardupilot()  # believes hover 0.39, the truth is 0.365
    demands = [(0.0, ControlDemand(DemandKind.ATTITUDE_CLIMB_RATE, climb_rate_m_s=rate))]
    flight = _fly(params, demands, 10.0, record=lambda v, fc: -v.vd)
    tail = flight.values[-round(4.0 * 400) :]
    climb = float(np.mean(tail))
    print(f"demanded {rate:+.2f} m/s, flew {climb:+.3f} m/s")
    # the velocity PI removes the wrong hover belief; noise 0.02 m/s averages away
    assert climb == pytest.approx(rate, abs=0.02 + 0.02 * abs(rate))


@pytest.mark.parametrize("start_throttle", [AP_TRUE_HOVER, 0.39])
def test_that_the_climb_rate_mode_at_half_thrust_holds_altitude(start_throttle: float) -> None:
    params = FlightControllerParams.ardupilot()
    demands = [(0.0, ControlDemand(DemandKind.ATTITUDE_CLIMB_RATE, climb_rate_m_s=0.0))]
    flight = _fly(params, demands, 12.0, record=lambda v, fc: -v.pd, start_throttle=start_throttle)
    h = flight.values
    # started at the believed 0.39 it rises a few cm until the integrator has learnt 0.365,
    # and the altitude loop brings it back
    assert max(h) - 50.0 < 0.1
    drift = (h[-1] - h[-round(10.0 * 400)]) / 10.0
    print(f"start at {start_throttle}: rose {max(h) - 50.0:.3f} m, then drifted {drift * 100:.2f} cm/s")
    assert abs(drift) < 0.01
    assert abs(h[-1] - 50.0) < 0.02


def test_that_holding_10_degrees_of_pitch_at_constant_altitude_reaches_4_45_m_s() -> None:
    params = FlightControllerParams.ardupilot()
    q = euler_to_quat(0.0, math.radians(-10.0), 0.0)
    demands = [(0.0, ControlDemand(DemandKind.ATTITUDE_CLIMB_RATE, q_body_to_ned=q, climb_rate_m_s=0.0))]
    flight = _fly(params, demands, 20.0, record=lambda v, fc: v.vn)
    speed = flight.values[-1]
    print(f"terminal speed at 10° pitch: {speed:.3f} m/s")
    assert speed == pytest.approx(4.45, rel=0.2)
    assert speed == pytest.approx(G * math.tan(math.radians(10.0)) / 0.39, rel=0.02)
    assert abs(flight.vehicle.pd + 50.0) < 0.3


def _terminal_speed(vp: VehicleParams, pitch_deg: float) -> float:
    """The forward speed after 40 s (≥ 9 time constants) at a pitch, altitude held by climb rate 0."""
    q = euler_to_quat(0.0, math.radians(-pitch_deg), 0.0)
    demands = [(0.0, ControlDemand(DemandKind.ATTITUDE_CLIMB_RATE, q_body_to_ned=q, climb_rate_m_s=0.0))]
    flight = _fly(FlightControllerParams.ardupilot(), demands, 40.0, vehicle_params=vp)
    return flight.vehicle.vn


@pytest.mark.parametrize("point", arducopter_sitl.DRAG, ids=lambda p: f"{p.speed_m_s}m_s")
def test_that_the_arducopter_preset_flies_the_measured_drag_at_each_speed(
    point: arducopter_sitl.DragPoint,
) -> None:
    vp = preset_params(VehiclePreset.ARDUCOPTER_SITL_PLUS)
    speed = _terminal_speed(vp, point.pitch_deg)
    drag = G * math.tan(math.radians(point.pitch_deg)) / speed
    print(f"pitch {point.pitch_deg}°: {speed:.3f} m/s (SITL {point.speed_m_s}), a/v {drag:.3f} 1/s")
    assert speed == pytest.approx(point.speed_m_s, rel=0.2)
    assert drag == pytest.approx(point.drag_1_s, rel=0.2)
    # the plant's drag law, read back: the steady state is where drag equals the thrust's tilt
    assert vp.rotor_drag_m_s2(speed * math.cos(math.radians(point.pitch_deg))) == pytest.approx(
        G * math.tan(math.radians(point.pitch_deg)), rel=0.02
    )


def test_that_the_paper_vehicle_drag_is_arducopters_only_at_4_5_m_s() -> None:
    # finding 5 of issue 19: linear 0.39 1/s is SITL's drag at 4.5 m/s, 60 % too much at 0.3 m/s
    fast, slow = arducopter_sitl.DRAG[2], arducopter_sitl.DRAG[0]
    vp = VehicleParams()
    assert _terminal_speed(vp, fast.pitch_deg) == pytest.approx(fast.speed_m_s, rel=0.2)
    slow_speed = _terminal_speed(vp, slow.pitch_deg)
    assert G * math.tan(math.radians(slow.pitch_deg)) / slow_speed > 1.5 * slow.drag_1_s


def test_that_quadratic_drag_is_odd_and_grows_with_the_square() -> None:
    vp = VehicleParams(rotor_drag_1_s=0.2, rotor_drag_quadratic_1_m=0.05)
    for u in (0.1, 1.0, 4.0):
        assert vp.rotor_drag_m_s2(-u) == -vp.rotor_drag_m_s2(u)
        assert vp.rotor_drag_m_s2(u) == pytest.approx(0.2 * u + 0.05 * u * u)
    # the accelerometer reads the same drag the body flies: level, 2 m/s north, no thrust
    v = Vehicle(vp, VehicleState(p_ned_m=(0.0, 0.0, -50.0), v_ned_m_s=(2.0, 0.0, 0.0)))
    assert v.specific_force_frd_m_s2()[0] == pytest.approx(-(0.2 * 2.0 + 0.05 * 4.0))
    v.step(0.0, (0.0, 0.0, 0.0))
    assert (v.vn - 2.0) / v.dt_s == pytest.approx(-(0.2 * 2.0 + 0.05 * 4.0), rel=1e-3)


def _alt_hold_drift(
    drift: HoverDrift, vp: VehicleParams, settle_s: float = 20.0, over_s: float = 30.0
) -> tuple[float, float]:
    """(horizontal, vertical) speed (m/s) of the position over ``over_s`` after ``settle_s`` of ALT_HOLD."""
    ap = ArduPilotCopter(boot_t_s=-10.0, mode=CopterMode.ALT_HOLD, armed=True, hover_drift=drift)
    v = Vehicle(vp, VehicleState.hovering(vp, (0.0, 0.0, -50.0)))
    fc = FlightController(FlightControllerParams.ardupilot(), vp, np.random.default_rng(0))
    ap.outgoing(0.0, v.truth())
    fc.reset(ap.demand(0.0), v)
    start = None
    while v.t_s < settle_s + over_s - 1e-9:
        if start is None and v.t_s >= settle_s - 1e-9:
            start = (v.pn, v.pe, v.pd, v.t_s)
        ap.outgoing(v.t_s, v.truth())
        fc.command(ap.demand(v.t_s), v.t_s)
        for _ in range(4):  # the emulator at 100 Hz, the plant at 400 Hz
            thrust, torque = fc.step(v)
            v.step(thrust, torque)
    assert start is not None
    dt = v.t_s - start[3]
    return math.hypot(v.pn - start[0], v.pe - start[1]) / dt, (start[2] - v.pd) / dt


@pytest.mark.parametrize("real", arducopter_sitl.ALT_HOLD, ids=lambda r: f"{r.tilt_deg}deg")
def test_that_alt_hold_drifts_as_arducopter_sitl_with_its_tilt_error(
    real: arducopter_sitl.HoverDrift,
) -> None:
    vp = preset_params(VehiclePreset.ARDUCOPTER_SITL_PLUS)
    horizontal, vertical = _alt_hold_drift(HoverDrift(tilt_deg=real.tilt_deg, seed=3), vp)
    print(f"ALT_HOLD drift {horizontal * 100:.2f} cm/s horizontal, {vertical * 100:.3f} cm/s vertical")
    assert horizontal == pytest.approx(real.horizontal_m_s, rel=0.2)
    # SITL's altitude holds (below its 1 cm resolution over 30 s); ours to what the climb-rate
    # loop's noise leaves over 30 s
    assert abs(vertical) < 0.005


def test_that_alt_hold_without_a_tilt_error_hovers_still() -> None:
    horizontal, vertical = _alt_hold_drift(HoverDrift(), VehicleParams(), settle_s=2.0, over_s=10.0)
    assert horizontal < 1e-6
    assert abs(vertical) < 0.005


def test_that_level_hold_levels_holds_the_heading_and_the_altitude() -> None:
    params = FlightControllerParams.ardupilot()
    tilted = euler_to_quat(math.radians(15.0), math.radians(-10.0), 0.0)
    hover = params.thrust_curve.true_hover_throttle
    demands = [
        (0.0, ControlDemand(DemandKind.ATTITUDE_THROTTLE, q_body_to_ned=tilted, throttle=hover + 0.05)),
        (2.0, ControlDemand(DemandKind.LEVEL_HOLD, yaw_rad=0.3)),
    ]
    flight = _fly(params, demands, 8.0, record=lambda v, fc: -v.vd)
    roll, pitch, yaw = _euler(flight.vehicle)
    assert abs(roll) < math.radians(0.2)
    assert abs(pitch) < math.radians(0.2)
    assert yaw == pytest.approx(0.3, abs=math.radians(0.5))
    assert abs(float(np.mean(flight.values[-400:]))) < 0.03


def test_that_land_descends_touches_down_and_disarms() -> None:
    params = FlightControllerParams.ardupilot()
    vp = VehicleParams()
    state = VehicleState.hovering(vp, (0.0, 0.0, -5.0))
    demands = [(0.0, ControlDemand(DemandKind.LAND, climb_rate_m_s=-0.5))]
    flight = _fly(params, demands, 14.0, record=lambda v, fc: -v.vd, state=state, ground_down_m=0.0)
    # 5 m at 0.5 m/s: on the ground after ~10 s, disarmed after land_detect_s more
    mid = flight.values[round(5.0 * 400)]
    assert mid == pytest.approx(-0.5, abs=0.05)
    assert flight.fc.landed
    assert flight.fc.kind is DemandKind.MOTORS_OFF
    assert flight.vehicle.on_ground
    assert flight.vehicle.thrust_n < 1e-3


def test_that_motors_off_gives_free_fall() -> None:
    params = FlightControllerParams.px4()
    vp = VehicleParams(rotor_drag_1_s=0.0, vertical_drag_1_s=0.0)
    demands = [(0.0, ControlDemand(DemandKind.MOTORS_OFF))]
    flight = _fly(params, demands, 1.0, record=lambda v, fc: v.vd, vehicle_params=vp)
    # the motors spin down within a few τ; after that the vehicle falls at g
    t, vd = flight.t_s, flight.values
    k0, k1 = round(0.5 * 400) - 1, len(t) - 1
    assert (vd[k1] - vd[k0]) / (t[k1] - t[k0]) == pytest.approx(G, rel=1e-9)


def test_that_a_demand_acts_after_the_transport_delay() -> None:
    params = FlightControllerParams.ardupilot()
    hover = params.thrust_curve.true_hover_throttle
    t_cmd = 1.0
    demands = [
        (0.0, ControlDemand(DemandKind.ATTITUDE_THROTTLE, throttle=hover)),
        (t_cmd, ControlDemand(DemandKind.ATTITUDE_THROTTLE, throttle=hover + 0.1)),
    ]
    flight = _fly(params, demands, 1.1, record=lambda v, fc: fc.throttle_out)
    changed = next(t for t, thr in zip(flight.t_s, flight.values, strict=True) if thr > hover + 0.05)
    # the value recorded after a step belongs to the step that started dt earlier
    assert changed - 1.0 / 400.0 == pytest.approx(t_cmd + params.demand_delay_s, abs=1e-9)


def test_that_the_thrust_curve_puts_the_weight_at_the_true_hover_throttle() -> None:
    curve = ThrustCurve(true_hover_throttle=0.42, expo=0.3)
    assert curve.thrust_n(0.42, 29.4) == pytest.approx(29.4)
    assert curve.thrust_n(0.0, 29.4) == 0.0
    assert curve.thrust_n(1.0, 29.4) == pytest.approx(29.4 / curve.fraction(0.42))
    ap = FlightControllerParams.ardupilot().thrust_curve
    assert ap.accel_per_throttle_m_s2(0.365) == pytest.approx(26.5, rel=0.005)


def _gusty_plant(flavour: str, seed: int) -> tuple[Vehicle, FlightController, Wind, np.random.Generator]:
    """A vehicle 2 m above a floor, its inner loop armed, and gusts drawing from the same generator."""
    vp = VehicleParams()
    rng = np.random.default_rng(seed)
    v = Vehicle(vp, VehicleState.hovering(vp, (0.0, 0.0, -2.0)), ground_down_m=0.0)
    fc = FlightController(getattr(FlightControllerParams, flavour)(), vp, rng, initial_throttle=0.37)
    wind = Wind(WindParams.isotropic((1.0, -0.5, 0.0), 0.8, 1.5), rng)
    return v, fc, wind, rng


# every kind of demand, some at instants that are not on the 400 Hz grid; LAND ends disarmed
_DEMANDS = [
    (0.3, ControlDemand(DemandKind.ATTITUDE_CLIMB_RATE, euler_to_quat(0.05, -0.1, 0.3), climb_rate_m_s=0.4)),
    (1.1013, ControlDemand(DemandKind.ATTITUDE_THROTTLE, euler_to_quat(-0.1, 0.0, 0.2), throttle=0.4)),
    (2.0, ControlDemand(DemandKind.LEVEL_HOLD, yaw_rad=-0.2)),
    (2.9, ControlDemand(DemandKind.LAND, climb_rate_m_s=-0.8)),
]


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_that_advancing_in_chunks_equals_stepping_one_at_a_time_bit_for_bit(flavour: str) -> None:
    duration_s = 8.0  # > 1024 steps: the noise blocks of the inner loop and the wind are redrawn
    one, fc1, wind1, rng1 = _gusty_plant(flavour, seed=5)
    states = {}
    i = 0
    while one.t_s < duration_s - 1e-9:
        while i < len(_DEMANDS) and _DEMANDS[i][0] <= one.t_s + 1e-9:
            fc1.command(_DEMANDS[i][1], _DEMANDS[i][0])
            i += 1
        one.step(*fc1.step(one), wind1.step())
        states[round(one.t_s * 400)] = one.state()
    assert fc1.landed  # the flight went through every mode

    chunked, fc2, wind2, rng2 = _gusty_plant(flavour, seed=5)
    sizes = [1, 7, 400, 3000, 2]  # chunk limits, cycled
    i = chunks = 0
    while chunked.t_s < duration_s - 1e-9:
        while i < len(_DEMANDS) and _DEMANDS[i][0] <= chunked.t_s + 1e-9:
            fc2.command(_DEMANDS[i][1], _DEMANDS[i][0])
            i += 1
        n_left = round((duration_s - chunked.t_s) * 400)
        next_demand = _DEMANDS[i][0] if i < len(_DEMANDS) else math.inf
        p = (chunked.pn, chunked.pe, chunked.pd)
        k = fc2.advance(
            chunked,
            wind2,
            min(sizes[chunks % len(sizes)], n_left),
            stop_before_s=next_demand,
            stop_beyond_m=0.05 if chunks % 3 == 0 else math.inf,
            origin_ned_m=p,
        )
        assert k >= 1
        chunks += 1
        assert chunked.state() == states[round(chunked.t_s * 400)]
    assert chunks > 10
    assert chunked.state() == one.state()
    assert (fc2.throttle_out, fc2.attitude_target, fc2.kind) == (
        fc1.throttle_out,
        fc1.attitude_target,
        fc1.kind,
    )
    assert wind2.wind_ned_m_s == wind1.wind_ned_m_s
    # the same draws from the shared generator, in the same order
    assert rng2.bit_generator.state == rng1.bit_generator.state


def test_that_advance_stops_at_the_events_it_is_given() -> None:
    v, fc, wind, _ = _gusty_plant("ardupilot", seed=1)
    # before the step that starts at 0.1 s (the caller's event), after the one ending at 0.2 s
    assert fc.advance(v, wind, 10_000, stop_before_s=0.1) == 40
    assert v.t_s == pytest.approx(0.1)
    assert fc.advance(v, wind, 10_000, stop_after_s=0.2) == 40
    assert v.t_s == pytest.approx(0.2)
    # at least one step even with the event already due; never more than asked
    assert fc.advance(v, wind, 10_000, stop_before_s=0.0) == 1
    assert fc.advance(v, wind, 3) == 3
    # after the step that leaves a 1 mm ball, and not before
    fc.command(ControlDemand(DemandKind.ATTITUDE_THROTTLE, throttle=0.45), v.t_s)
    origin = (v.pn, v.pe, v.pd)
    n = fc.advance(v, wind, 10_000, stop_beyond_m=1e-3, origin_ned_m=origin)
    assert 1 < n < 10_000
    assert math.dist((v.pn, v.pe, v.pd), origin) >= 1e-3


def test_that_a_lockstep_flight_in_chunks_is_the_flight_stepped_one_at_a_time() -> None:
    """The runner's fast path: without sensors it advances in chunks, with them step by step."""
    path = Path(__file__).resolve().parents[2] / "configs" / "scenarios" / "fig11-corner-a.yaml"
    spec = yaml.safe_load(path.read_text())
    spec["duration_s"] = 6.0
    spec["wind"] = {"mean_ned_m_s": [0.5, -0.3, 0.0], "gust_std_m_s": 0.6, "gust_correlation_time_s": 1.0}
    scenario = scenario_from_dict(spec)
    chunked = fly(scenario)
    stepped = fly(scenario, sensors=True)  # the exact-flow controller ignores the sensors
    for name in ("t_s", "d_m", "pseudo_d_m", "clearance_m", "thrust_norm"):
        assert getattr(chunked.log, name) == getattr(stepped.log, name), name
    np.testing.assert_array_equal(chunked.log.p_ned_m, stepped.log.p_ned_m)
    np.testing.assert_array_equal(chunked.log.v_ned_m_s, stepped.log.v_ned_m_s)
    for key in ("duration_s", "min_clearance_m", "final_d_m", "setpoints", "collided"):
        assert chunked.report[key] == stepped.report[key], key


@pytest.mark.parametrize(
    ("t_s", "factor"), [(-5.0, 1.0), (0.0, 1.0), (300.0, 0.925), (600.0, 0.85), (900.0, 0.85)]
)
def test_that_a_sagging_battery_gives_less_thrust_at_the_same_throttle(t_s: float, factor: float) -> None:
    # 15 % over 600 s, linear from t = 0, then held: the thrust at the true hover throttle, after the
    # motors' lag has settled on it, is that fraction of the weight
    vp = dataclasses.replace(VehicleParams(), battery_sag_fraction=0.15, battery_sag_duration_s=600.0)
    params = FlightControllerParams.ardupilot()
    hover = params.thrust_curve.true_hover_throttle
    v = Vehicle(vp, dataclasses.replace(VehicleState.hovering(vp, (0.0, 0.0, -50.0)), t_s=t_s))
    fc = FlightController(params, vp, np.random.default_rng(0))
    fc.reset(ControlDemand(DemandKind.ATTITUDE_THROTTLE, throttle=hover), v)
    thrust, _ = fc.step(v)
    # the sag over the step itself (2.5 ms) is far below the tolerance
    assert thrust == pytest.approx(factor * vp.weight_n, rel=1e-6)
    assert vp.battery_factor(t_s) == pytest.approx(factor)


def test_that_a_fresh_battery_flies_bit_for_bit_as_before() -> None:
    demands = [(0.0, ControlDemand(DemandKind.ATTITUDE_THROTTLE, throttle=0.37))]
    fresh = _fly(FlightControllerParams.ardupilot(), demands, 1.0, record=lambda v, fc: v.vd)
    none = dataclasses.replace(VehicleParams(), battery_sag_fraction=0.0, battery_sag_duration_s=1.0)
    same = _fly(
        FlightControllerParams.ardupilot(), demands, 1.0, record=lambda v, fc: v.vd, vehicle_params=none
    )
    assert fresh.values == same.values


def test_that_a_sagging_battery_sinks_a_vehicle_held_at_a_fixed_throttle() -> None:
    # 15 % in 10 s at the true hover throttle: by 2 s the thrust is 3 % short, a sink of ~0.3 m/s²
    vp = dataclasses.replace(VehicleParams(), battery_sag_fraction=0.15, battery_sag_duration_s=10.0)
    params = FlightControllerParams.ardupilot()
    demands = [
        (0.0, ControlDemand(DemandKind.ATTITUDE_THROTTLE, throttle=params.thrust_curve.true_hover_throttle))
    ]
    flight = _fly(params, demands, 2.0, vehicle_params=vp)
    assert flight.vehicle.vd > 0.15


def test_that_a_scenario_s_battery_sag_reaches_the_vehicle() -> None:
    from sitl.scenario import vehicle_params

    base = yaml.safe_load((Path(__file__).parents[2] / "configs/scenarios/exp-flat-floor.yaml").read_text())
    assert vehicle_params(scenario_from_dict(base)).battery_sag_fraction == 0.0
    base.setdefault("vehicle", {}).update(battery_sag_fraction=0.15, battery_sag_duration_s=600.0)
    vp = vehicle_params(scenario_from_dict(base))
    assert (vp.battery_sag_fraction, vp.battery_sag_duration_s) == (0.15, 600.0)
    base["vehicle"]["battery_sag_fraction"] = 1.0
    with pytest.raises(ConfigError, match="battery_sag_fraction"):
        scenario_from_dict(base)
