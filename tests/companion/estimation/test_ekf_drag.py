"""The EKF's drag model: momentum drag plus the body's quadratic drag, from the physics.

ArduCopter SITL's multicopter (``libraries/SITL/SIM_Frame.cpp``) flies each rotor-plane body axis
with the rotors' momentum drag, linear in the airspeed, plus a bluff-body drag
``½ ρ C_d A V|V|``; it prints the pair as ``EK3_DRAG_MCOEF`` (1/s) and ``EK3_DRAG_BCOEF`` (the
ballistic coefficient ``B = m / (C_d A)``, kg/m²) — 0.209 and 17.209 for its ``+`` frame. The
filter's model is the same, ``D(V) = −k V − (ρ / 2B) V|V|``, with ``ρ`` from its barometer.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.atmosphere import isa_pressure_pa
from companion.errors import ConfigError
from companion.estimation import Ekf, EkfConfig
from companion.estimation.state_history import quat_mul_exp
from companion.geometry import GRAVITY_M_S2, euler_to_quat
from companion.measurements import BaroSample, ImuSample

MCOEF_1_S = 0.209  # ArduCopter SITL's suggested EK3_DRAG_MCOEF for the + frame
BCOEF_KG_M2 = 17.209  # and EK3_DRAG_BCOEF_X/Y
SITL_HOME_ALT_M = 584.0  # the SITL's home (Canberra model field) AMSL
# ISA density at 500 m and 600 m (ICAO Doc 7488 tables), interpolated at the home's altitude
RHO_584_KG_M3 = 1.1673 + (1.1560 - 1.1673) * 0.84


def quadratic_config(**changes: float) -> EkfConfig:
    """The filter believing the SITL's drag: MCOEF linear, BCOEF quadratic."""
    fields = {"rotor_drag_1_s": MCOEF_1_S, "drag_ballistic_coef_kg_m2": BCOEF_KG_M2, **changes}
    return dataclasses.replace(EkfConfig(), **fields)


def true_drag_m_s2(v_m_s: float, k_1_s: float, b_kg_m2: float, rho_kg_m3: float) -> float:
    """The specific force of the SITL's drag on one body axis at airspeed ``v_m_s``."""
    quadratic = 0.5 * rho_kg_m3 * v_m_s * abs(v_m_s) / b_kg_m2 if b_kg_m2 > 0.0 else 0.0
    return -k_1_s * v_m_s - quadratic


@settings(max_examples=60, deadline=None)
@given(
    roll=st.floats(-0.6, 0.6),
    pitch=st.floats(-0.6, 0.6),
    yaw=st.floats(-math.pi, math.pi),
    v=st.tuples(st.floats(-8.0, 8.0), st.floats(-8.0, 8.0), st.floats(-3.0, 3.0)),
    k=st.floats(0.0, 1.0),
    b=st.sampled_from([0.0, 1.0, 5.0, BCOEF_KG_M2, 200.0]),
)
def test_that_the_drag_jacobian_is_the_derivative_of_the_predicted_drag(
    roll: float, pitch: float, yaw: float, v: tuple[float, float, float], k: float, b: float
) -> None:
    """``H`` of the drag update against central differences of ``f_xy`` over ``δθ`` and ``δv``."""
    config = dataclasses.replace(EkfConfig(), rotor_drag_1_s=max(k, 1e-3), drag_ballistic_coef_kg_m2=b)
    q = euler_to_quat(roll, pitch, yaw)
    f0, H = Ekf(config, 0.0, q, v).drag_prediction()
    h = 1e-7
    numeric = np.zeros((2, 6))
    for j in range(3):
        d = np.zeros(3)
        d[j] = h
        plus = Ekf(config, 0.0, quat_mul_exp(tuple(q), *d), v).drag_prediction()[0]
        minus = Ekf(config, 0.0, quat_mul_exp(tuple(q), *(-d)), v).drag_prediction()[0]
        numeric[:, j] = (np.array(plus) - np.array(minus)) / (2 * h)
        plus = Ekf(config, 0.0, q, np.array(v) + d).drag_prediction()[0]
        minus = Ekf(config, 0.0, q, np.array(v) - d).drag_prediction()[0]
        numeric[:, 3 + j] = (np.array(plus) - np.array(minus)) / (2 * h)
    analytic = np.hstack([H[:, 0:3], H[:, 6:9]])
    # central differences of a function with a continuous slope: the error is the rounding of f
    # (≈ 1e-16 · 50 / h ≈ 5e-8) plus, where a body speed crosses 0 within the step, the kink of V|V|:
    # 2 (ρ/2B) |∂V/∂x|² h ≤ 2 · 0.62 · 8² · 1e-7 ≈ 8e-6. A slope missing its quadratic part is off
    # by (ρ/B)|V|, up to 10 here
    assert np.allclose(analytic, numeric, rtol=1e-6, atol=1e-5), (analytic, numeric)
    assert np.array_equal(H[:, 11:13], np.eye(2))
    assert np.all(np.isfinite(f0))


