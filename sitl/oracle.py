"""Exact average flows from the world's geometry: the ``--measurement oracle`` of the SITL.

For an aperture around ``η̂`` the derotated average flow of eq 11 is
``ŵ = R̂t Λ⁻¹ R̂tᵀ ∫_cap π_q v / r(q) dA``, with ``r(q)`` the range to the terrain along ``q``
(the rotational part cancels exactly, eq 8–10). The integral is a Gauss–Legendre × trapezoid
quadrature over the cap whose rays are cast into the world: over a single plane ``1/r`` is linear
in ``q``, the integrand a cubic in ``q``, and the default 4 × 12 rule (exact to degree 7 in
``cos θ``, to the 11th harmonic in ``φ``) is exact; where the cap straddles facets (an edge, a
corner) it integrates the true, piecewise field, to 3 % of the largest flow at a step's edge
(the shipped scenarios fly as with 10 × 20 rays: final distances within 0.1 %, minimum
clearances within 1 %). A ray cast costs tens of µs whatever its size, so the 48 rays share one
cast with the probes. Rays that hit nothing contribute no flow (infinitely far).
"""

from __future__ import annotations

import functools

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.geometry import Vec3
from companion.optics.aperture import Aperture
from sitl.world import World


@functools.lru_cache(maxsize=64)
def cap_quadrature(
    theta0_rad: float, n_theta: int = 4, n_phi: int = 12
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Directions (cap frame, axis z) and solid-angle weights of a product rule over the cap (read-only)."""
    x, wx = np.polynomial.legendre.leggauss(n_theta)
    c0 = np.cos(theta0_rad)
    cos_t = 0.5 * (1.0 - c0) * x + 0.5 * (1.0 + c0)  # uniform in cos θ ⇔ in solid angle
    w_t = 0.5 * (1.0 - c0) * wx
    phi = (np.arange(n_phi) + 0.5) * (2.0 * np.pi / n_phi)
    C, P = np.meshgrid(cos_t, phi, indexing="ij")
    S = np.sqrt(1.0 - C**2)
    q = np.stack([S * np.cos(P), S * np.sin(P), C], axis=-1).reshape(-1, 3)
    w = (w_t[:, None] * np.full(n_phi, 2.0 * np.pi / n_phi)[None, :]).reshape(-1)
    q.setflags(write=False)
    w.setflags(write=False)
    return q, w


class OracleFlow:
    """Exact ``ŵ`` for a set of apertures, from the world seen at the vehicle's true position.

    ``probes_ned`` are extra directions cast in the same ray cast as the caps (one call per update
    instead of several: a cast costs tens of µs whatever its size); ``flows_and_probes`` returns
    what they hit.
    """

    def __init__(self, world: World, apertures: list[Aperture], probes_ned: ArrayLike | None = None) -> None:
        self.world = world
        self.apertures = apertures
        probes = (
            np.zeros((0, 3)) if probes_ned is None else np.array(probes_ned, dtype=np.float64).reshape(-1, 3)
        )
        self._n_probes = probes.shape[0]
        caps = [cap_quadrature(ap.theta0_rad) for ap in apertures]
        dirs = [q_cap @ ap.R_cap_to_ned.T for (q_cap, _), ap in zip(caps, apertures, strict=True)]
        self._all_dirs = np.concatenate([probes, *dirs])
        # ŵ = Λ⁻¹ Σ_k (w_k / r_k) (I − q_k q_kᵀ) v: per ray, Λ⁻¹ (I − q qᵀ) w as 9 columns of the
        # aperture's block, so that all the apertures' flow matrices are one product with 1/r
        n_rays = sum(d.shape[0] for d in dirs)
        per_ray = np.zeros((n_rays, 9 * len(apertures)))
        row = 0
        for i, (ap, d, (_, w)) in enumerate(zip(apertures, dirs, caps, strict=True)):
            proj = np.eye(3)[None, :, :] - d[:, :, None] * d[:, None, :]
            lam = np.einsum("ij,njk->nik", ap.lambda_inverse_ned(), proj) * w[:, None, None]
            per_ray[row : row + d.shape[0], 9 * i : 9 * i + 9] = lam.reshape(-1, 9)
            row += d.shape[0]
        self._flow_per_inv_r = per_ray

    def flows_and_probes(
        self, p_ned_m: ArrayLike, v_ned_m_s: ArrayLike
    ) -> tuple[list[Vec3], NDArray[np.intp], NDArray[np.float64]]:
        """``ŵi`` (NED, 1/s) of every aperture (eq 11 on the true geometry), and the facet hit and
        range along each probe (−1, inf: none)."""
        facets, ranges = self.world.raycast(p_ned_m, self._all_dirs)
        n_probes = self._n_probes
        cap_ranges = ranges[n_probes:]
        # 1/r, and 0 for a ray that hits nothing (r = inf) or starts on a facet (r = 0)
        inv_r = np.divide(1.0, cap_ranges, out=np.zeros_like(cap_ranges), where=cap_ranges > 0.0)
        flow_matrices = (inv_r @ self._flow_per_inv_r).reshape(-1, 3, 3)
        w = flow_matrices @ np.asarray(v_ned_m_s, dtype=np.float64)
        return list(w), facets[:n_probes], ranges[:n_probes]
