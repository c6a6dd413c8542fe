"""The SITL's world: terrain as planar convex facets in NED, with distance, clearance and ray queries.

Each facet is a convex polygon whose normal points toward the free space where the vehicle flies
(its "free side"). Vertices are listed counter-clockwise as seen from the free side, so the normal is
the right-hand-rule normal of the vertex order; ``Facet.with_normal`` orders them for you.

Facets are one-sided for rays (a ray only hits a facet it meets from the free side, as a camera only
sees the outside of a solid); distances and clearance are two-sided (true Euclidean distances).
Each facet carries its own 2-D coordinates ``(u, v)`` in metres (origin at its first vertex, ``u``
along its first edge), in which its texture is defined (see ``sitl.texture``).
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.errors import ConfigError
from sitl import world_kernels as wk

DEFAULT_CONTRAST = 0.25
DEFAULT_MEAN_GREY = 128.0
_EDGE_TOL_M = wk.EDGE_TOL_M  # a ray this close outside a facet's edge still hits it


def _point(p_ned: ArrayLike) -> tuple[float, float, float]:
    """``p_ned`` (a point ``[x, y, z]``) as three Python floats (a tuple of floats passes nearly free)."""
    if type(p_ned) is tuple and len(p_ned) == 3:
        x, y, z = p_ned
        return float(x), float(y), float(z)
    p = np.asarray(p_ned, dtype=np.float64)
    if p.shape != (3,):
        raise ValueError(f"expected a point [x, y, z], got shape {p.shape}")
    x, y, z = p.tolist()
    return x, y, z


def _kernel_array(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """``a`` as the kernels take it: C-contiguous and writable (one compiled version for all callers)."""
    if a.flags.c_contiguous and a.flags.writeable:
        return a
    return np.array(a, dtype=np.float64, order="C")


def _facet_seed(seed: int, index: int) -> int:
    """A texture seed for facet ``index`` of a shape built with ``seed`` (distinct per facet)."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


