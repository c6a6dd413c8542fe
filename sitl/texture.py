"""Seeded, scale-invariant facet textures, mip-mapped so that a camera can sample them without aliasing.

A texture is a sum of ``N_LAYERS`` layers of band-limited 1/f ("pink") noise, each a periodic tile of
``TILE_SIZE_PX``² texels laid on the facet at its own scale (texel ``FINEST_TEXEL_M · 32^ℓ``), with
its own rotation, mirror and offset drawn from the facet's seed. Each layer covers five octaves and
the layers' bands overlap with complementary sine/cosine tapers, so together they are 1/f noise (equal
variance per octave) from about 1 mm to about 30 m wavelength: a camera sees the same kind of
texture from 0.5 m and from 20 m, and a layer repeats only after ~1000 of its finest wavelengths.

Each tile is stored as a mip-map pyramid made in the Fourier domain (exact, periodic, level ``L``
sampled at texel positions ``i · 2^L``, pre-filtered by a Gaussian of ``LEVEL_SIGMA_TEXELS`` of its
own texels). A sample of footprint ``f`` metres reads level ``λ = log2(f / texel)`` trilinearly; a
layer fades to zero (its mean) above its last stored level.

The tiles come from a bank shared by all facets (generated once per process from a fixed seed); a
facet's own seed picks tiles, rotations, mirrors and offsets, so a facet's texture is a pure function
of its seed, contrast and mean grey level.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

TILE_SIZE_PX = 1024
N_TILES = 2
PAD_EXTENT_TEXELS = 512  # each level is also stored periodically extended by this much (for fast warps)
N_LEVELS = 6  # stored levels 0..5; a layer is zero from level 6 up (its band starts at 128 texels)
LAYER_OCTAVES = 5
N_LAYERS = 3
FINEST_TEXEL_M = 0.25e-3
LEVEL_SIGMA_TEXELS = 0.6
BANK_SEED = 0x7E57_0BA5


@dataclass(frozen=True, eq=False)
class TilePyramid:
    """One periodic tile of unit-variance band-limited 1/f noise, its mip levels and their padded copies."""

    # padded[L] is level L extended periodically by PAD_EXTENT_TEXELS + 4 texels, so that a warp whose
    # coordinates span up to PAD_EXTENT_TEXELS stays inside the image (OpenCV's BORDER_WRAP is several
    # times slower)

    levels: tuple[NDArray[np.float32], ...]
    padded: tuple[NDArray[np.float32], ...]

    @property
    def size_px(self) -> int:
        """Texels along a side of level 0."""
        return int(self.levels[0].shape[0])


def band_amplitude(f_cycles_per_texel: NDArray[np.float64]) -> NDArray[np.float64]:
    """A tile's spectral amplitude: 1/f over five octaves with one-octave sine/cosine tapers."""
    f = np.asarray(f_cycles_per_texel, dtype=np.float64)
    x = np.log2(np.where(f > 0.0, f, 1e-30))
    lo = -(LAYER_OCTAVES + 2.0)  # taper in over [lo, lo + 1], plateau, taper out over [-2, -1]
    hi = lo + LAYER_OCTAVES
    w = np.where(
        x < lo + 1.0,
        np.sin(0.5 * np.pi * np.clip(x - lo, 0.0, 1.0)),
        np.where(x > hi, np.cos(0.5 * np.pi * np.clip(x - hi, 0.0, 1.0)), 1.0),
    )
    w = np.where((x < lo) | (x > hi + 1.0), 0.0, w)
    return np.asarray(np.where(f > 0.0, w / np.where(f > 0.0, f, 1.0), 0.0), dtype=np.float64)


