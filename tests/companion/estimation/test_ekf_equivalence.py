"""The EKF against its algebra written out plainly: same states and covariances, step by step.

``Ekf`` does its IMU-rate algebra by hand (floats, preallocated arrays, closed-form small inverses)
for speed. ``Reference`` below is the filter as first written on filterpy, spelled out with dense
numpy: ``F`` built in full, ``P ← F P Fᵀ + Q`` then symmetrised, ``K = P Hᵀ S⁻¹`` with an explicit
inverse, the Joseph form ``(I − KH) P (I − KH)ᵀ + K R Kᵀ``, then the injection ``P ← G P Gᵀ``. Both
are fed the same SITL flights (``test_ekf.fly``), with the input faults, χ² rejections and gate
overrides the filter must handle; after every input the nominal state must agree to 1e-9 of its
own size (or of its sigma, for values near zero) and every covariance entry to 1e-9 of
``√(P_ii P_jj)``, and every outcome and counter exactly.

The reference knows no input checks: the faults are made here with the outcome they must have,
the reference skips them, and the filter must leave its state untouched by them.

Both take the IMU noise as configured (``ImuNoiseMode.FIXED``): measured, it only rewrites diagonal
entries of ``R`` and ``Q``, which ``test_ekf_noise`` holds to the measurement.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pytest
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2

from companion.atmosphere import isa_altitude_m, isa_pressure_pa
from companion.estimation import (
    Channel,
    Ekf,
    EkfConfig,
    ImuNoiseMode,
    Outcome,
    StateHistory,
    attitude_from_gravity,
)
from companion.geometry import GRAVITY_M_S2
from companion.measurements import BaroSample, ImuSample
from tests.companion.estimation.test_ekf import (
    AIR_PLAN,
    AutopilotEvent,
    BaroEvent,
    ImuEvent,
    Plan,
    Recording,
    fly,
)

Array = NDArray[np.float64]
N = 14
TH, BG, VEL, PD, BB, BA = slice(0, 3), slice(3, 6), slice(6, 9), 9, 10, slice(11, 14)
RECOVERY = {
    Channel.ACCEL: [6, 7, 8],
    Channel.AT_REST: [6, 7, 8, 3, 4, 5],
    Channel.BARO: [PD],
    Channel.AUTOPILOT_ATTITUDE: [0, 1, 2],
    Channel.AUTOPILOT_VELOCITY: [6, 7, 8],
}
STATE_RTOL = 1e-9
FIXED_NOISE = EkfConfig(imu_noise=ImuNoiseMode.FIXED)
COV_RTOL = 1e-9


# --- the reference algebra -----------------------------------------------------------------------


def skew(x: Array) -> Array:
    """``x×``."""
    return np.array([[0.0, -x[2], x[1]], [x[2], 0.0, -x[0]], [-x[1], x[0], 0.0]])


def qmul(p: Array, q: Array) -> Array:
    """Hamilton product."""
    pw, pv = p[0], p[1:]
    qw, qv = q[0], q[1:]
    return np.concatenate([[pw * qw - pv @ qv], pw * qv + qw * pv + np.cross(pv, qv)])


def qexp(r: Array) -> Array:
    """Unit quaternion of a rotation vector."""
    angle = float(np.linalg.norm(r))
    if angle < 2e-9:
        return np.concatenate([[1.0 - angle * angle / 8.0], 0.5 * r])
    return np.concatenate([[math.cos(angle / 2.0)], math.sin(angle / 2.0) / angle * r])


def qunit(q: Array) -> Array:
    """Normalised, scalar part non-negative."""
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0.0 else q


def qlog(q: Array) -> Array:
    """Rotation vector of a unit quaternion."""
    q = -q if q[0] < 0.0 else q
    s = float(np.linalg.norm(q[1:]))
    if s < 1e-12:
        return 2.0 * q[1:]
    return 2.0 * math.atan2(s, float(q[0])) / s * q[1:]


def rot(q: Array) -> Array:
    """Rotation matrix of a unit quaternion (body → NED)."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


