"""The ``wind`` section: the estimator's wind state and the height excitation, as the config says."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.assemble import build_pipeline
from companion.errors import ConfigError
from companion.pipeline import HeightExcitation
from tests.companion.test_assemble import told


def test_that_the_wind_section_is_off_by_default_and_the_estimator_is_todays() -> None:
    cfg = told()
    pipeline = build_pipeline(cfg, cfg.thrust_model(autopilot_tilt_compensation=False), 0.0)
    assert not pipeline.config.ekf.estimate_wind and pipeline.config.height_excitation is None


def test_that_the_wind_section_reaches_the_estimator_and_the_excitation() -> None:
    wind = {"estimate": True, "initial_std_m_s": 2.0, "excitation_amplitude": 0.1, "excitation_period_s": 8.0}
    cfg = told(wind=wind)
    pipeline = build_pipeline(cfg, cfg.thrust_model(autopilot_tilt_compensation=False), 0.0)
    ekf = pipeline.config.ekf
    assert ekf.estimate_wind and ekf.initial_wind_std_m_s == 2.0
    assert pipeline.config.height_excitation == HeightExcitation(0.1, 8.0)


@pytest.mark.parametrize("amplitude", [-0.1, 0.31, math.nan])
def test_that_an_excitation_beyond_its_bound_is_refused_naming_the_field(amplitude: float) -> None:
    with pytest.raises(ConfigError, match=r"wind\.excitation_amplitude"):
        told(wind={"estimate": True, "excitation_amplitude": amplitude})


def test_that_the_excitation_keeps_the_set_point_within_its_amplitude() -> None:
    e = HeightExcitation(0.1, 6.0)
    s = np.array([e.scale(t) for t in np.linspace(0.0, 12.0, 241)])
    assert s.min() == pytest.approx(0.9) and s.max() == pytest.approx(1.1)
    assert e.scale(1.5) == pytest.approx(1.1)  # a quarter period in
    with pytest.raises(ValueError, match="amplitude"):
        HeightExcitation(0.5, 6.0)