def make_tile(rng: np.random.Generator, size_px: int = TILE_SIZE_PX) -> TilePyramid:
    """A new tile pyramid from ``rng`` (white noise shaped in the Fourier domain)."""
    n = size_px
    if n < 2**N_LEVELS or n & (n - 1):
        raise ValueError(f"size_px must be a power of two ≥ {2**N_LEVELS}, got {n}")
    spec = np.fft.rfft2(rng.standard_normal((n, n)))
    fy = np.fft.fftfreq(n)[:, None]
    fx = np.fft.rfftfreq(n)[None, :]
    f = np.hypot(fy, fx)
    spec *= band_amplitude(f)
    spec /= float(np.fft.irfft2(spec, s=(n, n)).std())
    levels = []
    for level in range(N_LEVELS):
        m = n >> level
        blur = np.exp(-2.0 * (np.pi * LEVEL_SIGMA_TEXELS * f * 2**level) ** 2)
        s = spec * blur
        crop = np.zeros((m, m // 2 + 1), dtype=np.complex128)
        h = m // 2
        crop[:h, :h] = s[:h, :h]
        crop[h + 1 :, :h] = s[n - h + 1 :, :h]
        img = np.fft.irfft2(crop, s=(m, m)) * (m * m) / (n * n)
        levels.append(np.ascontiguousarray(img, dtype=np.float32))
    pad = PAD_EXTENT_TEXELS + 4
    padded = tuple(np.ascontiguousarray(np.pad(img, ((0, pad), (0, pad)), mode="wrap")) for img in levels)
    return TilePyramid(tuple(levels), padded)


@functools.lru_cache(maxsize=2)
def tile_bank(
    n_tiles: int = N_TILES, size_px: int = TILE_SIZE_PX, seed: int = BANK_SEED
) -> tuple[TilePyramid, ...]:
    """The shared tiles (generated once per process and cached)."""
    rng = np.random.default_rng(seed)
    return tuple(make_tile(rng, size_px) for _ in range(n_tiles))


def level_weights(lod: NDArray[np.floating], level: int) -> NDArray[np.float64]:
    """Trilinear weight of mip ``level`` at level-of-detail ``lod`` (level 0 takes all of ``lod ≤ 0``)."""
    w = np.clip(1.0 - np.abs(np.asarray(lod, dtype=np.float64) - level), 0.0, 1.0)
    if level == 0:
        w = np.where(lod <= 0.0, 1.0, w)
    return np.asarray(w, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class TextureLayer:
    """One layer: tile coordinates (level-0 texels) = ``uv_to_texel @ (u, v) + offset_texel``."""

    tile: TilePyramid
    texel_m: float
    uv_to_texel: NDArray[np.float64]  # (2, 2): rotation (maybe mirrored) / texel_m
    offset_texel: NDArray[np.float64]  # (2,)


@dataclass(frozen=True, eq=False)
class FacetTexture:
    """A facet's texture: grey = mean_grey · (1 + contrast · noise), noise of unit variance."""

    seed: int
    contrast: float
    mean_grey: float
    layers: tuple[TextureLayer, ...]

    @classmethod
    def from_seed(
        cls,
        seed: int,
        contrast: float = 0.25,
        mean_grey: float = 128.0,
        *,
        bank: tuple[TilePyramid, ...] | None = None,
    ) -> FacetTexture:
        """The texture of a facet with this seed (tiles from ``bank``, default the shared bank)."""
        tiles = tile_bank() if bank is None else bank
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7E47]))
        layers = []
        for ell in range(N_LAYERS):
            tile = tiles[int(rng.integers(len(tiles)))]
            theta = float(rng.uniform(0.0, 2.0 * np.pi))
            c, s = math.cos(theta), math.sin(theta)
            rot = np.array([[c, -s], [s, c]])
            if rng.random() < 0.5:
                rot = rot @ np.diag([1.0, -1.0])
            texel_m = FINEST_TEXEL_M * 2.0 ** (LAYER_OCTAVES * ell)
            offset = rng.uniform(0.0, tile.size_px, size=2)
            layers.append(TextureLayer(tile, texel_m, rot / texel_m, offset))
        return cls(int(seed), float(contrast), float(mean_grey), tuple(layers))

    @property
    def layer_gain(self) -> float:
        """Grey levels per unit of one layer's (unit-variance) noise."""
        return self.mean_grey * self.contrast / math.sqrt(len(self.layers))

    def sample(self, uv_m: ArrayLike, footprint_m: ArrayLike, lod_bias: float = 0.0) -> NDArray[np.float64]:
        """Grey levels at facet points ``uv_m`` (n, 2), pre-filtered for footprints ``footprint_m`` (n,)."""
        uv = np.atleast_2d(np.asarray(uv_m, dtype=np.float64))
        fp = np.broadcast_to(np.asarray(footprint_m, dtype=np.float64), uv.shape[:1])
        n = uv.shape[0]
        cols = min(max(n, 1), 4096)
        rows = -(-n // cols)
        out = np.full(n, self.mean_grey)
        for layer in self.layers:
            lod = np.log2(np.maximum(fp, 1e-12) / layer.texel_m) + lod_bias
            t0 = uv @ layer.uv_to_texel.T + layer.offset_texel
            for level in range(N_LEVELS):
                w = level_weights(lod, level)
                if not np.any(w > 0.0):
                    continue
                img = layer.tile.levels[level]
                m = img.shape[0]
                t = np.zeros((rows * cols, 2), dtype=np.float32)
                t[:n] = np.mod(t0 / 2.0**level, m)
                map_x = t[:, 0].reshape(rows, cols)
                map_y = t[:, 1].reshape(rows, cols)
                vals = cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP).ravel()[:n]
                out += self.layer_gain * w * vals
        return out
