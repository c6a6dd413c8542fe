"""The core's records (autopilot attitude, core build, core step) round-trip bit for bit."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from companion.control.setpoint import AttitudeSetpoint, ThrustCurve, ThrustModel
from companion.measurements import ImuSample
from companion.pipeline import ApertureStatus, ApertureTelemetry, GuardState, InFlightStart, Telemetry
from companion.record import (
    AttitudeRecord,
    CoreBuildReason,
    CoreBuildRecord,
    CoreStepRecord,
    FrameRef,
    LogIterator,
    Recorder,
    SampleRefs,
    read_log,
    schemas,
)

NAN = math.nan
# times as the daemon has them: TIMESYNC offsets and the monotonic clock, not whole nanoseconds
T = 13_869.743_912_345_678_9


def telemetry(t_s: float, *, flying: bool) -> Telemetry:
    return Telemetry(
        t_s=t_s,
        guard=GuardState.DEGRADED if flying else GuardState.INITIALISING,
        reason="apertures without a fresh flow: 1" if flying else "estimator starting",
        apertures=(
            ApertureTelemetry(ApertureStatus.OK, t_s - 0.08, (0.1 + 0.2, -1e-17, 0.2001), 210, 187),
            ApertureTelemetry(ApertureStatus.NO_PREVIOUS_FRAME, NAN, (NAN, NAN, NAN), 0, 0),
        ),
        beta_ned=(0.05, -0.0, 0.998_749_217_771_908_9) if flying else None,
        pseudo_distance_m=1.499_999_999_999_999_8 if flying else NAN,
        q_body_to_ned=(0.999_9, 0.001, -0.014_142_135_623_730_951, 1e-300),
        v_ned_m_s=(0.3, math.inf, -math.inf) if flying else (NAN, NAN, NAN),
        down_m=-1.5,
    )


def core_step(t_s: float, *, flying: bool) -> CoreStepRecord:
    setpoint = AttitudeSetpoint(np.array([0.999, 0.01, -0.04, 1 / 3]), 0.365_000_000_000_000_04, True, False)
    return CoreStepRecord(
        t_s=t_s,
        at_rest=not flying,
        imu=SampleRefs(17, (t_s - 0.01, t_s - 0.005 + 1e-13)),
        baro=SampleRefs(3, ()),
        attitude=SampleRefs(0, (t_s - 0.007,)),
        frames=(FrameRef(1, 4, t_s - 0.033_333_333_333_333_33), FrameRef(0, 4, t_s - 0.033)),
        setpoint=setpoint if flying else None,
        u_ned_n=(1.1, -0.0, 29.430_000_000_000_003) if flying else None,
        telemetry=telemetry(t_s, flying=flying),
    )


def test_that_the_core_records_round_trip_bit_for_bit_beside_the_old_channels(tmp_path: Path) -> None:
    path = tmp_path / "core.mcap"
    model = ThrustModel(3.0, 0.365, ThrustCurve.QUADRATIC, 0.05, 0.9, math.radians(35.0), True)
    attitude = AttitudeRecord(T, np.array([0.7, 0.1, -0.1, 0.7]) / 1.0141, np.array([NAN, NAN, NAN]))
    in_air = InFlightStart((0.998, 0.01, -0.05, 0.0 + 0.1 + 0.2), (0.44, -0.1 + 0.2, -0.0))
    builds = [
        CoreBuildRecord(CoreBuildReason.START, 0.1 + 0.2, model, False),
        CoreBuildRecord(CoreBuildReason.ENGAGE, -math.pi / 7, model, True),
        CoreBuildRecord(CoreBuildReason.START, 0.1 + 0.2, model, False, in_air),  # started in the air
        CoreBuildRecord(CoreBuildReason.START, 0.0, model, False, replace(in_air, v_ned_m_s=None)),
    ]
    steps = [core_step(T, flying=False), core_step(T + 0.04, flying=True)]
    with Recorder(path) as rec:
        assert rec.write_config("law: {}\n", 1)
        assert rec.write_imu(ImuSample(T, np.zeros(3), np.array([0.0, 0.0, -9.81])), 2)
        assert rec.write_attitude(attitude, 3)
        assert rec.write_core_build(builds[0], 4)
        assert rec.write_core_step(steps[0], 5)
        assert rec.write_core_build(builds[1], 6)
        assert rec.write_core_step(steps[1], 7)
        assert rec.write_core_build(builds[2], 8)
        assert rec.write_core_build(builds[3], 9)
    records = list(read_log(path))
    assert [r.topic for r in records] == [
        "/config",
        "/imu",
        "/autopilot/attitude",
        "/core/build",
        "/core/step",
        "/core/build",
        "/core/step",
        "/core/build",
        "/core/build",
    ]
    got_att = records[2].value
    assert isinstance(got_att, AttitudeRecord) and got_att.t_s == T  # exact, not via whole ns
    assert got_att.q_body_to_ned.tolist() == attitude.q_body_to_ned.tolist()
    assert np.isnan(got_att.omega_frd_rad_s).all()
    assert [r.value for r in records if r.topic == "/core/build"] == builds
    got_steps = [r.value for r in records if r.topic == "/core/step"]
    for got, sent in zip(got_steps, steps, strict=True):
        assert isinstance(got, CoreStepRecord)
        assert schemas.encode_core_step(got) == schemas.encode_core_step(sent)
        assert got.t_s == sent.t_s and got.imu == sent.imu and got.frames == sent.frames
        assert got.telemetry.apertures[0].w_ned_1_s == (0.1 + 0.2, -1e-17, 0.2001)
        assert math.copysign(1.0, got.telemetry.q_body_to_ned[3]) == 1.0
    assert got_steps[0].setpoint is None and got_steps[0].telemetry.beta_ned is None
    flying = got_steps[1]
    assert isinstance(flying, CoreStepRecord) and flying.setpoint is not None
    assert flying.setpoint.thrust_norm == 0.365_000_000_000_000_04
    assert flying.telemetry.v_ned_m_s[1] == math.inf and flying.telemetry.guard is GuardState.DEGRADED
    assert math.copysign(1.0, flying.telemetry.beta_ned[1]) == -1.0  # type: ignore[index]  # −0.0 kept


def test_that_a_step_logged_before_the_stamp_was_renamed_reads_the_same() -> None:
    step = core_step(T, flying=True)
    data = schemas.encode_core_step(step)
    old = data.replace(b'"t_stamp_s"', b'"t_exposure_s"')
    assert old != data
    got = schemas.decode("companion.CoreStep", old)
    assert isinstance(got, CoreStepRecord) and got.frames == step.frames
    assert schemas.encode_core_step(got) == data


def test_that_the_imu_noise_and_bias_read_back_exactly_and_are_nan_in_a_step_logged_before_them() -> None:
    imu = {
        "accel_noise_std_frd_m_s2": (0.5 + 1e-16, 1.7, 1.4),
        "gyro_noise_std_frd_rad_s": (7e-4, 0.01, 0.1 + 0.2),
        "accel_bias_frd_m_s2": (-0.27, -0.14, -0.0),
        "accel_bias_std_frd_m_s2": (0.011, 0.021, 0.3),
    }
    step = core_step(T, flying=True)
    step = replace(step, telemetry=replace(step.telemetry, **imu))
    data = schemas.encode_core_step(step)
    got = schemas.decode("companion.CoreStep", data)
    assert isinstance(got, CoreStepRecord)
    assert {name: getattr(got.telemetry, name) for name in imu} == imu
    assert math.copysign(1.0, got.telemetry.accel_bias_frd_m_s2[2]) == -1.0
    old = schemas.decode("companion.CoreStep", schemas._dumps(_without(json.loads(data), imu)))
    assert isinstance(old, CoreStepRecord)
    assert all(math.isnan(x) for name in imu for x in getattr(old.telemetry, name))


def test_that_the_hover_estimate_and_the_flown_flag_read_back_exactly_and_default_in_older_steps() -> None:
    hover = {
        "hover_throttle": 0.365_000_000_000_000_04,
        "hover_throttle_std": 1e-3 + 1e-19,
        "hover_learning": True,
    }
    step = core_step(T, flying=True)
    step = replace(step, setpoint_flown=True, telemetry=replace(step.telemetry, **hover))
    data = schemas.encode_core_step(step)
    got = schemas.decode("companion.CoreStep", data)
    assert isinstance(got, CoreStepRecord) and got.setpoint_flown
    assert {name: getattr(got.telemetry, name) for name in hover} == hover
    obj = _without(json.loads(data), hover)
    del obj["setpoint_flown"]
    old = schemas.decode("companion.CoreStep", schemas._dumps(obj))
    assert isinstance(old, CoreStepRecord) and not old.setpoint_flown
    assert math.isnan(old.telemetry.hover_throttle) and math.isnan(old.telemetry.hover_throttle_std)
    assert not old.telemetry.hover_learning


def test_that_the_wind_and_its_sigma_read_back_exactly_and_are_nan_in_a_step_logged_before_them() -> None:
    wind = {"wind_ned_m_s": (-1.0 + 1e-16, 0.1 + 0.2), "wind_std_ned_m_s": (0.077, 0.06)}
    step = core_step(T, flying=True)
    step = replace(step, telemetry=replace(step.telemetry, **wind))
    data = schemas.encode_core_step(step)
    got = schemas.decode("companion.CoreStep", data)
    assert isinstance(got, CoreStepRecord)
    assert {name: getattr(got.telemetry, name) for name in wind} == wind
    old = schemas.decode("companion.CoreStep", schemas._dumps(_without(json.loads(data), wind)))
    assert isinstance(old, CoreStepRecord)
    assert all(math.isnan(x) for name in wind for x in getattr(old.telemetry, name))


def _without(obj: dict, names: dict) -> dict:
    """A core step's JSON without those telemetry fields (as logged before they were)."""
    obj["telemetry"] = {k: v for k, v in obj["telemetry"].items() if k not in names}
    return obj


