"""The EKF on SITL sensor data: issue 4's targets, observability limits, robustness, determinism.

The flights are flown by the SITL vehicle (rotor drag 0.39/0.36 1/s) and its emulated ArduPilot
inner loop; a small truth-based outer loop here plays the autopilot's velocity controller (attitude
demands at 50 Hz, piecewise-constant climb-rate demands). The EKF sees only ``sitl.sensors.Imu`` and
``Barometer`` samples with their default noise, biases, drift and latencies, in delivery order,
plus (in the air-start flight) an autopilot attitude: truth + 0.3° noise, 50 Hz, 20 ms late.

Ground-start flight (seed 0, 60 s): 5 s on the ground, disarmed (``at_rest``), take-off at 1 m/s to
3 m, cruise at 0.5 m/s from 10 s with two 90° turns (25–30 s, 40–45 s, 18°/s) and ±1 m altitude
changes, heading along the track. Air-start flight (seed 1, 60 s): the same from a hover at 3 m,
the EKF started with a 1.4° tilt error and the gyro biases unknown.

Climb-rate demands are changed only at phase boundaries on purpose: each new demand makes the
emulated climb loop put a one-step thrust spike, and 50 Hz demands are phase-locked to the 400 Hz
physics, so the 200 Hz IMU (which samples instantaneously, without an anti-alias average) sees every
spike or none: that aliases into a ≈ 0.03 m/s² accelerometer bias on z, a SITL artefact.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import pytest
from numpy.typing import NDArray

from companion.errors import ConfigError
from companion.estimation import (
    Ekf,
    EkfConfig,
    ImuNoiseMode,
    Outcome,
    attitude_from_gravity,
    exposure_time_s,
)
from companion.estimation.state_history import quat_mul
from companion.geometry import (
    GRAVITY_M_S2,
    euler_to_quat,
    quat_from_rotvec,
    rotation_to_quat,
)
from companion.measurements import BaroSample, ImuSample
from sitl.flight_controller import FlightController, FlightControllerParams
from sitl.interfaces import ControlDemand, DemandKind
from sitl.sensors import Barometer, BaroParams, Imu, ImuParams
from sitl.vehicle import Vehicle, VehicleParams, VehicleState

DT_S = 1.0 / 400.0
CAMERA_LATENCY_S = 0.040
FRAME_PERIOD_S = 0.040  # 25 Hz, as the paper's cameras
AUTOPILOT_PERIOD_STEPS = 8  # 50 Hz
AUTOPILOT_LATENCY_S = 0.020
AUTOPILOT_ATTITUDE_NOISE_RAD = math.radians(0.3)
M_PER_PA = 1.0 / 12.02  # ISA dh/dp at sea level, for the true baro drift in metres

Array = NDArray[np.float64]


# --- the flights ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Plan:
    """What the outer loop flies: phases of the ground-start flight by default."""

    duration_s: float = 60.0
    ground_s: float = 5.0  # disarmed on the ground until then (0: start hovering in the air)
    start_altitude_m: float = 3.0  # air start only
    cruise_start_s: float = 10.0
    speed_m_s: float = 0.5
    turns: tuple[tuple[float, float, float], ...] = ((25.0, 5.0, math.pi / 2), (40.0, 5.0, math.pi / 2))
    climbs: tuple[tuple[float, float], ...] = (
        (5.0, 1.0),
        (8.0, 0.0),
        (30.0, 0.5),
        (32.0, 0.0),
        (50.0, -0.5),
        (52.0, 0.0),
    )

    def heading_rad(self, t_s: float) -> float:
        """Track and heading: north, turning right by each turn."""
        return sum(a * min(max((t_s - t0) / d, 0.0), 1.0) for t0, d, a in self.turns)

    def v_ref_ne_m_s(self, t_s: float) -> Array:
        """The horizontal velocity demand (ramped up over 2 s)."""
        if t_s < self.cruise_start_s:
            return np.zeros(2)
        s = self.speed_m_s * min((t_s - self.cruise_start_s) / 2.0, 1.0)
        psi = self.heading_rad(t_s)
        return s * np.array([math.cos(psi), math.sin(psi)])

    def climb_m_s(self, t_s: float) -> float:
        """The piecewise-constant climb-rate demand."""
        rate = 0.0
        for t0, r in self.climbs:
            if t_s >= t0 - 1e-9:
                rate = r
        return rate


AIR_PLAN = Plan(ground_s=0.0, climbs=((30.0, 0.5), (32.0, 0.0), (50.0, -0.5), (52.0, 0.0)))


@dataclass(frozen=True)
class ImuEvent:
    """An IMU sample delivered, and whether the vehicle is known to be at rest (disarmed)."""

    sample: ImuSample
    at_rest: bool


@dataclass(frozen=True)
class BaroEvent:
    """A barometer sample delivered."""

    sample: BaroSample


@dataclass(frozen=True)
class AutopilotEvent:
    """The autopilot's attitude and velocity estimate of ``t_s``, delivered later."""

    t_s: float
    q_body_to_ned: Array
    v_ned_m_s: Array


@dataclass(frozen=True)
class FrameEvent:
    """A camera frame stamped at capture, ``CAMERA_LATENCY_S`` after its exposure."""

    t_capture_s: float


Event = ImuEvent | BaroEvent | AutopilotEvent | FrameEvent


