"""The configured law as a state machine: equilibrium, integral action, drag feed-forward."""

from __future__ import annotations

import numpy as np
import pytest

from companion.control.law import LawConfig, LawKind, TerrainFollower
from companion.control.setpoint import ThrustModel
from companion.geometry import E1, E3, GRAVITY_M_S2

MODEL = ThrustModel(mass_kg=3.0, hover_throttle=0.365)
D_STAR, V_STAR = 1.5, 0.3


def config(**kw: float) -> LawConfig:
    base = {"k_p": 22.5, "k_d": 7.2, "k_v": 10.0}
    base.update(kw)
    return LawConfig(LawKind.UNKNOWN_NORMAL, V_STAR, D_STAR, **base)


def test_that_the_set_point_is_an_equilibrium_at_hover_thrust() -> None:
    f = TerrainFollower.engage(config(), MODEL, E1)
    v = V_STAR * E1
    _, out = f.step(0.0, [v / D_STAR], [E3], v, 0.0)
    np.testing.assert_allclose(out.u_ned_n, MODEL.mass_kg * GRAVITY_M_S2 * E3, atol=1e-9)
    assert out.setpoint.thrust_norm == pytest.approx(MODEL.hover_throttle)
    assert out.pseudo_distance_m == pytest.approx(D_STAR)


def test_that_the_drag_feed_forward_cancels_linear_drag() -> None:
    f = TerrainFollower.engage(config(drag_1_s=0.4), MODEL, E1)
    v = V_STAR * E1
    _, out = f.step(0.0, [v / D_STAR], [E3], v, 0.0)
    # m v̇ = −u + m g e3 − m k v = 0 at the set point
    np.testing.assert_allclose(-out.u_ned_n + MODEL.mass_kg * (GRAVITY_M_S2 * E3 - 0.4 * v), 0.0, atol=1e-9)


def test_that_the_integral_acts_on_the_forward_error_only_and_is_bounded() -> None:
    f = TerrainFollower.engage(config(k_vi=5.0, vi_max_n=2.0), MODEL, E1)
    v = np.array([0.25, 0.0, -0.1])  # slow, and climbing (the climb is along β: no integral)
    outs = []
    for k in range(400):
        f, out = f.step(0.04 * k, [v / D_STAR], [E3], v, 0.0)
        outs.append(out)
    assert f.v_err_integral_m is not None
    assert abs(f.v_err_integral_m @ E3) < 1e-12
    assert np.linalg.norm(5.0 * f.v_err_integral_m) == pytest.approx(2.0)  # saturated at the bound
    assert f.v_err_integral_m[0] < 0.0  # too slow: more forward thrust (u has −x)


def test_that_a_single_aperture_law_refuses_two_apertures() -> None:
    f = TerrainFollower.engage(config(), MODEL, E1)
    with pytest.raises(ValueError, match="one aperture"):
        f.step(0.0, [np.zeros(3), np.zeros(3)], [E3, E1], np.zeros(3), 0.0)


def test_that_the_reference_speed_can_vary() -> None:
    f = TerrainFollower.engage(config(), MODEL, E1)
    _, out = f.step(0.0, [np.zeros(3)], [E3], np.zeros(3), 0.0, v_star_m_s=0.5)
    assert np.linalg.norm(out.v_ref_ned_m_s) == pytest.approx(0.5)


def test_that_bad_gains_are_refused() -> None:
    with pytest.raises(ValueError, match="k_p"):
        config(k_p=0.0)
    with pytest.raises(ValueError, match="k_vi"):
        config(k_vi=-1.0)
