"""The IMU the companion takes from PX4: SCALED_IMU (as calibrated), not HIGHRES_IMU (issue 19, finding 4).

PX4's HIGHRES_IMU is its IMU minus EKF2's bias estimate (``mavlink/streams/HIGHRES_IMU.hpp``), a
bias that moves as EKF2 learns it and that, without GPS and on SIH (which simulates no accelerometer
bias at all), it learns wrong; the companion's estimator learns a bias of its own and takes the
accelerometer as calibrated: SCALED_IMU, ``vehicle_imu`` in mG and mrad/s (``SCALED_IMU.hpp``).

Data recorded on the real PX4 SITL (SIH, PX4 main, quadrotor X, instance 1, so system 2):
- ``data/px4_sih_hover_onboard.tlog``: 1 s of the onboard link's traffic in a hover (AUTO.LOITER),
  SCALED_IMU and HIGHRES_IMU both asked at 200 Hz (125 Hz each arrived), pymavlink tlog format;
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil

from companion.io.mavlink_link import PX4_STREAMS, ImuSample, MavlinkLink, StreamMessage

DATA = Path(__file__).parent / "data"
PX4_SYSTEM = 2  # MAV_SYS_ID of instance 1
SIH_ACCEL_NOISE_M_S2 = (0.5, 1.7, 1.4)  # SIH's armed accelerometer noise per sample (sih.cpp)


def _frames() -> list[tuple[float, Any]]:
    """The recorded frames: (arrival s, message)."""
    conn = mavutil.mavlink_connection(str(DATA / "px4_sih_hover_onboard.tlog"), dialect="common")
    out = []
    while (msg := conn.recv_match()) is not None:
        out.append((float(msg._timestamp), msg))
    return out


def test_that_the_companion_asks_px4_for_the_imu_as_calibrated_not_corrected_by_ekf2() -> None:
    asked = {r.message for r in PX4_STREAMS}
    assert StreamMessage.SCALED_IMU in asked and StreamMessage.HIGHRES_IMU not in asked


def test_that_real_px4s_scaled_imu_reaches_the_estimator_in_si_stamped_on_its_boot_time() -> None:
    frames = _frames()
    scaled = [m for _, m in frames if m.get_type() == "SCALED_IMU"]
    assert len(scaled) == 125 and sum(m.get_type() == "HIGHRES_IMU" for _, m in frames) == 125
    clock = [frames[0][0]]
    samples: list[ImuSample] = []

    async def body() -> None:
        link = MavlinkLink(
            "udpin://127.0.0.1:0", target_system=PX4_SYSTEM, streams=PX4_STREAMS, clock=lambda: clock[0]
        )
        await link.open()
        try:
            link.on_sample(lambda s: samples.append(s) if isinstance(s, ImuSample) else None)
            # one round trip pins the autopilot's clock to ours: its boot time at the first frame
            now_ns = round(clock[0] * 1e9)
            link.timesync.on_request_sent(now_ns)
            boot_ns = scaled[0].time_boot_ms * 1_000_000
            assert link.timesync.on_response(now_ns, boot_ns, now_ns)
            for t, msg in frames:
                clock[0] = t
                link.feed(msg.get_msgbuf())
        finally:
            await link.close()

    asyncio.run(asyncio.wait_for(body(), 30.0))
    assert len(samples) == len(scaled)  # SCALED_IMU only, each once: not HIGHRES_IMU as well
    accel = np.array([s.accel_frd_m_s2 for s in samples])
    as_sent = np.array([[m.xacc, m.yacc, m.zacc] for m in scaled]) * 9.80665e-3  # mG
    np.testing.assert_allclose(accel, as_sent, rtol=1e-3)  # these very messages, not HIGHRES_IMU's
    # mG to m/s²: hovering, the specific force is the thrust's, g up along body z; x, y are noise
    n = len(samples)
    assert float(np.mean(accel[:, 2])) == pytest.approx(
        -9.81, abs=4 * SIH_ACCEL_NOISE_M_S2[2] / math.sqrt(n) + 0.1
    )
    for axis in (0, 1):
        assert abs(float(np.mean(accel[:, axis]))) < 4 * SIH_ACCEL_NOISE_M_S2[axis] / math.sqrt(n) + 0.1
    stamps = np.diff([s.t_s for s in samples])
    assert np.all(stamps > 0.0) and float(np.median(stamps)) == pytest.approx(1 / 125, abs=0.002)


def test_that_px4s_highres_imu_is_its_calibrated_imu_minus_a_bias_that_sih_does_not_have() -> None:
    """Why the companion does not take HIGHRES_IMU: sample by sample (the same ``vehicle_imu``
    sample, the same stamp) it is SCALED_IMU shifted by a constant, EKF2's bias estimate, which on
    SIH (no accelerometer bias simulated) is wrong by all of it: here 0.09 m/s² in y after 45 s of
    hover; over a minute of the companion's flight it reached 0.19-0.49 m/s² (0.19-0.49 m/s of drag
    velocity at SIH's 1 1/s)."""
    frames = [m for _, m in _frames()]
    highres = {m.time_usec // 1000: (m.xacc, m.yacc, m.zacc) for m in frames if m.get_type() == "HIGHRES_IMU"}
    pairs = [
        (highres[m.time_boot_ms], np.array([m.xacc, m.yacc, m.zacc]) * 9.80665e-3)
        for m in frames
        if m.get_type() == "SCALED_IMU" and m.time_boot_ms in highres
    ]
    assert len(pairs) > 100
    offset = np.array([np.subtract(h, s) for h, s in pairs])
    # a constant: SCALED_IMU's 1 mG steps are all that varies, not SIH's noise of 0.5-1.7 m/s²
    assert np.all(offset.std(axis=0) < 0.02)
    assert abs(float(offset[:, 1].mean())) > 0.05  # EKF2's estimate, not the sensor's (SIH: none)
