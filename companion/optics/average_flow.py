"""The derotated average optical flow of one aperture from tracked bearing pairs (eq 8–12).

Each tracked point gives its bearing at two exposure instants, in the body frame of each. Both are
turned into the inertial frame with the attitude at their own instant, which removes the
rotational flow exactly, however large the rotation between frames (the paper's ``Ω × p`` term is
its first-order form). What is left is the translational flow of eq 7 in the inertial frame,

    f(q) = −(⟨q, η⟩ / d) π_q v = −π_q M q,   M = v ηᵀ / d,

a field linear in the 3×3 matrix ``M``. ``M`` is fitted to the points by least squares weighted by
the solid angle each point stands for, with gross outliers rejected by least median of squares
then a reweighted refit (the paper's "least-squares estimation of motion parameters"). The cap
integral ``∫ π_q M q dA`` is then taken in closed form from the cap's moments, so points lost to
the image border or to outliers do not bias the integral, and ``ŵ = R̂t Λ⁻¹ R̂tᵀ ∫ π_q M q dA``
(eq 11), which is ``v/d`` when ``η̂ = η`` and ``R̂t Λ⁻¹ Λ̂ R̂tᵀ v/d`` otherwise (eq 12).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.errors import EstimationError
from companion.geometry import Mat3, Vec3
from companion.optics.aperture import Aperture, cap_first_moment, cap_third_moment

MIN_POINTS = 8
_SAMPLE_SIZE = 5  # points per hypothesis: 10 independent equations for the model's 8 dof
_HYPOTHESES = 48  # P(no all-inlier sample) < 1e-5 at 25 % outliers
_MISFIT_FLOOR = 0.02
_DEFAULT_SEED = 0x5EED
_RCOND2 = 1e-12  # squared: singular values below 1e-6 of the largest are taken as zero


@dataclass(frozen=True)
class AverageFlow:
    """One aperture's derotated average flow ``ŵ`` (NED, 1/s) and how it was obtained."""

    w_ned_1_s: Vec3
    points_given: int
    points_used: int
    inliers: int
    residual_rms_1_s: float
    inlier_mask: NDArray[np.bool_]
    M_ned_1_s: Mat3  # the fitted flow model f(q) = −π_q M q (M = v ηᵀ/d for a plane), up to M + cI

    def around(self, aperture: Aperture) -> Vec3:
        """The flow of eq 10–11 for another cap, from the same fitted model (e.g. the known normal's)."""
        return np.asarray(aperture.lambda_inverse_ned() @ cap_flow_integral_ned(aperture, self.M_ned_1_s))

    @property
    def inlier_ratio(self) -> float:
        """Inliers over the finite points given."""
        return self.inliers / self.points_used if self.points_used else 0.0


def _design_matrices(m_ned: NDArray[np.float64]) -> NDArray[np.float64]:
    """Per point the 3×9 matrix ``A_k`` with ``f_k = A_k vec(M)`` (row-major vec)."""
    n = m_ned.shape[0]
    proj = np.eye(3)[None, :, :] - m_ned[:, :, None] * m_ned[:, None, :]
    return np.asarray(-(proj[:, :, :, None] * m_ned[:, None, None, :]).reshape(n, 3, 9))


