"""The guard's rules on their own: order of causes, reactions, the hand-back after a lasting hold."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from companion.config import GuardReaction, GuardSection
from companion.control.guard import (
    Guard,
    GuardAction,
    GuardCause,
    GuardInputs,
    core_refusal,
    guard_check,
    measuring_speed_m_s,
)
from companion.control.hold import BRAKE_DECEL_M_S2, BRAKE_SETTLE_S, braking_time_s, episode_setpoint
from companion.control.setpoint import AttitudeSetpoint, ThrustModel, setpoint_to_thrust_vector
from companion.geometry import E3, GRAVITY_M_S2

LEVEL = AttitudeSetpoint(np.array([1.0, 0.0, 0.0, 0.0]), 0.4, False, False)
HEALTHY = GuardInputs(
    now_s=10.0,
    link_alive=True,
    link_reason="",
    imu_age_s=0.005,
    frame_age_s=0.04,
    estimate_finite=True,
    pipeline_reason="",
    pseudo_distance_m=1.5,
    setpoint=LEVEL,
    setpoint_age_s=0.04,
    engaged_for_s=5.0,
)
# one input per cause that makes it the first thing wrong
FAULTS = {
    GuardCause.LINK_LOSS: {"link_alive": False, "link_reason": "no HEARTBEAT"},
    GuardCause.STALE_IMU: {"imu_age_s": 0.5},
    GuardCause.STALE_CAMERA: {"frame_age_s": 0.5},
    GuardCause.NON_FINITE: {"estimate_finite": False},
    GuardCause.LOW_CLEARANCE: {"pseudo_distance_m": 0.1},
    GuardCause.NO_FLOW: {"setpoint_age_s": 1.0},
}


def test_that_healthy_inputs_fly_the_core() -> None:
    assert guard_check(HEALTHY, GuardSection()) is None
    assert Guard(GuardSection()).decide(HEALTHY).action is GuardAction.FLY


@pytest.mark.parametrize("cause", list(GuardCause))
def test_that_each_fault_is_found_and_only_earlier_causes_mask_it(cause: GuardCause) -> None:
    order = list(GuardCause)
    inp = replace(HEALTHY, **FAULTS[cause])
    found = guard_check(inp, GuardSection())
    assert found is not None and found[0] is cause
    for later in order[order.index(cause) + 1 :]:  # a later cause alongside does not change the answer
        both = replace(inp, **FAULTS[later])
        assert guard_check(both, GuardSection())[0] is cause  # type: ignore[index]


def test_that_a_non_finite_setpoint_is_never_flown() -> None:
    bad = AttitudeSetpoint(np.array([math.nan, 0.0, 0.0, 0.0]), 0.4, False, False)
    d = Guard(GuardSection()).decide(replace(HEALTHY, setpoint=bad))
    assert d.action is GuardAction.HAND_BACK and d.cause is GuardCause.NON_FINITE


@pytest.mark.parametrize("react", list(GuardReaction))
def test_that_a_hold_or_climb_hands_back_once_it_lasts(react: GuardReaction) -> None:
    cfg = GuardSection(low_clearance=react, hand_back_after_s=2.0)
    guard = Guard(cfg)
    low = replace(HEALTHY, **FAULTS[GuardCause.LOW_CLEARANCE])
    first = guard.decide(low)
    assert first.event is not None and first.event[0] == "guard"
    if react is GuardReaction.HAND_BACK:
        assert first.action is GuardAction.HAND_BACK
        return
    expected = GuardAction.CLIMB if react is GuardReaction.CLIMB else GuardAction.HOLD
    assert first.action is expected
    assert guard.decide(replace(low, now_s=11.9)).action is expected
    assert guard.decide(replace(low, now_s=11.9)).event is None  # the same episode is told once
    late = guard.decide(replace(low, now_s=12.1))
    assert late.action is GuardAction.HAND_BACK and "for 2.1 s on low_clearance" in late.reason


def test_that_recovery_clears_the_episode_and_says_how_long_it_lasted() -> None:
    guard = Guard(GuardSection())
    guard.decide(replace(HEALTHY, **FAULTS[GuardCause.STALE_CAMERA]))
    cleared = guard.decide(replace(HEALTHY, now_s=10.75))
    assert cleared.action is GuardAction.FLY and cleared.event == ("guard_cleared", "after 0.75 s")
    assert guard.since_s is None and guard.cause is None


def test_that_a_core_not_yet_stepped_at_engagement_holds_without_an_episode() -> None:
    guard = Guard(GuardSection())
    d = guard.decide(replace(HEALTHY, setpoint=None, engaged_for_s=0.1))
    assert d.action is GuardAction.HOLD and d.event is None and guard.since_s is None


def test_that_a_hold_brakes_the_velocity_it_began_with_then_levels() -> None:
    guard = Guard(GuardSection())
    moving = replace(HEALTHY, **FAULTS[GuardCause.STALE_CAMERA], v_ned_m_s=(0.4, -0.3, 0.0))
    first = guard.decide(moving)
    assert first.action is GuardAction.HOLD and first.brake_v_ned_m_s == (0.4, -0.3, 0.0)
    # later periods brake what the hold began with, whatever the estimate says now
    later = guard.decide(replace(moving, now_s=10.2, v_ned_m_s=(9.0, 9.0, 9.0)))
    assert later.brake_v_ned_m_s == (0.4, -0.3, 0.0) and later.held_for_s == pytest.approx(0.2)


def test_that_an_untrusted_estimate_is_not_braked() -> None:
    d = Guard(GuardSection()).decide(replace(HEALTHY, estimate_finite=False, v_ned_m_s=(0.5, 0.0, 0.0)))
    assert d.action is GuardAction.HAND_BACK and d.brake_v_ned_m_s is None


@pytest.mark.parametrize("reaction", list(GuardReaction))
def test_that_an_implausible_estimate_is_reacted_to_as_non_finite_and_its_velocity_never_braked(
    reaction: GuardReaction,
) -> None:
    # the core flags it (its telemetry's estimate_implausible): finite, but no airframe flies it
    why = "implausible estimate: speed 133.0 m/s above the airframe's 20 m/s"
    bad = replace(HEALTHY, estimate_finite=False, pipeline_reason=why, v_ned_m_s=(0.0, -1.86, -133.0))
    d = Guard(GuardSection(non_finite=reaction)).decide(bad)
    assert d.cause is GuardCause.NON_FINITE and d.action is not GuardAction.FLY
    assert d.brake_v_ned_m_s is None  # braking −133 m/s would be a dive
    assert d.event is not None and f"non-finite or implausible estimate ({why})" in d.event[1]
    assert core_refusal(bad, GuardSection()) == f"non-finite or implausible estimate ({why})"


def test_that_a_hand_back_comes_after_the_brake_and_a_level_moment() -> None:
    cfg = GuardSection(link_loss=GuardReaction.HAND_BACK)
    guard = Guard(cfg)
    lost = replace(HEALTHY, **FAULTS[GuardCause.LINK_LOSS], v_ned_m_s=(0.5, 0.0, 0.0))
    brake_s = braking_time_s((0.5, 0.0, 0.0))  # 0.25 s at 2 m/s²
    for t in (0.0, brake_s - 0.01, brake_s + BRAKE_SETTLE_S - 0.01):
        d = guard.decide(replace(lost, now_s=10.0 + t))
        assert d.action is GuardAction.HOLD and "braking before the hand-back" in d.reason
    d = guard.decide(replace(lost, now_s=10.0 + brake_s + BRAKE_SETTLE_S + 0.01))
    assert d.action is GuardAction.HAND_BACK
    # at rest nothing is braked: the hand-back is at once; a sink rate alone is braked
    assert Guard(cfg).decide(replace(lost, v_ned_m_s=(0.0, 0.0, 0.0))).action is GuardAction.HAND_BACK
    assert Guard(cfg).decide(replace(lost, v_ned_m_s=(0.0, 0.0, 0.3))).action is GuardAction.HOLD


def _accel_ned(sp: AttitudeSetpoint, model: ThrustModel) -> np.ndarray:
    """The acceleration a setpoint asks for (NED), from its thrust vector."""
    return GRAVITY_M_S2 * E3 - setpoint_to_thrust_vector(sp, model) / model.mass_kg


@pytest.mark.parametrize("v", [(0.5, 0.0, 0.0), (-0.2, 0.7, 0.1), (0.05, -0.05, 0.0), (0.3, 0.0, 1.3)])
def test_that_a_hold_decelerates_against_the_velocity_for_the_time_it_takes_then_levels(
    v: tuple[float, float, float],
) -> None:
    model = ThrustModel(mass_kg=1.5, hover_throttle=0.4)
    speed = float(np.linalg.norm(v))
    assert braking_time_s(v) == pytest.approx(speed / BRAKE_DECEL_M_S2)
    a = _accel_ned(episode_setpoint(model, 0.3, v, 0.0), model)
    # against the velocity, all three axes (a descent too), at the braking deceleration
    np.testing.assert_allclose(a, -BRAKE_DECEL_M_S2 * np.array(v) / speed, atol=0.04)
    for after in (
        episode_setpoint(model, 0.3, v, braking_time_s(v) + 1e-6),
        episode_setpoint(model, 0.3, None, 0.0),
    ):
        np.testing.assert_allclose(_accel_ned(after, model), 0.0, atol=1e-9)  # level, hover thrust


def test_that_a_climb_brakes_a_descent_into_its_rate_up_then_holds_that_rate_against_the_drag() -> None:
    model = ThrustModel(mass_kg=1.5, hover_throttle=0.4)
    sinking = (0.0, 0.0, 0.4)  # 0.4 m/s down: to 0.5 m/s up is a change of 0.9 m/s, 0.45 s at 2 m/s²
    for t in (0.0, 0.44):
        a = _accel_ned(
            episode_setpoint(model, 0.0, sinking, t, climb_rate_m_s=0.5, vertical_drag_1_s=0.4), model
        )
        np.testing.assert_allclose(a, [0.0, 0.0, -BRAKE_DECEL_M_S2 - 0.2], atol=1e-9)  # up, plus the drag
    steady = episode_setpoint(model, 0.0, sinking, 0.46, climb_rate_m_s=0.5, vertical_drag_1_s=0.4)
    np.testing.assert_allclose(_accel_ned(steady, model), [0.0, 0.0, -0.2], atol=1e-9)  # k_z · 0.5 m/s


def test_that_a_low_clearance_climb_ends_only_once_the_estimate_stays_clear() -> None:
    """Near a corner's edge the estimate jumps (0.03, 0.76, 0.25 m): one good reading is no all-clear."""
    cfg = GuardSection(min_clearance_m=0.3, clearance_margin_m=0.15, clearance_confirm_s=0.25)
    guard = Guard(cfg)
    at = lambda t, d: replace(HEALTHY, now_s=10.0 + t, pseudo_distance_m=d)  # noqa: E731
    assert guard.decide(at(0.0, 0.1)).action is GuardAction.CLIMB
    for t, d in ((0.04, 0.76), (0.08, 0.35), (0.12, math.nan), (0.16, 0.5), (0.28, 0.5), (0.40, 0.44)):
        d_ = guard.decide(at(t, d))  # above the floor, but not 0.45 m for 0.25 s: still climbing
        assert d_.action is GuardAction.CLIMB and d_.cause is GuardCause.LOW_CLEARANCE, (t, d)
        assert d_.event is None  # one episode, told once
    for t in (0.44, 0.56):
        assert guard.decide(at(t, 0.6)).action is GuardAction.CLIMB
    cleared = guard.decide(at(0.69, 0.6))
    assert cleared.action is GuardAction.FLY and cleared.event == ("guard_cleared", "after 0.69 s")


