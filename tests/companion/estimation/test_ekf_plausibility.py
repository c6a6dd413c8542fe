"""The plausibility verdict on an estimate: faster than the airframe, or a velocity or tilt sigma blown up."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from companion.errors import ConfigError
from companion.estimation import Ekf, EkfConfig, EkfState
from companion.estimation.ekf import Implausibility, implausibility

CONFIG = EkfConfig()


def healthy() -> EkfState:
    """A fresh filter's estimate: level, still, its initial sigmas."""
    return Ekf(CONFIG, 0.0, (1.0, 0.0, 0.0, 0.0)).state()


def test_that_a_fresh_estimate_is_plausible() -> None:
    assert implausibility(healthy(), CONFIG) is None


@pytest.mark.parametrize(
    ("change", "why"),
    [
        ({"v_ned_m_s": np.array([0.0, 0.0, -133.0])}, Implausibility.SPEED),
        ({"v_ned_m_s": np.array([15.0, 15.0, 0.0])}, Implausibility.SPEED),  # 21 m/s over 20
        ({"v_std_ned_m_s": np.array([0.1, 0.1, 755.0])}, Implausibility.VELOCITY_STD),
        ({"attitude_std_rad": np.array([0.0, math.radians(12.0), 0.0])}, Implausibility.TILT_STD),
        ({"v_ned_m_s": np.array([math.nan, 0.0, 0.0])}, Implausibility.NON_FINITE),
        ({"v_std_ned_m_s": np.array([math.inf, 0.0, 0.0])}, Implausibility.NON_FINITE),
        ({"q_body_to_ned": np.array([math.nan, 0.0, 0.0, 0.0])}, Implausibility.NON_FINITE),
    ],
)
def test_that_an_estimate_the_airframe_cannot_have_is_named(change: dict, why: Implausibility) -> None:
    verdict = implausibility(replace(healthy(), **change), CONFIG)
    assert verdict is not None and verdict.why is why


def test_that_the_finding_reads_as_implausible_with_its_figures() -> None:
    state = replace(healthy(), v_ned_m_s=np.array([0.0, -1.86, -133.0]))
    verdict = implausibility(state, CONFIG)
    assert verdict is not None and verdict.detail == "speed 133.0 m/s above the airframe's 20 m/s"


def test_that_the_limits_are_the_configured_ones() -> None:
    state = replace(healthy(), v_ned_m_s=np.array([3.0, 0.0, 0.0]))
    assert implausibility(state, replace(CONFIG, max_speed_m_s=3.5)) is None
    assert implausibility(state, replace(CONFIG, max_speed_m_s=2.5)) is not None
    assert implausibility(healthy(), replace(CONFIG, max_velocity_std_m_s=0.04)) is not None
    assert implausibility(healthy(), replace(CONFIG, max_tilt_std_rad=math.radians(1.0))) is not None


def test_that_an_uncertain_yaw_is_not_implausible() -> None:
    # without a heading reference yaw's sigma grows by design: it says nothing of a divergence
    state = replace(healthy(), attitude_std_rad=np.array([0.01, 0.01, math.radians(90.0)]))
    assert implausibility(state, CONFIG) is None


@pytest.mark.parametrize("field", ["max_speed_m_s", "max_velocity_std_m_s", "max_tilt_std_rad"])
def test_that_a_limit_must_be_positive(field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        replace(CONFIG, **{field: 0.0})
