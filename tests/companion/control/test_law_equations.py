"""The laws' float hot path equals their equations written out with numpy (eq 27–28, 30–35).

The reference below is the straightforward evaluation: projectors as matrices, one numpy
expression per equation. ``TerrainFollower.step`` and ``LinearBaseline.step`` compute the same on
Python floats; they must agree to ~1e-12 of each quantity's natural scale on random inputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from companion.control.baseline import LinearBaseline
from companion.control.law import LawConfig, LawKind, LawOutput, TerrainFollower
from companion.control.multi_aperture import ReferenceVelocity
from companion.control.setpoint import ThrustCurve, ThrustModel
from companion.geometry import (
    GRAVITY_M_S2,
    cross3f,
    euler_to_rotation,
    float3,
    projector,
    quat_from_axes,
    reject3f,
    rotation_to_quat,
    unit3f,
)

Array = NDArray[np.float64]
E3 = np.array([0.0, 0.0, 1.0])
TOL = 1e-12


def _unit(x: Array) -> Array:
    return np.asarray(x / np.linalg.norm(x))


def _P(n: Array) -> Array:
    """``π_n = I − n nᵀ``."""
    return np.eye(3) - np.outer(n, n)


@dataclass(frozen=True)
class Case:
    """One update's inputs and the state it starts from."""

    baseline: bool
    config: LawConfig
    model: ThrustModel
    W: Array  # flows, one row an aperture
    H: Array  # observation directions (not normalised)
    v: Array
    forward: Array
    yaw_rad: float
    dt_s: float
    reference: tuple[Array, Array] | None  # (vr, Ωv) of the previous update, None at the first
    integral: Array | None
    z_1_s: float | None
    v_star_override: float | None


@dataclass(frozen=True)
class Expected:
    """The update written out with numpy, with the scale of ``u`` for the tolerance."""

    beta: Array
    w_beta: Array
    w_perp: float
    w_par: Array
    v_ref: Array
    omega_v: Array
    u: Array
    u_scale: float
    u_limited: Array
    tilt_limited: bool
    thrust_limited: bool
    q: Array
    throttle: float
    pseudo_distance_m: float
    integral: Array
    z_1_s: float | None


