"""The core never flies an estimate the airframe cannot have, and the guard reacts to it as non-finite.

Issue 19, finding 3: with a real airframe's accelerometer noise the drag update was gated for
100 samples in a row, the forced re-fusion then sent the velocity to hundreds of m/s with a sigma
of hundreds, every value finite: the guard stayed ``ok`` and the law flew it into the floor.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from hypothesis import event, given, settings
from hypothesis import strategies as st

from companion.config import EngageSection, GuardSection
from companion.control.guard import Guard, GuardAction, GuardCause
from companion.estimation import Ekf, EkfConfig, ImuNoiseMode
from companion.estimation.ekf import implausibility
from companion.geometry import GRAVITY_M_S2
from companion.measurements import AutopilotState, BaroSample, Frame, ImuSample
from companion.pipeline import IMPLAUSIBLE, Pipeline, PipelineInputs, estimate_is_finite
from companion.supervisor import Supervisor
from tests.companion.test_pipeline import RENDERER, V, config

# PX4 SIH's armed accelerometer noise per sample (x, y, z), the vibration of a real airframe
SIH_ACCEL_NOISE_M_S2 = np.array([0.5, 1.7, 1.4])
GYRO_NOISE_RAD_S = 7e-4  # the ICM-42688-P's 4.9e-5 rad/s/√Hz at 200 Hz
FRAME_PERIOD_S = 0.04
BARO_1_5_M = BaroSample(0.0, 101325.0 - 12.0 * 1.5, 15.0)
_FRAMES: list[np.ndarray] = []


def frame_image(k: int) -> np.ndarray:
    """The floor seen at 1.5 m, level, flying north at ``V`` (frame ``k``; rendered once)."""
    while len(_FRAMES) <= k:
        t = len(_FRAMES) * FRAME_PERIOD_S
        _FRAMES.append(RENDERER.render(np.array([V * t, 0.0, -1.5]), np.array([1.0, 0.0, 0.0, 0.0])))
    return _FRAMES[k]


def step_inputs(k: int, rng: np.random.Generator | None) -> PipelineInputs:
    """Frame ``k`` with the period's 200 Hz IMU (SIH's vibration when ``rng``, else exact) and baro."""
    t = k * FRAME_PERIOD_S
    imu = []
    for j in range(8):
        gyro = np.zeros(3) if rng is None else rng.normal(0.0, GYRO_NOISE_RAD_S, 3)
        accel = np.array([0.0, 0.0, -GRAVITY_M_S2])
        if rng is not None:
            accel = accel + SIH_ACCEL_NOISE_M_S2 * rng.normal(0.0, 1.0, 3)
        imu.append(ImuSample(t + j / 200.0, gyro, accel))
    return PipelineInputs(
        t, frames=[Frame(0, t, frame_image(k), k)], imu=imu, baro=[replace(BARO_1_5_M, t_s=t)]
    )


def link_up(t_s: float) -> AutopilotState:
    """An autopilot heard just now, armed, obeying the companion."""
    return AutopilotState(t_s, True, True, "GUIDED_NOGPS", True, t_s, True)


# the finding's filter: the IMU noise and the accelerometer bias as the datasheet says (measured,
# SIH's noise is no longer gated)
DATASHEET_NOISE = EkfConfig(
    imu_noise=ImuNoiseMode.FIXED, initial_accel_bias_std_m_s2=0.05, accel_bias_xy_random_walk_m_s3_rt_hz=3e-4
)
# and a forced re-fusion free to widen the sigmas as far as the innovation asks, as before the
# ceilings (EkfConfig.recovery_*): the SIH noise throws it to hundreds of m/s
UNBOUNDED_RECOVERY = replace(
    DATASHEET_NOISE,
    recovery_velocity_std_m_s=1e9,
    recovery_down_std_m=1e9,
    recovery_attitude_std_rad=1e9,
    recovery_gyro_bias_std_rad_s=1e9,
)


def fly_with_sih_vibration(ekf: EkfConfig) -> tuple[float, float, int]:
    """50 frames of level flight with SIH's accelerometer noise through the core, the supervisor
    and the guard, checking every step that an implausible estimate is never flown and reacted to.

    The instants of the first forced re-fusion and of the guard's first reaction, and the setpoints
    flown on a plausible estimate.
    """
    pipeline = Pipeline(replace(config(), ekf=ekf), [1.0, 0.0, 0.0])
    supervisor = Supervisor(EngageSection(), GuardSection(), vertical_drag_1_s=0.36, component_id=191)
    guard = Guard(GuardSection())
    rng = np.random.default_rng(1)
    first_override_s = first_reaction_s = math.nan
    flown = 0
    for k in range(50):
        inputs = step_inputs(k, rng)
        out = pipeline.step(inputs)
        t = inputs.t_s
        supervisor.imu_arrived(t)
        supervisor.frame_arrived(t)
        supervisor.core_stepped(t, out.telemetry, out.setpoint, has_ekf=True)
        decision = guard.decide(supervisor.guard_inputs(t, link_up(t)))
        assert pipeline.ekf is not None
        verdict = implausibility(pipeline.ekf.state(), pipeline.config.ekf)
        if pipeline.ekf.counters.gate_overrides and math.isnan(first_override_s):
            first_override_s = t
        if verdict is None:
            flown += out.setpoint is not None
            continue
        # implausible: nothing from the law, flagged, and the guard's non-finite reaction
        assert out.setpoint is None and out.telemetry.estimate_implausible
        assert out.telemetry.reason.startswith(IMPLAUSIBLE)
        assert not estimate_is_finite(out.telemetry, has_ekf=True)
        assert decision.cause is GuardCause.NON_FINITE and decision.action is GuardAction.HAND_BACK
        assert "implausible" in decision.reason
        first_reaction_s = t if math.isnan(first_reaction_s) else first_reaction_s
    return first_override_s, first_reaction_s, flown


def test_that_the_forced_refusion_under_real_airframe_vibration_is_never_flown_and_the_guard_reacts() -> None:
    first_override_s, first_reaction_s, flown = fly_with_sih_vibration(UNBOUNDED_RECOVERY)
    assert flown > 10  # it flew on the estimate while it was plausible
    assert not math.isnan(first_override_s), "the heavy noise should force a re-fusion"
    # the finding: the forced re-fusion blew the estimate up; the guard reacts in the same step
    assert first_reaction_s - first_override_s <= 1e-9


def test_that_under_real_airframe_vibration_the_bounded_refusion_keeps_the_estimate_plausible() -> None:
    first_override_s, first_reaction_s, flown = fly_with_sih_vibration(DATASHEET_NOISE)
    assert not math.isnan(first_override_s), "the heavy noise should force a re-fusion"
    assert math.isnan(first_reaction_s) and flown == 49  # every step but the first flown


def test_that_with_the_imu_noise_measured_real_airframe_vibration_forces_no_refusion() -> None:
    """Finding 3's cause: the filter now takes SIH's noise as what it is, the drag update passes its
    gate (a few of the first samples, before the noise is measured, excepted) and nothing is forced."""
    first_override_s, first_reaction_s, flown = fly_with_sih_vibration(EkfConfig())
    assert math.isnan(first_override_s) and math.isnan(first_reaction_s) and flown == 49


@settings(max_examples=40, deadline=None)
@given(
    v0=st.tuples(*[st.floats(-60.0, 60.0)] * 3),
    v0_std_m_s=st.floats(0.01, 20.0),
    tilt0_std_deg=st.floats(0.1, 40.0),
    max_speed_m_s=st.floats(0.5, 40.0),
    max_velocity_std_m_s=st.floats(0.05, 10.0),
    max_tilt_std_deg=st.floats(0.5, 20.0),
    noisy=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_that_no_setpoint_leaves_the_core_while_the_estimate_is_implausible(
    v0: tuple[float, float, float],
    v0_std_m_s: float,
    tilt0_std_deg: float,
    max_speed_m_s: float,
    max_velocity_std_m_s: float,
    max_tilt_std_deg: float,
    noisy: bool,
    seed: int,
) -> None:
    ekf = EkfConfig(
        initial_velocity_std_m_s=v0_std_m_s,
        initial_tilt_std_rad=math.radians(tilt0_std_deg),
        max_speed_m_s=max_speed_m_s,
        max_velocity_std_m_s=max_velocity_std_m_s,
        max_tilt_std_rad=math.radians(max_tilt_std_deg),
    )
    pipeline = Pipeline(replace(config(), ekf=ekf), [1.0, 0.0, 0.0])
    # the core's estimator started in the air at a velocity it may not believe, as a start from a
    # wrong autopilot velocity or a blown-up filter would leave it
    pipeline.ekf = Ekf(ekf, -0.01, (1.0, 0.0, 0.0, 0.0), v0_ned_m_s=v0)
    rng = np.random.default_rng(seed) if noisy else None
    guard = Guard(GuardSection())
    for k in range(8):
        out = pipeline.step(step_inputs(k, rng))
        verdict = implausibility(pipeline.ekf.state(), ekf)
        tel = out.telemetry
        assert tel.estimate_implausible is (verdict is not None)
        event("implausible" if verdict is not None else "plausible")
        event(f"setpoint: {out.setpoint is not None}")
        if verdict is not None:
            assert out.setpoint is None and out.law is None
            assert not estimate_is_finite(tel, has_ekf=True)
            t = tel.t_s
            supervisor = Supervisor(EngageSection(), GuardSection(), vertical_drag_1_s=0.36, component_id=191)
            supervisor.imu_arrived(t)
            supervisor.frame_arrived(t)
            supervisor.core_stepped(t, tel, out.setpoint, has_ekf=True)
            assert guard.decide(supervisor.guard_inputs(t, link_up(t))).action is not GuardAction.FLY


def test_that_a_plausible_flight_is_flown_as_before() -> None:
    pipeline = Pipeline(config(), [1.0, 0.0, 0.0])
    outs = [pipeline.step(step_inputs(k, None)) for k in range(8)]
    assert all(not o.telemetry.estimate_implausible for o in outs)
    assert all(o.setpoint is not None for o in outs[1:])
