"""Scenario files: clear errors that name the file and the bad field."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from companion.errors import ConfigError
from sitl.scenario import load_scenario, scenario_from_dict

GOOD = Path(__file__).resolve().parents[2] / "configs" / "scenarios" / "exp-flat-floor.yaml"


def good() -> dict:
    return yaml.safe_load(GOOD.read_text())


def test_that_a_shipped_scenario_loads() -> None:
    s = load_scenario(GOOD)
    assert s.name == "exp-flat-floor" and s.controller.d_star_m == 1.5


@pytest.mark.parametrize(
    ("edit", "field", "words"),
    [
        (lambda d: d["controller"].update(k_p=-1.0), "controller.k_p", "greater than 0"),
        (lambda d: d["controller"].update(kp=1.0), "controller.kp", "Extra inputs"),
        (lambda d: d.pop("initial"), "initial", "required"),
        (
            lambda d: d["controller"]["apertures"].append({"direction": "up"}),
            "controller.apertures",
            "exactly one",
        ),
        (
            lambda d: d["controller"]["apertures"][0].update(theta0_deg=95),
            "controller.apertures[0].theta0_deg",
            "less than 90",
        ),
        (lambda d: d["world"]["shapes"][0].update(kind="volcano"), "world.shapes[0].kind", "expected one of"),
        (
            lambda d: (
                d["autopilot"].update(flavour="inav")
                if "autopilot" in d
                else d.update(autopilot={"flavour": "inav"})
            ),
            "autopilot.flavour",
            "px4",
        ),
    ],
)
def test_that_a_bad_field_is_named(edit, field: str, words: str, tmp_path: Path) -> None:
    d = good()
    edit(d)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(d))
    with pytest.raises(ConfigError) as exc:
        load_scenario(path)
    assert exc.value.field == field
    assert str(path) in str(exc.value) and words in str(exc.value)


def test_that_broken_yaml_names_the_line(tmp_path: Path) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text("name: x\nworld: {shapes: [\n")
    with pytest.raises(ConfigError, match=r"line \d+"):
        load_scenario(path)


def test_that_a_missing_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_scenario(tmp_path / "nope.yaml")


def test_that_a_non_mapping_is_refused() -> None:
    with pytest.raises(ConfigError, match="mapping"):
        scenario_from_dict([1, 2, 3])
