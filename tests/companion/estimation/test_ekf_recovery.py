"""The gate's lock-out recovery (a forced re-fusion) cannot throw the state anywhere, whatever the sample.

Issue 19, finding 3: with a real airframe's accelerometer noise, the forced re-fusion after 100 gated
drag samples widened the velocity sigmas by the innovation, the vertical one too (which the drag
does not observe), and sent v_D to −133 m/s with a sigma of 755 m/s within 40 ms.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from hypothesis import event, given, settings
from hypothesis import strategies as st

from companion.estimation import Ekf, EkfConfig, EkfState, ImuNoiseMode
from companion.estimation.ekf import implausibility, recovery_std_ceilings
from companion.estimation.state_history import quat_conj, quat_log, quat_mul
from companion.geometry import GRAVITY_M_S2
from companion.measurements import BaroSample, ImuSample

SIH_ACCEL_NOISE_M_S2 = np.array([0.5, 1.7, 1.4])  # PX4 SIH armed, per sample (x, y, z)
VEL = slice(6, 9)
SLACK = 1.0 + 1e-6


def attitude_change_rad(a: EkfState, b: EkfState) -> np.ndarray:
    """The body-axes rotation vector from ``a``'s attitude to ``b``'s."""
    qa = tuple(float(x) for x in a.q_body_to_ned)
    qb = tuple(float(x) for x in b.q_body_to_ned)
    return np.array(quat_log(quat_mul(quat_conj(qa), qb)))  # type: ignore[arg-type]


@settings(max_examples=60, deadline=None)
@given(
    noise_scale=st.floats(0.0, 3.0),
    offset_xy_m_s2=st.tuples(st.floats(-40.0, 40.0), st.floats(-40.0, 40.0)),
    override_after=st.integers(2, 30),
    v0_std_m_s=st.floats(0.01, 3.0),
    seed=st.integers(0, 2**16),
)
def test_that_a_forced_refusion_moves_no_state_beyond_root_m_of_its_widened_sigma(
    noise_scale: float,
    offset_xy_m_s2: tuple[float, float],
    override_after: int,
    v0_std_m_s: float,
    seed: int,
) -> None:
    config = replace(EkfConfig(), gate_override_count=override_after, initial_velocity_std_m_s=v0_std_m_s)
    ceiling = recovery_std_ceilings(config)
    ekf = Ekf(config, 0.0, (1.0, 0.0, 0.0, 0.0))
    rng = np.random.default_rng(seed)
    offset = np.array([*offset_xy_m_s2, 0.0])
    forced = 0
    for i in range(1, 160):
        accel = (
            np.array([0.0, 0.0, -GRAVITY_M_S2])
            + offset
            + noise_scale * SIH_ACCEL_NOISE_M_S2 * rng.normal(size=3)
        )
        imu = ImuSample(i / 200.0, rng.normal(0.0, 7e-4, 3), accel)
        ekf.predict(imu)
        before, overrides = ekf.state(), ekf.counters.gate_overrides
        ekf.update_accel(imu)
        after = ekf.state()
        if ekf.counters.gate_overrides == overrides:
            continue
        forced += 1
        sd_v = before.v_std_ned_m_s
        widened_v = np.maximum(sd_v, ceiling[VEL])  # the most a recovery widens a velocity sigma to
        # |δx_i| ≤ σ'_i √m (m = 2 rows): the velocity by its widened sigma, the rest by their own
        assert np.all(np.abs(after.v_ned_m_s - before.v_ned_m_s) <= math.sqrt(2.0) * widened_v * SLACK)
        assert abs(after.down_m - before.down_m) <= math.sqrt(2.0) * before.down_std_m * SLACK + 1e-12
        dtheta = np.abs(attitude_change_rad(before, after))
        assert np.all(dtheta <= math.sqrt(2.0) * before.attitude_std_rad * SLACK + 1e-12)
        # and a fusion only narrows: no velocity sigma ends above what the recovery widened it to
        # (the attitude's are left out: the reset to the corrected attitude turns their axes a little)
        assert np.all(after.v_std_ned_m_s <= widened_v * SLACK)
    event(f"forced re-fusions: {'none' if forced == 0 else 'some'}")


def test_that_the_finding_replayed_on_the_filter_stays_within_the_airframe() -> None:
    """Hover with SIH's accelerometer noise and a barometer, the filter believing the datasheet's
    noise (as in the finding; measured, the noise is no longer gated): many forced re-fusions, none
    throwing the state (the finding: −133 m/s within 40 ms of the first)."""
    ekf = Ekf(EkfConfig(imu_noise=ImuNoiseMode.FIXED), 0.0, (1.0, 0.0, 0.0, 0.0))
    rng = np.random.default_rng(0)
    worst_speed = worst_vd_std = 0.0
    for i in range(1, 200 * 20):
        t = i / 200.0
        accel = np.array([0.0, 0.0, -GRAVITY_M_S2]) + SIH_ACCEL_NOISE_M_S2 * rng.normal(size=3)
        ekf.step_imu(ImuSample(t, rng.normal(0.0, 7e-4, 3), accel))
        if i % 4 == 0:  # 50 Hz, 1.5 m up
            ekf.update_baro(BaroSample(t, 101325.0 - 12.0 * 1.5 + rng.normal(0.0, 1.2), 15.0))
        s = ekf.state()
        assert implausibility(s, ekf.config) is None, (t, s.v_ned_m_s, s.v_std_ned_m_s)
        worst_speed = max(worst_speed, float(np.linalg.norm(s.v_ned_m_s)))
        worst_vd_std = max(worst_vd_std, float(s.v_std_ned_m_s[2]))
    assert ekf.counters.gate_overrides > 10  # the recovery was exercised, again and again
    assert worst_vd_std <= EkfConfig().recovery_velocity_std_m_s * SLACK
