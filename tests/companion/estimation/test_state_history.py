"""The state history: exact gyro interpolation, the latest estimate carried back, bounds, prediction."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray

from companion.estimation import OutsideHistoryError, StateHistory, exposure_time_s
from companion.geometry import (
    euler_to_quat,
    quat_to_rotation,
    rotation_to_quat,
    rotation_to_rotvec,
    rotvec_to_rotation,
)

RATE_HZ = 200.0
DT_S = 1.0 / RATE_HZ


def _turned(q: NDArray[np.float64], rotvec_body: NDArray[np.float64]) -> NDArray[np.float64]:
    """The attitude ``q`` turned by ``rotvec_body`` in body axes (composed as rotation matrices)."""
    return rotation_to_quat(quat_to_rotation(q) @ rotvec_to_rotation(rotvec_body))


def _angle(Ra: NDArray[np.float64], Rb: NDArray[np.float64]) -> float:
    """The rotation angle between two rotation matrices."""
    return float(np.linalg.norm(rotation_to_rotvec(Ra.T @ Rb)))


def _filled(n: int, omega: NDArray[np.float64], q0: NDArray[np.float64], capacity: int = 512) -> StateHistory:
    """A history of ``n`` entries at 200 Hz turning at the constant body rate ``omega`` from ``q0``."""
    h = StateHistory(capacity=capacity)
    q = q0
    for k in range(n):
        t = 1.0 + k * DT_S
        if k > 0:
            q = _turned(q, omega * DT_S)
        assert h.record(t, q, omega, np.array([1.0, 0.5, -0.2]), -3.0 - 0.2 * k * DT_S)
    return h


def test_that_attitude_between_entries_is_the_exact_constant_rate_rotation() -> None:
    omega = np.array([0.4, -0.7, 1.3])
    q0 = euler_to_quat(0.1, -0.2, 2.0)
    h = _filled(100, omega, q0)
    R0 = quat_to_rotation(q0)
    for t in (1.0, 1.0123, 1.25, 1.4331, 1.0 + 99 * DT_S):
        expected = R0 @ rotvec_to_rotation(omega * (t - 1.0))
        assert _angle(quat_to_rotation(h.attitude_at(t)), expected) < 1e-9


def test_that_rotation_between_two_instants_is_the_body_rotation_and_composes() -> None:
    rng = np.random.default_rng(3)
    h = StateHistory(capacity=256)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    truth = []
    for k in range(200):
        omega = rng.normal(0.0, 1.0, 3)
        if k > 0:
            q = _turned(q, omega * DT_S)
        h.record(k * DT_S, q, omega, np.zeros(3), 0.0)
        truth.append(quat_to_rotation(q))
    for _ in range(50):
        i, j, m = sorted(rng.integers(0, 200, 3))
        R_ij = h.rotation_between(i * DT_S, j * DT_S)
        assert _angle(R_ij, truth[i].T @ truth[j]) < 1e-9
        composed = R_ij @ h.rotation_between(j * DT_S, m * DT_S)
        assert _angle(composed, h.rotation_between(i * DT_S, m * DT_S)) < 1e-9
    t0, t1 = 0.3012, 0.7433  # between entries
    direct = quat_to_rotation(h.attitude_at(t0)).T @ quat_to_rotation(h.attitude_at(t1))
    assert _angle(h.rotation_between(t0, t1), direct) < 1e-9


def test_that_a_correction_of_the_latest_estimate_carries_back_to_past_instants() -> None:
    omega = np.array([0.0, 0.0, 0.5])
    h = _filled(50, omega, np.array([1.0, 0.0, 0.0, 0.0]))
    t_past = 1.0 + 20.3 * DT_S
    R_rel_before = h.rotation_between(t_past, 1.0 + 49 * DT_S)
    correction = np.radians([0.5, -0.3, 0.0])
    latest = h.latest()
    assert h.replace_latest(_turned(latest.q_body_to_ned, correction), latest.v_ned_m_s, latest.down_m)
    R_past = quat_to_rotation(h.attitude_at(t_past))
    R_now = quat_to_rotation(h.latest().q_body_to_ned)
    assert _angle(R_past @ R_rel_before, R_now) < 1e-9  # the past moved with the correction
    assert _angle(R_rel_before, h.rotation_between(t_past, 1.0 + 49 * DT_S)) < 1e-12  # gyro untouched


def test_that_memory_is_bounded_and_old_instants_are_refused() -> None:
    omega = np.array([0.1, 0.2, 0.3])
    h = _filled(3 * 64 + 5, omega, np.array([1.0, 0.0, 0.0, 0.0]), capacity=64)
    assert len(h) == 64
    latest = 1.0 + (3 * 64 + 4) * DT_S
    assert h.latest_s == pytest.approx(latest)
    assert h.oldest_s == pytest.approx(latest - 63 * DT_S)
    assert h.covers(latest - 63 * DT_S)
    assert not h.covers(latest - 64 * DT_S)
    with pytest.raises(OutsideHistoryError, match="outside the state history"):
        h.attitude_at(latest - 64 * DT_S)
    with pytest.raises(OutsideHistoryError):
        h.rotation_between(latest - 70 * DT_S, latest)
    with pytest.raises(OutsideHistoryError):
        h.attitude_at(math.nan)
    # the interpolation still holds over the wrap-around of the ring
    q_a, q_b = h.attitude_at(latest - 40.5 * DT_S), h.attitude_at(latest - 0.5 * DT_S)
    expected = rotvec_to_rotation(omega * 40 * DT_S)
    assert _angle(quat_to_rotation(q_a).T @ quat_to_rotation(q_b), expected) < 1e-9


def test_that_bad_records_are_refused_and_counted_and_a_gap_clears() -> None:
    h = StateHistory(capacity=16, max_gap_s=0.1)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    assert h.record(0.0, q, np.zeros(3), np.zeros(3), 0.0)
    assert h.record(0.005, q, np.zeros(3), np.zeros(3), 0.0)
    assert not h.record(0.005, q, np.zeros(3), np.zeros(3), 0.0)  # not after the latest
    assert not h.record(0.004, q, np.zeros(3), np.zeros(3), 0.0)
    assert not h.record(0.010, q, np.array([math.nan, 0.0, 0.0]), np.zeros(3), 0.0)
    assert not h.record(0.010, np.zeros(4), np.zeros(3), np.zeros(3), 0.0)
    assert not h.record(math.inf, q, np.zeros(3), np.zeros(3), 0.0)
    assert h.rejected == 5
    assert len(h) == 2
    assert h.record(0.5, q, np.zeros(3), np.zeros(3), 0.0)  # a dropout: nothing spans it
    assert h.gaps == 1
    assert len(h) == 1
    assert not h.covers(0.005)
    empty = StateHistory()
    assert not empty.covers(0.0)
    with pytest.raises(OutsideHistoryError, match="empty"):
        empty.predict(0.0)
    assert not empty.replace_latest(q, np.zeros(3), 0.0)


def test_that_prediction_holds_the_rate_and_velocity_and_stops_at_its_horizon() -> None:
    omega = np.array([0.0, 0.3, -0.2])
    q0 = euler_to_quat(0.05, 0.1, 0.3)
    h = _filled(20, omega, q0)
    latest = h.latest()
    dt = 0.12
    p = h.predict(latest.t_s + dt)
    expected = quat_to_rotation(latest.q_body_to_ned) @ rotvec_to_rotation(omega * dt)
    assert _angle(p.R_body_to_ned, expected) < 1e-9
    assert np.allclose(p.v_ned_m_s, latest.v_ned_m_s)
    assert p.down_m == pytest.approx(latest.down_m + latest.v_ned_m_s[2] * dt)
    assert np.allclose(p.omega_frd_rad_s, omega)
    assert not h.covers(latest.t_s + dt)  # beyond the small extrapolation of the window queries
    with pytest.raises(OutsideHistoryError, match="predict"):
        h.predict(latest.t_s + h.max_prediction_s + 1e-3)
    mid = h.predict(latest.t_s - 5.5 * DT_S)  # inside the window: interpolated, not predicted
    assert mid.down_m == pytest.approx(h.state_at(latest.t_s - 5.5 * DT_S).down_m)


def test_that_the_exposure_instant_is_the_capture_stamp_minus_the_latency() -> None:
    assert exposure_time_s(12.5, 0.04) == pytest.approx(12.46)


def test_that_a_bad_construction_is_refused() -> None:
    with pytest.raises(ValueError, match="capacity"):
        StateHistory(capacity=1)
    with pytest.raises(ValueError, match="max_gap_s"):
        StateHistory(max_gap_s=-1.0)
