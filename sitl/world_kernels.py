"""The world's geometric queries as numba kernels: ray casts, and distances to the facet polygons.

``sitl.world.World`` packs its facets into three arrays laid out by the column constants below
and calls these kernels; this module holds the only implementation of the queries' math. A query
from the lockstep loop (one point, or a few dozen rays over a few facets) costs about a
microsecond here, against tens of microseconds of fixed overhead in numpy temporaries; a
renderer-sized cast (a ray per pixel) is a plain loop over rays × facets × edges, with no
temporary arrays.

As in ``sitl.plant_kernels``: ``cache=True`` and no ``fastmath`` (IEEE arithmetic, operation for
operation as written: the same numbers every run), with numpy's error model (a zero direction
divides to NaN and hits nothing, as it did in numpy, instead of raising). Kernels do not check
shapes: the wrappers in ``sitl.world`` do.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

F64 = NDArray[np.float64]
INTP = NDArray[np.intp]

# --- facet table (FT_N floats a facet): the plane ``n · x = offset``, the (u, v) axes in NED and
# ``axis · (first vertex)`` for each axis (a point's (u, v) is ``axis · p − that``)
FT_NX, FT_NY, FT_NZ = 0, 1, 2
FT_OFFSET = 3
FT_UX, FT_UY, FT_UZ = 4, 5, 6
FT_VX, FT_VY, FT_VZ = 7, 8, 9
FT_U0, FT_V0 = 10, 11
FT_N = 12

# --- edge table (ET_N floats an edge; a facet's edges are rows starts[f] to starts[f + 1]): the
# edge's start and vector in (u, v), its squared length, its inward unit normal in (u, v) and in
# NED, and ``(inward normal in NED) · (edge start)`` (a point is inside the edge's half-plane of
# the facet's plane when ``inward · p − k ≥ 0``)
ET_AU, ET_AV = 0, 1
ET_DU, ET_DV = 2, 3
ET_LEN2 = 4
ET_IU, ET_IV = 5, 6
ET_IX, ET_IY, ET_IZ = 7, 8, 9
ET_K = 10
ET_N = 11

PARALLEL_COS = 1e-12  # a ray with cos(ray, normal) ≥ −this does not meet the facet from its free side
EDGE_TOL_M = 1e-9  # a ray hitting the plane this close outside an edge still hits the facet


@njit(cache=True, error_model="numpy")
def raycast(
    origins: F64, directions: F64, facets: F64, edges: F64, starts: INTP, idx: INTP, rng: F64
) -> None:
    """The first facet hit by each ray from its free side into ``idx``, the range into ``rng``; −1, inf: none.

    ``origins`` is ``(1, 3)`` (one origin for all rays) or ``(n, 3)``; ``directions`` is
    ``(n, 3)``, normalised here. A ray hits facet ``f`` at ``t ≥ 0`` along it if it meets the
    plane against its normal (``cos < −PARALLEL_COS``) and the hit point is inside every edge's
    half-plane to ``EDGE_TOL_M``; the first facet wins a tie.
    """
    n = directions.shape[0]
    nf = facets.shape[0]
    ne = edges.shape[0]
    num = np.empty(nf)  # offset − n · o: the plane's signed distance from the origin, negated
    base = np.empty(ne)  # inward · o − k: the origin's signed distance inside each edge
    one_origin = origins.shape[0] == 1
    for i in range(n):
        if i == 0 or not one_origin:
            j = 0 if one_origin else i
            ox, oy, oz = origins[j, 0], origins[j, 1], origins[j, 2]
            for f in range(nf):
                num[f] = facets[f, FT_OFFSET] - (
                    ox * facets[f, FT_NX] + oy * facets[f, FT_NY] + oz * facets[f, FT_NZ]
                )
            for e in range(ne):
                base[e] = (ox * edges[e, ET_IX] + oy * edges[e, ET_IY] + oz * edges[e, ET_IZ]) - edges[
                    e, ET_K
                ]
        dx, dy, dz = directions[i, 0], directions[i, 1], directions[i, 2]
        norm = math.sqrt(dx * dx + dy * dy + dz * dz)
        dx, dy, dz = dx / norm, dy / norm, dz / norm
        best = np.inf
        best_f = -1
        for f in range(nf):
            denom = dx * facets[f, FT_NX] + dy * facets[f, FT_NY] + dz * facets[f, FT_NZ]
            if not denom < -PARALLEL_COS:
                continue  # parallel, from behind, or not a number
            t = num[f] / denom
            if not (t >= 0.0 and t < best):
                continue  # behind the origin, no nearer than the best hit, or not finite
            inside = True
            for e in range(starts[f], starts[f + 1]):
                s = base[e] + t * (dx * edges[e, ET_IX] + dy * edges[e, ET_IY] + dz * edges[e, ET_IZ])
                if not s >= -EDGE_TOL_M:
                    inside = False
                    break
            if inside:
                best = t
                best_f = f
        idx[i] = best_f
        rng[i] = best


@njit(cache=True, error_model="numpy")
def facet_distance(f: int, px: float, py: float, pz: float, facets: F64, edges: F64, starts: INTP) -> float:
    """The true Euclidean distance from ``p`` to facet ``f``'s polygon (NaN if ``p`` is NaN)."""
    plane = (px * facets[f, FT_NX] + py * facets[f, FT_NY] + pz * facets[f, FT_NZ]) - facets[f, FT_OFFSET]
    u = (px * facets[f, FT_UX] + py * facets[f, FT_UY] + pz * facets[f, FT_UZ]) - facets[f, FT_U0]
    v = (px * facets[f, FT_VX] + py * facets[f, FT_VY] + pz * facets[f, FT_VZ]) - facets[f, FT_V0]
    min_signed = np.inf  # how far inside the nearest edge's half-plane (< 0: outside the polygon)
    min_edge = np.inf  # the in-plane distance to the nearest edge segment
    for e in range(starts[f], starts[f + 1]):
        ru, rv = u - edges[e, ET_AU], v - edges[e, ET_AV]
        du, dv = edges[e, ET_DU], edges[e, ET_DV]
        signed = ru * edges[e, ET_IU] + rv * edges[e, ET_IV]
        t = (ru * du + rv * dv) / edges[e, ET_LEN2]
        if t < 0.0:
            t = 0.0
        elif t > 1.0:
            t = 1.0
        ou, ov = ru - t * du, rv - t * dv
        dist = math.sqrt(ou * ou + ov * ov)
        # minima that keep a NaN, as numpy's
        if signed < min_signed or math.isnan(signed):
            min_signed = signed
        if dist < min_edge or math.isnan(dist):
            min_edge = dist
    in_plane = 0.0 if min_signed >= 0.0 else min_edge
    return math.hypot(plane, in_plane)


@njit(cache=True, error_model="numpy")
def nearest_facet(
    px: float, py: float, pz: float, facets: F64, edges: F64, starts: INTP
) -> tuple[int, float]:
    """The facet nearest to ``p`` and the distance to it, as numpy's argmin (the first NaN wins)."""
    best = np.inf
    best_f = -1
    for f in range(facets.shape[0]):
        d = facet_distance(f, px, py, pz, facets, edges, starts)
        if math.isnan(d):
            return f, d
        if best_f < 0 or d < best:
            best = d
            best_f = f
    return best_f, best
