"""Mono8 frames of the world from a camera at a vehicle pose: ray casting with anti-aliased texture sampling.

How a frame is made (all per camera set-up is done once, in ``Renderer.__init__``):

1. The image is rendered on an *ideal* pinhole image: the camera itself when it has no distortion,
   otherwise an undistorted image with the same focal lengths that covers every pixel's ray (from
   ``cv2.undistortPoints``); the frame is then resampled from it once with ``cv2.remap``.
2. Each facet the camera sees from its free side is clipped to the view frustum and projected; a
   label image says which facet each pixel's ray hits first: the facets are rasterised in a painter's
   order from Newell's tests (a facet wholly on the camera's side of another's plane cannot be hidden
   by it; other overlapping pairs are ordered by depth at the centre of their overlap), which is exact
   for convex facets that do not interpenetrate. Boundaries are rasterised to within a pixel.
3. For a pinhole ray bundle, the ray–plane intersection of every pixel is a plane homography
   ``pixel → (u, v)``: the facet's texture coordinates of each pixel's hit point are evaluated by
   ``cv2.warpPerspective`` (bilinear, periodic tiles) straight from that homography.
4. Anti-aliasing: on a coarse grid (every ``CELL_PX`` pixels) the pixel's footprint on the facet is the
   long axis of the Jacobian of pixel → (u, v), i.e. range · pixel angle / cos(incidence); from it each
   texture layer's mip level λ = log2(footprint / texel) is interpolated per pixel and the layer is
   read trilinearly (each mip level warped only over the pixels that need it, weighted by its tent).
5. Pixel noise (zero-mean Gaussian, the camera's std in grey levels, from the injected generator;
   drawn as one of 65536 equiprobable normal quantiles, i.e. Gaussian truncated at ±4.3σ) is added
   last, independently per pixel and frame; then the frame is rounded and saturated to mono8.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import ndtri

from sitl.camera import CameraModel
from sitl.texture import N_LEVELS, PAD_EXTENT_TEXELS, FacetTexture, TextureLayer
from sitl.world import World

CELL_PX = 8  # the footprint / mip-level grid spacing
_Z_NEAR_M = 1e-3
_FRUSTUM_MARGIN_PX = 2.0
_NO_LOD = 1e3  # level of detail of grid points whose ray misses the plane: every layer is faded out
_MIN_OVERLAP_PX2 = 0.5


def _noise_lut() -> NDArray[np.float32]:
    """Standard normal quantiles at 65536 equiprobable points, scaled to unit variance."""
    q = ndtri((np.arange(65536, dtype=np.float64) + 0.5) / 65536.0)
    return np.asarray(q / q.std(), dtype=np.float32)


@dataclass(frozen=True)
class _View:
    """One facet as the camera sees it in this frame."""

    index: int  # into world.facets
    poly_px: NDArray[np.float64]  # clipped polygon in ideal-image pixels (m, 2)
    poly_cam: NDArray[np.float64]  # the same polygon in the camera frame (m, 3)
    H_px_to_uv: NDArray[np.float64]  # ideal pixel (homogeneous) → facet (u, v, 1) up to scale
    n_cam: NDArray[np.float64]  # free-side normal in the camera frame
    delta_m: float  # offset − n · o (negative: the camera is on the free side)


@dataclass(frozen=True)
class _Plan:
    """A texture's (layer, mip level) pairs as flat lists and arrays, for vectorised weights."""

    layer: list[int]
    level: list[int]
    lod_offsets: list[float]  # add to log2(footprint_m) to get the pair's lod − level
    lod_offset: NDArray[np.float64]
    lod_floor: NDArray[np.float64]  # 0 at level 0 (which takes every lod ≤ 0), else −inf


def _plan(tex: FacetTexture, lod_bias: float) -> _Plan:
    """The flat (layer, level) plan of a texture."""
    layer = [ell for ell in range(len(tex.layers)) for _ in range(N_LEVELS)]
    level = [lev for _ in tex.layers for lev in range(N_LEVELS)]
    off = [lod_bias - math.log2(tex.layers[ell].texel_m) - lev for ell, lev in zip(layer, level, strict=True)]
    floor = np.where(np.array(level) == 0, 0.0, -np.inf)
    return _Plan(layer, level, off, np.array(off), floor)


