"""The batched, vectorised average flow against the estimator it replaced, kept here as the reference.

``reference_average_flow`` is the former ``companion.optics.average_flow.average_flow`` verbatim (its
stacked (3N, 9) design, per-call solves and eigensolve). On synthetic planes with noise, gross
outliers, few points, non-finite and zero-weight points, empty directions and rotations, on tracks
of rendered frames, and on degenerate inputs, the new estimator gives the same ŵ and model to
1e-9, and the same decisions: the same inlier mask, counts and errors.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import ArrayLike, NDArray

from companion.errors import EstimationError
from companion.geometry import Mat3, Vec3, rotation_to_quat, rotvec_to_rotation, unit
from companion.optics.aperture import Aperture
from companion.optics.average_flow import (
    AverageFlow,
    FlowPoints,
    _default_samples,
    _draw_samples,
    average_flows,
    cap_flow_integral_ned,
)
from companion.optics.tracker import TrackStatus, track_pair
from sitl.render import Renderer
from sitl.world import steps
from tests.companion.optics.test_average_flow import (
    THETA0,
    draw_case,
    fit_alone,
    plane_bearings,
    random_rotation,
)
from tests.companion.optics.test_tracker import cameras, random_case, track_case

TOLERANCE = 1e-9
EQUIVALENCE = settings(max_examples=300, deadline=None, derandomize=True, database=None)

# ---------------------------------------------------------------------------------------------
# the reference: the estimator before vectorisation, as it was
# ---------------------------------------------------------------------------------------------
_MIN_POINTS = 8
_MISFIT_FLOOR = 0.02
_RCOND2 = 1e-12


@dataclass(frozen=True)
class ReferenceFlow:
    """What the former estimator returned."""

    w_ned_1_s: Vec3
    points_given: int
    points_used: int
    inliers: int
    residual_rms_1_s: float
    inlier_mask: NDArray[np.bool_]
    M_ned_1_s: Mat3


def _ref_design_matrices(m_ned: NDArray[np.float64]) -> NDArray[np.float64]:
    n = m_ned.shape[0]
    proj = np.eye(3)[None, :, :] - m_ned[:, :, None] * m_ned[:, None, :]
    return np.asarray(-(proj[:, :, :, None] * m_ned[:, None, None, :]).reshape(n, 3, 9))


def _ref_weighted_fit(
    A: NDArray[np.float64], f: NDArray[np.float64], weights: NDArray[np.float64]
) -> NDArray[np.float64]:
    sw = np.sqrt(weights)
    Aw = (A * sw[:, None, None]).reshape(-1, 9)
    fw = (f * sw[:, None]).reshape(-1)
    lam, V = np.linalg.eigh(Aw.T @ Aw)
    keep = lam > _RCOND2 * lam[-1]
    Vk = V[:, keep]
    return np.asarray(Vk @ ((Vk.T @ (Aw.T @ fw)) / lam[keep]))


def _ref_residual_norms(
    A: NDArray[np.float64], f: NDArray[np.float64], vec_m: NDArray[np.float64]
) -> NDArray[np.float64]:
    r = (A.reshape(-1, 9) @ vec_m).reshape(-1, 3) - f
    return np.asarray(np.sqrt(np.einsum("ij,ij->i", r, r)))


def _ref_least_median_fit(
    A: NDArray[np.float64], f: NDArray[np.float64], idx: NDArray[np.intp]
) -> NDArray[np.float64]:
    n = A.shape[0]
    h = idx.shape[0]
    As = A[idx].reshape(h, -1, 9)
    fs = f[idx].reshape(h, -1, 1)
    AsT = As.transpose(0, 2, 1)
    AtA = AsT @ As + 1e-12 * np.eye(9)
    sols = np.linalg.solve(AtA, AsT @ fs)[:, :, 0]
    d = sols @ A.reshape(-1, 9).T
    d -= f.reshape(1, -1)
    d *= d
    d3 = d.reshape(h, n, 3)
    r2 = d3[:, :, 0] + d3[:, :, 1] + d3[:, :, 2]
    r2.sort(axis=1)
    m = n // 2
    median = r2[:, m] if n % 2 else 0.5 * (r2[:, m - 1] + r2[:, m])
    return np.asarray(sols[int(np.argmin(median))])


def _ref_median(x: NDArray[np.float64]) -> float:
    k = x.size
    xs = np.sort(x)
    return float(xs[k // 2]) if k % 2 else float(0.5 * (xs[k // 2 - 1] + xs[k // 2]))


def reference_average_flow(
    aperture: Aperture,
    bearings0_body: ArrayLike,
    bearings1_body: ArrayLike,
    R_body1_to_body0: ArrayLike,
    dt_s: float,
    R_body1_to_ned: ArrayLike,
    weights: ArrayLike | None = None,
    rng: np.random.Generator | None = None,
    empty_bearings0_body: ArrayLike | None = None,
    empty_weights_sr: ArrayLike | None = None,
) -> ReferenceFlow:
    """The former ``average_flow``'s fit, line for line, on inputs it accepts (the rejections are
    ``REJECTIONS``)."""
    p0 = np.asarray(bearings0_body, dtype=np.float64)
    p1 = np.asarray(bearings1_body, dtype=np.float64)
    n_given = p0.shape[0]
    w_all = np.ones(n_given) if weights is None else np.asarray(weights, dtype=np.float64)
    R1 = np.asarray(R_body1_to_ned, dtype=np.float64)
    R0 = R1 @ np.asarray(R_body1_to_body0, dtype=np.float64).T
    n0 = np.sqrt(np.einsum("ij,ij->i", p0, p0))
    n1 = np.sqrt(np.einsum("ij,ij->i", p1, p1))
    finite = np.isfinite(n0 + n1 + w_all) & (np.minimum(n0, n1) > 0.5) & (w_all > 0.0)
    n_used = int(np.count_nonzero(finite))
    assert n_used >= _MIN_POINTS
    if n_used < n_given:
        p0, p1, n0, n1, w = p0[finite], p1[finite], n0[finite], n1[finite], w_all[finite]
    else:
        w = w_all
    q0 = (p0 / n0[:, None]) @ R0.T
    q1 = (p1 / n1[:, None]) @ R1.T
    mid = q0 + q1
    mid /= np.sqrt(np.einsum("ij,ij->i", mid, mid))[:, None]
    f = q1 - q0
    f /= dt_s
    A = _ref_design_matrices(mid)
    idx = _default_samples(n_used) if rng is None else _draw_samples(rng, n_used)
    vec_m = _ref_least_median_fit(A, f, idx)
    r = _ref_residual_norms(A, f, vec_m)
    sigma = 1.4826 * (1.0 + 5.0 / max(n_used - 8, 1)) * math.sqrt(_ref_median(r * r))
    flow_median = _ref_median(np.sqrt(np.einsum("ij,ij->i", f, f)))
    threshold = max(2.5 * sigma, _MISFIT_FLOOR * flow_median, 1e-12)
    inliers = r <= threshold
    for _ in range(2):
        vec_m = _ref_weighted_fit(A, f, w * inliers)
        r = _ref_residual_norms(A, f, vec_m)
        refined = r <= threshold
        if np.array_equal(refined, inliers) or np.count_nonzero(refined) < _MIN_POINTS:
            break
        inliers = refined
    M = vec_m.reshape(3, 3)
    integral = cap_flow_integral_ned(aperture, M)
    if empty_bearings0_body is not None and empty_weights_sr is not None:
        qe = np.asarray(empty_bearings0_body, dtype=np.float64).reshape(-1, 3) @ R0.T
        we = np.asarray(empty_weights_sr, dtype=np.float64).reshape(-1)
        if qe.shape[0] == we.shape[0] and qe.shape[0] > 0:
            mq = qe @ M.T
            flow = mq - qe * np.einsum("ij,ij->i", qe, mq)[:, None]
            integral = integral - we @ flow
    w_ned = aperture.lambda_inverse_ned() @ integral
    if n_used < n_given:
        mask = np.zeros(n_given, dtype=bool)
        mask[np.flatnonzero(finite)[inliers]] = True
    else:
        mask = inliers
    n_in = int(np.count_nonzero(inliers))
    r_in = r[inliers]
    rms = math.sqrt(float(r_in @ r_in) / n_in) if n_in else math.nan
    return ReferenceFlow(np.asarray(w_ned, dtype=np.float64), n_given, n_used, n_in, rms, mask, M)


# ---------------------------------------------------------------------------------------------
# comparing the two
# ---------------------------------------------------------------------------------------------
def deviation(new: AverageFlow, ref: AverageFlow | ReferenceFlow) -> float:
    """The largest difference of ŵ and of M (relative above 1), after checking the decisions are the same."""
    assert new.points_given == ref.points_given
    assert new.points_used == ref.points_used
    assert new.inliers == ref.inliers
    np.testing.assert_array_equal(new.inlier_mask, ref.inlier_mask)
    scale_w = max(1.0, float(np.abs(ref.w_ned_1_s).max()))
    scale_m = max(1.0, float(np.abs(ref.M_ned_1_s).max()))
    if math.isnan(ref.residual_rms_1_s):
        assert math.isnan(new.residual_rms_1_s)
        d_rms = 0.0
    else:
        d_rms = abs(new.residual_rms_1_s - ref.residual_rms_1_s) / max(1.0, ref.residual_rms_1_s)
    return max(
        float(np.abs(new.w_ned_1_s - ref.w_ned_1_s).max()) / scale_w,
        float(np.abs(new.M_ned_1_s - ref.M_ned_1_s).max()) / scale_m,
        d_rms,
    )


def assert_equivalent(*args: Any, **kwargs: Any) -> float:
    """Both estimators on the same inputs (a fresh generator each if ``rng`` is a seed): same result."""
    seed = kwargs.pop("rng_seed", None)
    if seed is not None:
        kwargs["rng"] = np.random.default_rng(seed)
    ref = reference_average_flow(*args, **kwargs)
    if seed is not None:
        kwargs["rng"] = np.random.default_rng(seed)
    new = fit_alone(*args, **kwargs)
    d = deviation(new, ref)
    assert d <= TOLERANCE, d
    return d


def lk_noise(rng: np.random.Generator, p: NDArray[np.float64], rad: float) -> NDArray[np.float64]:
    """Bearings moved by an isotropic error of ``rad`` (LK's error on the sphere)."""
    return unit(p + rng.normal(scale=rad, size=p.shape))


cases = st.fixed_dictionaries(
    {
        "seed": st.integers(0, 2**32 - 1),
        "tilt_deg": st.floats(0.0, 60.0),
        "rot_deg": st.floats(0.0, 30.0),
        "motion_frac": st.floats(0.001, 0.05),
        "noise_rad": st.sampled_from([0.0, 1e-5, 1e-4, 1e-3]),
        "outliers": st.sampled_from([0.0, 0.1, 0.25, 0.4, 0.6]),
        "n": st.sampled_from([8, 9, 10, 12, 17, 40, 101, 202, 209, 210]),
        "weights": st.sampled_from(["none", "equal", "random"]),
        "rng": st.booleans(),
    }
)


def synthetic(c: dict[str, Any]) -> tuple[tuple[Any, ...], dict[str, Any]]:
    """A plane's bearings (test_average_flow's), with LK-like noise and gross outliers."""
    rng, aperture, eta, d0, dt, v, R0, R1 = draw_case(c)
    n = c["n"]
    p0, p1 = plane_bearings(aperture, eta, d0, v, dt, R0, R1, n=n)
    if c["noise_rad"] > 0.0:
        p1 = lk_noise(rng, p1, c["noise_rad"])
    bad = rng.random(n) < c["outliers"]
    if bad.any():
        p1[bad] = lk_noise(rng, p1[bad], math.radians(3.0))
    weights = {
        "none": None,
        "equal": np.full(n, aperture.area_sr / n),
        "random": rng.uniform(0.5, 1.5, n) * aperture.area_sr / n,
    }[c["weights"]]
    kwargs: dict[str, Any] = {"weights": weights}
    if c["rng"]:
        kwargs["rng_seed"] = int(rng.integers(2**31))
    return (aperture, p0, p1, R0.T @ R1, dt, R1), kwargs


@pytest.mark.slow
@EQUIVALENCE
@given(c=cases)
def test_that_synthetic_planes_give_the_former_estimate(c: dict[str, Any]) -> None:
    args, kwargs = synthetic(c)
    assert_equivalent(*args, **kwargs)


@pytest.mark.slow
@EQUIVALENCE
@given(
    c=cases,
    n_bad=st.integers(1, 12),
    kind=st.sampled_from(["nan", "inf", "short", "zero_weight", "negative_weight", "nan_weight"]),
)
def test_that_points_dropped_before_the_fit_are_dropped_alike(
    c: dict[str, Any], n_bad: int, kind: str
) -> None:
    args, kwargs = synthetic({**c, "n": max(c["n"], 20), "weights": "equal"})
    aperture, p0, p1, dR, dt, R1 = args
    rng = np.random.default_rng(c["seed"] + 1)
    rows = rng.choice(p0.shape[0], size=n_bad, replace=False)
    weights = kwargs["weights"].copy()
    if kind == "nan":
        p1[rows, rng.integers(3)] = np.nan
    elif kind == "inf":
        p0[rows, 0] = np.inf
    elif kind == "short":
        p0[rows] *= 0.3  # below half a unit vector
    else:
        weights[rows] = {"zero_weight": 0.0, "negative_weight": -1.0, "nan_weight": np.nan}[kind]
    kwargs["weights"] = weights
    assert_equivalent(aperture, p0, p1, dR, dt, R1, **kwargs)


@pytest.mark.slow
@EQUIVALENCE
@given(c=cases, n_empty=st.integers(0, 60))
def test_that_directions_seeing_nothing_are_taken_out_alike(c: dict[str, Any], n_empty: int) -> None:
    args, kwargs = synthetic(c)
    aperture, dR, R1 = args[0], args[3], args[5]
    rng = np.random.default_rng(c["seed"] + 2)
    R0 = R1 @ dR.T
    empty = aperture.sample_directions_ned(max(n_empty, 1), rng=rng)[:n_empty] @ R0
    kwargs["empty_bearings0_body"] = empty
    kwargs["empty_weights_sr"] = np.full(n_empty, aperture.area_sr / 210)
    assert_equivalent(*args, **kwargs)


def test_that_mismatched_or_missing_empty_directions_are_ignored_alike() -> None:
    args, kwargs = synthetic(
        {"seed": 5, "tilt_deg": 10.0, "rot_deg": 5.0, "motion_frac": 0.02, "noise_rad": 1e-4,
         "outliers": 0.1, "n": 210, "weights": "equal", "rng": False}
    )  # fmt: skip
    empty = args[0].sample_directions_ned(7)
    for eb, ew in ((empty, None), (None, np.ones(7)), (empty, np.ones(6)), (empty[:0], np.ones(0))):
        assert_equivalent(*args, **kwargs, empty_bearings0_body=eb, empty_weights_sr=ew)


# ---------------------------------------------------------------------------------------------
# tracks of rendered frames
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("size", [(160, 120), (320, 240)], ids=["160x120", "320x240"])
def test_that_tracks_of_rendered_planes_give_the_former_estimate(size: tuple[int, int]) -> None:
    sitl_cam, cam = cameras(*size)
    rng = np.random.default_rng(77 + size[0])
    for k in range(8):
        case = random_case(rng, tilted=k % 2 == 1)
        tracks = track_case(sitl_cam, cam, case)
        assert tracks.status is TrackStatus.OK
        ap = Aperture.around(case.eta_ned, THETA0)
        dR = case.R0.T @ case.R1
        assert_equivalent(
            ap, tracks.bearings0_body, tracks.bearings1_body, dR, 0.04, case.R1, tracks.weights_sr
        )
        # and around an axis off the normal (eq 12), with the tracks' empty directions
        off = Aperture.around(
            unit(case.eta_ned + 0.2 * unit(np.cross(case.eta_ned, [1.0, 0.0, 0.0]))), THETA0
        )
        assert_equivalent(
            off, tracks.bearings0_body, tracks.bearings1_body, dR, 0.04, case.R1, tracks.weights_sr,
            empty_bearings0_body=tracks.empty_bearings0_body, empty_weights_sr=tracks.empty_weights_sr,
        )  # fmt: skip


def test_that_tracks_across_a_step_in_depth_give_the_former_estimate() -> None:
    """Two flows in one cap (the edge of a 0.6 m step): the outlier search has a real choice to make."""
    sitl_cam, cam = cameras(320, 240)
    world = steps(x0_m=0.0, n_steps=1, rise_m=0.6, run_m=1.0, seed=5)
    renderer = Renderer(world, sitl_cam, rng=np.random.default_rng(5))
    R0 = rotvec_to_rotation([0.02, -0.05, 0.1])
    R1 = rotvec_to_rotation([0.03, -0.02, 0.14])
    down = Aperture.around([0.0, 0.0, 1.0], THETA0)
    dt = 0.16
    for x in (-0.4, -0.2, 0.0, 0.2):
        p0 = np.array([x, 0.0, -1.5])
        a = renderer.render(p0, rotation_to_quat(R0))
        b = renderer.render(p0 + np.array([0.5, 0.0, 0.0]) * dt, rotation_to_quat(R1))
        (tracks,) = track_pair(cam, [down], a, R0, b, R1, t0_s=0.0, t1_s=dt)
        assert tracks.status is TrackStatus.OK
        assert_equivalent(
            down, tracks.bearings0_body, tracks.bearings1_body, R0.T @ R1, dt, R1, tracks.weights_sr,
            empty_bearings0_body=tracks.empty_bearings0_body, empty_weights_sr=tracks.empty_weights_sr,
        )  # fmt: skip


# ---------------------------------------------------------------------------------------------
# degenerate inputs and the rejection paths
# ---------------------------------------------------------------------------------------------
def test_that_no_motion_and_pure_rotation_give_the_former_estimate() -> None:
    rng = np.random.default_rng(3)
    aperture = Aperture.around([0.0, 0.0, 1.0], THETA0)
    p = aperture.sample_directions_ned(210)
    assert_equivalent(aperture, p, p, np.eye(3), 0.04, np.eye(3))  # bit for bit no flow
    for angle_deg in (0.5, 5.0, 30.0, 90.0):
        R0 = random_rotation(rng, np.pi)
        R1 = R0 @ rotvec_to_rotation(unit(rng.normal(size=3)) * math.radians(angle_deg))
        p0, p1 = plane_bearings(aperture, aperture.axis_ned, 2.0, np.zeros(3), 0.04, R0, R1)
        assert_equivalent(aperture, p0, p1, R0.T @ R1, 0.04, R1)


def test_that_degenerate_point_sets_give_the_former_estimate() -> None:
    """Points on a few directions only, or on one great circle: the fits are rank deficient."""
    aperture = Aperture.around([0.0, 0.0, 1.0], THETA0)
    v, d0, dt = np.array([0.4, -0.2, 0.1]), 3.0, 0.04
    p0, p1 = plane_bearings(aperture, aperture.axis_ned, d0, v, dt, np.eye(3), np.eye(3), n=210)
    for picks in ([0] * 10, [0, 50] * 6, [0, 50, 100] * 4, [3, 70, 140, 200] * 3):
        assert_equivalent(aperture, p0[picks], p1[picks], np.eye(3), dt, np.eye(3))
    # a great circle through the cap: every point in the plane y = 0, four directions of M unseen
    t = np.linspace(-0.3, 0.3, 40)
    q = np.column_stack([np.sin(t), np.zeros_like(t), np.cos(t)])
    P = q * (d0 / q[:, 2])[:, None]
    q1 = unit(P - v * dt)
    assert_equivalent(aperture, q, q1, np.eye(3), dt, np.eye(3))


def test_that_an_ill_conditioned_fit_is_as_close_as_the_former_is_to_itself() -> None:
    """Noise takes the midpoints off the great circle by 1e-4: the unseen directions' eigenvalues
    rise to ~1e-9 of the largest, above the cut (1e-12), and the fit's condition number to ~1e10.
    Rounding then moves ŵ by ~1e-16 × 1e10: the former estimator's own ŵ moves by as much when every
    bearing moves by one ulp. The new one is within that, with the same decisions.
    """
    rng = np.random.default_rng(4)
    aperture = Aperture.around([0.0, 0.0, 1.0], THETA0)
    v, d0, dt = np.array([0.4, -0.2, 0.1]), 3.0, 0.04
    t = np.linspace(-0.3, 0.3, 40)
    q = np.column_stack([np.sin(t), np.zeros_like(t), np.cos(t)])
    q1 = lk_noise(rng, unit(q * (d0 / q[:, 2])[:, None] - v * dt), 1e-4)
    ref = reference_average_flow(aperture, q, q1, np.eye(3), dt, np.eye(3))
    own = 0.0
    for _ in range(5):
        ulp = q1 * (1.0 + rng.choice([-1.0, 0.0, 1.0], size=q1.shape) * np.finfo(float).eps)
        moved = reference_average_flow(aperture, q, ulp, np.eye(3), dt, np.eye(3))
        own = max(own, float(np.abs(moved.w_ned_1_s - ref.w_ned_1_s).max()))
    new = fit_alone(aperture, q, q1, np.eye(3), dt, np.eye(3))
    deviation(new, ref)  # the same decisions
    assert own > 1e-9  # ill-conditioned indeed
    assert float(np.abs(new.w_ned_1_s - ref.w_ned_1_s).max()) <= 10.0 * own


def test_that_every_rejection_is_the_former_error() -> None:
    """The former estimator's messages, as it gave them."""
    aperture = Aperture.around([0.0, 0.0, 1.0], THETA0)
    p = aperture.sample_directions_ned(20)
    nan_rows = p.copy()
    nan_rows[:13] = np.nan
    dt, bearings = "time between exposures must be positive, got ", "bearings must be two (N, 3) arrays, got "
    only_0, only_7 = (f"only {n} usable points in the aperture (need 8)" for n in (0, 7))
    bad: list[tuple[tuple[Any, ...], dict[str, Any], str]] = [
        ((aperture, p, p, np.eye(3), 0.0, np.eye(3)), {}, dt + "0.0"),
        ((aperture, p, p, np.eye(3), -0.04, np.eye(3)), {}, dt + "-0.04"),
        ((aperture, p, p, np.eye(3), math.nan, np.eye(3)), {}, dt + "nan"),
        ((aperture, p, p, np.eye(3), math.inf, np.eye(3)), {}, dt + "inf"),
        ((aperture, p, p[:19], np.eye(3), 0.04, np.eye(3)), {}, bearings + "(20, 3) and (19, 3)"),
        ((aperture, p[:, :2], p[:, :2], np.eye(3), 0.04, np.eye(3)), {}, bearings + "(20, 2) and (20, 2)"),
        ((aperture, p[0], p[0], np.eye(3), 0.04, np.eye(3)), {}, bearings + "(3,) and (3,)"),
        ((aperture, p, p, np.eye(3), 0.04, np.eye(3)), {"weights": np.ones(19)}, "weights must have shape (20,), got (19,)"),  # noqa: E501
        ((aperture, p[:7], p[:7], np.eye(3), 0.04, np.eye(3)), {}, only_7),
        ((aperture, p[:0], p[:0], np.eye(3), 0.04, np.eye(3)), {}, only_0),
        ((aperture, nan_rows, p, np.eye(3), 0.04, np.eye(3)), {}, only_7),
        ((aperture, p, p, np.eye(3), 0.04, np.eye(3)), {"weights": np.r_[np.zeros(13), np.ones(7)]}, only_7),
    ]  # fmt: skip
    for args, kwargs, message in bad:
        with pytest.raises(EstimationError, match=f"^{re.escape(message)}$"):
            fit_alone(*args, **kwargs)
        with pytest.raises(EstimationError, match=f"^{re.escape(message)}$"):
            FlowPoints.from_bearings(*args, **kwargs)


# ---------------------------------------------------------------------------------------------
# the batched entry point
# ---------------------------------------------------------------------------------------------
@pytest.mark.slow
@EQUIVALENCE
@given(batch=st.lists(cases, min_size=1, max_size=4))
def test_that_a_batch_gives_each_aperture_its_own_estimate(batch: list[dict[str, Any]]) -> None:
    """Beside others, padded to the longest: the same decisions, ŵ and M to rounding."""
    inputs = [synthetic({**c, "rng": False}) for c in batch]
    together = average_flows([FlowPoints.from_bearings(*args, **kwargs) for args, kwargs in inputs])
    assert len(together) == len(inputs)
    for (args, kwargs), flow in zip(inputs, together, strict=True):
        assert deviation(flow, reference_average_flow(*args, **kwargs)) <= TOLERANCE
        alone = fit_alone(*args, **kwargs)
        # padding changes the order BLAS sums in: rounding, which a fit close to its 8 degrees of
        # freedom amplifies (9 points with 5 inliers: 1.04e-12), still a hundredth of TOLERANCE
        assert deviation(flow, alone) <= 1e-11


def test_that_an_empty_batch_is_no_flows() -> None:
    assert average_flows([]) == []


def test_that_the_estimate_is_the_same_bits_run_after_run() -> None:
    args, kwargs = synthetic(
        {"seed": 11, "tilt_deg": 20.0, "rot_deg": 10.0, "motion_frac": 0.03, "noise_rad": 1e-3,
         "outliers": 0.25, "n": 210, "weights": "random", "rng": False}
    )  # fmt: skip
    first = fit_alone(*args, **kwargs)
    for _ in range(5):
        again = fit_alone(*args, **kwargs)
        np.testing.assert_array_equal(first.w_ned_1_s, again.w_ned_1_s)
        np.testing.assert_array_equal(first.M_ned_1_s, again.M_ned_1_s)
