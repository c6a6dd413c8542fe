"""Scenario files: clear errors that name the file and the bad field."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from companion.errors import ConfigError
from sitl.lockstep import flight_controller_params, fly, vehicle_params
from sitl.scenario import companion_config, load_scenario, scenario_from_dict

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


RAMP = GOOD.parent / "exp-ramp-25.yaml"


def test_that_without_a_companion_section_the_companion_is_told_the_truth() -> None:
    s = load_scenario(GOOD)
    told = companion_config(s)
    assert [c.name for c in told.cameras] == [c.name for c in s.camera_specs] == ["down", "forward"]
    assert [c.hfov_deg for c in told.cameras] == [c.hfov_deg for c in s.camera_specs]
    assert all(c.latency_s == 0.0 for c in told.cameras)  # the SITL stamps frames at exposure
    assert told.vehicle.mass_kg == vehicle_params(s).mass_kg
    assert told.vehicle.hover_throttle == flight_controller_params(s).thrust_curve.true_hover_throttle
    assert [(a.camera, a.direction, a.theta0_deg) for a in told.apertures] == [("down", "down", 20.0)]
    assert told.law.k_p == s.controller.k_p and told.law.drag_feedforward_1_s(told.vehicle) == 0.37


def test_that_an_aperture_is_hosted_by_the_camera_looking_its_way() -> None:
    d = good()
    d["controller"].update(law="multi_aperture")
    d["controller"]["apertures"] = [{"direction": "forward"}, {"direction": "down"}, {"direction": "right"}]
    d["cameras"] = [{"name": "r", "mount": "right"}, {"name": "f", "mount": "forward"}, {"name": "d"}]
    told = companion_config(scenario_from_dict(d))
    assert [a.camera for a in told.apertures] == ["f", "d", "r"]


def test_that_a_companion_section_is_laid_over_the_truth() -> None:
    d = good() | {"companion": {"vehicle": {"hover_throttle": 0.4}, "cameras": [{"latency_s": 0.03}, {}]}}
    told = companion_config(scenario_from_dict(d))
    truth = companion_config(load_scenario(GOOD))
    assert told.vehicle.hover_throttle == 0.4 and told.vehicle.mass_kg == truth.vehicle.mass_kg
    assert [c.latency_s for c in told.cameras] == [0.03, 0.0]
    assert told.cameras[0].model_copy(update={"latency_s": 0.0}) == truth.cameras[0]
    assert told.law == truth.law and told.apertures == truth.apertures


@pytest.mark.parametrize(
    ("companion", "field", "words"),
    [
        ({"law": {"k_p": -1.0}}, "companion.law.k_p", "greater than 0"),
        ({"vehicle": {"hover_mass": 1.0}}, "companion.vehicle.hover_mass", "Extra inputs"),
        ({"cameras": [{"latency_s": 0.03}]}, "companion.cameras[0].name", "required"),  # replaced
        (
            {
                "cameras": [
                    {"name": "down", "source": "sitl://", "width_px": 64, "height_px": 48, "hfov_deg": 70}
                ]
            },
            "companion.cameras",
            "2 cameras",
        ),
        ({"apertures": [{"camera": "up", "direction": "down"}]}, "companion", "names camera 'up'"),
    ],
)
def test_that_a_bad_companion_field_is_named(companion: dict, field: str, words: str) -> None:
    with pytest.raises(ConfigError) as exc:
        scenario_from_dict(good() | {"companion": companion}, "s.yaml")
    assert (exc.value.source, exc.value.field) == ("s.yaml", field)
    assert words in exc.value.problem


def test_that_a_companion_config_file_is_read_relative_to_the_scenario(tmp_path: Path) -> None:
    told = companion_config(load_scenario(GOOD)).model_dump(mode="json")
    told["law"]["k_p"] = 30.0
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "told.yaml").write_text(yaml.safe_dump(told))
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(good() | {"companion": "configs/told.yaml"}))
    assert companion_config(load_scenario(tmp_path / "s.yaml")).law.k_p == 30.0
    told["law"]["k_p"] = -1.0
    (tmp_path / "configs" / "told.yaml").write_text(yaml.safe_dump(told))
    with pytest.raises(ConfigError) as exc:
        load_scenario(tmp_path / "s.yaml")
    assert exc.value.source == str(tmp_path / "configs" / "told.yaml") and exc.value.field == "law.k_p"


def test_that_a_believed_hover_throttle_flies_the_vehicle_differently() -> None:
    d = good() | {"duration_s": 1.0}
    truth = fly(scenario_from_dict(d)).log.columns("pd_m")
    told = fly(scenario_from_dict(d | {"companion": {"vehicle": {"hover_throttle": 0.45}}})).log.columns(
        "pd_m"
    )
    # told more throttle hovers than it takes, the companion climbs faster than the truth-told one
    assert truth[0] == told[0] and told[-1] < truth[-1] - 0.3
