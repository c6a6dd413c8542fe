"""The scenario's IMU section and the autopilot's attitude error: defaults, presets, overrides, bad values."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
import yaml

from companion.errors import ConfigError
from sitl.scenario import attitude_params, imu_params, scenario_from_dict, with_imu
from sitl.sensors import AttitudeParams, ImuParams, ImuPreset, imu_preset

SCENARIOS = Path(__file__).resolve().parents[2] / "configs" / "scenarios"


def flat_floor(**sections: Any) -> dict[str, Any]:
    """The shipped flat-floor scenario with these sections laid over it (one level deep)."""
    d: dict[str, Any] = yaml.safe_load((SCENARIOS / "exp-flat-floor.yaml").read_text())
    for key, value in sections.items():
        d[key] = (d.get(key) or {}) | value
    return d


def test_that_without_an_imu_section_the_imu_is_the_quiet_one_and_the_attitude_true() -> None:
    s = scenario_from_dict(flat_floor())
    assert imu_params(s) == ImuParams()
    assert attitude_params(s) == AttitudeParams()


def test_that_a_preset_is_taken_and_fields_replace_the_preset_s() -> None:
    s = scenario_from_dict(flat_floor(imu={"preset": "px4_sih"}))
    assert imu_params(s) == imu_preset(ImuPreset.PX4_SIH)
    s = scenario_from_dict(
        flat_floor(
            imu={"preset": "px4_sih", "accel_offset_frd_m_s2": [0.0, 0.0, 0.0], "vibration_exponent": 1.0}
        )
    )
    p = imu_params(s)
    assert p.accel_offset_frd_m_s2 == (0.0, 0.0, 0.0) and p.vibration_exponent == 1.0
    assert p.vibration_accel_std_frd_m_s2 == imu_preset(ImuPreset.PX4_SIH).vibration_accel_std_frd_m_s2


def test_that_the_attitude_error_is_read_in_degrees() -> None:
    s = scenario_from_dict(flat_floor(autopilot={"flavour": "px4", "attitude_error_deg": [0.8, -0.2, 6.0]}))
    assert attitude_params(s).error_rpy_rad == pytest.approx(tuple(math.radians(a) for a in (0.8, -0.2, 6.0)))


@pytest.mark.parametrize(
    ("sections", "field", "words"),
    [
        ({"imu": {"preset": "mpu6000"}}, "imu.preset", "quiet_mems"),
        (
            {"imu": {"vibration_accel_std_frd_m_s2": [0.1, -0.5, 0.1]}},
            "imu.vibration_accel_std_frd_m_s2[1]",
            "greater",
        ),
        (
            {"imu": {"vibration_gyro_std_frd_rad_s": [0.1, 0.1]}},
            "imu.vibration_gyro_std_frd_rad_s[2]",
            "required",
        ),
        (
            {"imu": {"accel_offset_frd_m_s2": [0.0, float("nan"), 0.0]}},
            "imu.accel_offset_frd_m_s2[1]",
            "finite",
        ),
        ({"imu": {"vibration_exponent": 9.0}}, "imu.vibration_exponent", "less than"),
        ({"imu": {"vibration": 1.0}}, "imu.vibration", "Extra inputs"),
        (
            {"autopilot": {"attitude_error_deg": [0.0, 0.0, 45.0]}},
            "autopilot.attitude_error_deg[2]",
            "less than",
        ),
    ],
)
def test_that_a_bad_imu_or_attitude_error_field_is_named(
    sections: dict[str, Any], field: str, words: str
) -> None:
    with pytest.raises(ConfigError) as exc:
        scenario_from_dict(flat_floor(**sections), "bad.yaml")
    assert exc.value.field == field, str(exc.value)
    assert "bad.yaml" in str(exc.value) and words in str(exc.value)


def test_that_with_imu_replaces_the_imu_only() -> None:
    s = scenario_from_dict(flat_floor(imu={"accel_offset_frd_m_s2": [0.1, 0.0, 0.0]}))
    assert with_imu(s, None) is s
    sih = with_imu(s, ImuPreset.PX4_SIH)
    assert imu_params(sih) == imu_preset(ImuPreset.PX4_SIH)
    assert sih.model_dump(exclude={"imu"}) == s.model_dump(exclude={"imu"})