def test_that_the_predicted_drag_is_the_sitls_at_the_density_the_barometer_reads() -> None:
    """At 584 m AMSL, 4.5 m/s along body x: ``−k V − ½ ρ V² / B`` with the ISA's ρ there."""
    config = quadratic_config(origin_altitude_m=0.0)
    ekf = Ekf(config, 0.0, (1.0, 0.0, 0.0, 0.0), (4.5, 0.0, 0.0))
    at_sea_level = ekf.drag_prediction()[0][0]  # before any baro sample: the ISA at the origin (0 m)
    assert at_sea_level == pytest.approx(true_drag_m_s2(4.5, MCOEF_1_S, BCOEF_KG_M2, 1.225), rel=1e-4)
    ekf.update_baro(BaroSample(0.0, isa_pressure_pa(SITL_HOME_ALT_M), 20.0))
    got = ekf.drag_prediction()[0][0]
    want = true_drag_m_s2(4.5, MCOEF_1_S, BCOEF_KG_M2, RHO_584_KG_M3)
    # the table's density to its 4 digits, linear interpolation over 100 m: 2e-4 relative
    assert got == pytest.approx(want, rel=5e-4)
    assert abs(got) < abs(at_sea_level)  # thinner air, less drag


def test_that_no_ballistic_coefficient_is_the_linear_model() -> None:
    linear = dataclasses.replace(EkfConfig(), rotor_drag_1_s=0.39)
    ekf = Ekf(linear, 0.0, (1.0, 0.0, 0.0, 0.0), (4.5, -1.0, 0.0))
    ekf.update_baro(BaroSample(0.0, isa_pressure_pa(SITL_HOME_ALT_M), 20.0))
    f, H = ekf.drag_prediction()
    assert f == (-0.39 * 4.5, 0.39 * 1.0)
    assert H[0, 6] == -0.39 and H[1, 7] == -0.39


def test_that_a_ballistic_coefficient_below_one_is_refused_with_its_name() -> None:
    with pytest.raises(ConfigError, match="drag_ballistic_coef_kg_m2"):
        dataclasses.replace(EkfConfig(), drag_ballistic_coef_kg_m2=0.5)


def steady_pitch_rad(v_north_m_s: float, k: float, b: float, rho: float) -> float:
    """The pitch of steady level flight north at ``v_north_m_s``: ``g sin θ = D(cos θ · v)``.

    Unaccelerated, the specific force is ``−g e3``: in body axes ``(g sin θ, 0, −g cos θ)``
    (FRD, pitch θ, level wings), and along body x that is all drag, at the body speed ``cos θ v``.
    """
    theta = 0.0
    for _ in range(100):  # a contraction: |∂/∂θ| ≈ |D| sin θ / g ≪ 1
        theta = math.asin(true_drag_m_s2(math.cos(theta) * v_north_m_s, k, b, rho) / GRAVITY_M_S2)
    return theta


def recovered_speed(v_north_m_s: float, belief: EkfConfig, seconds: float = 30.0) -> float:
    """The filter's north speed after ``seconds`` of steady flight under the SITL's true drag.

    It starts knowing nothing of its speed (0 m/s, σ 5 m/s), with the autopilot's attitude fused as
    the product fuses it, and the barometer at the home's altitude.
    """
    alt = SITL_HOME_ALT_M + 1.5
    theta = steady_pitch_rad(v_north_m_s, MCOEF_1_S, BCOEF_KG_M2, RHO_584_KG_M3)
    q = euler_to_quat(0.0, theta, 0.0)
    accel = (GRAVITY_M_S2 * math.sin(theta), 0.0, -GRAVITY_M_S2 * math.cos(theta))
    config = dataclasses.replace(
        belief, initial_velocity_std_m_s=5.0, origin_altitude_m=alt, fuse_autopilot_attitude=True
    )
    ekf = Ekf(config, 0.0, q, (0.0, 0.0, 0.0))
    pressure = isa_pressure_pa(alt)
    for i in range(1, round(seconds * 200) + 1):
        t = i / 200.0
        ekf.step_imu(ImuSample(t, (0.0, 0.0, 0.0), accel))
        if i % 4 == 0:
            ekf.update_autopilot_attitude(t, q)
            ekf.update_baro(BaroSample(t, pressure, 20.0))
    return float(ekf.state().v_ned_m_s[0])


@pytest.mark.parametrize("speed_m_s", [0.3, 1.0, 4.5])
def test_that_the_velocity_is_recovered_from_a_steady_quadratic_drag(speed_m_s: float) -> None:
    """Belief = truth: the speed from the drag alone, within 1 % after 30 s (≈ 6 time constants of
    the drag, 1/(k + ρ|V|/B) ≤ 4.8 s, from a start 100 % off: e⁻⁶ ≈ 0.25 %, and no noise)."""
    got = recovered_speed(speed_m_s, quadratic_config())
    assert got == pytest.approx(speed_m_s, rel=0.01)


def test_that_a_linear_belief_reads_a_fast_steady_flight_much_too_fast() -> None:
    """The mismatch the quadratic term removes: believing ``MCOEF`` alone, 4.5 m/s of quadratic +
    momentum drag reads as ``k V' = −D(V)``: V' ≈ 4.5 + ½ ρ V² / (B k) ≈ 7.7 m/s."""
    got = recovered_speed(4.5, quadratic_config(drag_ballistic_coef_kg_m2=0.0))
    want = -true_drag_m_s2(4.5 * math.cos(0.1), MCOEF_1_S, BCOEF_KG_M2, RHO_584_KG_M3) / MCOEF_1_S
    assert got > 1.5 * 4.5
    assert got == pytest.approx(want, rel=0.05)