@dataclass(frozen=True, eq=False)
class Facet:
    """A planar convex polygon (vertices counter-clockwise seen from its free side) with its texture."""

    vertices_ned: NDArray[np.float64]
    texture_seed: int = 0
    contrast: float = DEFAULT_CONTRAST  # std of the texture's grey level / its mean grey level
    mean_grey: float = DEFAULT_MEAN_GREY
    name: str = ""
    normal_ned: NDArray[np.float64] = field(init=False, repr=False)
    offset_m: float = field(init=False, repr=False)  # the plane is normal_ned · x = offset_m
    axes_uv_ned: NDArray[np.float64] = field(init=False, repr=False)  # rows: u and v axes in NED
    polygon_uv_m: NDArray[np.float64] = field(init=False, repr=False)  # (n, 2), counter-clockwise
    _plane: tuple[float, float, float, float] = field(init=False, repr=False)  # normal, offset: floats

    def __post_init__(self) -> None:
        v = np.array(self.vertices_ned, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3:
            raise ValueError(
                f"vertices_ned must be a list of at least 3 [x, y, z] points, got shape {v.shape}"
            )
        if not np.all(np.isfinite(v)):
            raise ValueError("vertices_ned must be finite")
        if not math.isfinite(self.contrast) or self.contrast < 0.0:
            raise ValueError(f"contrast must be a finite number ≥ 0, got {self.contrast}")
        if not 0.0 < self.mean_grey < 255.0:
            raise ValueError(f"mean_grey must be in (0, 255), got {self.mean_grey}")
        centre = v.mean(axis=0)
        rel = v - centre
        newell = np.cross(rel, np.roll(rel, -1, axis=0)).sum(axis=0)
        size = float(np.max(np.linalg.norm(rel, axis=1)))
        area2 = float(np.linalg.norm(newell))
        if size == 0.0 or area2 <= 1e-12 * size * size:
            raise ValueError("vertices_ned are degenerate (zero area)")
        n = newell / area2
        if float(np.max(np.abs(rel @ n))) > 1e-6 * max(size, 1.0):
            raise ValueError("vertices_ned are not coplanar")
        edges = np.roll(v, -1, axis=0) - v
        lengths = np.linalg.norm(edges, axis=1)
        if np.any(lengths <= 1e-9 * max(size, 1.0)):
            raise ValueError("vertices_ned has repeated consecutive vertices")
        e_u = edges[0] / lengths[0]
        e_v = np.cross(n, e_u)
        axes = np.vstack([e_u, e_v])
        poly = (v - v[0]) @ axes.T
        d = np.roll(poly, -1, axis=0) - poly
        turns = d[:, 0] * np.roll(d, -1, axis=0)[:, 1] - d[:, 1] * np.roll(d, -1, axis=0)[:, 0]
        if np.any(turns < -1e-9 * size * size):
            raise ValueError("vertices_ned must form a convex polygon (split concave shapes into facets)")
        v.setflags(write=False)
        object.__setattr__(self, "vertices_ned", v)
        object.__setattr__(self, "normal_ned", n)
        object.__setattr__(self, "offset_m", float(n @ v[0]))
        object.__setattr__(self, "axes_uv_ned", axes)
        object.__setattr__(self, "polygon_uv_m", poly)
        nx, ny, nz = n.tolist()
        object.__setattr__(self, "_plane", (nx, ny, nz, self.offset_m))

    @classmethod
    def with_normal(
        cls,
        vertices_ned: ArrayLike,
        normal_ned: ArrayLike,
        *,
        texture_seed: int = 0,
        contrast: float = DEFAULT_CONTRAST,
        mean_grey: float = DEFAULT_MEAN_GREY,
        name: str = "",
    ) -> Facet:
        """A facet from vertices in either order, oriented so its normal is along ``normal_ned``."""
        v = np.array(vertices_ned, dtype=np.float64)
        hint = np.asarray(normal_ned, dtype=np.float64)
        if hint.shape != (3,) or not np.all(np.isfinite(hint)) or float(np.linalg.norm(hint)) == 0.0:
            raise ValueError(f"normal_ned must be a non-zero [x, y, z] vector, got {normal_ned!r}")
        f = cls(v, texture_seed, contrast, mean_grey, name)
        cos = float(f.normal_ned @ hint) / float(np.linalg.norm(hint))
        if abs(cos) < 1.0 - 1e-6:
            raise ValueError("normal_ned is not perpendicular to the facet's plane")
        if cos < 0.0:
            f = cls(v[::-1].copy(), texture_seed, contrast, mean_grey, name)
        return f

    def signed_distance(self, p_ned: ArrayLike) -> float:
        """Orthogonal distance from ``p_ned`` to the facet's plane, positive on the free side."""
        x, y, z = _point(p_ned)
        nx, ny, nz, offset = self._plane
        return (x * nx + y * ny + z * nz) - offset

    def to_uv(self, points_ned: ArrayLike) -> NDArray[np.float64]:
        """The facet's 2-D coordinates (metres) of points (projected onto its plane)."""
        p = np.asarray(points_ned, dtype=np.float64)
        return np.asarray((p - self.vertices_ned[0]) @ self.axes_uv_ned.T, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class World:
    """Terrain as a tuple of facets, with the geometric queries the SITL and the oracle need.

    The queries run in ``sitl.world_kernels``, on the facets packed into a table of planes and
    (u, v) axes and a table of edges (columns ``FT_*`` and ``ET_*`` of that module).
    """

    facets: tuple[Facet, ...]
    _facet_table: NDArray[np.float64] = field(init=False, repr=False)  # (F, FT_N)
    _edge_table: NDArray[np.float64] = field(init=False, repr=False)  # (E, ET_N), facet by facet
    _edge_starts: NDArray[np.intp] = field(init=False, repr=False)  # (F + 1,): facet f's edge rows

    def __post_init__(self) -> None:
        facets = tuple(self.facets)
        for i, f in enumerate(facets):
            if not isinstance(f, Facet):
                raise TypeError(f"facets[{i}] is not a Facet")
        object.__setattr__(self, "facets", facets)
        table = np.zeros((len(facets), wk.FT_N))
        edge_rows: list[NDArray[np.float64]] = []
        starts = [0]
        for i, f in enumerate(facets):
            table[i, wk.FT_NX : wk.FT_NZ + 1] = f.normal_ned
            table[i, wk.FT_OFFSET] = f.offset_m
            table[i, wk.FT_UX : wk.FT_UZ + 1] = f.axes_uv_ned[0]
            table[i, wk.FT_VX : wk.FT_VZ + 1] = f.axes_uv_ned[1]
            table[i, [wk.FT_U0, wk.FT_V0]] = f.axes_uv_ned @ f.vertices_ned[0]
            poly = f.polygon_uv_m
            d = np.roll(poly, -1, axis=0) - poly
            inward = np.column_stack([-d[:, 1], d[:, 0]]) / np.linalg.norm(d, axis=1)[:, None]
            in_ned = inward @ f.axes_uv_ned
            rows = np.zeros((len(poly), wk.ET_N))
            rows[:, [wk.ET_AU, wk.ET_AV]] = poly
            rows[:, [wk.ET_DU, wk.ET_DV]] = d
            rows[:, wk.ET_LEN2] = np.einsum("ij,ij->i", d, d)
            rows[:, [wk.ET_IU, wk.ET_IV]] = inward
            rows[:, wk.ET_IX : wk.ET_IZ + 1] = in_ned
            rows[:, wk.ET_K] = np.einsum("ij,ij->i", in_ned, f.vertices_ned)
            edge_rows.append(rows)
            starts.append(starts[-1] + len(poly))
        edges = np.vstack(edge_rows) if edge_rows else np.zeros((0, wk.ET_N))
        object.__setattr__(self, "_facet_table", table)
        object.__setattr__(self, "_edge_table", np.ascontiguousarray(edges))
        object.__setattr__(self, "_edge_starts", np.array(starts, dtype=np.intp))

    def __len__(self) -> int:
        return len(self.facets)

    def __add__(self, other: World) -> World:
        return World(self.facets + other.facets)

    def distance_to_plane(self, p_ned: ArrayLike, facet_index: int) -> float:
        """Orthogonal distance from ``p_ned`` to facet ``facet_index``'s plane, positive on its free side."""
        return self.facets[facet_index].signed_distance(p_ned)

    def clearance(self, p_ned: ArrayLike) -> float:
        """True minimum distance from ``p_ned`` to any facet polygon (not its plane); inf if no facets."""
        x, y, z = _point(p_ned)
        if not self.facets:
            return math.inf
        _, d = wk.nearest_facet(x, y, z, self._facet_table, self._edge_table, self._edge_starts)
        return float(d)

    def nearest_facet(self, p_ned: ArrayLike) -> tuple[int, float]:
        """The facet nearest to ``p_ned`` and the distance to it (−1, inf if no facets)."""
        x, y, z = _point(p_ned)
        if not self.facets:
            return -1, math.inf
        i, d = wk.nearest_facet(x, y, z, self._facet_table, self._edge_table, self._edge_starts)
        return int(i), float(d)

    def raycast(
        self, origins_ned: ArrayLike, directions_ned: ArrayLike
    ) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
        """First facet hit by each ray (from its free side) and the range in metres; −1 and inf for no hit.

        One origin ``(3,)`` for all the rays ``(n, 3)`` (or for one ray ``(3,)``), or an origin a
        ray. A ray hits a facet it meets against the facet's normal (coming from its free side),
        inside the polygon or within ``_EDGE_TOL_M`` of its edges; a ray starting on a facet's plane
        and heading into it hits it at range 0.
        """
        d = np.asarray(directions_ned, dtype=np.float64)
        if d.ndim == 1:
            d = d.reshape(1, -1)
        if d.ndim != 2 or d.shape[1] != 3:
            raise ValueError(f"directions_ned must be (n, 3) or (3,), got shape {d.shape}")
        o = np.asarray(origins_ned, dtype=np.float64)
        if o.shape in ((3,), (1, 3)):
            o = o.reshape(1, 3)  # one origin for all the rays
        elif o.shape != d.shape:
            o = np.broadcast_to(o, d.shape)  # a ValueError if it does not broadcast
        idx = np.empty(d.shape[0], dtype=np.intp)
        rng = np.empty(d.shape[0], dtype=np.float64)
        wk.raycast(
            _kernel_array(o),
            _kernel_array(d),
            self._facet_table,
            self._edge_table,
            self._edge_starts,
            idx,
            rng,
        )
        return idx, rng

    def facet_along(self, p_ned: ArrayLike, direction_ned: ArrayLike) -> int | None:
        """The facet that the ray from ``p_ned`` along ``direction_ned`` hits first, or None."""
        idx, _ = self.raycast(
            np.asarray(p_ned, dtype=np.float64), np.asarray(direction_ned, dtype=np.float64)
        )
        i = int(idx[0])
        return None if i < 0 else i

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "world") -> World:
        """A world from ``{"shapes": [{"kind": ...}], "facets": [...]}``; a ConfigError names a bad field."""
        if not isinstance(d, Mapping):
            raise ConfigError(source, "", f"expected a mapping with 'shapes' and/or 'facets', got {_kind(d)}")
        unknown = sorted(set(d) - {"shapes", "facets"})
        if unknown:
            raise ConfigError(source, str(unknown[0]), "unknown field (allowed: shapes, facets)")
        facets: list[Facet] = []
        shapes = d.get("shapes", [])
        if not isinstance(shapes, Sequence) or isinstance(shapes, str):
            raise ConfigError(source, "shapes", f"expected a list of shapes, got {_kind(shapes)}")
        for i, spec in enumerate(shapes):
            facets.extend(_shape_from_dict(spec, source, f"shapes[{i}]").facets)
        items = d.get("facets", [])
        if not isinstance(items, Sequence) or isinstance(items, str):
            raise ConfigError(source, "facets", f"expected a list of facets, got {_kind(items)}")
        for i, item in enumerate(items):
            facets.append(_facet_from_dict(item, source, f"facets[{i}]"))
        return cls(tuple(facets))


def _kind(x: object) -> str:
    """A short description of a value's type for error messages."""
    return f"{type(x).__name__} {x!r}" if isinstance(x, str | int | float | bool) else type(x).__name__


def _number(x: object, source: str, where: str) -> float:
    """``x`` as a finite float, or a ConfigError naming ``where``."""
    if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(float(x)):
        raise ConfigError(source, where, f"expected a finite number, got {_kind(x)}")
    return float(x)


def _integer(x: object, source: str, where: str) -> int:
    """``x`` as an int, or a ConfigError naming ``where``."""
    if isinstance(x, bool) or not isinstance(x, int):
        raise ConfigError(source, where, f"expected an integer, got {_kind(x)}")
    return int(x)


def _points(x: object, source: str, where: str, min_count: int) -> NDArray[np.float64]:
    """``x`` as an (n, 3) array of finite numbers, or a ConfigError naming ``where``."""
    if not isinstance(x, Sequence) or isinstance(x, str) or len(x) < min_count:
        raise ConfigError(source, where, f"expected a list of at least {min_count} [x, y, z] points")
    out = []
    for j, p in enumerate(x):
        if not isinstance(p, Sequence) or isinstance(p, str) or len(p) != 3:
            raise ConfigError(source, f"{where}[{j}]", f"expected [x, y, z], got {_kind(p)}")
        out.append([_number(c, source, f"{where}[{j}]") for c in p])
    return np.array(out, dtype=np.float64)


_FACET_FIELDS = ("vertices_ned", "normal_ned", "texture_seed", "contrast", "mean_grey", "name")


def _facet_from_dict(item: object, source: str, where: str) -> Facet:
    """One facet from its dict form, with errors naming the field."""
    if not isinstance(item, Mapping):
        raise ConfigError(source, where, f"expected a mapping with 'vertices_ned', got {_kind(item)}")
    unknown = sorted(set(item) - set(_FACET_FIELDS))
    if unknown:
        raise ConfigError(
            source, f"{where}.{unknown[0]}", f"unknown field (allowed: {', '.join(_FACET_FIELDS)})"
        )
    if "vertices_ned" not in item:
        raise ConfigError(source, f"{where}.vertices_ned", "missing")
    verts = _points(item["vertices_ned"], source, f"{where}.vertices_ned", 3)
    seed = _integer(item.get("texture_seed", 0), source, f"{where}.texture_seed")
    contrast = _number(item.get("contrast", DEFAULT_CONTRAST), source, f"{where}.contrast")
    mean = _number(item.get("mean_grey", DEFAULT_MEAN_GREY), source, f"{where}.mean_grey")
    name = item.get("name", "")
    if not isinstance(name, str):
        raise ConfigError(source, f"{where}.name", f"expected a string, got {_kind(name)}")
    for fname, value, ok in (
        ("contrast", contrast, contrast >= 0.0),
        ("mean_grey", mean, 0.0 < mean < 255.0),
    ):
        if not ok:
            raise ConfigError(source, f"{where}.{fname}", f"out of range: {value}")
    try:
        if "normal_ned" in item:
            normal = _points([item["normal_ned"]], source, f"{where}.normal_ned", 1)[0]
            try:
                return Facet.with_normal(
                    verts, normal, texture_seed=seed, contrast=contrast, mean_grey=mean, name=name
                )
            except ValueError as e:
                if "normal_ned" in str(e):
                    raise ConfigError(source, f"{where}.normal_ned", str(e)) from None
                raise
        return Facet(verts, seed, contrast, mean, name)
    except ValueError as e:
        raise ConfigError(source, f"{where}.vertices_ned", str(e)) from None


def _shape_from_dict(spec: object, source: str, where: str) -> World:
    """One builder call from ``{"kind": name, **kwargs}``, with errors naming the field."""
    if not isinstance(spec, Mapping):
        raise ConfigError(source, where, f"expected a mapping with 'kind', got {_kind(spec)}")
    kind = spec.get("kind")
    if kind not in SHAPES:
        raise ConfigError(
            source, f"{where}.kind", f"expected one of {', '.join(sorted(SHAPES))}, got {kind!r}"
        )
    builder = SHAPES[str(kind)]
    params = inspect.signature(builder).parameters
    kwargs: dict[str, Any] = {}
    for key, value in spec.items():
        if key == "kind":
            continue
        if key not in params:
            raise ConfigError(
                source, f"{where}.{key}", f"unknown field for {kind} (allowed: {', '.join(params)})"
            )
        default = params[key].default
        field_where = f"{where}.{key}"
        if value is None:
            kwargs[key] = None
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(source, field_where, f"expected true or false, got {_kind(value)}")
            kwargs[key] = value
        elif key in ("seed", "n_steps"):
            kwargs[key] = _integer(value, source, field_where)
        else:
            kwargs[key] = _number(value, source, field_where)
    missing = [k for k, p in params.items() if p.default is inspect.Parameter.empty and k not in kwargs]
    if missing:
        raise ConfigError(source, f"{where}.{missing[0]}", f"missing (required by {kind})")
    try:
        return builder(**kwargs)
    except ValueError as e:
        raise ConfigError(source, where, f"{kind}: {e}") from None


# ---------------------------------------------------------------------------------------------
# Builders. x is forward (north), y right (east), z down; "height" and "rise" are upward (−z).
# ---------------------------------------------------------------------------------------------

_UP = np.array([0.0, 0.0, -1.0])


def _rect_x(x0: float, x1: float, z0: float, z1: float, y0: float, y1: float) -> NDArray[np.float64]:
    """Corners of a quad spanning x0→x1 (with z0→z1) and y0→y1."""
    return np.array([[x0, y0, z0], [x0, y1, z0], [x1, y1, z1], [x1, y0, z1]])


def _wall_x(x: float, y0: float, y1: float, z0: float, z1: float) -> NDArray[np.float64]:
    """Corners of a vertical quad across the x axis at ``x``, spanning y0→y1 and z0→z1."""
    return np.array([[x, y0, z0], [x, y1, z0], [x, y1, z1], [x, y0, z1]])


def _wall_y(y: float, x0: float, x1: float, z0: float, z1: float) -> NDArray[np.float64]:
    """Corners of a vertical quad along the x axis at ``y``, spanning x0→x1 and z0→z1."""
    return np.array([[x0, y, z0], [x1, y, z0], [x1, y, z1], [x0, y, z1]])


def _build(
    quads: list[tuple[NDArray[np.float64], NDArray[np.float64], str]], seed: int, contrast: float
) -> World:
    """A world from (corners, free-side normal, name) triples, with per-facet seeds."""
    facets = [
        Facet.with_normal(c, n, texture_seed=_facet_seed(seed, i), contrast=contrast, name=name)
        for i, (c, n, name) in enumerate(quads)
    ]
    return World(tuple(facets))


def _check_positive(**values: float) -> None:
    """Raise ValueError naming the first value that is not > 0."""
    for k, v in values.items():
        if not v > 0.0:
            raise ValueError(f"{k} must be > 0, got {v}")


def flat_ground(
    *, z_ned_m: float = 0.0, half_size_m: float = 100.0, seed: int = 0, contrast: float = DEFAULT_CONTRAST
) -> World:
    """Horizontal ground at NED depth ``z_ned_m`` (height −z), a square of ±``half_size_m``."""
    _check_positive(half_size_m=half_size_m)
    h = half_size_m
    return _build([(_rect_x(-h, h, z_ned_m, z_ned_m, -h, h), _UP, "ground")], seed, contrast)


def ramp(
    *,
    x0_m: float,
    angle_rad: float | None = None,
    percent: float | None = None,
    rise_m: float | None = None,
    z_ned_m: float = 0.0,
    x_min_m: float = -100.0,
    x_max_m: float = 200.0,
    half_width_m: float = 100.0,
    seed: int = 0,
    contrast: float = DEFAULT_CONTRAST,
) -> World:
    """Ground to ``x0_m``, a slope up toward +x (``angle_rad`` or ``percent``), a plateau after ``rise_m``."""
    if (angle_rad is None) == (percent is None):
        raise ValueError("give exactly one of angle_rad and percent")
    if angle_rad is not None:
        tan_a = math.tan(angle_rad) if 0.0 < angle_rad < math.pi / 2 else -1.0
    else:
        tan_a = float(percent or 0.0) / 100.0
    if not 0.0 < tan_a < 1e3:
        raise ValueError(f"the slope must rise toward +x with an angle in (0, 90°), got tan = {tan_a}")
    _check_positive(half_width_m=half_width_m)
    if not x_min_m < x0_m < x_max_m:
        raise ValueError(f"need x_min_m < x0_m < x_max_m, got {x_min_m}, {x0_m}, {x_max_m}")
    w = half_width_m
    x1 = x_max_m if rise_m is None else x0_m + rise_m / tan_a
    if rise_m is not None:
        _check_positive(rise_m=rise_m)
        if x1 >= x_max_m:
            raise ValueError(f"the slope ends at x = {x1:.3f} m, beyond x_max_m = {x_max_m}")
    z1 = z_ned_m - (x1 - x0_m) * tan_a
    cos_a = 1.0 / math.sqrt(1.0 + tan_a * tan_a)
    n_slope = np.array([-tan_a * cos_a, 0.0, -cos_a])
    quads = [
        (_rect_x(x_min_m, x0_m, z_ned_m, z_ned_m, -w, w), _UP, "ground"),
        (_rect_x(x0_m, x1, z_ned_m, z1, -w, w), n_slope, "slope"),
    ]
    if rise_m is not None:
        quads.append((_rect_x(x1, x_max_m, z1, z1, -w, w), _UP, "plateau"))
    return _build(quads, seed, contrast)


def steps(
    *,
    x0_m: float,
    n_steps: int,
    rise_m: float,
    run_m: float,
    z_ned_m: float = 0.0,
    x_min_m: float = -100.0,
    x_max_m: float = 200.0,
    half_width_m: float = 100.0,
    seed: int = 0,
    contrast: float = DEFAULT_CONTRAST,
) -> World:
    """Ground to ``x0_m``, then ``n_steps`` steps up (``rise_m`` high, ``run_m`` deep), then a plateau."""
    _check_positive(rise_m=rise_m, run_m=run_m, half_width_m=half_width_m)
    if n_steps < 1:
        raise ValueError(f"n_steps must be ≥ 1, got {n_steps}")
    x_end = x0_m + (n_steps - 1) * run_m
    if not (x_min_m < x0_m and x_end < x_max_m):
        raise ValueError(f"the steps span x = {x0_m}…{x_end} m, outside x_min_m…x_max_m")
    w = half_width_m
    quads = [(_rect_x(x_min_m, x0_m, z_ned_m, z_ned_m, -w, w), _UP, "ground")]
    for k in range(n_steps):
        x = x0_m + k * run_m
        z_lo = z_ned_m - k * rise_m
        z_hi = z_lo - rise_m
        quads.append((_wall_x(x, -w, w, z_lo, z_hi), -np.eye(3)[0], f"riser{k}"))
        x_next = x_max_m if k == n_steps - 1 else x + run_m
        quads.append((_rect_x(x, x_next, z_hi, z_hi, -w, w), _UP, f"tread{k}"))
    return _build(quads, seed, contrast)


def wall_ahead(
    *,
    x_m: float,
    height_m: float = 50.0,
    with_ground: bool = True,
    z_ned_m: float = 0.0,
    x_min_m: float = -100.0,
    half_width_m: float = 100.0,
    seed: int = 0,
    contrast: float = DEFAULT_CONTRAST,
) -> World:
    """A vertical wall across the x axis at ``x_m`` facing −x, ``height_m`` tall, with ground before it."""
    _check_positive(height_m=height_m, half_width_m=half_width_m)
    if not x_min_m < x_m:
        raise ValueError(f"need x_min_m < x_m, got {x_min_m}, {x_m}")
    w = half_width_m
    z_top = z_ned_m - height_m
    quads = [(_wall_x(x_m, -w, w, z_ned_m, z_top), -np.eye(3)[0], "wall")]
    if with_ground:
        quads.insert(0, (_rect_x(x_min_m, x_m, z_ned_m, z_ned_m, -w, w), _UP, "ground"))
    return _build(quads, seed, contrast)


def room_corner(
    *,
    front_x_m: float,
    side_y_m: float | None = None,
    front_height_m: float | None = None,
    wall_height_m: float = 20.0,
    z_ned_m: float = 0.0,
    x_min_m: float = -100.0,
    x_max_m: float = 200.0,
    half_width_m: float = 100.0,
    seed: int = 0,
    contrast: float = DEFAULT_CONTRAST,
) -> World:
    """Floor, front wall at ``front_x_m`` (an obstacle with ``front_height_m``), side wall at ``side_y_m``."""
    # With front_height_m the front wall is that high with a flat top to x_max_m; side_y_m=None: no side
    # wall; the side wall faces the x axis.
    _check_positive(wall_height_m=wall_height_m, half_width_m=half_width_m)
    if not x_min_m < front_x_m < x_max_m:
        raise ValueError(f"need x_min_m < front_x_m < x_max_m, got {x_min_m}, {front_x_m}, {x_max_m}")
    if side_y_m is not None and not 0.0 < abs(side_y_m) < half_width_m:
        raise ValueError(f"side_y_m must be non-zero and within ±half_width_m, got {side_y_m}")
    y_lo, y_hi = -half_width_m, half_width_m
    if side_y_m is not None:
        y_lo, y_hi = (y_lo, side_y_m) if side_y_m > 0.0 else (side_y_m, y_hi)
    x_far = x_max_m if front_height_m is not None else front_x_m
    z = z_ned_m
    front_top = z - (wall_height_m if front_height_m is None else front_height_m)
    if front_height_m is not None:
        _check_positive(front_height_m=front_height_m)
    quads = [
        (_rect_x(x_min_m, front_x_m, z, z, y_lo, y_hi), _UP, "floor"),
        (_wall_x(front_x_m, y_lo, y_hi, z, front_top), -np.eye(3)[0], "front"),
    ]
    if front_height_m is not None:
        quads.append((_rect_x(front_x_m, x_max_m, front_top, front_top, y_lo, y_hi), _UP, "top"))
    if side_y_m is not None:
        y = side_y_m
        n_side = np.array([0.0, -math.copysign(1.0, y), 0.0])
        z_top = z - wall_height_m
        if front_height_m is None:
            quads.append((_wall_y(y, x_min_m, x_far, z, z_top), n_side, "side"))
        else:
            quads.append((_wall_y(y, x_min_m, front_x_m, z, z_top), n_side, "side"))
            if front_top > z_top:
                quads.append((_wall_y(y, front_x_m, x_max_m, front_top, z_top), n_side, "side_above_top"))
    return _build(quads, seed, contrast)


def corridor(
    *,
    width_m: float,
    center_y_m: float = 0.0,
    with_floor: bool = True,
    wall_height_m: float = 20.0,
    z_ned_m: float = 0.0,
    x_min_m: float = -100.0,
    x_max_m: float = 200.0,
    seed: int = 0,
    contrast: float = DEFAULT_CONTRAST,
) -> World:
    """Two parallel walls along x, ``width_m`` apart around ``center_y_m``, facing inward; optional floor."""
    _check_positive(width_m=width_m, wall_height_m=wall_height_m)
    if not x_min_m < x_max_m:
        raise ValueError(f"need x_min_m < x_max_m, got {x_min_m}, {x_max_m}")
    y_l, y_r = center_y_m - width_m / 2.0, center_y_m + width_m / 2.0
    z, z_top = z_ned_m, z_ned_m - wall_height_m
    quads = [
        (_wall_y(y_l, x_min_m, x_max_m, z, z_top), np.eye(3)[1], "left"),
        (_wall_y(y_r, x_min_m, x_max_m, z, z_top), -np.eye(3)[1], "right"),
    ]
    if with_floor:
        quads.append((_rect_x(x_min_m, x_max_m, z, z, y_l, y_r), _UP, "floor"))
    return _build(quads, seed, contrast)


SHAPES: dict[str, Callable[..., World]] = {
    "flat_ground": flat_ground,
    "ramp": ramp,
    "steps": steps,
    "wall_ahead": wall_ahead,
    "room_corner": room_corner,
    "corridor": corridor,
}