def test_that_a_low_clearance_climb_goes_on_without_flow_and_yields_to_a_worse_cause() -> None:
    guard = Guard(GuardSection())
    guard.decide(replace(HEALTHY, pseudo_distance_m=0.1))
    blind = guard.decide(replace(HEALTHY, now_s=10.1, pseudo_distance_m=math.nan, setpoint=None))
    assert blind.action is GuardAction.CLIMB and blind.cause is GuardCause.LOW_CLEARANCE  # not a hold
    worse = guard.decide(replace(HEALTHY, now_s=10.2, **FAULTS[GuardCause.STALE_IMU]))
    assert worse.action is GuardAction.HOLD and worse.cause is GuardCause.STALE_IMU
    # and a later all-clear after the worse cause is an ordinary one: nothing left of the climb
    assert guard.decide(replace(HEALTHY, now_s=10.3)).action is GuardAction.FLY


@pytest.mark.parametrize(
    ("speed_m_s", "reacts"),
    [(0.0, False), (0.02, False), (0.099, False), (0.1, True), (0.3, True), (math.inf, True)],
)
def test_that_a_low_pseudo_distance_is_reacted_to_only_when_the_speed_along_the_terrain_measures_it(
    speed_m_s: float, reacts: bool
) -> None:
    """‖π_β v‖/‖w∥β‖ at hover is the ratio of two figures near zero: 0.23 m was read at 1.5 m (real PX4)."""
    cfg = GuardSection(min_clearance_m=0.3, clearance_min_speed_m_s=0.1)
    inp = replace(HEALTHY, pseudo_distance_m=0.23, parallel_speed_m_s=speed_m_s)
    found = guard_check(inp, cfg)
    assert (found is not None and found[0] is GuardCause.LOW_CLEARANCE) is reacts
    assert (core_refusal(inp, cfg) is not None) is reacts
    assert Guard(cfg).decide(inp).action is (GuardAction.CLIMB if reacts else GuardAction.FLY)


