"""The TIMESYNC offset estimator against synthetic clocks: delays, asymmetry, drift, jumps, forgeries."""

from __future__ import annotations

import numpy as np
import pytest

from companion.io.timesync import NS_PER_S, TimesyncConfig, TimesyncEstimator

OFFSET_NS = 1234 * NS_PER_S + 567_891  # companion time minus autopilot time
T0_NS = 2000 * NS_PER_S  # the companion clock when the tests start (autopilot clock ≈ 766 s)


def round_trip(
    est: TimesyncEstimator,
    t_companion_ns: int,
    up_ns: int,
    down_ns: int,
    offset_ns: float = OFFSET_NS,
    drift: float = 0.0,
) -> bool:
    """One request at ``t_companion_ns`` answered after ``up_ns``, received ``down_ns`` later."""
    est.on_request_sent(t_companion_ns)
    t_at_autopilot = t_companion_ns + up_ns
    tc1 = round((t_at_autopilot - offset_ns) * (1.0 + drift))
    return est.on_response(t_companion_ns, tc1, t_at_autopilot + down_ns)


def true_offset_ns(t_companion_ns: int, offset_ns: float = OFFSET_NS, drift: float = 0.0) -> float:
    """Companion minus autopilot time at ``t_companion_ns`` for a drifting autopilot clock."""
    return t_companion_ns - (t_companion_ns - offset_ns) * (1.0 + drift)


def test_that_symmetric_random_delays_converge_to_well_under_a_millisecond() -> None:
    rng = np.random.default_rng(1)
    est = TimesyncEstimator()
    t = T0_NS
    for _ in range(200):
        d = int(rng.uniform(0.2e6, 4e6))
        assert round_trip(est, t, d + int(rng.normal(0, 2e5)), d + int(rng.normal(0, 2e5)))
        t += NS_PER_S // 10
    assert est.offset_ns is not None
    assert abs(est.offset_ns - OFFSET_NS) < 0.1e6
    assert abs(est.autopilot_to_companion_s(10.0) - (10.0 + OFFSET_NS / NS_PER_S)) < 1e-4


def test_that_an_asymmetric_link_biases_the_midpoint_by_half_the_asymmetry() -> None:
    est = TimesyncEstimator()
    t = T0_NS
    for _ in range(100):
        round_trip(est, t, up_ns=3_000_000, down_ns=1_000_000)
        t += NS_PER_S // 10
    assert est.offset_ns == pytest.approx(OFFSET_NS - 1_000_000, abs=1e3)  # (3 − 1) / 2 ms


def test_that_a_drifting_autopilot_clock_is_tracked_by_the_skew_term() -> None:
    rng = np.random.default_rng(2)
    drift = 50e-6  # 50 ppm, a poor crystal
    est = TimesyncEstimator()
    t = T0_NS
    errors = []
    for i in range(1500):
        d = int(rng.uniform(0.5e6, 2e6))
        round_trip(est, t, d, d, drift=drift)
        if i > 600:
            assert est.offset_ns is not None
            errors.append(abs(est.offset_ns - true_offset_ns(t + d, drift=drift)))
        t += NS_PER_S // 10
    # the offset moves by 5 µs per sample; the double filter follows it without lag
    assert max(errors) < 0.5e6, max(errors)


def test_that_round_trips_over_10_ms_are_rejected_and_leave_the_estimate_alone() -> None:
    est = TimesyncEstimator()
    t = T0_NS
    for _ in range(20):
        round_trip(est, t, 1_000_000, 1_000_000)
        t += NS_PER_S // 10
    before = est.offset_ns
    assert not round_trip(est, t, 9_000_000, 2_000_000)  # 11 ms round trip, badly asymmetric
    assert est.offset_ns == before
    assert est.stats.rejected_rtt == 1


def test_that_answers_to_no_request_of_ours_are_ignored() -> None:
    est = TimesyncEstimator()
    assert not est.on_response(ts1_ns=42, tc1_ns=1_000, now_ns=50)  # forged: we never sent ts1 = 42
    est.on_request_sent(100)
    assert not est.on_response(ts1_ns=100, tc1_ns=0, now_ns=200)  # a request, not an answer
    assert est.stats.unmatched == 2
    assert not est.has_estimate
    with pytest.raises(RuntimeError):
        est.autopilot_to_companion_s(1.0)


def test_that_a_clock_jump_resets_the_filter_after_more_than_five_deviating_samples() -> None:
    est = TimesyncEstimator(TimesyncConfig())
    t = T0_NS
    for _ in range(50):
        round_trip(est, t, 1_000_000, 1_000_000)
        t += NS_PER_S // 10
    new_offset = OFFSET_NS + 7 * NS_PER_S  # the autopilot rebooted
    accepted = [round_trip(est, t + i * NS_PER_S // 10, 1_000_000, 1_000_000, new_offset) for i in range(6)]
    assert accepted == [False] * 6
    assert est.stats.resets == 1 and not est.has_estimate
    t += NS_PER_S
    assert round_trip(est, t, 1_000_000, 1_000_000, new_offset)
    assert est.offset_ns == pytest.approx(new_offset, abs=1e3)


def test_that_a_single_outlier_does_not_reset_the_filter() -> None:
    est = TimesyncEstimator()
    t = T0_NS
    for i in range(60):
        offset = OFFSET_NS + (NS_PER_S if i == 30 else 0)
        round_trip(est, t, 1_000_000, 1_000_000, offset)
        t += NS_PER_S // 10
    assert est.stats.resets == 0 and est.stats.rejected_deviation == 1
    assert est.offset_ns == pytest.approx(OFFSET_NS, abs=1e3)


def test_that_the_gains_fall_from_005_to_0003_over_the_convergence_window() -> None:
    est = TimesyncEstimator()
    assert est._gains() == pytest.approx((0.05, 0.05))
    for k in range(500):
        round_trip(est, T0_NS + (k + 1) * NS_PER_S // 10, 1_000_000, 1_000_000)
    assert est.converged
    assert est._gains() == pytest.approx((0.003, 0.003))