def expected_update(c: Case) -> Expected:
    cfg, m, g = c.config, c.model.mass_kg, GRAVITY_M_S2
    dt = 0.0 if c.reference is None else c.dt_s  # the first update has no interval
    W = c.W[:1] if c.baseline else c.W
    H = c.H[: len(W)] / np.linalg.norm(c.H[: len(W)], axis=1, keepdims=True)
    # eq 30–33
    weights = np.linalg.norm(W, axis=1)
    if weights.max() < 1e-9:
        weights = np.ones(len(W))
    beta = _unit(weights @ H)
    w_beta = (H @ beta) @ W
    w_perp = float(beta @ w_beta)
    P = _P(beta)
    w_par = P @ w_beta
    w_par_norm = float(np.linalg.norm(w_par))
    # the reference velocity: vr ⟂ β, turned by the smallest rotation, ⟨Ωv, β⟩ = 0
    if c.reference is None:
        v_ref, omega_v = cfg.v_star_m_s * _unit(P @ c.forward), np.zeros(3)
    else:
        vr0 = c.reference[0]
        v_ref = np.linalg.norm(vr0) * _unit(P @ vr0)
        axis = np.cross(vr0, v_ref)
        angle = math.atan2(float(np.linalg.norm(axis)), float(vr0 @ v_ref))
        omega_v = _unit(axis) * angle / dt if angle > 0.0 else np.zeros(3)
    if c.v_star_override is not None:
        v_ref = v_ref * c.v_star_override / np.linalg.norm(v_ref)
    # eq 34
    turn = np.cross(omega_v, c.v)
    u_par = cfg.k_v * (P @ c.v - v_ref) - m * P @ turn + m * g * P @ E3
    if c.baseline:  # the linear PD on ρ = ‖π_β v‖/‖w∥β‖
        rho = min(float(np.linalg.norm(P @ c.v)) / w_par_norm, 10.0 * cfg.d_star_m)
        d_star, omega_star = cfg.d_star_m, cfg.v_star_m_s / cfg.d_star_m
        u_perp = (
            m * g * beta[2] + cfg.k_p * omega_star / d_star * (d_star - rho) + cfg.k_d / d_star * w_perp * rho
        )
    else:  # eq 35
        omega_star = cfg.v_star_m_s / cfg.d_star_m
        u_perp = cfg.k_p * (w_par_norm - omega_star) + cfg.k_d * w_perp - m * float((turn - g * E3) @ beta)
    u = u_par + u_perp * beta
    u_scale = float(
        cfg.k_v * (np.linalg.norm(c.v) + np.linalg.norm(v_ref)) + m * (np.linalg.norm(turn) + g) + abs(u_perp)
    )
    # rotor drag fed forward and the integral of the forward error, bounded
    u = u - m * cfg.drag_1_s * c.v
    integral = np.zeros(3) if c.integral is None else c.integral
    if cfg.k_vi > 0.0:
        integral = P @ (integral + (P @ c.v - v_ref) * dt)
        if cfg.k_vi * np.linalg.norm(integral) > cfg.vi_max_n:
            integral = integral * cfg.vi_max_n / (cfg.k_vi * np.linalg.norm(integral))
    u = u + cfg.k_vi * integral
    u_scale += float(m * cfg.drag_1_s * np.linalg.norm(c.v) + cfg.vi_max_n)
    # eq 27–28
    z = None if c.baseline else c.z_1_s
    if not c.baseline:
        z = w_par_norm if z is None else z
        damping = cfg.k_d2 * w_par_norm**2 * (z - w_par_norm)
        u = u - damping * beta
        u_scale += abs(damping)
        if cfg.k_d2 > 0.0 and dt > 0.0:
            z = w_par_norm + (z - w_par_norm) * math.exp(-cfg.k_z_1_s * dt)
    # the limits, vertical priority, then the attitude of body z along u at the commanded yaw
    model = c.model
    t_min, t_max = model.thrust_n(model.throttle_min), model.thrust_n(model.throttle_max)
    uz = min(max(float(u[2]), t_min), t_max)
    h = u[:2]
    h_max = min(uz * math.tan(model.tilt_max_rad), math.sqrt(max(t_max**2 - uz**2, 0.0)))
    h_norm = float(np.linalg.norm(h))
    tilt_limited = h_norm > uz * math.tan(model.tilt_max_rad)
    thrust_limited = uz != u[2] or h_norm > math.sqrt(max(t_max**2 - uz**2, 0.0))
    if h_norm > h_max:
        h = h * h_max / h_norm
    u_limited = np.array([h[0], h[1], uz])
    z_b = _unit(u_limited)
    y_b = _unit(np.cross(z_b, [math.cos(c.yaw_rad), math.sin(c.yaw_rad), 0.0]))
    q = rotation_to_quat(np.column_stack([np.cross(y_b, z_b), y_b, z_b]))
    thrust = float(np.linalg.norm(u_limited)) * (z_b[2] if model.autopilot_tilt_compensation else 1.0)
    throttle = min(max(model.throttle(thrust), 0.0), 1.0)
    pseudo = rho if c.baseline else float(np.linalg.norm(P @ c.v)) / w_par_norm
    return Expected(
        beta, w_beta, w_perp, w_par, v_ref, omega_v, u, u_scale, u_limited, tilt_limited, thrust_limited,
        q, throttle, pseudo, integral, z,
    )  # fmt: skip


def run_update(c: Case) -> tuple[LawOutput, Array, float | None]:
    """The product's update from the case's state: its output, the new integral and ``z``."""
    reference = None if c.reference is None else ReferenceVelocity(*c.reference)
    t_last = None if c.reference is None else 10.0
    t = 10.0 + c.dt_s
    flows, axes = list(c.W), list(c.H)
    if c.baseline:
        b = LinearBaseline(c.config, c.model, c.forward, reference, t_last, c.integral)
        b, out = b.step(t, flows, axes, c.v, c.yaw_rad, c.v_star_override)
        assert b.v_err_integral_m is not None
        return out, b.v_err_integral_m, None
    f = TerrainFollower(c.config, c.model, c.forward, reference, t_last, c.integral, c.z_1_s)
    f, out = f.step(t, flows, axes, c.v, c.yaw_rad, c.v_star_override)
    assert f.v_err_integral_m is not None
    return out, f.v_err_integral_m, f.z_1_s


def _vec(low: float, high: float) -> st.SearchStrategy[Array]:
    return st.tuples(*[st.floats(low, high)] * 3).map(np.array)


def _direction() -> st.SearchStrategy[Array]:
    return _vec(-1.0, 1.0).filter(lambda x: np.linalg.norm(x) > 0.2)