class Reference:
    """The error-state EKF of ``companion.estimation.ekf``, dense and plain (no input checks)."""

    def __init__(
        self,
        c: EkfConfig,
        P0: Array,
        t0: float,
        q0: Array,
        v0: ArrayLike = (0.0, 0.0, 0.0),
        down0: float = 0.0,
    ) -> None:
        """Started where the filter starts: its initial covariance ``P0`` (checked on its own below)."""
        self.c = c
        self.t = t0
        self.q = qunit(np.asarray(q0, dtype=np.float64))
        self.bg = np.zeros(3)
        self.v = np.array(v0, dtype=np.float64)
        self.pd = down0
        self.bb = 0.0
        self.ba = np.zeros(3)
        self.w = np.zeros(3)  # the last bias-corrected rate
        self.aligned = not c.baro_align_on_first_sample
        self.P = np.array(P0)
        sigma_f2 = c.accel_noise_density_m_s2_rt_hz**2 * c.imu_rate_hz
        sigma_g2 = c.gyro_noise_density_rad_s_rt_hz**2 * c.imu_rate_hz
        self.r_accel = np.eye(2) * (sigma_f2 + c.drag_model_std_m_s2**2)
        self.r_rest = np.diag(
            [c.at_rest_velocity_std_m_s**2] * 3 + [sigma_g2] * 3 + [sigma_f2 + c.drag_model_std_m_s2**2] * 3
        )
        self.r_baro = np.array([[c.baro_noise_std_m**2]])
        self.r_att = np.diag([c.autopilot_tilt_std_rad**2] * 2 + [c.autopilot_yaw_std_rad**2])
        self.r_vel = np.eye(3) * c.autopilot_velocity_std_m_s**2
        tail = math.erfc(c.gate_sigma / math.sqrt(2.0))
        self.gate = {m: float(chi2.isf(tail, m)) for m in (1, 2, 3, 9)}
        self.run = dict.fromkeys(Channel, 0)
        self.overrides = 0
        self.counts = {ch: dict.fromkeys(Outcome, 0) for ch in Channel}
        self.history = StateHistory(
            capacity=c.history_capacity,
            max_extrapolation_s=2.0 / c.imu_rate_hz,
            max_prediction_s=c.history_max_prediction_s,
            max_gap_s=c.max_imu_gap_s,
        )
        self.history.record(self.t, self.q, np.zeros(3), self.v, self.pd)

    def vector(self) -> Array:
        """The nominal state as one vector."""
        return np.concatenate([self.q, self.bg, self.v, [self.pd, self.bb], self.ba])

    def count(self, ch: Channel, outcome: Outcome) -> Outcome:
        """Count and return."""
        self.counts[ch][outcome] += 1
        return outcome

    def process_noise(self, R: Array, dt: float) -> Array:
        """``Q`` over ``dt``."""
        c = self.c
        q = np.zeros(N)
        q[TH] = c.gyro_noise_density_rad_s_rt_hz**2
        q[BG] = c.gyro_bias_random_walk_rad_s2_rt_hz**2
        q[BB] = c.baro_bias_random_walk_m_rt_s**2
        q[BA] = [c.accel_bias_xy_random_walk_m_s3_rt_hz**2] * 2 + [c.accel_bias_random_walk_m_s3_rt_hz**2]
        Q = np.diag(q * dt)
        qv = np.array([c.horizontal_accel_noise_m_s2_rt_hz**2] * 2 + [c.accel_noise_density_m_s2_rt_hz**2])
        Q[VEL, VEL] = R @ np.diag(qv * dt) @ R.T
        return Q

    def predict(self, s: ImuSample) -> Outcome:
        """Nominal propagation and ``P ← F P Fᵀ + Q`` (the sample is known good)."""
        k = self.c.rotor_drag_1_s
        gyro, accel = np.asarray(s.gyro_frd_rad_s), np.asarray(s.accel_frd_m_s2)
        dt = s.t_s - self.t
        w = self.w = gyro - self.bg
        R = rot(self.q)
        V = R.T @ self.v
        ab = np.array([-k * V[0], -k * V[1], accel[2] - self.ba[2]])
        acc = R @ ab + np.array([0.0, 0.0, GRAVITY_M_S2])
        self.pd += self.v[2] * dt + 0.5 * acc[2] * dt * dt
        self.v = self.v + acc * dt
        self.q = qunit(qmul(self.q, qexp(w * dt)))
        F = np.eye(N)
        F[TH, TH] = rot(qexp(w * dt)).T
        F[TH, BG] = -dt * np.eye(3)
        RP = R.copy()
        RP[:, 2] = 0.0
        F[VEL, TH] = -dt * (R @ skew(ab) + k * RP @ skew(V))
        F[VEL, VEL] -= k * dt * RP @ R.T
        F[VEL, 13] = -dt * R[:, 2]
        F[PD, 8] = dt
        P = F @ self.P @ F.T + self.process_noise(R, dt)
        self.P = 0.5 * (P + P.T)
        self.t = s.t_s
        self.history.record(self.t, self.q, w, self.v, self.pd)
        return self.count(Channel.IMU, Outcome.ACCEPTED)

    def time_reset(self, t: float) -> Outcome:
        """An IMU time jump confirmed: re-anchor with the uncertainty of the time unseen (≤ 1 s)."""
        c = self.c
        unseen = min(max(t - self.t, c.max_imu_gap_s), 1.0)
        P = self.P + self.process_noise(rot(self.q), unseen)
        P[VEL, VEL] += (c.gap_accel_std_m_s2 * unseen) ** 2 * np.eye(3)
        P[TH, TH] += (c.gap_rate_std_rad_s * unseen) ** 2 * np.eye(3)
        P[PD, PD] += (abs(float(self.v[2])) * unseen + 0.5 * c.gap_accel_std_m_s2 * unseen**2) ** 2
        self.P = P
        self.t = t
        self.history.clear()
        self.history.record(t, self.q, self.w, self.v, self.pd)
        return self.count(Channel.IMU, Outcome.TIME_RESET)

    def update_accel(self, s: ImuSample) -> Outcome:
        """Drag: ``f_xy = −k (Rᵀ v)_xy + b_a,xy``."""
        k = self.c.rotor_drag_1_s
        Rt = rot(self.q).T
        V = Rt @ self.v
        y = np.asarray(s.accel_frd_m_s2)[:2] - (-k * V[:2] + self.ba[:2])
        H = np.zeros((2, N))
        H[:, TH] = -k * skew(V)[:2]
        H[:, VEL] = -k * Rt[:2]
        H[0, 11] = H[1, 12] = 1.0
        return self.fuse(Channel.ACCEL, y, H, self.r_accel)

    def update_at_rest(self, s: ImuSample) -> Outcome:
        """Landed: ``v = 0``, gyro ``= b_g``, accel ``= −g Rᵀ e3 + b_a``."""
        down = rot(self.q).T[:, 2]
        gyro, accel = np.asarray(s.gyro_frd_rad_s), np.asarray(s.accel_frd_m_s2)
        y = np.concatenate([-self.v, gyro - self.bg, accel - (-GRAVITY_M_S2 * down + self.ba)])
        H = np.zeros((9, N))
        H[0:3, VEL] = np.eye(3)
        H[3:6, BG] = np.eye(3)
        H[6:9, TH] = -GRAVITY_M_S2 * skew(down)
        H[6:9, BA] = np.eye(3)
        return self.fuse(Channel.AT_REST, y, H, self.r_rest)

    def update_baro(self, b: BaroSample) -> Outcome:
        """Baro altitude ``= −p_d(t_b) + b_baro``; the first one aligns ``b_baro``."""
        c = self.c
        lag = self.t - b.t_s
        if abs(lag) > c.max_measurement_delay_s:
            return self.count(Channel.BARO, Outcome.BAD_TIME)
        z = isa_altitude_m(b.pressure_pa, c.sea_level_pressure_pa, c.sea_level_temperature_k)
        z -= c.origin_altitude_m
        if not self.aligned:
            self.bb = z + self.pd - self.v[2] * lag
            J = np.zeros(N)
            J[PD], J[8] = 1.0, -lag
            row = J @ self.P
            self.P[BB, :] = row
            self.P[:, BB] = row
            self.P[BB, BB] = row @ J + c.baro_noise_std_m**2
            self.aligned = True
            return self.count(Channel.BARO, Outcome.ACCEPTED)
        y = np.array([z - (-(self.pd - self.v[2] * lag) + self.bb)])
        H = np.zeros((1, N))
        H[0, PD], H[0, 8], H[0, BB] = -1.0, lag, 1.0
        return self.fuse(Channel.BARO, y, H, self.r_baro)

    def past(self, t: float) -> float | None:
        """The instant a delayed measurement is compared at."""
        if abs(t - self.t) > self.c.max_measurement_delay_s:
            return None
        if t >= self.t:
            return self.t
        return t if self.history.covers(t) else None

    def update_autopilot_attitude(self, t: float, q_meas: Array) -> Outcome:
        """``log(R̂(t)ᵀ R_ap) = R_rel δθ``."""
        past = self.past(t)
        if past is None:
            return self.count(Channel.AUTOPILOT_ATTITUDE, Outcome.BAD_TIME)
        q_past, R_rel = self.q, np.eye(3)
        if past != self.t:
            q_past = qunit(np.asarray(self.history.attitude_at(past)))
            R_rel = self.history.rotation_between(past, self.t)
        conj = q_past * np.array([1.0, -1.0, -1.0, -1.0])
        y = qlog(qmul(conj, qunit(np.asarray(q_meas, dtype=np.float64))))
        H = np.zeros((3, N))
        H[:, TH] = R_rel
        return self.fuse(Channel.AUTOPILOT_ATTITUDE, y, H, self.r_att)

    def update_autopilot_velocity(self, t: float, v_meas: Array) -> Outcome:
        """The autopilot's NED velocity against the history's."""
        past = self.past(t)
        if past is None:
            return self.count(Channel.AUTOPILOT_VELOCITY, Outcome.BAD_TIME)
        v_past = self.v if past == self.t else self.history.state_at(past).v_ned_m_s
        H = np.zeros((3, N))
        H[:, VEL] = np.eye(3)
        return self.fuse(Channel.AUTOPILOT_VELOCITY, np.asarray(v_meas) - v_past, H, self.r_vel)

    def recovery_ceiling(self, i: int) -> float:
        """The most a recovery widens error state ``i``'s sigma to."""
        if i < 3:
            return self.c.recovery_attitude_std_rad
        if i < 6:
            return self.c.recovery_gyro_bias_std_rad_s
        return self.c.recovery_velocity_std_m_s if i < 9 else self.c.recovery_down_std_m

    def fuse(self, ch: Channel, y: Array, H: Array, Rm: Array) -> Outcome:
        """χ² gate (with the lock-out recovery), Joseph-form update, injection and reset."""
        P = self.P
        d2 = float(y @ np.linalg.inv(H @ P @ H.T + Rm) @ y)
        if d2 > self.gate[len(y)]:
            self.run[ch] += 1
            if self.run[ch] <= self.c.gate_override_count:
                return self.count(ch, Outcome.GATED)
            self.overrides += 1
            # widen the channel's states' sigmas toward √(d²/m) of themselves, within their ceilings,
            # then, if still beyond 1σ, take the sample as noisy as its innovation: S'' = (d'²/m) S'
            m = len(y)
            idx = RECOVERY[ch]
            ceiling = np.array([self.recovery_ceiling(i) for i in idx])
            sd = np.sqrt(np.diag(P)[idx])
            scale = np.ones(N)
            scale[idx] = np.maximum(sd, np.minimum(sd * math.sqrt(d2 / m), ceiling)) / sd
            P = P * np.outer(scale, scale)
            S = H @ P @ H.T + Rm
            d2_widened = float(y @ np.linalg.inv(S) @ y)
            if d2_widened > m:
                Rm = Rm + (d2_widened / m - 1.0) * S
        else:
            self.run[ch] = 0
        K = P @ H.T @ np.linalg.inv(H @ P @ H.T + Rm)
        dx = K @ y
        I_KH = np.eye(N) - K @ H
        P = I_KH @ P @ I_KH.T + K @ Rm @ K.T
        th = dx[TH]
        self.q = qunit(qmul(self.q, qexp(th)))
        self.bg = self.bg + dx[BG]
        self.v = self.v + dx[VEL]
        self.pd += dx[PD]
        self.bb += dx[BB]
        self.ba = self.ba + dx[BA]
        G = np.eye(N)
        G[TH, TH] = np.eye(3) - 0.5 * skew(th)
        self.P = G @ P @ G.T
        self.history._replace_latest(
            (float(self.q[0]), float(self.q[1]), float(self.q[2]), float(self.q[3])),
            (float(self.v[0]), float(self.v[1]), float(self.v[2])),
            self.pd,
        )
        return self.count(ch, Outcome.ACCEPTED)