@dataclass(frozen=True)
class Recording:
    """Truth at every physics step and the sensor events in delivery order."""

    plan: Plan
    t_s: Array
    q: Array
    v_ned: Array
    down_m: Array
    gyro_bias: Array  # true bias of the last IMU sample taken at each step
    baro_drift_pa: Array
    events: tuple[Event, ...]

    def index(self, t_s: float | Array) -> NDArray[np.int64]:
        """The physics step of an instant (every sample instant is one)."""
        return np.rint(np.asarray(t_s) / DT_S).astype(np.int64)


def _demand_q(thrust_accel_ned: Array, yaw_rad: float) -> Array:
    """The attitude whose body −z points along the wanted thrust, with the given heading."""
    z = -thrust_accel_ned / np.linalg.norm(thrust_accel_ned)
    x_c = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    y = np.cross(z, x_c)
    y /= np.linalg.norm(y)
    return rotation_to_quat(np.column_stack([np.cross(y, z), y, z]))


def fly(plan: Plan, seed: int, autopilot: bool = False) -> Recording:
    """Fly ``plan`` in the SITL and record truth and the sensors' deliveries."""
    vp = VehicleParams()
    rng = np.random.default_rng(seed)
    r_fc, r_imu, r_baro, r_ap = (np.random.default_rng(int(s)) for s in rng.integers(0, 2**32, 4))
    if plan.ground_s > 0.0:
        vehicle = Vehicle(vp, VehicleState(), ground_down_m=0.0)
    else:
        vehicle = Vehicle(vp, VehicleState.hovering(vp, (0.0, 0.0, -plan.start_altitude_m)))
    fc = FlightController(FlightControllerParams.ardupilot(), vp, r_fc)
    if plan.ground_s == 0.0:
        level = np.array([1.0, 0.0, 0.0, 0.0])
        fc.reset(ControlDemand(DemandKind.ATTITUDE_CLIMB_RATE, q_body_to_ned=level), vehicle)
    imu = Imu(ImuParams(), r_imu)
    baro = Barometer(BaroParams(), r_baro)
    n = round(plan.duration_s / DT_S)
    t = np.zeros(n + 1)
    q = np.zeros((n + 1, 4))
    v = np.zeros((n + 1, 3))
    d = np.zeros(n + 1)
    bias = np.zeros((n + 1, 3))
    drift = np.zeros(n + 1)
    q[0] = (vehicle.qw, vehicle.qx, vehicle.qy, vehicle.qz)
    d[0] = vehicle.pd
    events: list[Event] = []
    pending_ap: list[tuple[float, AutopilotEvent]] = []
    next_frame_s = FRAME_PERIOD_S + CAMERA_LATENCY_S
    next_cmd_s = 0.0
    for i in range(1, n + 1):
        now = vehicle.t_s
        if now >= plan.ground_s - 1e-9 and now + 1e-9 >= next_cmd_s:
            next_cmd_s += 0.02
            v_ne = np.array([vehicle.vn, vehicle.ve])
            a = 1.0 * (plan.v_ref_ne_m_s(now) - v_ne) + vp.rotor_drag_1_s * v_ne
            qd = _demand_q(np.array([a[0], a[1], -GRAVITY_M_S2]), plan.heading_rad(now))
            demand = ControlDemand(
                DemandKind.ATTITUDE_CLIMB_RATE, q_body_to_ned=qd, climb_rate_m_s=plan.climb_m_s(now)
            )
            fc.command(demand, now)
        thrust, torque = fc.step(vehicle)
        vehicle.step(thrust, torque)
        truth = vehicle.truth()
        t[i], q[i], v[i], d[i] = truth.t_s, truth.q_body_to_ned, truth.v_ned_m_s, truth.p_ned_m[2]
        imu.push(truth)
        baro.push(truth)
        bias[i] = imu.bias()[0]
        drift[i] = baro.drift_pa()
        if autopilot and i % AUTOPILOT_PERIOD_STEPS == 0:
            noise = quat_from_rotvec(r_ap.normal(0.0, AUTOPILOT_ATTITUDE_NOISE_RAD, 3))
            q_ap = np.array(quat_mul(tuple(truth.q_body_to_ned), tuple(noise)))
            v_ap = truth.v_ned_m_s + r_ap.normal(0.0, 0.05, 3)
            pending_ap.append((truth.t_s + AUTOPILOT_LATENCY_S, AutopilotEvent(truth.t_s, q_ap, v_ap)))
        for s in imu.ready(truth.t_s):
            events.append(ImuEvent(s, at_rest=s.t_s < plan.ground_s))
        for b in baro.ready(truth.t_s):
            events.append(BaroEvent(b))
        while pending_ap and pending_ap[0][0] <= truth.t_s + 1e-9:
            events.append(pending_ap.pop(0)[1])
        if truth.t_s + 1e-9 >= next_frame_s:
            events.append(FrameEvent(next_frame_s))
            next_frame_s += FRAME_PERIOD_S
    return Recording(plan, t, q, v, d, bias, drift, tuple(events))


@dataclass(frozen=True)
class Run:
    """The EKF's estimate after every IMU sample, and its attitude at each frame's exposure."""

    t_s: Array
    q: Array
    v_ned: Array
    down_m: Array
    gyro_bias: Array
    exposure_t_s: Array
    q_exposure_history: Array  # ``history.attitude_at(t_capture − latency)``
    q_exposure_naive: Array  # the latest estimate when the frame is processed
    ekf: Ekf


