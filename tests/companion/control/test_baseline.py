"""The linear height baseline: same equilibrium and small-signal gains as the paper's law."""

from __future__ import annotations

import numpy as np
import pytest

from companion.control.baseline import LinearBaseline, height_estimate_m, linear_normal_thrust
from companion.control.law import LawConfig, LawKind
from companion.control.setpoint import ThrustModel
from companion.control.terrain import FlowGains, normal_thrust_known_normal
from companion.geometry import E1, E3, GRAVITY_M_S2

CONFIG = LawConfig(LawKind.UNKNOWN_NORMAL, v_star_m_s=0.3, d_star_m=1.5, k_p=22.5, k_d=7.2, k_v=10.0)
MODEL = ThrustModel(mass_kg=3.0, hover_throttle=0.365)


def test_that_the_set_point_is_its_equilibrium() -> None:
    b = LinearBaseline.engage(CONFIG, MODEL, E1)
    v = 0.3 * E1
    _, out = b.step(0.0, [v / 1.5], [E3], v, 0.0)
    np.testing.assert_allclose(out.u_ned_n, MODEL.mass_kg * GRAVITY_M_S2 * E3, atol=1e-9)
    assert out.pseudo_distance_m == pytest.approx(1.5)


def test_that_its_gains_are_the_laws_linearisation() -> None:
    """Small steps in d and ḋ give the same thrust from both laws, to first order."""
    gains = FlowGains(CONFIG.k_p, CONFIG.k_d, 0.2)
    for d, d_dot in ((1.5 + 1e-4, 0.0), (1.5, 1e-4), (1.5 - 1e-4, -1e-4)):
        v = np.array([0.3, 0.0, -d_dot])
        w = v / d
        nonlinear = normal_thrust_known_normal(w, E3, gains, MODEL.mass_kg)
        rho = height_estimate_m(float(np.hypot(w[0], w[1])), 0.3, 1.5)
        linear = linear_normal_thrust(rho, float(w[2]), E3, CONFIG, MODEL.mass_kg)
        assert linear == pytest.approx(nonlinear, abs=1e-6)


def test_that_the_height_estimate_is_bounded_without_flow() -> None:
    assert height_estimate_m(0.0, 0.3, 1.5) == pytest.approx(15.0)
    assert height_estimate_m(0.2, 0.3, 1.5) == pytest.approx(1.5)