def _weighted_fit(
    A: NDArray[np.float64], f: NDArray[np.float64], weights: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Weighted least-squares ``vec(M)``, minimum-norm along the unobservable ``M + cI``."""
    sw = np.sqrt(weights)
    Aw = (A * sw[:, None, None]).reshape(-1, 9)
    fw = (f * sw[:, None]).reshape(-1)
    # the normal equations' pseudo-inverse: a 9×9 eigensolve instead of an SVD of the (3N, 9)
    # system; the null direction vec(I) (and any other below 1e-6 of the largest singular value)
    # is left out, which is the minimum-norm solution
    lam, V = np.linalg.eigh(Aw.T @ Aw)
    keep = lam > _RCOND2 * lam[-1]
    Vk = V[:, keep]
    return np.asarray(Vk @ ((Vk.T @ (Aw.T @ fw)) / lam[keep]))


def _residual_norms(
    A: NDArray[np.float64], f: NDArray[np.float64], vec_m: NDArray[np.float64]
) -> NDArray[np.float64]:
    r = (A.reshape(-1, 9) @ vec_m).reshape(-1, 3) - f
    return np.asarray(np.sqrt(np.einsum("ij,ij->i", r, r)))


def _draw_samples(rng: np.random.Generator, n: int) -> NDArray[np.intp]:
    """``_HYPOTHESES`` minimal samples of ``_SAMPLE_SIZE`` distinct indices among ``n``."""
    return np.asarray(np.argsort(rng.random((_HYPOTHESES, n)), axis=1)[:, :_SAMPLE_SIZE])


@functools.lru_cache(maxsize=256)
def _default_samples(n: int) -> NDArray[np.intp]:
    """The samples the default seed draws for ``n`` points (a function of ``n`` alone, so cached)."""
    idx = _draw_samples(np.random.default_rng(_DEFAULT_SEED), n)
    idx.setflags(write=False)
    return idx


def _least_median_fit(
    A: NDArray[np.float64], f: NDArray[np.float64], idx: NDArray[np.intp]
) -> NDArray[np.float64]:
    """The hypothesis, from the minimal samples ``idx`` (H, k), with the least median residual."""
    n = A.shape[0]
    h = idx.shape[0]
    As = A[idx].reshape(h, -1, 9)
    fs = f[idx].reshape(h, -1, 1)
    AsT = As.transpose(0, 2, 1)
    # the null direction M + cI is fixed by a tiny ridge: it does not change any flow
    AtA = AsT @ As + 1e-12 * np.eye(9)
    sols = np.linalg.solve(AtA, AsT @ fs)[:, :, 0]
    d = sols @ A.reshape(-1, 9).T  # (H, 3N): each hypothesis's flow at each point
    d -= f.reshape(1, -1)
    d *= d
    d3 = d.reshape(h, n, 3)
    r2 = d3[:, :, 0] + d3[:, :, 1] + d3[:, :, 2]
    r2.sort(axis=1)  # numpy's sort is vectorised; a two-element partition (np.median) is not
    m = n // 2
    median = r2[:, m] if n % 2 else 0.5 * (r2[:, m - 1] + r2[:, m])
    return np.asarray(sols[int(np.argmin(median))])


def cap_flow_integral_ned(aperture: Aperture, M_ned: Mat3) -> Vec3:
    """``∫_cap π_q M q dA`` in closed form (NED), for the flow field ``f(q) = −π_q M q``."""
    R = aperture.R_cap_to_ned
    M = (R.T @ M_ned @ R).tolist()
    # ∫ M q dA − ∫ q (qᵀ M q) dA: the cap's first moment is (0, 0, m1) and its third moment's
    # only entries are xxz, yyz (t1) and zzz (t3), in the cap's frame
    m1, t1, t3 = _cap_moments(aperture.theta0_rad)
    integral_cap = np.array(
        [
            m1 * M[0][2] - t1 * (M[0][2] + M[2][0]),
            m1 * M[1][2] - t1 * (M[1][2] + M[2][1]),
            m1 * M[2][2] - t1 * (M[0][0] + M[1][1]) - t3 * M[2][2],
        ]
    )
    return np.asarray(R @ integral_cap)


@functools.lru_cache(maxsize=64)
def _cap_moments(theta0_rad: float) -> tuple[float, float, float]:
    """The cap's first moment's z and its third moment's xxz and zzz entries, in its frame."""
    T = cap_third_moment(theta0_rad)
    return float(cap_first_moment(theta0_rad)[2]), float(T[0, 0, 2]), float(T[2, 2, 2])


def average_flow(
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
) -> AverageFlow:
    """Derotated average flow ``ŵ`` of eq 10–12 from bearing pairs of one aperture.

    ``bearings0_body``/``bearings1_body``: (N, 3) unit vectors at the first and second exposure,
    each in the body frame at its own instant. ``R_body1_to_body0``: the body's rotation between
    the exposures (a vector in body-1 coordinates, expressed in body-0). ``R_body1_to_ned``: the
    attitude at the second exposure. ``weights``: solid angle each point stands for (default
    equal, right for points sampled uniformly in solid angle). ``rng`` seeds the outlier search
    (default: a fixed seed, so the estimator is a deterministic function of its inputs).
    ``empty_bearings0_body`` (body frame at the first exposure) and ``empty_weights_sr``: directions
    of the cap known to see nothing (in view, no texture: sky, a black background); they are taken
    out of the cap integral, as a surface at infinity, so the model is integrated only where it was
    observed. The result holds ``v/d`` at the midpoint of the two exposures.
    """
    if not dt_s > 0.0 or not np.isfinite(dt_s):
        raise EstimationError(f"time between exposures must be positive, got {dt_s}")
    p0 = np.asarray(bearings0_body, dtype=np.float64)
    p1 = np.asarray(bearings1_body, dtype=np.float64)
    if p0.ndim != 2 or p0.shape[1] != 3 or p0.shape != p1.shape:
        raise EstimationError(f"bearings must be two (N, 3) arrays, got {p0.shape} and {p1.shape}")
    n_given = p0.shape[0]
    w_all = np.ones(n_given) if weights is None else np.asarray(weights, dtype=np.float64)
    if w_all.shape != (n_given,):
        raise EstimationError(f"weights must have shape ({n_given},), got {w_all.shape}")
    R1 = np.asarray(R_body1_to_ned, dtype=np.float64)
    R0 = R1 @ np.asarray(R_body1_to_body0, dtype=np.float64).T

    n0 = np.sqrt(np.einsum("ij,ij->i", p0, p0))
    n1 = np.sqrt(np.einsum("ij,ij->i", p1, p1))
    # a non-finite bearing has a non-finite norm, and a non-finite sum with the weight
    finite = np.isfinite(n0 + n1 + w_all) & (np.minimum(n0, n1) > 0.5) & (w_all > 0.0)
    n_used = int(np.count_nonzero(finite))
    if n_used < MIN_POINTS:
        raise EstimationError(f"only {n_used} usable points in the aperture (need {MIN_POINTS})")
    if n_used < n_given:
        p0, p1, n0, n1, w = p0[finite], p1[finite], n0[finite], n1[finite], w_all[finite]
    else:
        w = w_all

    q0 = (p0 / n0[:, None]) @ R0.T
    q1 = (p1 / n1[:, None]) @ R1.T
    # the chord q1 − q0 is exactly tangent to the sphere at the midpoint direction
    mid = q0 + q1
    mid /= np.sqrt(np.einsum("ij,ij->i", mid, mid))[:, None]
    f = q1 - q0
    f /= dt_s
    A = _design_matrices(mid)

    idx = _default_samples(n_used) if rng is None else _draw_samples(rng, n_used)
    vec_m = _least_median_fit(A, f, idx)
    r = _residual_norms(A, f, vec_m)
    # classical LMedS threshold, floored at the model's own misfit: the first-order flow model
    # departs from finite inter-frame motion by a few parts in a hundred of the flow
    sigma = 1.4826 * (1.0 + 5.0 / max(n_used - 8, 1)) * math.sqrt(_median(r * r))
    flow_median = _median(np.sqrt(np.einsum("ij,ij->i", f, f)))
    threshold = max(2.5 * sigma, _MISFIT_FLOOR * flow_median, 1e-12)
    inliers = r <= threshold
    for _ in range(2):
        vec_m = _weighted_fit(A, f, w * inliers)
        r = _residual_norms(A, f, vec_m)
        refined = r <= threshold
        if np.array_equal(refined, inliers) or np.count_nonzero(refined) < MIN_POINTS:
            break
        inliers = refined

    M = vec_m.reshape(3, 3)
    integral = cap_flow_integral_ned(aperture, M)
    if empty_bearings0_body is not None and empty_weights_sr is not None:
        qe = np.asarray(empty_bearings0_body, dtype=np.float64).reshape(-1, 3) @ R0.T
        we = np.asarray(empty_weights_sr, dtype=np.float64).reshape(-1)
        if qe.shape[0] == we.shape[0] and qe.shape[0] > 0:
            mq = qe @ M.T  # M q for each empty direction
            flow = mq - qe * np.einsum("ij,ij->i", qe, mq)[:, None]  # π_q M q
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
    return AverageFlow(
        w_ned_1_s=np.asarray(w_ned, dtype=np.float64),
        points_given=n_given,
        points_used=n_used,
        inliers=n_in,
        residual_rms_1_s=rms,
        inlier_mask=mask,
        M_ned_1_s=M,
    )


def _median(x: NDArray[np.float64]) -> float:
    """The median of ``x`` (not empty), as ``np.median``: numpy's sort is vectorised, its median not."""
    k = x.size
    xs = np.sort(x)
    return float(xs[k // 2]) if k % 2 else float(0.5 * (xs[k // 2 - 1] + xs[k // 2]))