# --- the scenarios -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Step:
    """One input; ``expect`` set for a fault the reference must not see (its outcome is known)."""

    event: ImuEvent | BaroEvent | AutopilotEvent
    expect: Outcome | None = None
    reset: bool = False  # an IMU sample confirming a time jump


def shifted(e: ImuEvent | BaroEvent | AutopilotEvent, dt: float) -> ImuEvent | BaroEvent | AutopilotEvent:
    """The event ``dt`` later."""
    if isinstance(e, ImuEvent):
        return ImuEvent(dataclasses.replace(e.sample, t_s=e.sample.t_s + dt), e.at_rest)
    if isinstance(e, BaroEvent):
        return BaroEvent(dataclasses.replace(e.sample, t_s=e.sample.t_s + dt))
    return AutopilotEvent(e.t_s + dt, e.q_body_to_ned, e.v_ned_m_s)


def imu_with(e: ImuEvent, gyro: object = None, accel: object = None, t_s: float | None = None) -> ImuEvent:
    """An IMU event with fields replaced."""
    s = e.sample
    return ImuEvent(
        ImuSample(
            s.t_s if t_s is None else t_s,
            s.gyro_frd_rad_s if gyro is None else gyro,  # type: ignore[arg-type]
            s.accel_frd_m_s2 if accel is None else accel,  # type: ignore[arg-type]
        ),
        e.at_rest,
    )