def run_ekf(
    rec: Recording,
    config: EkfConfig,
    events: Sequence[Event] | None = None,
    initial_tilt_error_rad: tuple[float, float] = (0.0, 0.0),
) -> Run:
    """Feed the recorded events to a fresh EKF (ground start: levelled from the first sample)."""
    ekf: Ekf | None = None
    if rec.plan.ground_s == 0.0:
        err = quat_from_rotvec(np.array([*initial_tilt_error_rad, 0.0]))
        ekf = Ekf(config, 0.0, np.array(quat_mul(tuple(rec.q[0]), tuple(err))), down0_m=float(rec.down_m[0]))
    t: list[float] = []
    q: list[Array] = []
    v: list[Array] = []
    d: list[float] = []
    bg: list[Array] = []
    exp_t: list[float] = []
    exp_h: list[Array] = []
    exp_n: list[Array] = []
    for e in rec.events if events is None else events:
        if isinstance(e, ImuEvent):
            if ekf is None:
                q0 = attitude_from_gravity(e.sample.accel_frd_m_s2, 0.0)
                ekf = Ekf(config, e.sample.t_s, q0, down0_m=0.0)
                continue
            if ekf.step_imu(e.sample, e.at_rest) is Outcome.ACCEPTED:
                s = ekf.state()
                t.append(s.t_s)
                q.append(s.q_body_to_ned)
                v.append(s.v_ned_m_s)
                d.append(s.down_m)
                bg.append(s.gyro_bias_frd_rad_s)
        elif ekf is None:
            continue
        elif isinstance(e, BaroEvent):
            ekf.update_baro(e.sample)
        elif isinstance(e, AutopilotEvent):
            ekf.update_autopilot_attitude(e.t_s, e.q_body_to_ned)
            ekf.update_autopilot_velocity(e.t_s, e.v_ned_m_s)
        else:
            t_exposure = exposure_time_s(e.t_capture_s, CAMERA_LATENCY_S)
            if ekf.history.covers(t_exposure):
                exp_t.append(t_exposure)
                exp_h.append(ekf.history.attitude_at(t_exposure))
                exp_n.append(ekf.state().q_body_to_ned)
    assert ekf is not None
    return Run(
        np.array(t),
        np.array(q),
        np.array(v),
        np.array(d),
        np.array(bg),
        np.array(exp_t),
        np.array(exp_h),
        np.array(exp_n),
        ekf,
    )


def angle_rad(qa: Array, qb: Array) -> Array:
    """The rotation angle between rows of two quaternion arrays (accurate near zero)."""
    w = np.abs(np.sum(qa * qb, axis=-1))
    rel_vec = qa[..., :1] * qb[..., 1:] - qb[..., :1] * qa[..., 1:] - np.cross(qa[..., 1:], qb[..., 1:])
    return np.asarray(2.0 * np.arctan2(np.linalg.norm(rel_vec, axis=-1), w), dtype=np.float64)


def tilt_rad(qa: Array, qb: Array) -> Array:
    """The angle between the body z axes (in NED) of two quaternion arrays: the tilt error."""

    def z_axis(q: Array) -> Array:
        w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
        return np.column_stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])

    za, zb = z_axis(qa), z_axis(qb)
    return np.asarray(np.arctan2(np.linalg.norm(np.cross(za, zb), axis=1), np.sum(za * zb, axis=1)))


def rms(x: Array) -> float:
    """Root mean square."""
    return float(np.sqrt(np.mean(np.square(x))))


@pytest.fixture(scope="module")
def ground_flight() -> Recording:
    """The ground-start flight (seed 0)."""
    return fly(Plan(), seed=0)


@pytest.fixture(scope="module")
def ground_run(ground_flight: Recording) -> Run:
    """The EKF with the default config on the ground-start flight."""
    return run_ekf(ground_flight, EkfConfig())


@pytest.fixture(scope="module")
def air_flight() -> Recording:
    """The air-start flight (seed 1), with the autopilot's attitude streamed."""
    return fly(AIR_PLAN, seed=1, autopilot=True)


TILT_ERROR_RAD = (math.radians(1.0), math.radians(-1.0))


# --- configuration -------------------------------------------------------------------------------


def test_that_the_config_defaults_match_the_sitl_sensor_and_vehicle_models() -> None:
    c = EkfConfig()
    imu = ImuParams()
    baro = BaroParams()
    vehicle = VehicleParams()
    assert c.imu_rate_hz == imu.rate_hz
    assert c.gyro_noise_density_rad_s_rt_hz == imu.gyro_noise_density_rad_s_rt_hz
    assert c.gyro_bias_random_walk_rad_s2_rt_hz == imu.gyro_bias_random_walk_rad_s2_rt_hz
    assert c.accel_noise_density_m_s2_rt_hz == imu.accel_noise_density_m_s2_rt_hz
    assert c.accel_bias_random_walk_m_s3_rt_hz == imu.accel_bias_random_walk_m_s3_rt_hz
    assert c.initial_gyro_bias_std_rad_s == imu.gyro_initial_bias_std_rad_s
    # the accelerometer's bias as an autopilot's corrected stream has it: wider than the SITL's
    assert c.initial_accel_bias_std_m_s2 >= imu.accel_initial_bias_std_m_s2
    assert c.accel_bias_xy_random_walk_m_s3_rt_hz >= imu.accel_bias_random_walk_m_s3_rt_hz
    assert c.gyro_limit_rad_s == imu.gyro_range_rad_s
    assert c.accel_limit_m_s2 == imu.accel_range_m_s2
    assert c.rotor_drag_1_s == vehicle.rotor_drag_1_s
    assert c.vertical_drag_1_s == vehicle.vertical_drag_1_s
    m_per_pa = 1.0 / 12.0
    assert c.baro_noise_std_m == pytest.approx(baro.pressure_noise_std_pa * m_per_pa)
    drift_m = baro.drift_std_pa * m_per_pa
    assert c.baro_bias_random_walk_m_rt_s == pytest.approx(drift_m * math.sqrt(2.0 / baro.drift_tau_s))
    assert c.sea_level_pressure_pa == baro.sea_level_pressure_pa