def _clip(poly: list[list[float]], planes: NDArray[np.float64]) -> list[list[float]]:
    """Sutherland–Hodgman clipping of a 3-D polygon by half-spaces ``a·x + b·y + c·z + d ≥ 0``."""
    for a, b, c, d in planes.tolist():
        if not poly:
            break
        out: list[list[float]] = []
        prev = poly[-1]
        sp = a * prev[0] + b * prev[1] + c * prev[2] + d
        for cur in poly:
            sc = a * cur[0] + b * cur[1] + c * cur[2] + d
            if sc >= 0.0:
                if sp < 0.0:
                    t = sp / (sp - sc)
                    out.append([p + t * (q - p) for p, q in zip(prev, cur, strict=True)])
                out.append(cur)
            elif sp >= 0.0:
                t = sp / (sp - sc)
                out.append([p + t * (q - p) for p, q in zip(prev, cur, strict=True)])
            prev, sp = cur, sc
        poly = out
    return poly


class Renderer:
    """Renders mono8 frames of ``world`` seen by ``camera``; one instance per camera."""

    def __init__(
        self,
        world: World,
        camera: CameraModel,
        *,
        rng: np.random.Generator | None = None,
        lod_bias: float = 0.0,
        background_grey: float = 0.0,
    ) -> None:
        self.world = world
        self.camera = camera
        self.rng = rng if rng is not None else np.random.default_rng(camera.seed)
        self.lod_bias = float(lod_bias)
        self.background_grey = float(background_grey)
        self.textures = tuple(
            FacetTexture.from_seed(f.texture_seed, f.contrast, f.mean_grey) for f in world.facets
        )
        self._plans = tuple(_plan(t, self.lod_bias) for t in self.textures)
        facets = world.facets
        self._verts = np.vstack([f.vertices_ned for f in facets]) if facets else np.zeros((0, 3))
        self._vert_starts = np.cumsum([0] + [len(f.vertices_ned) for f in facets[:-1]]).astype(np.intp)
        self._normals = np.array([f.normal_ned for f in facets]).reshape(-1, 3)
        self._offsets = np.array([f.offset_m for f in facets])
        self._label_values = [np.array([float(k)]) for k in range(256)]
        self._noise_lut = _noise_lut() if camera.pixel_noise_std_grey > 0.0 else np.zeros(1, np.float32)
        fx, fy = camera.fx_px, camera.fy_px
        W, H = camera.width_px, camera.height_px
        self._maps: tuple[NDArray[np.int16], NDArray[np.uint16]] | None = None
        if camera.distorted:
            xy = camera.pixel_rays_cam().reshape(-1, 3)
            xn, yn = xy[:, 0] / xy[:, 2], xy[:, 1] / xy[:, 2]
            xs, ys = fx * xn, fy * yn
            cx_i = 2.0 - float(xs.min())
            cy_i = 2.0 - float(ys.min())
            w_i = math.ceil(float(xs.max()) + cx_i + 2.0)
            h_i = math.ceil(float(ys.max()) + cy_i + 2.0)
            map_x = (xs + cx_i).reshape(H, W).astype(np.float32)
            map_y = (ys + cy_i).reshape(H, W).astype(np.float32)
            m1, m2 = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
            self._maps = (np.asarray(m1, dtype=np.int16), np.asarray(m2, dtype=np.uint16))
        else:
            cx_i, cy_i, w_i, h_i = camera.cx_px, camera.cy_px, W, H
        self._K = np.array([[fx, 0.0, cx_i], [0.0, fy, cy_i], [0.0, 0.0, 1.0]])
        self._K_inv = np.linalg.inv(self._K)
        self._gw = -(-w_i // CELL_PX)
        self._gh = -(-h_i // CELL_PX)
        self._w_i = self._gw * CELL_PX
        self._h_i = self._gh * CELL_PX
        # grid point i is the centre of cell i − 1: one ring of cells beyond the image, so that the
        # interpolated level of detail is never extrapolated at the image's borders
        gx = CELL_PX * (np.arange(self._gw + 2) - 1) + 0.5 * (CELL_PX - 1)
        gy = CELL_PX * (np.arange(self._gh + 2) - 1) + 0.5 * (CELL_PX - 1)
        GX, GY = np.meshgrid(gx, gy)
        self._gx, self._gy = GX, GY
        self._grid_scale = np.zeros(GX.shape)  # log2 of the distortion's footprint magnification
        if camera.distorted:
            self._grid_scale = self._distortion_log2_magnification(GX, GY)
        x_lo = (-0.5 - _FRUSTUM_MARGIN_PX - cx_i) / fx
        x_hi = (self._w_i - 0.5 + _FRUSTUM_MARGIN_PX - cx_i) / fx
        y_lo = (-0.5 - _FRUSTUM_MARGIN_PX - cy_i) / fy
        y_hi = (self._h_i - 0.5 + _FRUSTUM_MARGIN_PX - cy_i) / fy
        self._planes = np.array(
            [
                [0.0, 0.0, 1.0, -_Z_NEAR_M],
                [1.0, 0.0, -x_lo, 0.0],
                [-1.0, 0.0, x_hi, 0.0],
                [0.0, 1.0, -y_lo, 0.0],
                [0.0, -1.0, y_hi, 0.0],
            ]
        )

    def _distortion_log2_magnification(
        self, GX: NDArray[np.float64], GY: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """log2 of how many ideal pixels one camera pixel spans at each grid point (≥ 0)."""
        cam = self.camera
        h = 0.5
        pts = np.column_stack([GX.ravel(), GY.ravel()])

        def fwd(p: NDArray[np.float64]) -> NDArray[np.float64]:
            xn = (p[:, 0] - self._K[0, 2]) / cam.fx_px
            yn = (p[:, 1] - self._K[1, 2]) / cam.fy_px
            return cam.distort_normalized(np.column_stack([xn, yn]))

        dx, dy = np.array([h, 0.0]), np.array([0.0, h])
        jx = (fwd(pts + dx) - fwd(pts - dx)) / (2 * h)
        jy = (fwd(pts + dy) - fwd(pts - dy)) / (2 * h)
        J = np.stack([jx, jy], axis=2)  # d(camera px)/d(ideal px)
        s_min = np.linalg.svd(J, compute_uv=False)[:, -1]
        mag = 1.0 / np.maximum(s_min, 1e-6)
        return np.asarray(np.log2(np.maximum(mag, 1.0)).reshape(GX.shape), dtype=np.float64)

    # ---------------------------------------------------------------------------------------------

    def render(
        self, p_ned_m: ArrayLike, q_body_to_ned: ArrayLike, *, noise: bool = True
    ) -> NDArray[np.uint8]:
        """The mono8 frame (H, W) seen at this vehicle pose (with pixel noise unless ``noise=False``)."""
        frame = self.render_float(p_ned_m, q_body_to_ned)
        sigma = self.camera.pixel_noise_std_grey
        if noise and sigma > 0.0:
            idx = self.rng.integers(0, 65536, size=frame.shape, dtype=np.uint16)
            frame = np.asarray(cv2.scaleAdd(np.take(self._noise_lut, idx), sigma, frame), dtype=np.float32)
        return np.asarray(cv2.add(frame, 0.0, dtype=cv2.CV_8U), dtype=np.uint8)

    def render_float(self, p_ned_m: ArrayLike, q_body_to_ned: ArrayLike) -> NDArray[np.float32]:
        """The noise-free frame (H, W) in grey levels before rounding to mono8."""
        o, R_cn = self.camera.pose_cam_to_ned(p_ned_m, q_body_to_ned)
        views = self._views(o, R_cn)
        frame = np.full((self._h_i, self._w_i), self.background_grey, dtype=np.float32)
        if views:
            labels = np.full((self._h_i, self._w_i), 255, dtype=np.uint8)
            for k in self._back_to_front(views):
                pts = np.round(views[k].poly_px * 16.0).astype(np.int32)
                cv2.fillConvexPoly(labels, pts, k, cv2.LINE_8, 4)
            for k, view in enumerate(views):
                self._shade(frame, labels, k, view)
        if self._maps is not None:
            return np.asarray(
                cv2.remap(frame, self._maps[0], self._maps[1], cv2.INTER_LINEAR), dtype=np.float32
            )
        return np.ascontiguousarray(frame[: self.camera.height_px, : self.camera.width_px])

    def _views(self, o: NDArray[np.float64], R_cn: NDArray[np.float64]) -> list[_View]:
        """The facets in view from ``o`` (free side, inside the frustum), clipped and projected."""
        views: list[_View] = []
        if not self.world.facets:
            return views
        K, K_inv = self._K, self._K_inv
        deltas = (self._offsets - self._normals @ o).tolist()
        V_all = (self._verts - o) @ R_cn
        S_all = V_all @ self._planes[:, :3].T + self._planes[:, 3]
        s_max = np.maximum.reduceat(S_all, self._vert_starts, axis=0)
        s_min = np.minimum.reduceat(S_all, self._vert_starts, axis=0)
        outside = [bool(x) for x in np.any(s_max < 0.0, axis=1)]
        inside = [bool(x) for x in np.all(s_min >= 0.0, axis=1)]
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        for i, f in enumerate(self.world.facets):
            delta = deltas[i]
            if delta > -1e-9 or outside[i]:
                continue
            V = V_all[self._vert_starts[i] : self._vert_starts[i] + len(f.vertices_ned)]
            if inside[i]:
                P = V
            else:
                clipped = _clip(V.tolist(), self._planes)
                if len(clipped) < 3:
                    continue
                P = np.array(clipped)
            px = np.column_stack([P[:, 0] / P[:, 2] * fx + cx, P[:, 1] / P[:, 2] * fy + cy])
            n_cam = R_cn.T @ f.normal_ned
            top = f.axes_uv_ned @ (np.outer(o - f.vertices_ned[0], n_cam) / delta + R_cn)
            H = np.vstack([top, n_cam / delta]) @ K_inv
            views.append(_View(i, px, P, H, n_cam, delta))
            if len(views) == 255:
                break
        return views

    def _back_to_front(self, views: list[_View]) -> list[int]:
        """A painter's order: each facet after every facet it may hide (Newell's plane and overlap tests)."""
        # If facet a lies wholly on the free side of b's plane (the camera's side), b cannot hide a;
        # only pairs that neither test orders get a projected-overlap and depth test.
        n = len(views)
        if n == 1:
            return [0]
        K_inv = self._K_inv

        def depth(v: _View, px: NDArray[np.float64]) -> float:
            m = K_inv @ np.array([px[0], px[1], 1.0])
            den = float(v.n_cam @ m)
            return v.delta_m / den if den < 0.0 else math.inf

        ref = [depth(v, v.poly_px.mean(axis=0)) for v in views]
        pts = np.vstack([v.poly_cam for v in views])
        starts = np.cumsum([0] + [len(v.poly_cam) for v in views[:-1]])
        n_cam = np.array([v.n_cam for v in views])
        delta = np.array([v.delta_m for v in views])
        # on_free[a, b]: every visible point of a is on b's free side (b cannot hide a)
        signed = pts @ n_cam.T - delta[None, :]
        on_free = (np.minimum.reduceat(signed, starts, axis=0) >= -1e-6).tolist()
        behind: list[set[int]] = [set() for _ in range(n)]  # behind[a]: facets to draw before a
        polys = [np.zeros((0, 1, 2), np.float32)] * n  # projected polygons, made when needed
        for a in range(n):
            for b in range(a + 1, n):
                ab, ba = on_free[a][b], on_free[b][a]
                if ab and ba:
                    continue
                if ab:
                    behind[a].add(b)
                    continue
                if ba:
                    behind[b].add(a)
                    continue
                for k in (a, b):
                    if polys[k].size == 0:
                        polys[k] = views[k].poly_px.astype(np.float32).reshape(-1, 1, 2)
                area, inter = cv2.intersectConvexConvex(polys[a], polys[b])
                if area < _MIN_OVERLAP_PX2 or inter is None:
                    continue
                c = inter.reshape(-1, 2).astype(np.float64).mean(axis=0)
                if depth(views[a], c) < depth(views[b], c):
                    behind[a].add(b)
                else:
                    behind[b].add(a)
        order: list[int] = []
        left = set(range(n))
        while left:
            ready = [k for k in left if not (behind[k] & left)] or list(left)  # a cycle: farthest first
            k = max(ready, key=lambda j: ref[j])
            order.append(k)
            left.remove(k)
        return order

    def _shade(self, frame: NDArray[np.float32], labels: NDArray[np.uint8], k: int, view: _View) -> None:
        """Texture the pixels labelled ``k`` with facet ``view.index``'s anti-aliased texture."""
        gw, gh = self._gw, self._gh
        pmin, pmax = view.poly_px.min(axis=0), view.poly_px.max(axis=0)
        c0, r0 = max(int(pmin[0] // CELL_PX), 0), max(int(pmin[1] // CELL_PX), 0)
        c1, r1 = min(int(pmax[0] // CELL_PX) + 1, gw), min(int(pmax[1] // CELL_PX) + 1, gh)
        if c0 >= c1 or r0 >= r1:
            return
        x0, y0 = c0 * CELL_PX, r0 * CELL_PX
        x1, y1 = c1 * CELL_PX, r1 * CELL_PX
        mask = cv2.compare(labels[y0:y1, x0:x1], self._label_values[k], cv2.CMP_EQ)
        if cv2.countNonZero(mask) == 0:
            return
        tex = self.textures[view.index]
        acc = np.full((y1 - y0, x1 - x0), tex.mean_grey, dtype=np.float32)
        # the grid "region": the facet's cells with a one-cell margin (grid index = cell + 1), so that
        # the weights interpolated from it match those of the whole image
        mr0, mr1, mc0, mc1 = r0, r1 + 2, c0, c1 + 2
        H = view.H_px_to_uv
        h = H.ravel().tolist()
        GX, GY = self._gx[mr0:mr1, mc0:mc1], self._gy[mr0:mr1, mc0:mc1]
        Wh = h[6] * GX + h[7] * GY + h[8]
        ok = Wh > 1e-12
        Wh = np.where(ok, Wh, 1.0)
        iw = 1.0 / Wh
        u = (h[0] * GX + h[1] * GY + h[2]) * iw
        v = (h[3] * GX + h[4] * GY + h[5]) * iw
        # footprint: the long axis of the Jacobian d(u, v)/d(pixel) (range · pixel angle / cos(incidence))
        j00, j01 = (h[0] - u * h[6]) * iw, (h[1] - u * h[7]) * iw
        j10, j11 = (h[3] - v * h[6]) * iw, (h[4] - v * h[7]) * iw
        a = j00 * j00 + j01 * j01 + j10 * j10 + j11 * j11
        det = j00 * j11 - j01 * j10
        s_max2 = a + np.sqrt(np.maximum(a * a - 4.0 * det * det, 0.0))  # twice the squared long axis
        lod_fp = np.where(ok, 0.5 * np.log2(np.maximum(s_max2, 1e-30)) - 0.5, _NO_LOD)
        lod_fp += self._grid_scale[mr0:mr1, mc0:mc1]
        # the (layer, level) pairs with a non-zero trilinear weight somewhere in the region
        lod_lo = float(lod_fp.min())
        lod_hi = float(np.where(ok, lod_fp, -np.inf).max())
        plan = self._plans[view.index]
        pairs = [
            j
            for j, off in enumerate(plan.lod_offsets)
            if lod_lo + off < 1.0 and lod_hi + off > (-np.inf if plan.level[j] == 0 else -1.0)
        ]
        if not pairs:
            cv2.copyTo(acc, mask, frame[y0:y1, x0:x1])
            return
        d = np.maximum(lod_fp[:, :, None] + plan.lod_offset[pairs], plan.lod_floor[pairs])
        weights = np.maximum(1.0 - np.abs(d), 0.0)
        weights *= tex.layer_gain
        nz = np.asarray(weights > 0.0)
        any_rows = np.asarray(nz.any(axis=1))  # (rows, pairs)
        any_cols = np.asarray(nz.any(axis=0))  # (cols, pairs)
        # a level-0 pair is constant (1) over the region when every lod there is ≤ 0
        all_ok = bool(ok.all())
        constant = [all_ok and plan.level[j] == 0 and lod_hi + plan.lod_offsets[j] <= 0.0 for j in pairs]
        roi = (1, r1 - r0 + 1, 1, c1 - c0 + 1)  # the facet's cells, in region cells
        texels: dict[int, tuple[list[list[float]], NDArray[np.float64], NDArray[np.float64]]] = {}
        for n_j, j in enumerate(pairs):
            rows = np.flatnonzero(any_rows[:, n_j])
            if rows.size == 0:
                continue
            cols = np.flatnonzero(any_cols[:, n_j])
            # the cells whose pixels can get a non-zero (interpolated) weight
            sr0, sr1 = max(int(rows[0]) - 1, roi[0]), min(int(rows[-1]) + 2, roi[1])
            sc0, sc1 = max(int(cols[0]) - 1, roi[2]), min(int(cols[-1]) + 2, roi[3])
            if sr0 >= sr1 or sc0 >= sc1:
                continue
            ell, level = plan.layer[j], plan.level[j]
            layer = tex.layers[ell]
            if ell not in texels:
                A, b = layer.uv_to_texel, layer.offset_texel
                T0 = np.array([[A[0, 0], A[0, 1], b[0]], [A[1, 0], A[1, 1], b[1]], [0.0, 0.0, 1.0]]) @ H
                texels[ell] = (
                    T0.tolist(),
                    A[0, 0] * u + A[0, 1] * v + b[0],
                    A[1, 0] * u + A[1, 1] * v + b[1],
                )
            T0l, tx, ty = texels[ell]
            self._add_level(
                acc,
                (-1, -1),
                (r0 - 1, c0 - 1),
                layer,
                level,
                T0l,
                weights[:, :, n_j],
                tx,
                ty,
                (sr0, sr1, sc0, sc1),
                constant[n_j],
            )
        cv2.copyTo(acc, mask, frame[y0:y1, x0:x1])

    def _add_level(
        self,
        acc: NDArray[np.float32],
        acc_origin: tuple[int, int],
        grid_origin: tuple[int, int],
        layer: TextureLayer,
        level: int,
        T0: list[list[float]],
        w: NDArray[np.float64],
        tx: NDArray[np.float64],
        ty: NDArray[np.float64],
        sub: tuple[int, int, int, int],
        constant: bool,
    ) -> None:
        """Add mip ``level`` of ``layer``, weighted by the region's grid weights ``w``, over cells ``sub``."""
        # T0 maps ideal pixels to the layer's level-0 texels; tx, ty are those texels at the region's
        # grid points; constant says w is the same everywhere. Cells are region cells; acc_origin and
        # grid_origin are the region's first cell in acc's and in the image's cells.
        rh, rw = w.shape
        m = layer.tile.levels[level].shape[0]
        s = 2.0**-level
        (t00, t01, t02), (t10, t11, t12), (t20, t21, t22) = T0
        # texels per pixel where the weight is non-zero (lod ≤ level + 1): at most 2^(1 − lod_bias)
        margin = 2.0 * CELL_PX * 2.0 ** (1.0 - self.lod_bias) + 2.0
        stack = [sub]
        while stack:
            sr0, sr1, sc0, sc1 = stack.pop()
            wr0, wr1, wc0, wc1 = max(sr0 - 1, 0), min(sr1 + 1, rh), max(sc0 - 1, 0), min(sc1 + 1, rw)
            wsub = w[wr0:wr1, wc0:wc1]
            px0 = (grid_origin[1] + sc0) * CELL_PX
            py0 = (grid_origin[0] + sr0) * CELL_PX
            w_px, h_px = (sc1 - sc0) * CELL_PX, (sr1 - sr0) * CELL_PX
            # the block's texel extent: from its corner pixels when its rays all hit the plane in
            # front (a homography maps the block to a convex quadrilateral), else from the grid
            # points that have a weight, with a margin
            xs, ys = [], []
            for cx, cy in (
                (px0, py0),
                (px0 + w_px - 1, py0),
                (px0, py0 + h_px - 1),
                (px0 + w_px - 1, py0 + h_px - 1),
            ):
                wh = t20 * cx + t21 * cy + t22
                if wh <= 1e-12:
                    break
                xs.append((t00 * cx + t01 * cy + t02) / wh)
                ys.append((t10 * cx + t11 * cy + t12) / wh)
            fits = False
            if len(xs) == 4:
                lo_x, hi_x = min(xs) * s - 2.0, max(xs) * s + 2.0
                lo_y, hi_y = min(ys) * s - 2.0, max(ys) * s + 2.0
                fits = max(hi_x - lo_x, hi_y - lo_y) <= PAD_EXTENT_TEXELS
            if not fits:
                nz = wsub > 0.0
                txs = tx[wr0:wr1, wc0:wc1][nz]
                if txs.size == 0:
                    continue
                tys = ty[wr0:wr1, wc0:wc1][nz]
                lo_x, hi_x = float(txs.min()) * s - margin, float(txs.max()) * s + margin
                lo_y, hi_y = float(tys.min()) * s - margin, float(tys.max()) * s + margin
            if max(hi_x - lo_x, hi_y - lo_y) <= PAD_EXTENT_TEXELS:
                sx, sy = math.floor((lo_x - 1.0) / m) * m, math.floor((lo_y - 1.0) / m) * m
                # (BORDER_REPLICATE: every coordinate is inside; OpenCV 5.1's BORDER_CONSTANT path zeroes
                # some in-range pixels under strong perspective)
                src, border = layer.tile.padded[level], cv2.BORDER_REPLICATE
            elif (sr1 - sr0 > 1 or sc1 - sc0 > 1) and self.lod_bias > -1.0:
                if sr1 - sr0 >= sc1 - sc0:
                    mid = (sr0 + sr1) // 2
                    stack += [(sr0, mid, sc0, sc1), (mid, sr1, sc0, sc1)]
                else:
                    mid = (sc0 + sc1) // 2
                    stack += [(sr0, sr1, sc0, mid), (sr0, sr1, mid, sc1)]
                continue
            else:  # strongly minified (a negative lod_bias): wrap around the tile, several times slower
                sx, sy = math.floor(0.5 * (lo_x + hi_x) / m) * m, math.floor(0.5 * (lo_y + hi_y) / m) * m
                src, border = layer.tile.levels[level], cv2.BORDER_WRAP
            # pixel of the block → texel of the (shifted) level image
            a0, a1, a2 = s * t00 - sx * t20, s * t01 - sx * t21, s * t02 - sx * t22
            b0, b1, b2 = s * t10 - sy * t20, s * t11 - sy * t21, s * t12 - sy * t22
            Hs = np.array(
                [
                    [a0, a1, a2 + px0 * a0 + py0 * a1],
                    [b0, b1, b2 + px0 * b0 + py0 * b1],
                    [t20, t21, t22 + px0 * t20 + py0 * t21],
                ]
            )
            warped = cv2.warpPerspective(
                src, Hs, (w_px, h_px), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=border
            )
            ay0 = (acc_origin[0] + sr0) * CELL_PX
            ax0 = (acc_origin[1] + sc0) * CELL_PX
            dst = acc[ay0 : ay0 + h_px, ax0 : ax0 + w_px]
            if constant:
                cv2.scaleAdd(warped, float(wsub.flat[0]), dst, dst=dst)
                continue
            wfull = cv2.resize(
                wsub.astype(np.float32),
                ((wc1 - wc0) * CELL_PX, (wr1 - wr0) * CELL_PX),
                interpolation=cv2.INTER_LINEAR,
            )
            oy, ox = (sr0 - wr0) * CELL_PX, (sc0 - wc0) * CELL_PX
            cv2.accumulateProduct(warped, wfull[oy : oy + h_px, ox : ox + w_px], dst)
