"""The companion's configuration: shipped files load, each bad field is named, guarantees reported."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from companion.config import config_from_dict, load_config
from companion.errors import ConfigError

CONFIGS = sorted((Path(__file__).resolve().parents[2] / "configs").glob("*.yaml"))
SITL = next(p for p in CONFIGS if p.name == "sitl-ardupilot.yaml")


@pytest.mark.parametrize("path", CONFIGS, ids=[p.stem for p in CONFIGS])
def test_that_every_shipped_config_loads(path: Path) -> None:
    cfg = load_config(path)
    assert cfg.law.d_star_m > 0 and cfg.cameras


@pytest.mark.parametrize(
    ("edit", "field", "words"),
    [
        (lambda d: d["vehicle"].update(mass_kg=0), "vehicle.mass_kg", "greater than 0"),
        (lambda d: d["law"].update(kp=1), "law.kp", "Extra inputs"),
        (lambda d: d["cameras"][0].pop("hfov_deg"), "cameras[0]", "hfov_deg or fx_px"),
        (lambda d: d["apertures"][0].update(camera="rear"), "", "names camera 'rear'"),
        (lambda d: d["autopilot"].update(flavour="inav"), "autopilot.flavour", "px4"),
        (lambda d: d["apertures"].append({"camera": "forward", "direction": "forward"}), "", "exactly one"),
        (lambda d: d["vehicle"].update(max_speed_m_s=0.2), "", "must be above law.v_star_m_s"),
        (
            lambda d: d.setdefault("guard", {}).update(max_velocity_std_m_s=0),
            "guard.max_velocity_std_m_s",
            "greater than 0",
        ),
        (lambda d: d.setdefault("guard", {}).update(max_tilt_std_deg=95), "guard.max_tilt_std_deg", "90"),
        (lambda d: d.setdefault("imu", {}).update(noise="loud"), "imu.noise", "'estimated' or 'fixed'"),
        (
            lambda d: d.setdefault("imu", {}).update(max_accel_noise_std_m_s2=0.001),
            "imu",
            "max_accel_noise_std is below",
        ),
        (
            lambda d: d.setdefault("hover_estimation", {}).update(max_rate_per_s=0),
            "hover_estimation.max_rate_per_s",
            "greater than 0",
        ),
        (
            lambda d: d.setdefault("hover_estimation", {}).update(range_fraction=1.5),
            "hover_estimation.range_fraction",
            "less than 1",
        ),
    ],
)
def test_that_a_bad_field_is_named(edit, field: str, words: str) -> None:
    d = yaml.safe_load(SITL.read_text())
    edit(d)
    with pytest.raises(ConfigError) as exc:
        config_from_dict(d, "test.yaml")
    assert exc.value.field == field and words in str(exc.value)


def check_config(path: Path) -> subprocess.CompletedProcess[str]:
    """``companion check-config PATH`` as a user runs it."""
    return subprocess.run(
        [sys.executable, "-m", "companion.cli", "check-config", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


@pytest.mark.integration
def test_that_check_config_reports_the_steepest_guaranteed_slope() -> None:
    r = check_config(SITL)
    assert r.returncode == 0, r.stderr
    assert "unknown slopes up to 67.9°" in r.stdout  # kD/kP = 0.32, θ0 = 20°: the upper bound of (25)


@pytest.mark.integration
def test_that_a_broken_file_is_one_clear_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("vehicle: {mass_kg: [\n")
    r = check_config(bad)
    assert r.returncode == 2 and "not valid YAML" in r.stderr and "Traceback" not in r.stderr