@pytest.mark.parametrize(
    ("field", "value"),
    [("rotor_drag_1_s", 0.0), ("baro_noise_std_m", -1.0), ("gate_sigma", math.nan), ("history_capacity", 1)],
)
def test_that_a_bad_config_names_the_field(field: str, value: float) -> None:
    with pytest.raises(ConfigError, match=field):
        EkfConfig(**cast(dict[str, Any], {field: value}))


def test_that_attitude_from_gravity_recovers_roll_and_pitch() -> None:
    q = euler_to_quat(math.radians(7.0), math.radians(-12.0), math.radians(40.0))
    R = np.array(
        [
            [
                1 - 2 * (q[2] ** 2 + q[3] ** 2),
                2 * (q[1] * q[2] - q[0] * q[3]),
                2 * (q[1] * q[3] + q[0] * q[2]),
            ],
            [
                2 * (q[1] * q[2] + q[0] * q[3]),
                1 - 2 * (q[1] ** 2 + q[3] ** 2),
                2 * (q[2] * q[3] - q[0] * q[1]),
            ],
            [
                2 * (q[1] * q[3] - q[0] * q[2]),
                2 * (q[2] * q[3] + q[0] * q[1]),
                1 - 2 * (q[1] ** 2 + q[2] ** 2),
            ],
        ]
    )
    f = -GRAVITY_M_S2 * R.T @ np.array([0.0, 0.0, 1.0])
    q_est = attitude_from_gravity(f, math.radians(40.0))
    assert float(angle_rad(q_est[None], q[None])[0]) < 1e-9


# --- issue 4's targets on the ground-start flight ------------------------------------------------


@pytest.mark.slow
def test_that_the_attitude_error_rms_is_below_1_deg(ground_flight: Recording, ground_run: Run) -> None:
    """Measured (seeds 0–5): 0.05–0.16° RMS (tilt 0.04–0.11°), ≤ 0.34° max, over the 55 s airborne."""
    j = ground_flight.index(ground_run.t_s)
    err = angle_rad(ground_run.q, ground_flight.q[j])
    tilt = tilt_rad(ground_run.q, ground_flight.q[j])
    airborne = ground_run.t_s > ground_flight.plan.ground_s + 0.5
    assert rms(err[airborne]) < math.radians(1.0), math.degrees(rms(err[airborne]))
    assert rms(tilt[airborne]) < math.radians(0.3), math.degrees(rms(tilt[airborne]))
    assert float(np.max(err[airborne])) < math.radians(1.0)


@pytest.mark.slow
def test_that_the_gyro_bias_converges_at_rest_and_stays_converged_in_flight(
    ground_flight: Recording, ground_run: Run
) -> None:
    """At rest every axis is read directly: from 5e-3 rad/s (0.29°/s) prior std to < 2e-4 in 1 s.

    Measured (seeds 0–5): every axis < 1.2e-4 rad/s from 0.5 s at rest on (≈ 1e-5 rad/s noise
    floor after 5 s); in flight x/y < 2.8e-4 (held by the drag through the tilt) and z < 3.2e-4
    rad/s (held only by the bias random walk: no heading reference) up to 60 s.
    """
    j = ground_flight.index(ground_run.t_s)
    err = np.abs(ground_run.gyro_bias - ground_flight.gyro_bias[j])
    t = ground_run.t_s - ground_run.t_s[0]
    assert np.max(np.abs(ground_flight.gyro_bias[1])) > 1e-3  # there was a bias to find
    after_1s = t >= 1.0
    assert float(np.max(err[after_1s & (ground_run.t_s < ground_flight.plan.ground_s)])) < 2e-4
    assert float(np.max(err[after_1s][:, :2])) < 5e-4
    assert float(np.max(err[after_1s][:, 2])) < 6e-4


@pytest.mark.slow
def test_that_horizontal_velocity_from_drag_alone_has_rms_below_0_1_m_s(
    ground_flight: Recording, ground_run: Run
) -> None:
    """No GPS, no autopilot velocity. Measured (seeds 0–5): 0.007–0.016 m/s RMS, ≤ 0.033 m/s max.

    The rest phase before take-off pins the accelerometer's x/y bias (velocity known to be zero);
    see the air-start test for what happens without it.
    """
    j = ground_flight.index(ground_run.t_s)
    err = np.linalg.norm(ground_run.v_ned[:, :2] - ground_flight.v_ned[j, :2], axis=1)
    cruise = ground_run.t_s > ground_flight.plan.cruise_start_s + 2.0
    speed = np.linalg.norm(ground_flight.v_ned[j, :2], axis=1)[cruise]
    assert np.median(speed) == pytest.approx(0.5, abs=0.05)  # it did cruise at 0.5 m/s
    assert rms(err[cruise]) < 0.1, rms(err[cruise])
    assert float(np.max(err[cruise])) < 0.1