def ground_steps(rec: Recording) -> list[Step]:
    """At rest, take-off, climb and hover, with every kind of fault and gate episode (by IMU index)."""
    steps: list[Step] = []
    shift = 0.0
    k = 0  # IMU samples so far (200 Hz)
    baro_faults_done = False
    for e in rec.events:
        if not isinstance(e, ImuEvent | BaroEvent):
            continue
        if isinstance(e, BaroEvent):
            b = e.sample
            t = b.t_s
            if 9.0 < t < 9.4:  # 8 m off: gated, then the recovery fuses (and again once it ends)
                b = dataclasses.replace(b, pressure_pa=b.pressure_pa - 96.0)
            steps.append(Step(shifted(BaroEvent(b), shift)))
            if t > 7.0 and not baro_faults_done:
                baro_faults_done = True
                steps.append(
                    Step(BaroEvent(dataclasses.replace(b, pressure_pa=math.nan)), Outcome.NON_FINITE)
                )
                steps.append(Step(BaroEvent(dataclasses.replace(b, pressure_pa=-5.0)), Outcome.OUT_OF_RANGE))
            continue
        k += 1
        s = e.sample
        if k == 400:  # at rest: a NaN gyro instead of the sample (the next one spans two periods)
            steps.append(Step(imu_with(e, gyro=np.array([math.nan, 0.0, 0.0])), Outcome.NON_FINITE))
        elif k == 1500:  # in flight: one 3 g spike on accel x (gated once)
            steps.append(Step(imu_with(e, accel=s.accel_frd_m_s2 + np.array([30.0, 0.0, 0.0]))))
        elif 1600 <= k < 1620:  # 0.3 g on accel y for 0.1 s: gated, then recovered
            steps.append(Step(imu_with(e, accel=s.accel_frd_m_s2 + np.array([0.0, 3.0, 0.0]))))
        elif k == 2200:  # an IMU time jump of 3 s: rejected once, confirmed by the next sample
            shift = 3.0
            steps.append(Step(shifted(e, shift), Outcome.BAD_TIME))
        elif k == 2201:
            steps.append(Step(shifted(e, shift), Outcome.TIME_RESET, reset=True))
        else:
            steps.append(Step(shifted(e, shift)))
        if k == 1200:  # a malformed sample, one beyond range, an impossible jump, the same instant
            steps.append(Step(imu_with(e, gyro=np.zeros(2)), Outcome.MALFORMED))
            steps.append(Step(imu_with(e, accel=np.array([1e4, 0.0, -9.8])), Outcome.OUT_OF_RANGE))
            glitch = s.gyro_frd_rad_s + np.array([0.0, 30.0, 0.0])
            steps.append(Step(imu_with(e, gyro=glitch, t_s=s.t_s + 0.0025), Outcome.OUT_OF_RANGE))
            steps.append(Step(imu_with(e), Outcome.BAD_TIME))
    return steps


