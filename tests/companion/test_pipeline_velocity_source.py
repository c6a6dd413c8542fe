"""The core with the autopilot's velocity: fused while aided, the source in use and its sigma in the
telemetry, no setpoint when told to fly on it and it has none.

The fixture's IMU reads no horizontal force while the frames move at 0.3 m/s: to the drag model the
vehicle is still (as in a tail wind of 0.3 m/s), to an aided autopilot it flies at 0.3 m/s.
"""

from __future__ import annotations

import dataclasses

import pytest

from companion.estimation.velocity_source import VelocityInUse, VelocitySource, VelocitySourceConfig
from companion.measurements import AutopilotVelocitySample, VelocityAiding
from companion.pipeline import GuardState, Pipeline, PipelineConfig, PipelineInputs, PipelineOutput
from tests.companion.test_pipeline import V, config, flight_inputs


def with_source(source: VelocitySource) -> PipelineConfig:
    """The fixture's core with the velocity from ``source`` (the estimator fusing it where it must)."""
    c = config()
    fuses = source is not VelocitySource.DRAG
    ekf = dataclasses.replace(c.ekf, fuse_autopilot_velocity=fuses)
    return dataclasses.replace(c, ekf=ekf, velocity=VelocitySourceConfig(source))


def test_that_a_source_other_than_drag_needs_the_estimator_to_fuse_it() -> None:
    with pytest.raises(ValueError, match="fuse_autopilot_velocity"):
        dataclasses.replace(config(), velocity=VelocitySourceConfig(VelocitySource.AUTO))


def flown(
    source: VelocitySource, aiding: VelocityAiding | None, n_frames: int = 12, lose_after: int | None = None
) -> tuple[Pipeline, list[PipelineOutput]]:
    """The fixture's flight with ``source``, in the air at 0.3 m/s throughout (its first 5 s without
    frames); each step carries the autopilot's velocity (the truth, stamped 20 ms back) with ``aiding``
    (None: no samples), not aided from frame ``lose_after`` on."""
    p = Pipeline(with_source(source), [1.0, 0.0, 0.0])
    outs = []
    for inputs in flight_inputs(n_frames):
        v = V
        a = aiding
        if a is not None and lose_after is not None and inputs.t_s >= lose_after * 0.04:
            a = VelocityAiding.NOT_AIDED
        samples = () if a is None else (AutopilotVelocitySample(inputs.t_s - 0.02, (v, 0.0, 0.0), None, a),)
        outs.append(p.step(dataclasses.replace(inputs, velocity=samples)))
    return p, outs


def test_that_by_default_the_drag_is_the_velocity_and_the_autopilots_is_not_fused() -> None:
    p, outs = flown(VelocitySource.DRAG, VelocityAiding.AIDED)
    tel = outs[-1].telemetry
    assert tel.velocity_source is VelocityInUse.DRAG
    assert tel.v_ned_m_s[0] == pytest.approx(0.0, abs=0.05)  # the drag reads no force: no air velocity
    assert p.ekf is not None and p.ekf.counters.autopilot_velocity.accepted == 0


def test_that_an_aided_autopilot_velocity_is_flown_on_with_its_sigma_in_the_telemetry() -> None:
    p, outs = flown(VelocitySource.AUTOPILOT, VelocityAiding.AIDED)
    last = outs[-1]
    tel = last.telemetry
    assert tel.guard is GuardState.OK and last.setpoint is not None
    assert tel.velocity_source is VelocityInUse.AUTOPILOT
    assert tel.v_ned_m_s[0] == pytest.approx(V, abs=0.05)  # the ground velocity, not the drag's 0
    assert 0.0 < tel.velocity_std_m_s < 0.1
    assert p.ekf is not None and p.ekf.velocity_aided and p.ekf.counters.autopilot_velocity.accepted > 100


@pytest.mark.parametrize("aiding", [None, VelocityAiding.NOT_AIDED, VelocityAiding.NO_STATUS])
def test_that_told_to_fly_on_the_autopilots_velocity_without_it_there_is_no_setpoint(
    aiding: VelocityAiding | None,
) -> None:
    _, outs = flown(VelocitySource.AUTOPILOT, aiding)
    last = outs[-1]
    assert last.setpoint is None and last.telemetry.guard is GuardState.NO_FLOW
    assert last.telemetry.reason.startswith("velocity source autopilot: ")
    assert last.telemetry.velocity_source is VelocityInUse.NONE


def test_that_auto_falls_back_to_the_drag_when_the_aiding_is_lost_and_logs_the_switch() -> None:
    p, outs = flown(VelocitySource.AUTO, VelocityAiding.AIDED, n_frames=20, lose_after=8)
    assert [o.telemetry.velocity_source for o in outs[-1:]] == [VelocityInUse.DRAG]
    assert outs[-1].setpoint is not None  # flown on the drag
    assert p.ekf is not None and not p.ekf.velocity_aided
    switches = [s for o in outs for s in o.velocity_switches]  # each step's output says its own
    assert not p.velocity.switches  # drained into them
    assert [(s.was, s.now) for s in switches] == [
        (VelocityInUse.DRAG, VelocityInUse.AUTOPILOT),
        (VelocityInUse.AUTOPILOT, VelocityInUse.DRAG),
    ]
    assert switches[0].t_s < 0.0  # aided from the first sample
    assert switches[1].t_s == pytest.approx(8 * 0.04)  # at the first sample flagged not aided
    assert "not aided" in switches[1].why


def test_that_velocity_samples_before_the_estimator_starts_are_taken_safely() -> None:
    p = Pipeline(with_source(VelocitySource.AUTO), [1.0, 0.0, 0.0])
    s = AutopilotVelocitySample(0.0, (1.0, 0.0, 0.0), 0.1, VelocityAiding.AIDED)
    out = p.step(PipelineInputs(0.0, velocity=[s]))
    assert out.setpoint is None and out.telemetry.guard is GuardState.INITIALISING
