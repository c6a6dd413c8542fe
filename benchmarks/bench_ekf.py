"""Cost of the EKF's steps and of the state-history queries (µs per call, median and p90).

Run ``python -m benchmarks.bench_ekf`` (or this file). Not a test: it prints figures only. The
inputs are a seeded synthetic cruise (0.5 m/s, 1° of pitch, a slow yaw, sensor noise as the SITL's
defaults) with 200 Hz IMU and 50 Hz baro, and a landed vehicle for the at-rest update; each call
is timed on its own, in the order a shell makes them.

It also times the EKF's part of one camera period as the pipeline has it (25 Hz frames, 200 Hz
IMU: 8 ``step_imu`` then one ``update_baro``), median and p99 over ``_PERIODS`` periods of the same
cruise; ``time_period`` takes the filter class, so another implementation can be timed beside
this one in the same process.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np

from companion.atmosphere import isa_pressure_pa
from companion.estimation import Ekf, EkfConfig
from companion.geometry import GRAVITY_M_S2, euler_to_quat
from companion.measurements import BaroSample, ImuSample

_SAMPLES = 4000
_WARMUP = 200
_PERIODS = 2000
_IMU_PER_PERIOD = 8  # 200 Hz IMU, 25 Hz frames


def _timed(fn: Callable[[], object], out: list[float]) -> None:
    """Call ``fn`` once, appending its wall time in µs to ``out``."""
    t0 = time.perf_counter()
    fn()
    out.append((time.perf_counter() - t0) * 1e6)


def _summary(name: str, us: list[float]) -> str:
    """One line: median and 90th percentile."""
    us = sorted(us[_WARMUP:] if len(us) > 2 * _WARMUP else us)
    return f"{name:34s} {statistics.median(us):8.1f} {us[int(0.9 * (len(us) - 1))]:8.1f}"


def _cruise_period_inputs(periods: int) -> list[tuple[list[ImuSample], BaroSample]]:
    """``periods`` camera periods of the cruise: 8 IMU samples and the baro sample of each."""
    rng = np.random.default_rng(1)
    pitch = math.radians(-1.1)
    f_true = np.array([-0.39 * 0.5, 0.0, -GRAVITY_M_S2 / math.cos(pitch)])
    sigma_g = 4.9e-5 * math.sqrt(200.0)
    sigma_a = 6.9e-4 * math.sqrt(200.0)
    out = []
    for j in range(periods):
        imu = []
        for i in range(j * _IMU_PER_PERIOD + 1, (j + 1) * _IMU_PER_PERIOD + 1):
            gyro = np.array([0.0, 0.0, math.radians(2.0)]) + rng.normal(0.0, sigma_g, 3) + 1e-3
            imu.append(ImuSample(i / 200.0, gyro, f_true + rng.normal(0.0, sigma_a, 3)))
        t = imu[-1].t_s
        out.append((imu, BaroSample(t - 0.01, isa_pressure_pa(3.0) + float(rng.normal(0.0, 1.2)), 15.0)))
    return out


def time_period(ekf_class: Any = Ekf, config_class: Any = EkfConfig, periods: int = _PERIODS) -> list[float]:
    """µs per camera period (8 ``step_imu`` and an ``update_baro``) of the cruise, one per period."""
    pitch = math.radians(-1.1)
    ekf = ekf_class(
        config_class(), 0.0, euler_to_quat(0.0, pitch, 0.0), v0_ned_m_s=(0.5, 0.0, 0.0), down0_m=-3.0
    )
    us: list[float] = []
    clock = time.perf_counter
    for imu, baro in _cruise_period_inputs(periods):
        t0 = clock()
        for s in imu:
            ekf.step_imu(s)
        ekf.update_baro(baro)
        us.append((clock() - t0) * 1e6)
    return us


def period_summary(name: str, us: list[float]) -> str:
    """One line: median and 99th percentile of a period's cost (after the warm-up)."""
    us = sorted(us[_WARMUP // _IMU_PER_PERIOD :])
    return f"{name:34s} {statistics.median(us):8.1f} {us[int(0.99 * (len(us) - 1))]:8.1f}"


def main() -> None:
    """Print µs per predict, per update of each kind and per history query, and per camera period."""
    rng = np.random.default_rng(0)
    pitch = math.radians(-1.1)
    yaw_rate = math.radians(2.0)
    k = 0.39
    v_body = np.array([0.5, 0.0, 0.0])
    f_true = np.array([-k * v_body[0], 0.0, -GRAVITY_M_S2 / math.cos(pitch)])
    sigma_g = 4.9e-5 * math.sqrt(200.0)
    sigma_a = 6.9e-4 * math.sqrt(200.0)
    config = EkfConfig(fuse_autopilot_attitude=True, fuse_autopilot_velocity=True)
    ekf = Ekf(config, 0.0, euler_to_quat(0.0, pitch, 0.0), v0_ned_m_s=(0.5, 0.0, 0.0), down0_m=-3.0)
    # µs per call of each, in the order printed
    us: dict[str, list[float]] = {
        name: []
        for name in (
            "predict (IMU, 200 Hz)",
            "update_accel (drag, 200 Hz)",
            "update_at_rest (9 rows)",
            "update_baro (50 Hz)",
            "update_autopilot_attitude",
            "update_autopilot_velocity",
            "state() snapshot",
            "history.attitude_at",
            "history.rotation_between",
            "history.predict (+30 ms)",
        )
    }
    predict, accel, rest, baro, att, vel, state, attitude_at, rotation, forward = us.values()
    for i in range(1, _SAMPLES + 1):
        t = i / 200.0
        gyro = np.array([0.0, 0.0, yaw_rate]) + rng.normal(0.0, sigma_g, 3) + 1e-3
        acc = f_true + rng.normal(0.0, sigma_a, 3)
        s = ImuSample(t, gyro, acc)
        _timed(partial(ekf.predict, s), predict)
        _timed(partial(ekf.update_accel, s), accel)
        if i % 4 == 0:
            b = BaroSample(t - 0.01, isa_pressure_pa(3.0) + float(rng.normal(0.0, 1.2)), 15.0)
            _timed(partial(ekf.update_baro, b), baro)
        if i % 4 == 2 and i > 8:
            q = ekf.history.attitude_at(t - 0.02)
            _timed(partial(ekf.update_autopilot_attitude, t - 0.02, q), att)
            v = ekf.history.state_at(t - 0.02).v_ned_m_s
            _timed(partial(ekf.update_autopilot_velocity, t - 0.02, v), vel)
        if i % 8 == 0:
            _timed(ekf.state, state)
    landed = Ekf(config, 0.0, np.array([1.0, 0.0, 0.0, 0.0]))
    for i in range(1, 2001):
        s = ImuSample(
            i / 200.0,
            rng.normal(0.0, sigma_g, 3) + 1e-3,
            np.array([0.0, 0.0, -GRAVITY_M_S2]) + rng.normal(0.0, sigma_a, 3),
        )
        landed.predict(s)
        _timed(partial(landed.update_at_rest, s), rest)
    h = ekf.history
    t_now = ekf.t_s
    for j in range(2000):
        t_e = t_now - 0.04 - 1e-4 * (j % 100)
        _timed(partial(h.attitude_at, t_e), attitude_at)
        _timed(partial(h.rotation_between, t_e - 0.04, t_e), rotation)
        _timed(partial(h.predict, t_now + 0.03), forward)
    print(f"{'EKF step (µs per call)':34s} {'median':>8s} {'p90':>8s}")
    for name, samples in us.items():
        print(_summary(name, samples))
    per_imu = statistics.median(predict) + statistics.median(accel)
    print(
        f"per IMU sample (predict + accel): {per_imu:.0f} µs, {per_imu * 200 / 1e4:.1f} % of a core at 200 Hz"
    )
    print(f"{'EKF camera period (µs)':34s} {'median':>8s} {'p99':>8s}")
    print(period_summary("8 step_imu + update_baro (25 Hz)", time_period()))


if __name__ == "__main__":
    main()