def run_both(
    config: EkfConfig,
    steps: Sequence[Step],
    start: tuple[float, Array, Array, float] | None,
    separate: bool,
) -> tuple[float, float, Ekf, Reference]:
    """Feed both filters; the largest state and covariance deviations (relative, as the docstring)."""
    ekf: Ekf | None = None
    ref: Reference | None = None
    if start is not None:
        t0, q0, v0, d0 = start
        ekf = Ekf(config, t0, q0, v0_ned_m_s=v0, down0_m=d0)
        ref = Reference(config, ekf.state().covariance, t0, q0, v0, d0)
    worst_x = worst_p = 0.0
    for st in steps:
        e = st.event
        if ekf is None or ref is None:
            if isinstance(e, ImuEvent):
                q0 = attitude_from_gravity(e.sample.accel_frd_m_s2, 0.0)
                ekf = Ekf(config, e.sample.t_s, q0)
                ref = Reference(config, ekf.state().covariance, e.sample.t_s, q0)
            continue
        before = ekf.state()
        if isinstance(e, ImuEvent):
            if separate:
                got = ekf.predict(e.sample)
                if got is Outcome.ACCEPTED:
                    (ekf.update_at_rest if e.at_rest else ekf.update_accel)(e.sample)
            else:
                got = ekf.step_imu(e.sample, e.at_rest)
            if st.reset:
                want = ref.time_reset(e.sample.t_s)
            elif st.expect is not None:
                want = ref.count(Channel.IMU, st.expect)
            else:
                want = ref.predict(e.sample)
                (ref.update_at_rest if e.at_rest else ref.update_accel)(e.sample)
        elif isinstance(e, BaroEvent):
            got = ekf.update_baro(e.sample)
            want = ref.update_baro(e.sample) if st.expect is None else ref.count(Channel.BARO, st.expect)
        else:
            got = ekf.update_autopilot_attitude(e.t_s, e.q_body_to_ned)
            want = ref.update_autopilot_attitude(e.t_s, e.q_body_to_ned)
            assert got is want
            got = ekf.update_autopilot_velocity(e.t_s, e.v_ned_m_s)
            want = ref.update_autopilot_velocity(e.t_s, e.v_ned_m_s)
        assert got is want, (e, got, want)
        s = ekf.state()
        if st.expect is not None and not st.reset:  # a fault leaves no trace at all
            assert np.array_equal(s.covariance, before.covariance)
            assert np.array_equal(s.q_body_to_ned, before.q_body_to_ned)
            assert s.down_m == before.down_m
        x = np.concatenate(
            [
                s.q_body_to_ned,
                s.gyro_bias_frd_rad_s,
                s.v_ned_m_s,
                [s.down_m, s.baro_bias_m],
                s.accel_bias_frd_m_s2,
            ]
        )
        xr = ref.vector()
        sd = np.sqrt(np.diag(ref.P))
        floor = np.concatenate([[1.0] * 4, sd[3:]])  # quaternion: unit scale; the rest: its sigma
        worst_x = max(worst_x, float(np.max(np.abs(x - xr) / np.maximum(np.abs(xr), floor))))
        worst_p = max(worst_p, float(np.max(np.abs(s.covariance - ref.P) / np.outer(sd, sd))))
        assert ekf.t_s == ref.t
    assert ekf is not None and ref is not None
    return worst_x, worst_p, ekf, ref


