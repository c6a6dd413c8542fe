"""``Pipeline.reengaged``: the core rebuilt at an engagement gives a fresh law's setpoint at once.

Rendered frames of level flight at 0.3 m/s, 1.5 m over the floor (``test_pipeline.flight_inputs``):
after 12 frames the core is rebuilt, as at an engagement, and stepped on nothing new.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from companion.control.law import LawConfig, LawKind
from companion.optics.aperture import Aperture
from companion.pipeline import ApertureConfig, GuardState, Pipeline, PipelineInputs
from tests.companion.test_pipeline import D_STAR, V, config, flight_inputs

# with the forward loop's integral, which the hover before engagement winds up
WINDING_LAW = LawConfig(LawKind.KNOWN_NORMAL, V, D_STAR, k_p=22.5, k_d=7.2, k_v=10.0, k_vi=5.0)


def flown(n_frames: int) -> tuple[Pipeline, list[PipelineInputs]]:
    """A core after the rest and ``n_frames`` frames, and the frames after those."""
    inputs = flight_inputs(n_frames + 20)
    cfg = replace(config(), law=WINDING_LAW)
    p = Pipeline(cfg, [1.0, 0.0, 0.0])
    n_rest = sum(1 for i in inputs if i.t_s < 0.0)
    for i in inputs[: n_rest + n_frames]:
        p.step(i, at_rest=i.t_s < 0.0)
    return p, inputs[n_rest + n_frames :]


def test_that_the_rebuilt_core_keeps_its_estimator_and_flies_a_fresh_law_at_once() -> None:
    p, later = flown(12)
    assert p.follower.v_err_integral_m is not None  # the law has integrated
    t = p.ekf.t_s if p.ekf is not None else math.nan
    rebuilt = p.reengaged(p.config, [1.0, 0.0, 0.0])
    assert rebuilt.ekf is p.ekf and rebuilt.follower.v_err_integral_m is None
    out = rebuilt.step(PipelineInputs(t))  # at once, on nothing new: the kept flow
    assert out.setpoint is not None and out.telemetry.guard is GuardState.OK
    np.testing.assert_allclose(out.telemetry.apertures[0].w_ned_1_s, [V / 1.5, 0.0, 0.0], atol=0.01)
    # the same law built afresh on the same flow and velocity gives the same setpoint
    fresh = Pipeline(p.config, [1.0, 0.0, 0.0]).follower
    v = out.telemetry.v_ned_m_s
    _, expected = fresh.step(t, [out.telemetry.apertures[0].w_ned_1_s], [[0.0, 0.0, 1.0]], v, 0.0)
    np.testing.assert_array_equal(out.setpoint.q_body_to_ned, expected.setpoint.q_body_to_ned)
    assert out.setpoint.thrust_norm == expected.setpoint.thrust_norm
    for i in later:  # and it flies on, every step
        assert rebuilt.step(i).telemetry.guard is GuardState.OK


def test_that_a_changed_aperture_is_tracked_again_on_the_kept_frames() -> None:
    """At another heading a cap that is not the same is measured on the camera's kept frames."""
    p, _ = flown(12)
    tilted = Aperture.around([math.sin(0.1), 0.0, math.cos(0.1)], math.radians(20.0))
    cfg = replace(p.config, apertures=(ApertureConfig(0, tilted),))
    t = p.ekf.t_s if p.ekf is not None else math.nan
    out = p.reengaged(cfg, [1.0, 0.0, 0.0]).step(PipelineInputs(t))
    assert out.setpoint is not None and out.telemetry.guard is GuardState.OK
    w = np.array(out.telemetry.apertures[0].w_ned_1_s)
    # the floor is seen 0.1 rad off the cap's axis: its distance along it, and the flow, barely change
    np.testing.assert_allclose(w, [V / 1.5, 0.0, 0.0], atol=0.02)
