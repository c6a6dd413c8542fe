"""The accelerometer's x/y bias learnt in flight, where the flight makes it observable, and only there.

Issue 19, finding 4: PX4's HIGHRES_IMU, already corrected by PX4's own bias estimate, keeps residual
offsets of −0.27 (x) and −0.14 (y) m/s²; started in the air, the filter had no rest period to learn
them and its drag velocity was off by 0.15–0.31 m/s. The flights are ``test_ekf_noise``'s steady
cruise at 0.75 m/s with SIH's armed noise, the offsets added to the accelerometer.

What makes the bias observable (``companion.estimation.ekf``, "Observability"): the drag reads
``f = −k V + b``; the velocity it is read against comes from the velocity dynamics
``v̇ = g·tilt − k v`` with the tilt known absolutely (the autopilot's attitude fused), or from a
known velocity (at rest, the autopilot's, the one the filter was started with). Without either, the
combination (tilt ε, bias g ε, velocity g ε/k) is unobservable, and the filter must say so.

The bound: the figure issue 19 asks for is the pseudo-distance within 10 % of the true one; the
pseudo-distance is the velocity over the flow, so a mean velocity error of 10 % of the law's speed
(v* = 0.3 m/s over the flat floor: 0.03 m/s) is what that allows. It is taken as a mean over 5 s
(two of the drag's time constants 1/k), since the noise alone moves the estimate by its steady sigma
(0.06 m/s, ``test_ekf_noise``) from one instant to the next.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from companion.estimation import EkfConfig
from tests.companion.estimation.test_ekf_noise import Flown, fly

PX4_RESIDUAL_FRD_M_S2 = np.array([-0.27, -0.14, 0.0])
BOUND_M_S = 0.1 * 0.3
WINDOW_S = 5.0
# before this work: the datasheet's bias, fixed in flight but for the sensor's own slow walk
SENSOR_BIAS = dataclasses.replace(
    EkfConfig(), initial_accel_bias_std_m_s2=0.05, accel_bias_xy_random_walk_m_s3_rt_hz=3.0e-4
)


def mean_error_m_s(flown: Flown, t0_s: float) -> np.ndarray:
    """The horizontal velocity error averaged over ``[t0, t0 + WINDOW_S)``."""
    window = (flown.t_s >= t0_s) & (flown.t_s < t0_s + WINDOW_S)
    return np.abs(np.mean(flown.v_err_ned_m_s[window, :2], axis=0))


def test_that_started_in_the_air_the_bias_is_learnt_against_the_tilt_within_two_drag_time_constants() -> None:
    """Started on the autopilot's velocity and attitude, the offsets are there from the first sample:
    the filter's prior (0.2 m/s², PX4's switch-on sigma) lets it take them as bias, and the velocity
    is within the bound after two of the drag's time constants (2/k = 5.1 s)."""
    flown = fly(EkfConfig(), 20.0, accel_bias_frd_m_s2=PX4_RESIDUAL_FRD_M_S2)
    t_learnt = 2.0 / EkfConfig().rotor_drag_1_s
    for t0 in np.arange(t_learnt, 20.0 - WINDOW_S + 1e-9, WINDOW_S):
        assert (mean_error_m_s(flown, float(t0)) <= BOUND_M_S).all(), (t0, mean_error_m_s(flown, float(t0)))
    last = flown.ekf.state()
    b, sd = last.accel_bias_frd_m_s2[:2], last.accel_bias_std_frd_m_s2[:2]
    assert (np.abs(b - PX4_RESIDUAL_FRD_M_S2[:2]) <= 3.0 * sd).all(), (b, sd)
    assert (sd <= 0.05).all(), sd


def test_that_a_bias_appearing_in_flight_is_learnt_as_fast_as_its_random_walk_allows() -> None:
    """PX4's −0.27 m/s² x offset appears 10 s into the flight, the filter sure of a bias near zero
    (within its steady sigma σ, what the drag leaves of it: ≈ k σ_v). It can only take
    it as fast as the bias may move: a random walk of density q tracked to a steady sigma σ has the
    time constant τ = σ²/q² (a few seconds); after three of them the velocity is within the bound.
    With the sensor's own walk (3e-4 m/s³/√Hz, as before) τ is a thousand times longer: the
    finding's error."""
    config = EkfConfig()
    step_s = 10.0
    before = fly(config, step_s)
    sigma = float(before.ekf.state().accel_bias_std_frd_m_s2[0])
    tau = sigma**2 / config.accel_bias_xy_random_walk_m_s3_rt_hz**2
    assert 2.0 <= tau <= 10.0, tau
    t_check = step_s + 3.0 * tau
    offset = PX4_RESIDUAL_FRD_M_S2 * (1.0, 0.0, 0.0)
    flown = fly(config, t_check + WINDOW_S, accel_bias_frd_m_s2=offset, bias_from_s=step_s)
    assert (mean_error_m_s(flown, t_check) <= BOUND_M_S).all(), mean_error_m_s(flown, t_check)
    old = fly(SENSOR_BIAS, t_check + WINDOW_S, accel_bias_frd_m_s2=offset, bias_from_s=step_s)
    assert mean_error_m_s(old, t_check)[0] > BOUND_M_S


def test_that_without_a_tilt_or_velocity_reference_the_bias_is_not_invented() -> None:
    """Started in the air with no velocity to go by (sigma 1 m/s) and no autopilot attitude: the bias
    stays as unsure as its prior allows (the tilt's 2° is g·2° = 0.34 m/s² of it), the velocity's
    sigma says the drag velocity is unknown to g ε/k — and it is not off by more than the sigma says.
    Given the autopilot's attitude, the same flight learns both."""
    unsure = dataclasses.replace(EkfConfig(), initial_velocity_std_m_s=1.0)
    start = np.zeros(3)  # hovering, says the filter; the vehicle cruises at 0.75 m/s
    blind = fly(
        unsure, 20.0, accel_bias_frd_m_s2=PX4_RESIDUAL_FRD_M_S2, autopilot_attitude=False, v0_ned_m_s=start
    )
    s = blind.ekf.state()
    assert (s.accel_bias_std_frd_m_s2[:2] >= 0.1).all(), s.accel_bias_std_frd_m_s2
    assert (s.v_std_ned_m_s[:2] >= 0.25).all(), s.v_std_ned_m_s
    assert (np.abs(blind.v_err_ned_m_s[-1, :2]) <= 3.0 * s.v_std_ned_m_s[:2]).all()
    seen = fly(unsure, 20.0, accel_bias_frd_m_s2=PX4_RESIDUAL_FRD_M_S2, v0_ned_m_s=start)
    s = seen.ekf.state()
    assert (s.accel_bias_std_frd_m_s2[:2] <= 0.05).all(), s.accel_bias_std_frd_m_s2
    assert (mean_error_m_s(seen, 15.0) <= BOUND_M_S).all(), mean_error_m_s(seen, 15.0)