def assert_counters_match(ekf: Ekf, ref: Reference) -> None:
    """Every channel's counts and the gate overrides, exactly."""
    c = ekf.counters
    for ch in Channel:
        got = dataclasses.asdict(getattr(c, ch.value))
        assert got == {o.value: n for o, n in ref.counts[ch].items()}, ch
    assert c.gate_overrides == ref.overrides


@pytest.fixture(scope="module")
def ground() -> Recording:
    """14 s of the ground-start flight (seed 0): at rest, take-off, climb, hover, cruise start."""
    return fly(Plan(duration_s=14.0), seed=0)


@pytest.fixture(scope="module")
def air() -> Recording:
    """6 s of the air-start flight (seed 1) with the autopilot's attitude and velocity."""
    return fly(dataclasses.replace(AIR_PLAN, duration_s=6.0), seed=1, autopilot=True)


@pytest.mark.slow
@pytest.mark.parametrize("separate", [False, True], ids=["step_imu", "predict_then_update"])
def test_that_the_filter_matches_the_plain_algebra_through_faults_gates_and_overrides(
    ground: Recording, separate: bool
) -> None:
    config = dataclasses.replace(FIXED_NOISE, gate_override_count=4)
    steps = ground_steps(ground)
    worst_x, worst_p, ekf, ref = run_both(config, steps, None, separate)
    assert worst_x < STATE_RTOL, worst_x
    assert worst_p < COV_RTOL, worst_p
    assert_counters_match(ekf, ref)
    c = ekf.counters
    # the sequence did exercise what it is for
    assert c.accel.accepted > 1000 and c.at_rest.accepted > 900 and c.baro.accepted > 300
    assert c.accel.gated >= 5 and c.baro.gated >= 4 and c.gate_overrides >= 2
    assert (c.imu.time_reset, c.imu.non_finite, c.imu.malformed, c.imu.out_of_range) == (1, 1, 1, 2)
    assert (c.baro.non_finite, c.baro.out_of_range) == (1, 1)
    t = ekf.t_s - 0.1
    assert np.allclose(ekf.history.attitude_at(t), ref.history.attitude_at(t), rtol=0.0, atol=1e-12)


