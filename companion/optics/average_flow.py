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

Two steps, so that several apertures are fitted in one call: ``FlowPoints.from_bearings`` checks
one aperture's bearing pairs and turns them into the inertial frame (it raises ``EstimationError``
for that aperture alone), and ``average_flows`` fits a list of them, every numpy call of the fit
shared by the batch (the apertures' points side by side, padded to the longest); one aperture is
a batch of one. The outlier search draws from a fixed seed by default, so the estimate
is a deterministic function of its inputs and of the batch it is fitted in: an aperture fitted
alone or beside others differs by rounding only (BLAS sums padded rows in another order), with
the same inliers.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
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
_RIDGE = 1e-12  # fixes a hypothesis's null direction M + cI: it does not change any flow
_REFITS = 2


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


# --------------------------------------------------------------------------- the outlier search
def _draw_samples(rng: np.random.Generator, n: int) -> NDArray[np.intp]:
    """``_HYPOTHESES`` minimal samples of ``_SAMPLE_SIZE`` distinct indices among ``n``."""
    return np.asarray(np.argsort(rng.random((_HYPOTHESES, n)), axis=1)[:, :_SAMPLE_SIZE])


@functools.lru_cache(maxsize=256)
def _default_samples(n: int) -> NDArray[np.intp]:
    """The samples the default seed draws for ``n`` points (a function of ``n`` alone, so cached)."""
    idx = _draw_samples(np.random.default_rng(_DEFAULT_SEED), n)
    idx.setflags(write=False)
    return idx


# --------------------------------------------------------------------------- the cap's constants
@dataclass(frozen=True)
class _CapConstants:
    """What the fitted model's integral over one cap needs, computed once per cap geometry."""

    lambda_inverse_ned: Mat3  # R̂t Λ⁻¹ R̂tᵀ (eq 10–11)
    w_of_vec_m: NDArray[np.float64]  # (3, 9): ŵ = this @ vec(M), the closed-form integral then Λ⁻¹


@functools.lru_cache(maxsize=64)
def _cap_constants_of(theta0_rad: float, R_bytes: bytes) -> _CapConstants:
    R = np.frombuffer(R_bytes, dtype=np.float64).reshape(3, 3).copy()
    aperture = Aperture(axis_ned=R[:, 2].copy(), theta0_rad=theta0_rad, R_cap_to_ned=R)
    lam_inv = aperture.lambda_inverse_ned()
    integral = np.column_stack([cap_flow_integral_ned(aperture, e.reshape(3, 3)) for e in np.eye(9)])
    lam_inv.setflags(write=False)
    w_of_vec_m = lam_inv @ integral
    w_of_vec_m.setflags(write=False)
    return _CapConstants(lam_inv, w_of_vec_m)


def _cap_constants(aperture: Aperture) -> _CapConstants:
    R = np.ascontiguousarray(aperture.R_cap_to_ned, dtype=np.float64)
    return _cap_constants_of(float(aperture.theta0_rad), R.tobytes())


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


# --------------------------------------------------------------------------- the inputs
_ONES3 = np.ones(3)


@dataclass(frozen=True, eq=False)
class FlowPoints:
    """One aperture's usable bearing pairs, checked and in the inertial frame: what ``average_flows`` fits.

    ``q_ned`` (3, N): each pair's midpoint direction; ``f_ned_1_s`` (3, N): its chord over the time
    between the exposures, tangent to the sphere at ``q_ned`` (the translational flow of eq 7,
    derotated). ``used``: which of the ``points_given`` pairs these are (None: all of them).
    ``samples`` (H, k): the outlier search's minimal samples. ``empty_q_ned`` (M, 3) and
    ``empty_weights_sr`` (M,): the cap's directions known to see nothing (``from_bearings``).
    """

    aperture: Aperture
    q_ned: NDArray[np.float64]
    f_ned_1_s: NDArray[np.float64]
    weights_sr: NDArray[np.float64]
    points_given: int
    used: NDArray[np.bool_] | None
    samples: NDArray[np.intp]
    empty_q_ned: NDArray[np.float64] | None = None
    empty_weights_sr: NDArray[np.float64] | None = None

    @property
    def points_used(self) -> int:
        """The pairs kept (finite, of unit length, positive weight)."""
        return int(self.q_ned.shape[1])

    @staticmethod
    def from_bearings(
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
    ) -> FlowPoints:
        """Check one aperture's bearing pairs and derotate them, for ``average_flows`` to fit.

        ``bearings0_body``/``bearings1_body``: (N, 3) unit vectors at the first and second exposure,
        each in the body frame at its own instant. ``R_body1_to_body0``: the body's rotation between
        the exposures (a vector in body-1 coordinates, expressed in body-0). ``R_body1_to_ned``: the
        attitude at the second exposure. ``weights``: solid angle each point stands for (default
        equal, right for points sampled uniformly in solid angle). ``rng`` seeds the outlier search
        (default: a fixed seed, so the estimator is a deterministic function of its inputs).
        ``empty_bearings0_body`` (body frame at the first exposure) and ``empty_weights_sr``: directions
        of the cap known to see nothing (in view, no texture: sky, a black background); they are taken
        out of the cap integral, as a surface at infinity, so the model is integrated only where it was
        observed. The fitted flow holds ``v/d`` at the midpoint of the two exposures.

        Raises ``EstimationError`` for a non-positive ``dt_s``, mis-shaped bearings or weights, or
        fewer than ``MIN_POINTS`` usable pairs.
        """
        if not dt_s > 0.0 or not math.isfinite(dt_s):
            raise EstimationError(f"time between exposures must be positive, got {dt_s}")
        p0 = np.asarray(bearings0_body, dtype=np.float64)
        p1 = np.asarray(bearings1_body, dtype=np.float64)
        if p0.ndim != 2 or p0.shape[1] != 3 or p0.shape != p1.shape:
            raise EstimationError(f"bearings must be two (N, 3) arrays, got {p0.shape} and {p1.shape}")
        n_given = p0.shape[0]
        w = np.ones(n_given) if weights is None else np.asarray(weights, dtype=np.float64)
        if w.shape != (n_given,):
            raise EstimationError(f"weights must have shape ({n_given},), got {w.shape}")
        R1 = np.asarray(R_body1_to_ned, dtype=np.float64)
        R0 = R1 @ np.asarray(R_body1_to_body0, dtype=np.float64).T

        p = np.stack((p0, p1))  # (2, N, 3): both exposures at once
        norms = np.sqrt((p * p) @ _ONES3)
        # a non-finite bearing has a non-finite norm, and a non-finite sum with the weight
        total = norms[0] + norms[1] + w
        used: NDArray[np.bool_] | None = None  # None: all of them (the usual case, checked at once)
        if not (n_given and total.max() < math.inf and norms.min() > 0.5 and w.min() > 0.0):
            used = np.isfinite(total) & (np.minimum(norms[0], norms[1]) > 0.5) & (w > 0.0)
        n_used = n_given if used is None else int(np.count_nonzero(used))
        if n_used < MIN_POINTS:
            raise EstimationError(f"only {n_used} usable points in the aperture (need {MIN_POINTS})")
        if used is not None:
            p, norms, w = p[:, used], norms[:, used], w[used]

        # (3, N) from here on: the per-point arithmetic runs along the points
        q = np.stack((R0, R1)) @ (p / norms[:, :, None]).transpose(0, 2, 1)
        # the chord q1 − q0 is exactly tangent to the sphere at the midpoint direction
        mid = q[0] + q[1]
        mid /= np.sqrt(_ONES3 @ (mid * mid))
        f = q[1] - q[0]
        f /= dt_s

        samples = _default_samples(n_used) if rng is None else _draw_samples(rng, n_used)
        empty_q = empty_w = None
        if empty_bearings0_body is not None and empty_weights_sr is not None:
            eb = np.asarray(empty_bearings0_body, dtype=np.float64).reshape(-1, 3)
            we = np.asarray(empty_weights_sr, dtype=np.float64).reshape(-1)
            if eb.shape[0] == we.shape[0] and eb.shape[0] > 0:
                empty_q, empty_w = eb @ R0.T, we
        return FlowPoints(aperture, mid, f, w, n_given, used, samples, empty_q, empty_w)


# --------------------------------------------------------------------------- the fit
_EYE3 = np.eye(3)[:, :, None]
_RIDGED = np.arange(0, 90, 11)  # the diagonal of the 9×9 block, in a row-major 10×10


class _Batch:
    """Several apertures' fits at once: their points side by side, (B, ·, N), padded to the largest N.

    ``design`` (B, 10, 3, N): ``[b, :9, i, k]`` is the i-th row of ``A_k = −π_k ⊗ q_kᵀ`` (so that
    ``f_k = A_k vec(M)``, row-major vec) and ``[b, 9, i, k]`` is ``f_k,i``: ``[vec(M), −1] ·
    design[b, :, i, k]`` is a residual, and ``designᵀ design`` holds ``AᵀA`` and ``Aᵀf`` side by
    side. Padding points have ``q = f = 0`` (no equation) and an infinite residual: they sort last
    and are never inliers. Every step is one numpy call for the whole batch.
    """

    def __init__(self, points: Sequence[FlowPoints]) -> None:
        self.points = points
        b = len(points)
        self.n_of = [p.points_used for p in points]
        n = max(self.n_of)
        if b == 1:
            q, f, w = points[0].q_ned[None], points[0].f_ned_1_s[None], points[0].weights_sr[None]
        elif min(self.n_of) == n:
            q = np.stack([p.q_ned for p in points])
            f = np.stack([p.f_ned_1_s for p in points])
            w = np.stack([p.weights_sr for p in points])
        else:
            q, f, w = np.zeros((b, 3, n)), np.zeros((b, 3, n)), np.zeros((b, n))
            for j, p in enumerate(points):
                q[j, :, : p.points_used] = p.q_ned
                f[j, :, : p.points_used] = p.f_ned_1_s
                w[j, : p.points_used] = p.weights_sr
        self.f, self.w = f, w
        self.padding: NDArray[np.float64] | None = None
        if min(self.n_of) < n:
            self.padding = np.where(np.arange(n) < np.array(self.n_of)[:, None], 0.0, np.inf)
        qq_minus_eye = q[:, :, None, :] * q[:, None, :, :]
        qq_minus_eye -= _EYE3
        design = np.empty((b, 10, 3, n))  # [:9] split (j, l) is a view: splitting an axis never copies
        np.multiply(qq_minus_eye[:, :, None], q[:, None, :, None], out=design[:, :9].reshape(b, 3, 3, 3, n))
        design[:, 9] = f
        self.design = design
        self.rows = design.reshape(b, 10, 3 * n)
        self.batch = np.arange(b)
        # each aperture's median ranks: the lower and upper middle (one and the same for an odd count)
        self.lo = np.array([(m - 1) // 2 for m in self.n_of])
        self.hi = None if all(m % 2 for m in self.n_of) else np.array([m // 2 for m in self.n_of])

    def _medians(self, sorted_: NDArray[np.float64]) -> NDArray[np.float64]:
        """Each aperture's median of ``sorted_`` (B, …, N), sorted along N."""
        lo = sorted_[self.batch, ..., self.lo]
        if self.hi is None:
            return np.asarray(lo)
        return np.asarray(0.5 * (lo + sorted_[self.batch, ..., self.hi]))  # an odd count's: x itself

    def _residual_norms(self) -> NDArray[np.float64]:
        """``|A_k vec(M) − f_k|`` at each point of each aperture's model ``self.x`` (B, 10)."""
        b, _, _, n = self.design.shape
        e = self.x[:, None, :] @ self.rows
        e *= e
        r2 = e.reshape(b, 3, n).sum(axis=1)
        if self.padding is not None:
            r2 += self.padding
        return np.asarray(np.sqrt(r2))

    def least_median(self) -> None:
        """Per aperture, the minimal samples' least-squares models; the one with the least median
        squared residual; the inlier threshold it gives."""
        b, _, _, n = self.design.shape
        by_point = np.ascontiguousarray(self.design.transpose(0, 3, 2, 1)).reshape(b * n, 30)
        idx = _sample_rows(self.points, n)
        rows = by_point[idx].reshape(-1, 3 * _SAMPLE_SIZE, 10)  # (BH, 3k, 10)
        G = rows.transpose(0, 2, 1) @ rows
        # the null direction M + cI is fixed by a tiny ridge: it does not change any flow
        G.reshape(-1, 100)[:, _RIDGED] += _RIDGE
        x = np.empty((b, _HYPOTHESES, 10))
        x[:, :, :9] = np.linalg.solve(G[:, :9, :9], G[:, :9, 9:]).reshape(b, _HYPOTHESES, 9)
        x[:, :, 9] = -1.0
        # each hypothesis's squared residual at each point, a flow component at a time: (B, H, N)
        # arrays only, the (B, H, 3N) one would be the call's largest by far
        r2, d = np.empty((b, _HYPOTHESES, n)), np.empty((b, _HYPOTHESES, n))
        np.matmul(x, self.design[:, :, 0], out=r2)
        np.square(r2, out=r2)
        for i in (1, 2):
            np.matmul(x, self.design[:, :, i], out=d)
            np.square(d, out=d)
            r2 += d
        del d
        if self.padding is not None:
            r2 += self.padding[:, None, :]
        medians = self._medians(np.sort(r2, axis=-1))  # numpy's sort is vectorised, np.median not
        best = np.argmin(medians, axis=1)
        self.x = x[self.batch, best]  # (B, 10)
        self.r = np.sqrt(r2[self.batch, best])
        # classical LMedS threshold, floored at the model's own misfit: the first-order flow model
        # departs from finite inter-frame motion by a few parts in a hundred of the flow
        flow = np.sqrt((self.f * self.f).sum(axis=1))
        if self.padding is not None:
            flow += self.padding
        flow.sort(axis=-1)
        threshold = []
        for m, r2_median, flow_median in zip(
            self.n_of, medians[self.batch, best].tolist(), self._medians(flow).tolist(), strict=True
        ):
            sigma = 1.4826 * (1.0 + 5.0 / max(m - 8, 1)) * math.sqrt(r2_median)
            threshold.append(max(2.5 * sigma, _MISFIT_FLOOR * flow_median, 1e-12))
        self.threshold = np.array(threshold)[:, None]
        self.inliers = self.r <= self.threshold

    def refit(self) -> None:
        """Up to two refits weighted by solid angle over the inliers, each reclassifying the points."""
        active = None  # all
        for _ in range(_REFITS):
            weighted = (self.design * (self.w * self.inliers)[:, None, None, :]).reshape(self.rows.shape)
            G = weighted @ self.rows.transpose(0, 2, 1)  # (B, 10, 10)
            if active is None:
                self.x[:, :9] = _pseudo_solve(G)
            else:
                self.x[active, :9] = _pseudo_solve(G[active])
            r = self._residual_norms()
            refined = r <= self.threshold
            go = (refined != self.inliers).any(axis=1) & (refined.sum(axis=1) >= MIN_POINTS)
            if active is not None:
                go &= active
            self.r = r
            if not go.any():
                break
            self.inliers[go] = refined[go]
            active = go

    def results(self) -> list[AverageFlow]:
        """The cap integral of each fitted model, inverted (eq 11), and how it was obtained."""
        vec_m = self.x[:, :9].copy()
        caps = [_cap_constants(p.aperture) for p in self.points]
        w_ned = (np.stack([c.w_of_vec_m for c in caps]) @ vec_m[:, :, None])[:, :, 0]
        inliers = self.inliers.sum(axis=1).tolist()
        r_in = np.where(self.inliers, self.r, 0.0)
        r2_in = np.einsum("bk,bk->b", r_in, r_in).tolist()
        out = []
        for j, (points, cap) in enumerate(zip(self.points, caps, strict=True)):
            M = vec_m[j].reshape(3, 3)
            w = w_ned[j]
            if points.empty_q_ned is not None and points.empty_weights_sr is not None:
                qe = points.empty_q_ned
                mq = qe @ M.T  # M q for each empty direction
                flow = mq - qe * np.einsum("ij,ij->i", qe, mq)[:, None]  # π_q M q
                w = w - cap.lambda_inverse_ned @ (points.empty_weights_sr @ flow)
            if points.used is None:
                mask = self.inliers[j, : points.points_used].copy()
            else:
                mask = np.zeros(points.points_given, dtype=bool)
                mask[np.flatnonzero(points.used)[self.inliers[j, : points.points_used]]] = True
            n_in = inliers[j]
            out.append(
                AverageFlow(
                    w_ned_1_s=w,
                    points_given=points.points_given,
                    points_used=points.points_used,
                    inliers=n_in,
                    residual_rms_1_s=math.sqrt(r2_in[j] / n_in) if n_in else math.nan,
                    inlier_mask=mask,
                    M_ned_1_s=M,
                )
            )
        return out


def _sample_rows(points: Sequence[FlowPoints], n: int) -> NDArray[np.intp]:
    """The minimal samples as rows of the batch's points, (B H k,): aperture ``j``'s from ``j n`` on."""
    if all(p.samples is _default_samples(p.points_used) for p in points):
        return _default_sample_rows(tuple(p.points_used for p in points), n)
    return np.concatenate([p.samples.reshape(-1) + j * n for j, p in enumerate(points)])


@functools.lru_cache(maxsize=256)
def _default_sample_rows(n_of: tuple[int, ...], n: int) -> NDArray[np.intp]:
    rows = np.concatenate([_default_samples(m).reshape(-1) + j * n for j, m in enumerate(n_of)])
    rows.setflags(write=False)
    return rows


def _pseudo_solve(G: NDArray[np.float64]) -> NDArray[np.float64]:
    """Minimum-norm ``vec(M)`` (B, 9) of stacked normal equations ``G`` (B, 10, 10) laid out as above.

    The normal equations' pseudo-inverse: a 9×9 eigensolve instead of an SVD of the (3N, 9)
    system; the null direction vec(I) (and any other below 1e-6 of the largest singular value)
    is left out, which is the minimum-norm solution.
    """
    lam, V = np.linalg.eigh(G[:, :9, :9])
    y = (G[:, 9:, :9] @ V)[:, 0]  # (Vᵀ Aᵀf)ᵀ
    y /= np.where(lam > _RCOND2 * lam[:, -1:], lam, np.inf)  # a direction left out: 0
    return np.asarray((V @ y[:, :, None])[:, :, 0])


def average_flows(points: Sequence[FlowPoints]) -> list[AverageFlow]:
    """The derotated average flow ``ŵ`` of eq 10–12 of each aperture, fitted together.

    Per aperture: the least-median-of-squares model among the minimal samples' least-squares fits,
    then up to two refits weighted by solid angle over its inliers; ŵ is the fitted model's
    closed-form cap integral, less the directions seeing nothing, through ``R̂t Λ⁻¹ R̂tᵀ`` (eq 11).
    The apertures share each numpy call (their solves stacked), which is what makes a batch cheaper
    than its apertures one by one; each result is that aperture's fitted alone to rounding
    (1e-15 of the flow), with the same decisions.
    """
    if not points:
        return []
    batch = _Batch(points)
    batch.least_median()
    batch.refit()
    return batch.results()