MODELS = [
    ThrustModel(mass_kg=1.5, hover_throttle=0.365),
    ThrustModel(mass_kg=3.0, hover_throttle=0.5, curve=ThrustCurve.QUADRATIC),
    ThrustModel(mass_kg=0.85, hover_throttle=0.39, autopilot_tilt_compensation=True),
]


@st.composite
def cases(draw: st.DrawFn, baseline: bool) -> Case:
    n = 1 if baseline else draw(st.integers(1, 3))
    kind = LawKind.MULTI_APERTURE if n > 1 else draw(st.sampled_from(LawKind))
    config = LawConfig(
        kind,
        v_star_m_s=draw(st.floats(0.1, 2.0)),
        d_star_m=draw(st.floats(0.5, 10.0)),
        k_p=draw(st.floats(0.1, 30.0)),
        k_d=draw(st.floats(0.1, 30.0)),
        k_v=draw(st.floats(0.5, 40.0)),
        k_d2=draw(st.sampled_from([0.0, 0.5, 3.0])),
        k_z_1_s=draw(st.floats(0.1, 5.0)),
        k_vi=draw(st.sampled_from([0.0, 0.5, 5.0])),
        vi_max_n=draw(st.floats(0.1, 5.0)),
        drag_1_s=draw(st.sampled_from([0.0, 0.39])),
    )
    W = np.array([draw(_vec(-3.0, 3.0)) for _ in range(n)])
    H = np.array([draw(_direction()) for _ in range(n)])
    dt = draw(st.floats(0.02, 0.1))  # the law runs at 10–50 Hz
    first = draw(st.booleans())
    reference = None
    if not first:
        v_ref = draw(_direction()) * draw(st.floats(0.1, 2.0))
        reference = (v_ref, draw(_vec(-1.0, 1.0)))
    return Case(
        baseline=baseline,
        config=config,
        model=draw(st.sampled_from(MODELS)),
        W=W,
        H=H,
        v=draw(_vec(-3.0, 3.0)),
        forward=draw(_direction()),
        yaw_rad=draw(st.floats(-math.pi, math.pi)),
        dt_s=dt,
        reference=reference,
        integral=None if first else draw(_vec(-0.5, 0.5)),
        z_1_s=None if first else draw(st.floats(0.0, 3.0)),
        v_star_override=draw(st.none() | st.floats(0.1, 2.0)),
    )


def _close(actual: object, expected: object, scale: float = 1.0) -> None:
    np.testing.assert_allclose(actual, expected, rtol=TOL, atol=TOL * scale)


@pytest.mark.slow
@settings(max_examples=400, deadline=None)
@given(case=st.booleans().flatmap(cases))
def test_that_the_float_path_equals_the_equations_in_numpy(case: Case) -> None:
    W = case.W[:1] if case.baseline else case.W
    H = case.H[: len(W)] / np.linalg.norm(case.H[: len(W)], axis=1, keepdims=True)
    weights = np.linalg.norm(W, axis=1)
    # stay where the equations are well conditioned: β defined (eq 30), the reference not along β,
    # forward flow present (the pseudo-distance divides by it)
    assume(weights.max() > 1e-6 and np.linalg.norm(weights @ H) > 0.05 * weights.max())
    beta = _unit(weights @ H)
    previous = case.forward if case.reference is None else case.reference[0]
    assume(np.linalg.norm(_P(beta) @ previous) > 0.05 * np.linalg.norm(previous))
    w_beta = (H @ beta) @ W
    assume(np.linalg.norm(_P(beta) @ w_beta) > 1e-3 * np.linalg.norm(w_beta))
    assume(np.linalg.norm(_P(beta) @ case.v) > 1e-3 * np.linalg.norm(case.v))

    e = expected_update(case)
    out, integral, z = run_update(case)

    c = out.combined
    w_scale = float(np.linalg.norm(e.w_beta))
    _close(c.beta_ned, e.beta)
    _close(c.w_beta_ned_1_s, e.w_beta, w_scale)
    _close(c.w_perp_1_s, e.w_perp, w_scale)
    _close(c.w_par_ned_1_s, e.w_par, w_scale)
    _close(out.v_ref_ned_m_s, e.v_ref, float(np.linalg.norm(e.v_ref)))
    assert isinstance(out.u_ned_n, np.ndarray) and out.u_ned_n.shape == (3,)
    _close(out.u_ned_n, e.u, e.u_scale)
    _close(integral, e.integral, float(np.linalg.norm(e.v_ref) + np.linalg.norm(case.v)))
    if z is not None or e.z_1_s is not None:
        _close(z, e.z_1_s, 10.0)
    sp = out.setpoint
    assert (sp.tilt_limited, sp.thrust_limited) == (e.tilt_limited, e.thrust_limited)
    direction_scale = e.u_scale / float(np.linalg.norm(e.u_limited))  # u's error, relative to ‖u‖
    assert isinstance(sp.q_body_to_ned, np.ndarray) and sp.q_body_to_ned.shape == (4,)
    _close(sp.q_body_to_ned, e.q, direction_scale)
    _close(sp.thrust_norm, e.throttle, direction_scale)
    # ‖π_β v‖/‖w∥β‖ is as well conditioned as the two norms are
    v_par = _P(e.beta) @ case.v
    cond = w_scale / float(np.linalg.norm(e.w_par)) + float(np.linalg.norm(case.v) / np.linalg.norm(v_par))
    _close(out.pseudo_distance_m, e.pseudo_distance_m, cond * e.pseudo_distance_m)