@pytest.mark.slow
def test_that_the_attitude_at_an_exposure_instant_is_within_0_2_deg_with_40_ms_latency(
    ground_flight: Recording, ground_run: Run
) -> None:
    """Frames at 25 Hz stamped 40 ms after exposure; the attitude from ``history.attitude_at``.

    Measured (seeds 0–5): 0.05–0.16° RMS (tilt 0.04–0.11° RMS, ≤ 0.2° max), the same as the
    filter's own attitude error: the gyro carries the latest estimate back 40 ms without adding
    any. The naive attitude (the latest estimate when the frame arrives) is 0.30–0.39° RMS, up to
    1.1° in the 18°/s turns.
    """
    j = ground_flight.index(ground_run.exposure_t_s)
    airborne = ground_run.exposure_t_s > ground_flight.plan.ground_s + 0.5
    truth = ground_flight.q[j][airborne]
    err = angle_rad(ground_run.q_exposure_history[airborne], truth)
    naive = angle_rad(ground_run.q_exposure_naive[airborne], truth)
    assert len(err) > 1000
    assert rms(err) < math.radians(0.2), math.degrees(rms(err))
    assert rms(tilt_rad(ground_run.q_exposure_history[airborne], truth)) < math.radians(0.2)
    # the latency compensation is what makes it: without it the turns cost far more
    assert float(np.max(naive)) > math.radians(0.5), math.degrees(float(np.max(naive)))
    assert float(np.max(err)) < 0.6 * float(np.max(naive))


@pytest.mark.slow
def test_that_height_follows_the_barometer_within_its_drift(
    ground_flight: Recording, ground_run: Run
) -> None:
    """The baro bias is aligned at start; after that the height error is the MS5611's own drift.

    Stated bound: ``|height error| ≤ |baro drift since alignment| + 0.25 m`` at every sample, and
    ``< 1 m`` (3σ of the drift) overall. Measured (seeds 0–5): the filter adds at most 0.13–0.17 m
    to the drift, which itself moved 0.13–0.50 m in the 60 s; seed 0: 0.46 m max height error.
    """
    j = ground_flight.index(ground_run.t_s)
    height_err = -(ground_run.down_m - ground_flight.down_m[j])
    drift_since_start_m = -(ground_flight.baro_drift_pa[j] - ground_flight.baro_drift_pa[j[0]]) * M_PER_PA
    excess = np.abs(height_err) - np.abs(drift_since_start_m)
    assert float(np.max(excess)) < 0.25, float(np.max(excess))
    assert float(np.max(np.abs(height_err))) < 1.0
    assert float(np.max(-ground_flight.down_m)) > 3.5  # it did climb


# --- air start: what the autopilot's attitude adds -----------------------------------------------


@pytest.mark.slow
def test_that_from_an_air_start_tilt_and_roll_pitch_biases_converge_through_the_drag(
    air_flight: Recording,
) -> None:
    """No rest phase, no autopilot: tilt converges; yaw and the z gyro bias are unobservable.

    Measured (seed 1): tilt 0.13° RMS, 0.23° max after 10 s; x/y gyro bias < 3e-4 rad/s after 10 s
    from 6.9e-3; the yaw error grows with the unknown z bias (6.6° at 60 s, 4.5° RMS). Horizontal
    velocity 0.044 m/s RMS (seeds 0–4: 0.02–0.11): the accelerometer's x/y bias is only partly
    separated by the turns, and an unknown bias ``b`` costs ``b/k``.
    """
    run = run_ekf(air_flight, EkfConfig(), initial_tilt_error_rad=TILT_ERROR_RAD)
    j = air_flight.index(run.t_s)
    settled = run.t_s > 10.0
    tilt = tilt_rad(run.q, air_flight.q[j])
    bias_err = np.abs(run.gyro_bias - air_flight.gyro_bias[j])
    assert float(np.max(bias_err[0, :2])) > 2e-3  # it started wrong
    assert rms(tilt[settled]) < math.radians(0.5), math.degrees(rms(tilt[settled]))
    assert float(np.max(bias_err[settled][:, :2])) < 5e-4


@pytest.mark.slow
def test_that_the_autopilot_attitude_fixes_yaw_and_the_z_gyro_bias(air_flight: Recording) -> None:
    """Attitude 50 Hz, 20 ms late, 0.3° noise. Measured (seed 1): 0.05° RMS including yaw; z bias
    < 1e-4 rad/s after 20 s; horizontal velocity 0.007 m/s RMS without any rest phase, because the
    known tilt pins ``v̇`` and with it the accelerometer's x/y bias.
    """
    run = run_ekf(
        air_flight,
        EkfConfig(fuse_autopilot_attitude=True),
        initial_tilt_error_rad=TILT_ERROR_RAD,
    )
    j = air_flight.index(run.t_s)
    err = angle_rad(run.q, air_flight.q[j])
    bias_err = np.abs(run.gyro_bias - air_flight.gyro_bias[j])
    assert rms(err) < math.radians(1.0), math.degrees(rms(err))
    assert float(np.max(bias_err[run.t_s > 20.0][:, 2])) < 1e-3
    dv = np.linalg.norm(run.v_ned[:, :2] - air_flight.v_ned[j, :2], axis=1)
    assert rms(dv[run.t_s > 12.0]) < 0.05
    counts = run.ekf.counters.autopilot_attitude
    assert counts.accepted > 2500
    assert run.ekf.counters.autopilot_velocity.disabled == counts.accepted + counts.rejected


