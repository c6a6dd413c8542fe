"""The EKF on the IMU stream of the real PX4 SIH (recorded, ``data/px4_sih_hover_imu.csv``).

Ten seconds of HIGHRES_IMU as PX4 streams it by default (50 Hz, corrected by PX4's own bias
estimate), armed, holding 2.4 m after a take-off, with the attitude and the velocity PX4 reported
beside each sample. Issue 19, finding 3: a filter that believes the datasheet's noise rejects
nearly every drag update on this stream.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.estimation import Ekf, EkfConfig, ImuNoiseEstimator, ImuNoiseMode
from companion.measurements import BaroSample, ImuSample

DATA = Path(__file__).parent / "data" / "px4_sih_hover_imu.csv"


def recorded() -> dict[str, np.ndarray]:
    """The recording's columns by name."""
    lines = [ln for ln in DATA.read_text().splitlines() if not ln.startswith("#")]
    names = lines[0].split(",")
    values = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]])
    return {name: values[:, i] for i, name in enumerate(names)}


@pytest.fixture(scope="module")
def sih() -> dict[str, np.ndarray]:
    return recorded()


def test_that_the_real_streams_noise_is_white_and_measured_as_its_spread(sih: dict[str, np.ndarray]) -> None:
    """Per axis, the second differences read the spread about the hover's mean to within 20 % (the
    vehicle still slowing from its take-off moves x a little): the noise is white at 50 Hz, and it is
    SIH's vibration, ~1 m/s² per sample, not the datasheet's 0.01."""
    est = ImuNoiseEstimator(time_constant_s=1.0)
    t = sih["t_s"]
    for i in range(len(t)):
        gyro = (sih["gx"][i], sih["gy"][i], sih["gz"][i])
        accel = (sih["ax"][i], sih["ay"][i], sih["az"][i])
        est.add(gyro, accel, float(t[i] - t[i - 1]) if i else 0.0, at_rest=False)
    noise = est.estimate()
    assert noise.sample_interval_s == pytest.approx(0.02, rel=0.02)
    spread = np.array([np.std(sih[a]) for a in ("ax", "ay", "az")])
    np.testing.assert_allclose(noise.accel_std_frd_m_s2, spread, rtol=0.2)
    assert min(noise.accel_std_frd_m_s2) >= 0.3


@pytest.mark.parametrize("mode", [ImuNoiseMode.ESTIMATED, ImuNoiseMode.FIXED])
def test_that_on_the_real_stream_the_drag_update_passes_its_gate_once_the_noise_is_measured(
    sih: dict[str, np.ndarray], mode: ImuNoiseMode
) -> None:
    """Started on PX4's attitude and velocity, fed its attitude and barometer as the companion is:
    with the noise measured, the first samples aside, the drag update passes its gate as a
    consistent filter's does (5 sigma); with the datasheet's, nine in ten are rejected."""
    config = EkfConfig(imu_noise=mode, fuse_autopilot_attitude=True)
    t = sih["t_s"]
    q = np.column_stack([sih["qw"], sih["qx"], sih["qy"], sih["qz"]])
    v = np.column_stack([sih["vn"], sih["ve"], sih["vd"]])
    ekf = Ekf(config, float(t[0]), q[0], v0_ned_m_s=v[0])
    for i in range(1, len(t)):
        gyro = [sih[g][i] for g in ("gx", "gy", "gz")]
        ekf.step_imu(ImuSample(float(t[i]), gyro, [sih[a][i] for a in ("ax", "ay", "az")]))
        ekf.update_baro(BaroSample(float(t[i]), 100.0 * float(sih["pressure_hpa"][i]), 15.0))
        ekf.update_autopilot_attitude(float(t[i]), q[i])
    counts = ekf.counters.accel
    assert counts.accepted + counts.gated == len(t) - 1
    if mode is ImuNoiseMode.ESTIMATED:
        assert counts.gated <= 5 and ekf.counters.gate_overrides == 0
    else:
        assert counts.gated >= 0.9 * (len(t) - 1)