def test_that_the_turn_rate_is_the_reference_velocitys_turn_over_dt() -> None:
    """``Ωv`` of ``advance`` written out: ``atan2(‖vr × vr'‖, ⟨vr, vr'⟩)/dt`` about ``vr × vr'``."""
    rng = np.random.default_rng(7)
    for _ in range(200):
        beta = _unit(rng.normal(size=3))
        vr0 = rng.normal(size=3)
        dt = float(rng.uniform(0.01, 0.1))
        ref = ReferenceVelocity(vr0, np.zeros(3)).advance(beta, dt)
        v_new = np.linalg.norm(vr0) * _unit(_P(beta) @ vr0)
        axis = np.cross(vr0, v_new)
        omega = _unit(axis) * math.atan2(float(np.linalg.norm(axis)), float(vr0 @ v_new)) / dt
        np.testing.assert_allclose(ref.v_ref_ned_m_s, v_new, rtol=TOL, atol=TOL * float(np.linalg.norm(vr0)))
        np.testing.assert_allclose(ref.omega_v_ned_rad_s, omega, rtol=TOL, atol=TOL / dt)


@settings(max_examples=300, deadline=None)
@given(
    roll=st.floats(-math.pi, math.pi),
    pitch=st.floats(-math.pi / 2, math.pi / 2),
    yaw=st.floats(-math.pi, math.pi),
)
def test_that_the_float_quaternion_is_shepperds_on_the_matrix(roll: float, pitch: float, yaw: float) -> None:
    R = euler_to_rotation(roll, pitch, yaw)
    q = quat_from_axes(float3(R[:, 0]), float3(R[:, 1]), float3(R[:, 2]))
    np.testing.assert_allclose(q, rotation_to_quat(R), rtol=0.0, atol=1e-15)
    assert q[0] >= 0.0


def test_that_every_branch_of_the_float_quaternion_matches() -> None:
    """Half-turns about each axis pick each branch of Shepperd's method."""
    for R in (np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])):
        q = quat_from_axes(float3(R[:, 0]), float3(R[:, 1]), float3(R[:, 2]))
        np.testing.assert_array_equal(q, rotation_to_quat(R))


@settings(max_examples=200, deadline=None)
@given(x=_vec(-10.0, 10.0), n=_direction())
def test_that_the_float_vector_helpers_match_numpy(x: Array, n: Array) -> None:
    n = _unit(n)
    np.testing.assert_allclose(reject3f(float3(x), float3(n)), projector(n) @ x, rtol=TOL, atol=1e-14 * 10.0)
    np.testing.assert_allclose(cross3f(float3(x), float3(n)), np.cross(x, n), rtol=TOL, atol=1e-14 * 10.0)
    np.testing.assert_allclose(unit3f(float3(n)), n, rtol=TOL, atol=1e-15)


def test_that_float3_takes_arrays_lists_and_tuples_and_unit3f_refuses_zero() -> None:
    for x in (np.array([1, 2, 3]), [1, 2, 3], (1, 2, 3), np.array([1.0, 2.0, 3.0], dtype=np.float32)):
        f = float3(x)
        assert f == (1.0, 2.0, 3.0) and all(type(c) is float for c in f)
    with pytest.raises(ValueError, match="zero vector"):
        unit3f((0.0, 0.0, 0.0))