@given(st.floats(allow_nan=False), st.floats(width=64))
def test_that_any_step_time_and_distance_read_back_exactly(t_s: float, d_m: float) -> None:
    step = core_step(t_s, flying=True)
    step = replace(step, telemetry=replace(step.telemetry, pseudo_distance_m=d_m))
    got = schemas.decode("companion.CoreStep", schemas.encode_core_step(step))
    assert isinstance(got, CoreStepRecord)
    assert got.t_s == t_s and got.imu.t_s == step.imu.t_s
    got_d = got.telemetry.pseudo_distance_m
    assert got_d == d_m or (math.isnan(got_d) and math.isnan(d_m))


def test_that_a_replay_writes_beside_the_recorded_channels_and_copies_messages_as_they_are(
    tmp_path: Path,
) -> None:
    source, copy = tmp_path / "source.mcap", tmp_path / "copy.mcap"
    setpoint = AttitudeSetpoint(np.array([1.0, 0.0, 0.0, 0.0]), 0.4, False, False)
    with Recorder(source) as rec:
        rec.write_config("a: 1\n", 0)
        rec.write_setpoint(setpoint, 1)
        rec.write_core_step(core_step(T, flying=True), 2)
    with Recorder(copy) as rec:
        for m in LogIterator(source).raw():
            assert rec.write_raw(m.topic, m.schema_name, m.data, m.log_time_ns)
        assert not rec.write_raw("/mystery", "nobody.Knows", b"{}", 3)  # an unknown schema: not copied
        assert rec.write_config("a: 2\n", 4, replayed=True)
        assert rec.write_setpoint(setpoint, 5, replayed=True)
        assert rec.write_telemetry({"guard": "ok"}, 6, replayed=True)
        assert rec.write_core_step(core_step(T, flying=False), 7, replayed=True)
    original = [(m.topic, m.log_time_ns, m.data) for m in LogIterator(source).raw()]
    copied = [(m.topic, m.log_time_ns, m.data) for m in LogIterator(copy).raw()]
    assert copied[: len(original)] == original
    assert [c[0] for c in copied[len(original) :]] == [
        "/replay/config",
        "/replay/setpoint",
        "/replay/telemetry",
        "/replay/core/step",
    ]
    schemas_by_topic = {m.topic: m.schema_name for m in LogIterator(copy).raw()}
    assert schemas_by_topic["/replay/core/step"] == schemas_by_topic["/core/step"] == "companion.CoreStep"


def test_that_a_core_build_recorded_before_in_flight_starts_reads_as_a_ground_start() -> None:
    model = ThrustModel(3.0, 0.365, ThrustCurve.QUADRATIC, 0.05, 0.9, math.radians(35.0), True)
    data = schemas.encode_core_build(CoreBuildRecord(CoreBuildReason.START, 0.5, model, False))
    old = data.replace(b'"in_flight":null,', b"")
    assert old != data
    decoded = schemas.decode("companion.CoreBuild", old)
    assert isinstance(decoded, CoreBuildRecord) and decoded.in_flight is None and decoded.yaw_rad == 0.5
