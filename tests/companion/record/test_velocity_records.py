"""The autopilot's velocity in the log: its samples on ``/autopilot/velocity``, exact, with their aiding;
a step's refs to them; the velocity source and its sigma in the step's telemetry."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

from companion.estimation.velocity_source import VelocityInUse
from companion.measurements import AutopilotVelocitySample, VelocityAiding
from companion.record import CoreStepRecord, Recorder, SampleRefs, read_log, schemas
from tests.companion.record.test_core_records import T, core_step


def test_that_velocity_samples_round_trip_exactly_with_their_sigma_and_aiding(tmp_path: Path) -> None:
    samples = [
        AutopilotVelocitySample(T, (0.1 + 0.2, -1e-17, 0.5), None, VelocityAiding.AIDED),
        AutopilotVelocitySample(T + 0.033, (0.3, 0.0, -0.0), 0.1 + 0.02, VelocityAiding.NOT_AIDED),
        AutopilotVelocitySample(T + 0.066, (0.3, 0.0, 0.0), math.nan, VelocityAiding.NO_STATUS),
    ]
    path = tmp_path / "velocity.mcap"
    with Recorder(path) as rec:
        for k, s in enumerate(samples):
            assert rec.write_velocity(s, k + 1)
    got = [r.value for r in read_log(path) if r.topic == "/autopilot/velocity"]
    assert got[:2] == samples[:2]
    assert isinstance(got[2], AutopilotVelocitySample) and math.isnan(got[2].std_m_s or 0.0)


def test_that_a_step_names_the_velocity_samples_it_was_given_and_a_drag_step_reads_as_before() -> None:
    step = core_step(T, flying=True)
    tel = replace(step.telemetry, velocity_source=VelocityInUse.AUTOPILOT, velocity_std_m_s=0.031)
    fused = replace(step, telemetry=tel, velocity=SampleRefs(40, (T - 0.02, T - 0.01 + 1e-13)))
    got = schemas.decode("companion.CoreStep", schemas.encode_core_step(fused))
    assert isinstance(got, CoreStepRecord) and got.velocity == fused.velocity
    assert (
        got.telemetry.velocity_source is VelocityInUse.AUTOPILOT and got.telemetry.velocity_std_m_s == 0.031
    )
    drag = json.loads(schemas.encode_core_step(step))
    assert "velocity" not in drag  # no samples: the step's record is the one a drag flight always wrote
    del drag["telemetry"]["velocity_source"], drag["telemetry"]["velocity_std_m_s"]
    old = schemas.decode("companion.CoreStep", schemas._dumps(drag))
    assert isinstance(old, CoreStepRecord)
    assert old.telemetry.velocity_source is VelocityInUse.DRAG and math.isnan(old.telemetry.velocity_std_m_s)
    assert old.velocity.count == 0
