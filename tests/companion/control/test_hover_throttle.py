"""The hover throttle estimator against the physics it models: ``T/m = g·f(τ/h)``.

The vehicle here is the model itself: the thrust per unit mass the accelerometer reads is
``g·τ/h_true`` (or the quadratic curve's), delayed by the motors, with white noise of the size the
filter is tuned for, for the throttle the core sent. The figures asserted are the ones the module's
docstring states: from 20 % off the rate bound dominates (0.03/s), then the filter's time constant
of about 2 s; a 15 % sag over 10 min followed within a small lag.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.control.hover_throttle import HoverEstimatorConfig, HoverThrottleEstimator, hover_seed
from companion.control.setpoint import ThrustCurve, ThrustModel
from companion.geometry import GRAVITY_M_S2

G = GRAVITY_M_S2
IMU_HZ = 200.0
CORE_HZ = 25.0


def _model(hover: float, curve: ThrustCurve = ThrustCurve.LINEAR, tilt_comp: bool = False) -> ThrustModel:
    return ThrustModel(mass_kg=3.0, hover_throttle=hover, curve=curve, autopilot_tilt_compensation=tilt_comp)


def _thrust_accel(throttle: float, hover: float, curve: ThrustCurve) -> float:
    x = throttle / hover
    return G * (x if curve is ThrustCurve.LINEAR else x * x)


def _fly(
    est: HoverThrottleEstimator,
    true_hover: object,
    duration_s: float,
    *,
    t0_s: float = 0.0,
    noise_std: float = 0.5,
    delay_s: float = 0.02,
    flown: bool = True,
    tilt_rad: float = 0.0,
    seed: int = 0,
    throttle_swing: float = 0.03,
) -> list[tuple[float, float]]:
    """Fly the estimator: the core sends at 25 Hz the throttle that holds the vehicle (by the true
    hover throttle, ± a swing), which acts ``delay_s`` later; (t, estimate) at each core step.

    ``true_hover``: a float or a function of time."""
    rng = np.random.default_rng(seed)
    hover_at = true_hover if callable(true_hover) else (lambda t, h=true_hover: h)
    model = est._model
    curve = model.curve
    sent: list[tuple[float, float]] = []  # (t, throttle) as sent, for the delayed thrust
    out = []
    n_core = round(duration_s * CORE_HZ)
    per = round(IMU_HZ / CORE_HZ)
    c = math.cos(tilt_rad)
    for k in range(n_core):
        t_core = t0_s + k / CORE_HZ
        # what the law asks: the hover thrust, plus a slow swing (the law's corrections)
        swing = 1.0 + throttle_swing * math.sin(2 * math.pi * 0.3 * t_core)
        throttle = hover_at(t_core) * swing
        sent.append((t_core, throttle))
        est.setpoint_sent(t_core, throttle)
        if not flown:  # the shell says so before the samples of the period (as Pipeline.step does)
            est.last_not_flown()
        out.append((t_core, est.estimate.hover_throttle))
        for j in range(1, per + 1):
            t = t_core + j / IMU_HZ
            in_force = next((thr for ts, thr in reversed(sent[-8:]) if ts <= t - delay_s), sent[0][1])
            a = _thrust_accel(in_force, hover_at(t), curve)
            if model.autopilot_tilt_compensation:
                a /= c  # the autopilot's boost: the body-z thrust is larger by 1/cos
            est.imu(t, a + noise_std * rng.standard_normal(), c)
    return out


@pytest.mark.parametrize("error", [0.2, -0.2])
def test_that_it_converges_to_the_true_hover_throttle_from_20_percent_off(error: float) -> None:
    true = 0.365
    est = HoverThrottleEstimator(HoverEstimatorConfig(), _model(true * (1 + error)))
    trace = _fly(est, true, 8.0)
    at = dict(trace)
    # the rate bound: 0.073 of throttle at 0.03/s takes 2.4 s; after 1 s it is still well off
    assert abs(at[1.0] - true) > 0.5 * abs(error) * true
    # within 1 % 4 s in (the rate bound, then a time constant or two), and it stays there
    assert all(abs(h - true) < 0.01 * true for t, h in trace if t >= 4.0)
    assert est.estimate.std < 0.005


@settings(max_examples=15, deadline=None)
@given(
    st.floats(0.2, 0.7),
    st.floats(-0.2, 0.2),
    st.sampled_from([ThrustCurve.LINEAR, ThrustCurve.QUADRATIC]),
    st.booleans(),
    st.floats(0.0, math.radians(25.0)),
)
def test_that_any_hover_throttle_is_learnt_within_1_percent_in_5_s(
    true: float, error: float, curve: ThrustCurve, tilt_comp: bool, tilt_rad: float
) -> None:
    est = HoverThrottleEstimator(HoverEstimatorConfig(), _model(true * (1 + error), curve, tilt_comp))
    _fly(est, true, 5.0, tilt_rad=tilt_rad)
    assert est.estimate.hover_throttle == pytest.approx(true, rel=0.01)


def test_that_it_follows_a_15_percent_sag_over_10_minutes() -> None:
    # thrust per unit throttle falls by 15 % linearly: the hover throttle rises as 1 / (1 − s(t))
    h0 = 0.365
    est = HoverThrottleEstimator(HoverEstimatorConfig(), _model(h0))

    def true(t: float) -> float:
        return h0 / (1.0 - 0.15 * min(t / 600.0, 1.0))

    trace = _fly(est, true, 600.0)
    worst = max(abs(h - true(t)) / true(t) for t, h in trace if t >= 5.0)
    assert true(600.0) == pytest.approx(0.429, abs=1e-3)
    # the lag of a ramp of 1e-4/s through a 2 s time constant, and the noise: well under 0.5 %
    assert worst < 0.005
    assert trace[-1][1] == pytest.approx(true(600.0), rel=0.005)


def test_that_the_estimate_moves_no_faster_than_its_rate_bound() -> None:
    cfg = HoverEstimatorConfig(max_rate_per_s=0.03)
    est = HoverThrottleEstimator(cfg, _model(0.3))
    trace = _fly(est, 0.45, 10.0, noise_std=0.0)  # 50 % off: far beyond what the bound lets move at once
    steps = [b[1] - a[1] for a, b in itertools.pairwise(trace)]
    assert max(abs(s) for s in steps) <= 0.03 / CORE_HZ + 1e-12
    assert max(steps) == pytest.approx(0.03 / CORE_HZ, rel=1e-6)  # it did move at the bound
    assert trace[-1][1] == pytest.approx(0.45, rel=0.01)


def test_that_it_stays_within_its_range_around_the_seed() -> None:
    est = HoverThrottleEstimator(HoverEstimatorConfig(range_fraction=0.2), _model(0.3))
    _fly(est, 0.5, 20.0, noise_std=0.0)
    assert est.estimate.hover_throttle == pytest.approx(0.36)  # the seed · 1.2, not the 0.5 it read


def test_that_it_is_frozen_while_the_core_s_setpoints_are_not_flown() -> None:
    est = HoverThrottleEstimator(HoverEstimatorConfig(), _model(0.3))
    std0 = est.estimate.std
    # the guard holds: the throttle in force is not what the core sent, whatever the IMU says
    _fly(est, 0.4, 5.0, flown=False)
    e = est.estimate
    assert e.hover_throttle == 0.3 and e.filter_hover_throttle == 0.3
    assert e.samples_fused == 0 and not e.learning
    assert e.std >= std0
    # flown again, it learns
    _fly(est, 0.4, 6.0, t0_s=5.0)
    assert est.estimate.hover_throttle == pytest.approx(0.4, rel=0.01)


def test_that_nothing_is_learnt_before_any_setpoint() -> None:
    est = HoverThrottleEstimator(HoverEstimatorConfig(), _model(0.3))
    for k in range(400):
        est.imu(k / IMU_HZ, 2.0 * G, 1.0)  # the vehicle climbs hard on the autopilot's own throttle
    assert est.estimate.hover_throttle == 0.3 and est.estimate.samples_fused == 0


def test_that_the_thrust_latency_is_taken_into_account() -> None:
    # a throttle that swings ±10 % at 2 Hz, the thrust 40 ms behind it: with the latency configured
    # the swing is no error; without, each swing reads as a change of the hover throttle
    def run(latency_s: float) -> float:
        est = HoverThrottleEstimator(HoverEstimatorConfig(latency_s=latency_s), _model(0.4))
        trace = _fly(est, 0.4, 20.0, noise_std=0.05, delay_s=0.04, throttle_swing=0.10)
        return max(abs(h - 0.4) for t, h in trace if t >= 5.0)

    with_latency, without = run(0.04), run(0.0)
    assert with_latency < 0.001
    assert without > 2.0 * with_latency


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_that_non_finite_samples_are_ignored(bad: float) -> None:
    est = HoverThrottleEstimator(HoverEstimatorConfig(), _model(0.3))
    est.setpoint_sent(0.0, 0.3)
    est.imu(0.1, bad, 1.0)
    est.imu(0.2, G, bad)
    est.imu(bad, G, 1.0)
    assert est.estimate.hover_throttle == 0.3 and est.estimate.samples_fused == 0


def test_that_a_bad_config_is_refused() -> None:
    with pytest.raises(ValueError, match="max_rate_per_s"):
        HoverEstimatorConfig(max_rate_per_s=0.0)
    with pytest.raises(ValueError, match="range_fraction"):
        HoverEstimatorConfig(range_fraction=1.0)


LIMITS = (0.05, 0.9)


def test_that_the_autopilot_s_hover_throttle_seeds_the_estimator_quietly_when_near_the_config() -> None:
    seed = hover_seed(0.365, 0.39, "MOT_THST_HOVER", 0.10, LIMITS)
    assert (seed.hover_throttle, seed.from_autopilot, seed.warning) == (0.39, True, False)
    assert "MOT_THST_HOVER is 0.390 (+6.8 % from the configured 0.365)" in seed.message


@pytest.mark.parametrize(("reported", "off"), [(0.438, "+20 %"), (0.292, "-20 %")])
def test_that_a_hover_throttle_10_percent_off_the_config_is_used_and_warned_of(
    reported: float, off: str
) -> None:
    seed = hover_seed(0.365, reported, "MPC_THR_HOVER", 0.10, LIMITS)
    assert (seed.hover_throttle, seed.from_autopilot, seed.warning) == (reported, True, True)
    assert f"{off} from the configured vehicle.hover_throttle 0.365 (more than 10 %)" in seed.message


@pytest.mark.parametrize(
    ("reported", "why", "said"),
    [
        (
            None,
            "the autopilot did not answer: PARAM_VALUE MPC_THR_HOVER",
            "not read (the autopilot did not answer",
        ),
        (math.nan, "", "not read (no answer)"),
        (0.0, "", "outside the throttle limits"),
        (0.95, "", "outside the throttle limits"),
    ],
)
def test_that_a_missing_or_garbage_hover_throttle_falls_back_to_the_config(
    reported: float | None, why: str, said: str
) -> None:
    seed = hover_seed(0.365, reported, "MPC_THR_HOVER", 0.10, LIMITS, why_missing=why)
    assert (seed.hover_throttle, seed.from_autopilot, seed.warning) == (0.365, False, True)
    assert said in seed.message and "the configured 0.365 is used" in seed.message
