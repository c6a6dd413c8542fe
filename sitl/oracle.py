"""Exact average flows from the world's geometry: the ``--measurement oracle`` of the SITL.

For an aperture around ``η̂`` the derotated average flow of eq 11 is
``ŵ = R̂t Λ⁻¹ R̂tᵀ ∫_cap π_q v / r(q) dA``, with ``r(q)`` the range to the terrain along ``q``
(the rotational part cancels exactly, eq 8–10). The integral is a Gauss–Legendre × trapezoid
quadrature over the cap whose rays are cast into the world: over a single plane ``1/r`` is linear
in ``q`` and the rule is exact; where the cap straddles facets (an edge, a corner) it integrates
the true, piecewise field. Rays that hit nothing contribute no flow (infinitely far).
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
    theta0_rad: float, n_theta: int = 10, n_phi: int = 20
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
    """Exact ``ŵ`` for a set of apertures, from the world seen at the vehicle's true position."""

    def __init__(self, world: World, apertures: list[Aperture]) -> None:
        self.world = world
        self.apertures = apertures
        self._rays: list[tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]] = []
        for ap in apertures:
            q_cap, w = cap_quadrature(ap.theta0_rad)
            self._rays.append((q_cap @ ap.R_cap_to_ned.T, w, ap.lambda_inverse_ned()))
        self._all_dirs = np.concatenate([r[0] for r in self._rays])

    def flows(self, p_ned_m: ArrayLike, v_ned_m_s: ArrayLike) -> list[Vec3]:
        """``ŵi`` (NED, 1/s) of every aperture, in order (eq 11 on the true geometry)."""
        p = np.asarray(p_ned_m, dtype=np.float64)
        v = np.asarray(v_ned_m_s, dtype=np.float64)
        origins = np.broadcast_to(p, self._all_dirs.shape)
        _, ranges = self.world.raycast(origins, self._all_dirs)
        inv_r = np.where(np.isfinite(ranges) & (ranges > 0.0), 1.0 / np.where(ranges > 0.0, ranges, 1.0), 0.0)
        out: list[Vec3] = []
        start = 0
        for dirs, w, lam_inv in self._rays:
            n = dirs.shape[0]
            k = w * inv_r[start : start + n]
            start += n
            # Σ w_k π_q v / r_k = v Σ w_k/r_k − Σ (w_k/r_k) q_k ⟨q_k, v⟩
            integral = v * k.sum() - (k * (dirs @ v)) @ dirs
            out.append(np.asarray(lam_inv @ integral))
        return out


def ranges_along(world: World, p_ned_m: ArrayLike, axes_ned: list[Vec3]) -> NDArray[np.float64]:
    """``ρi``: the range to the terrain along each axis from ``p`` (inf where nothing is hit)."""
    axes = np.array(axes_ned, dtype=np.float64)
    origins = np.broadcast_to(np.asarray(p_ned_m, dtype=np.float64), axes.shape)
    _, ranges = world.raycast(origins, axes)
    return np.where(np.isfinite(ranges) & (ranges > 0.0), ranges, np.inf)
