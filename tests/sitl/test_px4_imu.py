"""The emulated PX4's IMU and attitude streams as real PX4 SIH sends them: HIGHRES_IMU corrected by PX4's
bias estimate (a residual offset left), ATTITUDE_QUATERNION and ATTITUDE off the truth by EKF2's error."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from companion.geometry import euler_to_rotation, quat_to_rotation, rotation_to_euler
from sitl.px4 import Px4Autopilot
from sitl.sensors import Imu, ImuPreset, imu_preset
from tests import px4_sih
from tests.sitl.mavlink_clients import HOVER, Client
from tests.sitl.test_sensors import noiseless

# the first SIH flight's EKF2 attitude error (roll, pitch, yaw)
SIH_ERROR_RAD = tuple(math.radians(a) for a in px4_sih.HOVER_ATTITUDE_ERROR_DEG[0])


def messages(ap: Px4Autopilot, imu: Imu | None, duration_s: float, mtype: str) -> list[Any]:
    """The ``mtype`` messages the hovering autopilot sends over ``duration_s``, fed ``imu``'s samples."""
    client = Client()
    out: list[Any] = []
    for k in range(round(duration_s * 200.0)):  # the autopilot's loop at the IMU's 200 Hz
        t = k / 200.0
        truth = replace(HOVER, t_s=t)
        sample = imu.sample(truth, 1.0) if imu is not None else None
        out += [m for m in client.decode(ap.outgoing(t, truth, sample, None)) if m.get_type() == mtype]
    return out


def test_that_highres_imu_carries_the_residual_offset_of_px4s_bias_correction() -> None:
    """On the wire: HIGHRES_IMU is the true specific force plus SIH's residual (float32), every message."""
    params = noiseless(imu_preset(ImuPreset.PX4_SIH))
    ap = Px4Autopilot(boot_t_s=-10.0)
    got = messages(ap, Imu(params, np.random.default_rng(0)), 1.0, "HIGHRES_IMU")
    assert len(got) >= 45  # PX4's default 50 Hz
    expected = HOVER.specific_force_frd_m_s2 + np.array(px4_sih.HOVER_ACCEL_RESIDUAL_FRD_M_S2)
    for m in got:
        assert (m.xacc, m.yacc, m.zacc) == pytest.approx(tuple(expected), abs=1e-5)
        assert (m.xgyro, m.ygyro, m.zgyro) == pytest.approx((0.0, 0.0, 0.0), abs=1e-7)


def test_that_highres_imu_of_the_sih_preset_is_as_noisy_as_real_sih_per_axis() -> None:
    """The per-axis spread on the wire is the preset's (y the noisiest, as on SIH), within sampling error."""
    params = imu_preset(ImuPreset.PX4_SIH)
    ap = Px4Autopilot(boot_t_s=-10.0)
    got = messages(ap, Imu(params, np.random.default_rng(3)), 20.0, "HIGHRES_IMU")
    accel = np.array([(m.xacc, m.yacc, m.zacc) for m in got])
    _, accel_std = params.std_per_sample(1.0)
    n = len(accel)
    assert np.all(np.abs(accel.std(axis=0) / accel_std - 1.0) < 4.0 / math.sqrt(2.0 * n))
    bound = 4.0 * accel_std / math.sqrt(n)
    assert np.all(
        np.abs(accel.mean(axis=0) - HOVER.specific_force_frd_m_s2 - params.accel_offset_frd_m_s2) < bound
    )


@pytest.mark.parametrize("error_rad", [(0.0, 0.0, 0.0), SIH_ERROR_RAD])
def test_that_the_attitude_streams_are_off_the_truth_by_ekf2s_error(
    error_rad: tuple[float, float, float],
) -> None:
    """ATTITUDE_QUATERNION and ATTITUDE report R_err · R_true; without an error, the truth."""
    ap = Px4Autopilot(boot_t_s=-10.0, attitude_error_rpy_rad=error_rad)
    R_true = quat_to_rotation(HOVER.q_body_to_ned)
    quats = messages(ap, None, 0.5, "ATTITUDE_QUATERNION")
    assert quats
    for m in quats:
        R_err = quat_to_rotation(np.array([m.q1, m.q2, m.q3, m.q4])) @ R_true.T
        assert rotation_to_euler(R_err) == pytest.approx(error_rad, abs=1e-6)
    ap = Px4Autopilot(boot_t_s=-10.0, attitude_error_rpy_rad=error_rad)
    eulers = messages(ap, None, 0.5, "ATTITUDE")
    assert eulers
    for m in eulers:
        R_err = euler_to_rotation(m.roll, m.pitch, m.yaw) @ R_true.T
        assert rotation_to_euler(R_err) == pytest.approx(error_rad, abs=1e-6)


def test_that_both_shells_build_the_emulated_px4_with_the_scenario_s_attitude_error() -> None:
    from sitl.lockstep import lockstep_autopilot
    from sitl.scenario import scenario_from_dict
    from sitl.serve import make_autopilot
    from tests.sitl.test_scenario_imu import flat_floor

    error_deg = px4_sih.HOVER_ATTITUDE_ERROR_DEG[0]
    scenario = scenario_from_dict(
        flat_floor(autopilot={"flavour": "px4", "attitude_error_deg": list(error_deg)})
    )
    rng = np.random.default_rng(0)
    R_true = quat_to_rotation(HOVER.q_body_to_ned)
    for ap in (lockstep_autopilot(scenario, rng), make_autopilot(scenario, -10.0, rng)):
        assert isinstance(ap, Px4Autopilot)
        [m, *_] = messages(ap, None, 0.1, "ATTITUDE_QUATERNION")
        R_err = quat_to_rotation(np.array([m.q1, m.q2, m.q3, m.q4])) @ R_true.T
        assert rotation_to_euler(R_err) == pytest.approx(SIH_ERROR_RAD, abs=1e-6)