def test_that_a_zero_speed_floor_trusts_the_pseudo_distance_as_it_reads() -> None:
    cfg = GuardSection(min_clearance_m=0.3, clearance_min_speed_m_s=0.0)
    found = guard_check(replace(HEALTHY, pseudo_distance_m=0.23, parallel_speed_m_s=0.0), cfg)
    assert found is not None and found[0] is GuardCause.LOW_CLEARANCE


def test_that_on_a_slope_the_low_clearance_rule_reads_the_clearance_to_the_tilted_surface() -> None:
    """60° climb, 0.25 m radius, centre 0.45 m off the plane: the pseudo-distance reads 0.82 m (long by
    1/(cos α (1 + λ tan²α))); the core's clearance, 0.20 m, is what is below the 0.3 m floor."""
    cfg = GuardSection(min_clearance_m=0.3)
    inp = replace(HEALTHY, pseudo_distance_m=0.82, parallel_speed_m_s=0.3)
    assert guard_check(inp, cfg) is None  # what it read before: no reaction before contact
    low = replace(inp, clearance_m=0.20)
    found = guard_check(low, cfg)
    assert found is not None and found[0] is GuardCause.LOW_CLEARANCE and "0.20 m" in found[1]
    guard = Guard(cfg)
    assert guard.decide(low).action is GuardAction.CLIMB
    # the climb ends on the clearance too, not on the pseudo-distance that reads long
    for t in (0.1, 0.2, 0.3, 0.4):
        assert guard.decide(replace(low, now_s=10.0 + t, clearance_m=0.35)).action is GuardAction.CLIMB
    assert guard.decide(replace(low, now_s=10.5, clearance_m=0.5)).action is GuardAction.CLIMB
    assert guard.decide(replace(low, now_s=10.8, clearance_m=0.5)).action is GuardAction.FLY


def test_that_the_speed_gate_of_the_low_clearance_rule_is_above_what_the_flow_noise_asks() -> None:
    """At the measuring speed a reading at d* falls below the floor 0.13 % of the time (3 σ), at
    hover most of the time; the shipped gate (0.1 m/s) is above it for the shipped floor and d*, with
    the flow noise the slope estimator assumes and the hover's velocity-to-flow noise of 0.25 m."""
    floor, d, sw = 0.3, 1.5, 0.02
    sv = 0.25 * sw
    v_min = measuring_speed_m_s(floor, d, sw, sv)
    assert GuardSection().clearance_min_speed_m_s > 3.0 * v_min
    rng = np.random.default_rng(16)
    n = 200_000

    def false_low(v: float) -> float:
        read = (v + rng.normal(0.0, sv, n)) / np.abs(v / d + rng.normal(0.0, sw, n))
        return float(np.mean(read < floor))

    assert false_low(v_min) == pytest.approx(0.00135, abs=0.0004)
    assert false_low(0.001) > 0.5
    assert false_low(GuardSection().clearance_min_speed_m_s) == 0.0
    assert measuring_speed_m_s(0.3, 0.3, sw, sv) == math.inf