# --- robustness and determinism ------------------------------------------------------------------


def _event_time_s(e: Event) -> float:
    """The instant an event is stamped with."""
    if isinstance(e, ImuEvent | BaroEvent):
        return e.sample.t_s
    if isinstance(e, AutopilotEvent):
        return e.t_s
    return e.t_capture_s


def _first(rec: Recording, t_end_s: float) -> list[Event]:
    """The events stamped before ``t_end_s``."""
    return [e for e in rec.events if _event_time_s(e) < t_end_s]


def _final(run: Run) -> Array:
    """The final estimate, every number of it, as one vector."""
    s = run.ekf.state()
    return np.concatenate(
        [
            s.q_body_to_ned,
            s.gyro_bias_frd_rad_s,
            s.v_ned_m_s,
            [s.down_m, s.baro_bias_m],
            s.accel_bias_frd_m_s2,
            s.covariance.ravel(),
        ]
    )


def _imu_like(e: ImuEvent, t_s: float | None = None, gyro: object = None, accel: object = None) -> ImuEvent:
    """A copy of an IMU event with some fields replaced (types deliberately unchecked)."""
    s = e.sample
    sample = ImuSample(
        s.t_s if t_s is None else t_s,
        s.gyro_frd_rad_s if gyro is None else gyro,  # type: ignore[arg-type]
        s.accel_frd_m_s2 if accel is None else accel,  # type: ignore[arg-type]
    )
    return ImuEvent(sample, e.at_rest)


@pytest.mark.slow
def test_that_bad_samples_are_rejected_counted_and_leave_no_trace(ground_flight: Recording) -> None:
    clean = _first(ground_flight, 20.0)
    imu_idx = [i for i, e in enumerate(clean) if isinstance(e, ImuEvent)]
    baro_idx = [i for i, e in enumerate(clean) if isinstance(e, BaroEvent)]
    inserts: dict[int, list[Event]] = {}

    def after(i: int, e: Event) -> None:
        inserts.setdefault(i, []).append(e)

    def imu_at(k: int) -> tuple[int, ImuEvent]:
        i = imu_idx[k]
        e = clean[i]
        assert isinstance(e, ImuEvent)
        return i, e

    nan3 = np.array([math.nan, 0.0, 0.0])
    i, e = imu_at(300)  # on the ground
    after(i, _imu_like(e, gyro=nan3))
    i, e = imu_at(1500)  # climbing
    after(i, _imu_like(e, accel=np.array([0.0, math.inf, -9.8])))
    i, e = imu_at(1600)
    after(i, _imu_like(e, accel=np.array([1.0e4, 0.0, -9.8])))  # beyond ±16 g
    i, e = imu_at(1700)
    after(i, _imu_like(e, gyro=np.zeros(2)))  # malformed
    i, e = imu_at(1800)
    after(i, _imu_like(e, t_s=math.nan))
    i, e = imu_at(2500)  # cruising
    after(i, _imu_like(e))  # the same timestamp again
    i, e = imu_at(2600)
    after(i, _imu_like(e, t_s=e.sample.t_s - 1.0))  # back in time
    i, e = imu_at(2700)
    after(i, _imu_like(e, t_s=e.sample.t_s + 100.0))  # far future, not confirmed by the next
    i, e = imu_at(2800)
    glitch = e.sample.gyro_frd_rad_s + np.array([0.0, 30.0, 0.0])
    after(i, _imu_like(e, t_s=e.sample.t_s + 0.0025, gyro=glitch))  # an impossible jump
    for k, (p, t_shift) in enumerate(
        [(math.nan, 0.0), (-5.0, 0.0), (1.0e7, 0.0), (None, -10.0), (None, math.inf)]
    ):
        i = baro_idx[200 + 100 * k]
        b = clean[i]
        assert isinstance(b, BaroEvent)
        pressure = b.sample.pressure_pa if p is None else p
        after(i, BaroEvent(BaroSample(b.sample.t_s + t_shift, pressure, b.sample.temperature_c)))
    dirty: list[Event] = []
    for i, ev in enumerate(clean):
        dirty.append(ev)
        dirty.extend(inserts.get(i, []))

    config = EkfConfig()
    ref = run_ekf(ground_flight, config, clean)
    run = run_ekf(ground_flight, config, dirty)

    assert np.array_equal(_final(run), _final(ref))  # bit for bit: nothing leaked into the state
    c, r = run.ekf.counters, ref.ekf.counters
    assert (c.imu.non_finite, c.imu.out_of_range, c.imu.malformed, c.imu.bad_time) == (3, 2, 1, 3)
    assert (c.baro.non_finite, c.baro.out_of_range, c.baro.bad_time) == (2, 2, 1)
    assert c.imu.accepted == r.imu.accepted
    assert c.rejected == 14
    assert r.rejected == 0