@pytest.mark.slow
def test_that_the_autopilot_fusions_match_the_plain_algebra(air: Recording) -> None:
    config = dataclasses.replace(FIXED_NOISE, fuse_autopilot_attitude=True, fuse_autopilot_velocity=True)
    start = (0.0, air.q[0], air.v_ned[0], float(air.down_m[0]))
    steps = [Step(e) for e in air.events if isinstance(e, ImuEvent | BaroEvent | AutopilotEvent)]
    worst_x, worst_p, ekf, ref = run_both(config, steps, start, separate=False)
    assert worst_x < STATE_RTOL, worst_x
    assert worst_p < COV_RTOL, worst_p
    assert_counters_match(ekf, ref)
    assert ekf.counters.autopilot_attitude.accepted > 250
    assert ekf.counters.autopilot_velocity.accepted > 250


@pytest.mark.slow
def test_that_the_at_rest_lock_out_recovery_matches_the_plain_algebra(ground: Recording) -> None:
    """On the ground believing it moves at 1.5 m/s: 100 gated, then the recovery (9-row updates)."""
    k0 = 400
    start = (float(ground.t_s[k0]), ground.q[k0], np.array([1.5, 0.0, 0.0]), 0.0)
    t0 = start[0]
    steps = [
        Step(e)
        for e in ground.events
        if isinstance(e, ImuEvent | BaroEvent) and t0 < e.sample.t_s <= t0 + 1.0
    ]
    worst_x, worst_p, ekf, ref = run_both(FIXED_NOISE, steps, start, separate=False)
    assert worst_x < STATE_RTOL, worst_x
    assert worst_p < COV_RTOL, worst_p
    assert_counters_match(ekf, ref)
    assert ekf.counters.at_rest.gated == 100 and ekf.counters.gate_overrides >= 1


@pytest.mark.parametrize("align", [True, False], ids=["baro-aligned", "baro-bias-given"])
def test_that_the_filter_starts_with_the_configured_sigmas_on_the_diagonal(align: bool) -> None:
    """θ (tilt, tilt, yaw), b_g, v, p_d, b_baro, b_a: the defaults' sigmas squared, uncorrelated; b_baro's
    is the first sample's to set when aligned on it."""
    config = EkfConfig(baro_align_on_first_sample=align, imu_noise=ImuNoiseMode.FIXED)
    P = Ekf(config, 0.0, np.array([1.0, 0.0, 0.0, 0.0])).state().covariance
    sigmas = [math.radians(2.0)] * 2 + [math.radians(0.1)] + [5e-3] * 3 + [0.05] * 3 + [0.01]
    sigmas += [0.0 if align else 0.5] + [0.2] * 3
    np.testing.assert_allclose(P, np.diag(np.square(sigmas)), rtol=1e-15, atol=0.0)


def test_that_a_baro_sample_before_alignment_sets_the_bias_as_the_plain_algebra() -> None:
    """The first baro sample (30 ms old, while climbing) aligns ``b_baro`` and its covariance row."""
    config = FIXED_NOISE
    q0 = np.array([1.0, 0.0, 0.0, 0.0])
    ekf = Ekf(config, 0.0, q0, v0_ned_m_s=(0.0, 0.0, -1.0), down0_m=-2.0)
    ref = Reference(config, ekf.state().covariance, 0.0, q0, (0.0, 0.0, -1.0), -2.0)
    f = np.array([0.0, 0.0, -GRAVITY_M_S2])
    for i in range(1, 11):
        s = ImuSample(i / 200.0, np.array([1e-3, -2e-3, 5e-3]), f + 1e-3 * i)
        assert ekf.step_imu(s) is ref.predict(s)
        ref.update_accel(s)
    b = BaroSample(ekf.t_s - 0.03, isa_pressure_pa(2.1), 15.0)
    assert ekf.update_baro(b) is ref.update_baro(b) is Outcome.ACCEPTED
    est = ekf.state()
    assert est.baro_bias_m == pytest.approx(ref.bb, rel=1e-12)
    sd = np.sqrt(np.diag(ref.P))
    assert float(np.max(np.abs(est.covariance - ref.P) / np.outer(sd, sd))) < COV_RTOL


def test_that_a_non_finite_covariance_makes_every_update_numerical_and_leaves_the_state() -> None:
    """The one path no flight reaches: ``S`` non-finite, so the update is refused and counted."""
    ekf = Ekf(FIXED_NOISE, 0.0, np.array([1.0, 0.0, 0.0, 0.0]))
    s = ImuSample(0.005, np.zeros(3), np.array([0.0, 0.0, -GRAVITY_M_S2]))
    baro = BaroSample(0.005, isa_pressure_pa(0.0), 15.0)
    assert ekf.step_imu(s) is Outcome.ACCEPTED
    assert ekf.update_baro(baro) is Outcome.ACCEPTED  # the alignment
    ekf._kf.P[1, 1] = math.inf
    before = ekf.state()
    with np.errstate(invalid="ignore", over="ignore"):
        outcomes = [ekf.update_accel(s), ekf.update_baro(baro), ekf.update_at_rest(s)]
    assert outcomes == [Outcome.NUMERICAL] * 3
    after = ekf.state()
    assert np.array_equal(after.covariance, before.covariance)
    assert np.array_equal(after.q_body_to_ned, before.q_body_to_ned)
    assert np.array_equal(after.v_ned_m_s, before.v_ned_m_s)
    c = ekf.counters
    assert (c.accel.numerical, c.baro.numerical, c.at_rest.numerical) == (1, 1, 1)