@pytest.mark.slow
def test_that_dropped_samples_and_a_gated_spike_only_cost_a_little(ground_flight: Recording) -> None:
    """1 % of IMU samples NaN (the next integrates over two periods) and one 3 g spike on accel x."""
    clean = _first(ground_flight, 20.0)
    rng = np.random.default_rng(7)
    dirty: list[Event] = []
    spiked = False
    for e in clean:
        if isinstance(e, ImuEvent) and e.sample.t_s > 6.0 and rng.random() < 0.01:
            dirty.append(_imu_like(e, accel=np.full(3, math.nan)))
        elif isinstance(e, ImuEvent) and not spiked and e.sample.t_s > 15.0:
            dirty.append(_imu_like(e, accel=e.sample.accel_frd_m_s2 + np.array([30.0, 0.0, 0.0])))
            spiked = True
        else:
            dirty.append(e)
    ref = run_ekf(ground_flight, EkfConfig(), clean)
    run = run_ekf(ground_flight, EkfConfig(), dirty)
    c = run.ekf.counters
    assert c.imu.non_finite > 15
    assert c.accel.gated == 1
    assert ref.ekf.counters.accel.gated == 0
    s, r = run.ekf.state(), ref.ekf.state()
    j = ground_flight.index(s.t_s)
    assert float(angle_rad(s.q_body_to_ned[None], r.q_body_to_ned[None])[0]) < math.radians(0.05)
    assert float(np.linalg.norm(s.v_ned_m_s - r.v_ned_m_s)) < 0.01
    assert float(angle_rad(s.q_body_to_ned[None], ground_flight.q[j][None])[0]) < math.radians(0.5)


@pytest.mark.slow
def test_that_an_imu_time_jump_is_taken_only_when_the_next_sample_confirms_it(
    ground_flight: Recording,
) -> None:
    events = [e for e in _first(ground_flight, 8.0) if isinstance(e, ImuEvent)]
    shift = 3.0
    jumped = [*events[:1000], *(_imu_like(e, t_s=e.sample.t_s + shift) for e in events[1000:])]
    run = run_ekf(ground_flight, EkfConfig(), jumped)
    c = run.ekf.counters.imu
    assert (c.bad_time, c.time_reset) == (1, 1)
    assert run.ekf.t_s == pytest.approx(events[-1].sample.t_s + shift)
    assert len(run.ekf.history) > 100  # the history restarted on the new time base
    s = run.ekf.state()
    assert float(np.linalg.norm(s.v_ned_m_s)) < 2.0  # flying on, not diverged


def _replay_from(rec: Recording, ekf: Ekf, t0_s: float, duration_s: float) -> None:
    """Feed ``ekf`` the IMU and baro events stamped in ``(t0_s, t0_s + duration_s]``."""
    for e in rec.events:
        if isinstance(e, ImuEvent) and t0_s < e.sample.t_s <= t0_s + duration_s:
            ekf.step_imu(e.sample, e.at_rest)
        elif isinstance(e, BaroEvent) and t0_s < e.sample.t_s <= t0_s + duration_s:
            ekf.update_baro(e.sample)


@pytest.mark.slow
def test_that_the_gate_cannot_lock_the_filter_out_of_the_baro(ground_flight: Recording) -> None:
    """Started 5 m off in height with a confident prior: gated for 0.5 s (25 samples), then recovered."""
    t0 = 12.0
    k0 = int(ground_flight.index(t0))
    config = dataclasses.replace(
        EkfConfig(), baro_align_on_first_sample=False, initial_baro_bias_std_m=0.1, gate_override_count=25
    )
    ekf = Ekf(
        config,
        float(ground_flight.t_s[k0]),
        ground_flight.q[k0],
        v0_ned_m_s=ground_flight.v_ned[k0],
        down0_m=float(ground_flight.down_m[k0]) + 5.0,
    )
    _replay_from(ground_flight, ekf, float(ground_flight.t_s[k0]), 5.0)
    c = ekf.counters
    assert c.baro.gated == 25
    assert c.gate_overrides >= 1
    k = int(ground_flight.index(ekf.t_s))
    assert abs(ekf.state().down_m - float(ground_flight.down_m[k])) < 0.5


@pytest.mark.slow
def test_that_the_gate_cannot_lock_the_filter_out_at_rest(ground_flight: Recording) -> None:
    """On the ground believing it moves at 1.5 m/s: the zero-velocity updates win within a second."""
    t0 = float(ground_flight.t_s[400])  # 1 s, disarmed
    ekf = Ekf(EkfConfig(), t0, ground_flight.q[400], v0_ned_m_s=(1.5, 0.0, 0.0))
    _replay_from(ground_flight, ekf, t0, 1.0)
    assert ekf.counters.at_rest.gated == 100
    assert ekf.counters.gate_overrides >= 1
    assert float(np.linalg.norm(ekf.state().v_ned_m_s)) < 0.05


@pytest.mark.slow
def test_that_measuring_a_quiet_imus_noise_leaves_the_estimate_as_it_was(
    ground_flight: Recording, ground_run: Run
) -> None:
    """The SITL's IMU has the datasheet's noise, the floor of the measured one: the horizontal
    velocity and the attitude move by the scatter of the estimate above the floor only. On z the
    accelerometer reads the emulated climb loop's thrust spikes too (module docstring) as 4× the
    datasheet's noise: the height trusts the barometer a little more, and is no worse for it. The
    first 8 samples, before the noise is measured, are weighed at the ceilings' noise: the attitude
    is levelled a fraction of a second later than with the noise fixed, and is the same after 1 s."""
    fixed = run_ekf(ground_flight, EkfConfig(imu_noise=ImuNoiseMode.FIXED))
    assert len(fixed.t_s) == len(ground_run.t_s)
    # 2 mm/s: a fifteenth of the 0.03 m/s that issue 19's 10 % on the distance allows at v* = 0.3 m/s
    assert float(np.max(np.abs(ground_run.v_ned[:, :2] - fixed.v_ned[:, :2]))) <= 2e-3
    later = ground_run.t_s >= ground_run.t_s[0] + 1.0
    assert math.degrees(float(np.max(angle_rad(ground_run.q[later], fixed.q[later])))) <= 0.05
    truth = ground_flight.down_m[ground_flight.index(ground_run.t_s)]
    assert rms(ground_run.down_m - truth) <= rms(fixed.down_m - truth) + 0.01
    used = ground_run.ekf.state().accel_noise_std_frd_m_s2
    np.testing.assert_allclose(used[:2], fixed.ekf.state().accel_noise_std_frd_m_s2[:2], rtol=0.1)


@pytest.mark.slow
def test_that_the_filter_is_deterministic(ground_flight: Recording) -> None:
    events = _first(ground_flight, 15.0)
    a = run_ekf(ground_flight, EkfConfig(), events)
    b = run_ekf(ground_flight, EkfConfig(), events)
    assert np.array_equal(a.q, b.q)
    assert np.array_equal(a.v_ned, b.v_ned)
    assert np.array_equal(_final(a), _final(b))
    assert a.ekf.counters == b.ekf.counters


def test_that_disabled_fusions_and_stale_or_odd_inputs_are_counted_not_raised() -> None:
    ekf = Ekf(EkfConfig(), 10.0, [1.0, 0.0, 0.0, 0.0])
    assert ekf.update_autopilot_attitude(10.0, [1.0, 0.0, 0.0, 0.0]) is Outcome.DISABLED
    assert ekf.update_autopilot_velocity(10.0, [0.0, 0.0, 0.0]) is Outcome.DISABLED
    on = Ekf(
        dataclasses.replace(EkfConfig(), fuse_autopilot_attitude=True, fuse_autopilot_velocity=True),
        10.0,
        [1.0, 0.0, 0.0, 0.0],
    )
    assert on.update_autopilot_attitude(10.0, [0.0, 0.0, 0.0, 0.0]) is Outcome.OUT_OF_RANGE
    assert on.update_autopilot_attitude(10.0, "not a quaternion") is Outcome.MALFORMED
    assert on.update_autopilot_attitude(8.0, [1.0, 0.0, 0.0, 0.0]) is Outcome.BAD_TIME  # too old
    assert on.update_autopilot_velocity(10.0, [math.nan, 0.0, 0.0]) is Outcome.NON_FINITE
    assert on.update_autopilot_velocity(10.0, [500.0, 0.0, 0.0]) is Outcome.OUT_OF_RANGE
    assert on.update_autopilot_velocity(10.0, [0.01, 0.0, 0.0]) is Outcome.ACCEPTED
    sample = ImuSample(10.005, np.zeros(3), np.array([0.0, 0.0, -GRAVITY_M_S2]))
    assert on.update_accel(sample) is Outcome.BAD_TIME  # not predicted yet
    assert on.predict(sample) is Outcome.ACCEPTED
    assert on.update_accel(sample) is Outcome.ACCEPTED
    assert on.update_baro(None) is Outcome.MALFORMED  # type: ignore[arg-type]
    counts = on.counters
    assert counts.autopilot_attitude.rejected == 3
    assert counts.autopilot_velocity.rejected == 2
    assert ekf.counters.rejected == 0
    assert counts.accel.bad_time == 1


@pytest.mark.slow
@pytest.mark.parametrize("t_gap_s", [30.0, 25.5])  # the climb's start; mid-turn
def test_that_after_an_imu_dropout_the_filter_knows_it_is_unsure_and_recovers(
    ground_flight: Recording, t_gap_s: float
) -> None:
    """0.5 s without IMU samples while the vehicle accelerates: the velocity it had is no longer its
    velocity; re-anchored, the filter's σ must cover the error (honest) and the drag and baro must pull
    the error back within 2 s, not leave it for the law to fly on (it did, 0.4 m/s, for 5 s)."""
    gap = (t_gap_s, t_gap_s + 0.5)
    events = [
        e
        for e in _first(ground_flight, t_gap_s + 4.0)
        if not (isinstance(e, ImuEvent) and gap[0] < e.sample.t_s <= gap[1])
    ]
    ekf: Ekf | None = None
    after: list[tuple[float, Array, Array]] = []  # (t, error, σ) of the velocity after the gap
    for e in events:
        if isinstance(e, ImuEvent):
            if ekf is None:
                ekf = Ekf(EkfConfig(), e.sample.t_s, attitude_from_gravity(e.sample.accel_frd_m_s2, 0.0))
                continue
            if ekf.step_imu(e.sample, e.at_rest) is Outcome.ACCEPTED and e.sample.t_s > gap[1]:
                s = ekf.state()
                err = s.v_ned_m_s - ground_flight.v_ned[ground_flight.index(s.t_s)]
                after.append((s.t_s, err, s.v_std_ned_m_s))
        elif ekf is not None and isinstance(e, BaroEvent):
            ekf.update_baro(e.sample)
    assert ekf is not None and ekf.counters.imu.time_reset == 1
    _, err0, sd0 = after[0]
    assert np.all(np.abs(err0) <= 3.0 * sd0), (err0, sd0)  # unsure, and says so
    late = [float(np.linalg.norm(err)) for t, err, _ in after if t > gap[1] + 2.0]
    assert max(late) < 0.15, max(late)
