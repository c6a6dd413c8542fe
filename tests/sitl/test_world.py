"""World geometry: plane distances, true clearance, collisions and ray casts against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from companion.errors import ConfigError
from sitl.world import (
    Facet,
    World,
    corridor,
    flat_ground,
    ramp,
    room_corner,
    steps,
    wall_ahead,
)

TAN_25 = 0.25
SIN_25 = TAN_25 / math.sqrt(1 + TAN_25**2)
COS_25 = 1 / math.sqrt(1 + TAN_25**2)


def _index(world: World, name: str) -> int:
    """The index of the facet called ``name``."""
    return next(i for i, f in enumerate(world.facets) if f.name == name)


def test_that_a_facet_normal_points_to_the_given_free_side_whatever_the_vertex_order() -> None:
    square = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
    for verts in (square, square[::-1]):
        f = Facet.with_normal(verts, [0, 0, -1])
        np.testing.assert_allclose(f.normal_ned, [0, 0, -1], atol=1e-15)
        assert f.signed_distance([0.5, 0.5, -2.0]) == pytest.approx(2.0)
        # polygon in the facet's (u, v) metres, counter-clockwise, area 1
        x, y = f.polygon_uv_m.T
        assert 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)) == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("verts", "problem"),
    [
        ([[0, 0, 0], [1, 0, 0]], "at least 3"),
        ([[0, 0, 0], [1, 0, 0], [2, 0, 0]], "degenerate"),
        ([[0, 0, 0], [1, 0, 0], [1, 1, 0.5], [0, 1, 0]], "coplanar"),
        ([[0, 0, 0], [2, 0, 0], [1, 0.2, 0], [2, 2, 0], [0, 2, 0]], "convex"),
    ],
)
def test_that_bad_facets_are_refused_with_the_reason(verts: list[list[float]], problem: str) -> None:
    with pytest.raises(ValueError, match=problem):
        Facet(np.array(verts, dtype=float))


def test_that_ramp_distances_match_the_hand_computed_geometry() -> None:
    world = ramp(x0_m=0.0, percent=25.0)
    slope, ground = _index(world, "slope"), _index(world, "ground")
    # 5 m up at x = 10: the slope is 2.5 m below, so the orthogonal distance is 2.5 cos α
    p = np.array([10.0, 0.0, -5.0])
    assert world.distance_to_plane(p, slope) == pytest.approx(2.5 * COS_25, abs=1e-12)
    assert world.distance_to_plane(p, ground) == pytest.approx(5.0, abs=1e-12)
    assert world.clearance(p) == pytest.approx(2.5 * COS_25, abs=1e-12)
    # before the ramp the slope's plane is nearer (1.21 m) than its polygon (its edge, √2 m): ground wins
    q = np.array([-1.0, 0.0, -1.0])
    assert world.distance_to_plane(q, slope) == pytest.approx(SIN_25 + COS_25, abs=1e-12)
    assert world.clearance(q) == pytest.approx(1.0, abs=1e-12)
    assert world.nearest_facet(q) == (ground, pytest.approx(1.0, abs=1e-12))
    # in the concave foot of the ramp the slope is nearest
    r = np.array([0.2, 0.0, -0.1])
    assert world.clearance(r) == pytest.approx(0.1 * COS_25 - 0.2 * SIN_25, abs=1e-12)


def test_that_a_ramp_with_a_rise_ends_in_a_plateau() -> None:
    world = ramp(x0_m=2.0, angle_rad=math.radians(30.0), rise_m=2.0)
    x1 = 2.0 + 2.0 / math.tan(math.radians(30.0))
    plateau = _index(world, "plateau")
    assert world.distance_to_plane([x1 + 5.0, 0.0, -3.0], plateau) == pytest.approx(1.0)
    assert world.clearance([x1 + 5.0, 0.0, -3.0]) == pytest.approx(1.0)
    # just past the convex top edge, 0.5 m above the plateau
    assert world.clearance([x1 + 0.1, 0.0, -2.5]) == pytest.approx(0.5)


def test_that_clearance_is_the_distance_to_a_convex_edge_not_to_its_planes() -> None:
    # a 1 m frontal obstacle at x = 5: a point just in front of and above its top edge
    world = room_corner(front_x_m=5.0, front_height_m=1.0)
    p = np.array([4.8, 0.0, -1.1])
    assert world.distance_to_plane(p, _index(world, "top")) == pytest.approx(0.1)
    assert world.distance_to_plane(p, _index(world, "front")) == pytest.approx(0.2)
    assert world.clearance(p) == pytest.approx(math.hypot(0.2, 0.1), abs=1e-12)
    assert world.clearance([6.0, 0.0, -1.5]) == pytest.approx(0.5)


def test_that_room_corner_distances_and_collisions_match_hand_computed_values() -> None:
    world = room_corner(front_x_m=5.0, side_y_m=3.0)
    front, side, floor = (_index(world, n) for n in ("front", "side", "floor"))
    p = np.array([4.0, 2.0, -1.0])
    for i in (front, side, floor):
        assert world.distance_to_plane(p, i) == pytest.approx(1.0)
    assert world.clearance(p) == pytest.approx(1.0)
    # behind the front wall: negative on its plane, the true distance is still to its polygon
    behind = np.array([6.0, 0.0, -1.0])
    assert world.distance_to_plane(behind, front) == pytest.approx(-1.0)
    assert world.clearance(behind) == pytest.approx(1.0)
    # into the corner along the diagonal: the three walls are √3/3 of the way closer
    q = np.array([4.5, 2.5, -0.5])
    assert world.clearance(q) == pytest.approx(0.5)


def test_that_corridor_distances_raycasts_and_open_ends_match_hand_computed_values() -> None:
    world = corridor(width_m=4.0)
    left, right, floor = (_index(world, n) for n in ("left", "right", "floor"))
    p = np.array([0.0, 0.5, -1.0])
    assert world.distance_to_plane(p, left) == pytest.approx(2.5)
    assert world.distance_to_plane(p, right) == pytest.approx(1.5)
    assert world.clearance(p) == pytest.approx(1.0)
    assert world.clearance([0.0, 0.5, -3.0]) == pytest.approx(1.5)
    dirs = np.array([[0, 1, 0], [0, -1, 0], [0, 1, 1], [0, 1, 0.2], [0, 0, -1], [1, 0, 0]], dtype=float)
    idx, rng = world.raycast(p, dirs)
    assert idx.tolist() == [right, left, floor, right, -1, -1]
    np.testing.assert_allclose(rng[:4], [1.5, 2.5, math.sqrt(2.0), 1.5 * math.hypot(1.0, 0.2)], rtol=1e-12)
    assert np.isinf(rng[4:]).all()
    assert world.facet_along(p, [0.0, 0.0, 1.0]) == floor
    assert world.facet_along(p, [1.0, 0.0, 0.0]) is None


def test_that_steps_and_a_wall_ahead_are_where_their_parameters_put_them() -> None:
    world = steps(x0_m=3.0, n_steps=2, rise_m=0.25, run_m=1.0)
    idx, rng = world.raycast([0.0, 0.0, -0.1], [1.0, 0.0, 0.0])
    assert world.facets[int(idx[0])].name == "riser0"
    assert rng[0] == pytest.approx(3.0)
    idx, rng = world.raycast([3.5, 0.0, -1.0], [0.0, 0.0, 1.0])
    assert world.facets[int(idx[0])].name == "tread0"
    assert rng[0] == pytest.approx(0.75)
    idx, rng = world.raycast([10.0, 0.0, -1.0], [0.0, 0.0, 1.0])
    assert world.facets[int(idx[0])].name == "tread1"
    assert rng[0] == pytest.approx(0.5)
    wall = wall_ahead(x_m=7.0, height_m=3.0)
    idx, rng = wall.raycast([0.0, 0.0, -1.0], [1.0, 0.0, 0.0])
    assert wall.facets[int(idx[0])].name == "wall" and rng[0] == pytest.approx(7.0)
    # over the top of the wall nothing is hit, and from behind the wall (its back face) neither
    assert wall.raycast([0.0, 0.0, -4.0], [1.0, 0.0, 0.0])[0][0] == -1
    assert wall.raycast([9.0, 0.0, -1.0], [-1.0, 0.0, 0.0])[0][0] == -1


def test_that_vectorized_raycasts_match_analytic_plane_intersections() -> None:
    rng_gen = np.random.default_rng(7)
    world = ramp(x0_m=1.0, percent=25.0, x_max_m=60.0)
    ground, slope = _index(world, "ground"), _index(world, "slope")
    origin = np.array([0.0, 0.0, -3.0])
    d = rng_gen.normal(size=(2000, 3))
    d[:, 2] = np.abs(d[:, 2]) * 0.7  # mostly downward, some nearly horizontal
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    idx, rng = world.raycast(origin, d)
    # analytic: ground z = 0 for −100 ≤ x ≤ 1; slope z = −(x − 1)·0.25 for 1 ≤ x ≤ 60 (|y| ≤ 100)
    t_ground = np.where(d[:, 2] > 0, 3.0 / np.where(d[:, 2] > 0, d[:, 2], 1.0), np.inf)
    x_g = origin[0] + t_ground * d[:, 0]
    y_g = t_ground * d[:, 1]
    t_ground = np.where((x_g >= -100.0) & (x_g <= 1.0) & (np.abs(y_g) <= 100.0), t_ground, np.inf)
    # slope plane: z + 0.25 (x − 1) = 0
    den = d[:, 2] + TAN_25 * d[:, 0]
    t_slope = np.where(den > 0, (3.0 + TAN_25) / np.where(den > 0, den, 1.0), np.inf)
    x_s, y_s = t_slope * d[:, 0], t_slope * d[:, 1]
    t_slope = np.where((x_s >= 1.0) & (x_s <= 60.0) & (np.abs(y_s) <= 100.0), t_slope, np.inf)
    expected = np.minimum(t_ground, t_slope)
    hit = np.isfinite(expected)
    assert 0.5 < hit.mean() < 1.0  # the set covers hits on both facets and misses
    np.testing.assert_allclose(rng[hit], expected[hit], rtol=1e-9)
    assert np.all(idx[~hit] == -1) and np.all(np.isinf(rng[~hit]))
    expected_idx = np.where(t_ground <= t_slope, ground, slope)
    assert np.array_equal(idx[hit], expected_idx[hit])


def test_that_flat_ground_ranges_follow_height_over_cosine() -> None:
    world = flat_ground(z_ned_m=0.5)
    angles = np.radians(np.linspace(0.0, 80.0, 9))
    dirs = np.column_stack([np.sin(angles), np.zeros_like(angles), np.cos(angles)])
    idx, rng = world.raycast([0.0, 0.0, -1.5], dirs)
    np.testing.assert_allclose(rng, 2.0 / np.cos(angles), rtol=1e-12)
    assert np.all(idx == 0)


@settings(max_examples=60, deadline=None)
@given(
    st.floats(-3.0, 8.0),
    st.floats(-4.0, 4.0),
    st.floats(-4.0, 1.0),
    st.integers(0, 2**31 - 1),
)
def test_that_clearance_is_a_true_minimum_distance_to_the_polygons(
    x: float, y: float, z: float, seed: int
) -> None:
    world = room_corner(front_x_m=5.0, side_y_m=3.0, front_height_m=1.5, x_max_m=12.0, half_width_m=8.0)
    p = np.array([x, y, z])
    c = world.clearance(p)
    # never more than the distance to any point of any facet ...
    gen = np.random.default_rng(seed)
    for f in world.facets:
        w = gen.dirichlet(np.ones(len(f.vertices_ned)), size=200)
        pts = w @ f.vertices_ned
        assert c <= float(np.min(np.linalg.norm(pts - p, axis=1))) + 1e-9
        # ... and never less than the distance to the facets' planes
        assert c >= min(abs(g.signed_distance(p)) for g in world.facets) - 1e-9
    # the facet it names is at that distance
    i, d = world.nearest_facet(p)
    assert d == pytest.approx(c)
    assert World((world.facets[i],)).clearance(p) == pytest.approx(c)


# --- the kernels against straightforward references written here (3-D, from the vertices) ---------

EDGE_TOL_M = 1e-9  # the world's edge tolerance for rays, restated


def _random_world(gen: np.random.Generator, n_facets: int) -> World:
    """Convex polygons (3 to 7 vertices on a circle) in random planes, some crossing each other."""
    facets: list[Facet] = []
    while len(facets) < n_facets:
        n = gen.normal(size=3)
        n /= np.linalg.norm(n)
        a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(n, a)
        angles = np.sort(gen.uniform(0.0, 2.0 * math.pi, int(gen.integers(3, 8))))
        if np.min(np.diff(np.append(angles, angles[0] + 2.0 * math.pi))) < 0.05:
            continue  # nearly repeated vertices
        centre, r = gen.normal(size=3) * 2.0, gen.uniform(0.5, 3.0)
        v = centre + r * (np.cos(angles)[:, None] * a + np.sin(angles)[:, None] * b)
        facets.append(Facet.with_normal(v, n))
    return World(tuple(facets))


def _inward_normals(f: Facet) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """(start vertex, unit inward normal in the facet's plane) of each edge."""
    v, n = f.vertices_ned, f.normal_ned
    out = []
    for j in range(len(v)):
        inward = np.cross(n, v[(j + 1) % len(v)] - v[j])
        out.append((v[j], inward / np.linalg.norm(inward)))
    return out


def _reference_raycast(
    world: World, origins: NDArray[np.float64], directions: NDArray[np.float64]
) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """The nearest facet met against its normal (cos < −1e-12) at t ≥ 0, within the edge tolerance."""
    d = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    o = np.broadcast_to(origins, d.shape)
    best = np.full(len(d), np.inf)
    idx = np.full(len(d), -1, dtype=np.intp)
    for i, f in enumerate(world.facets):
        cos = d @ f.normal_ned
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (f.offset_m - o @ f.normal_ned) / cos
        x = o + t[:, None] * d
        inside = np.ones(len(d), dtype=bool)
        for a, inward in _inward_normals(f):
            inside &= (x - a) @ inward >= -EDGE_TOL_M
        hit = (cos < -1e-12) & (t >= 0.0) & inside & (t < best)
        best = np.where(hit, t, best)
        idx = np.where(hit, i, idx)
    return idx, best


def _reference_distance(f: Facet, p: NDArray[np.float64]) -> float:
    """Distance from ``p`` to the polygon: to the plane if ``p`` projects inside, else to the nearest edge."""
    h = float(f.normal_ned @ p) - f.offset_m
    q = p - h * f.normal_ned
    if all(float((q - a) @ inward) >= 0.0 for a, inward in _inward_normals(f)):
        return abs(h)
    v = f.vertices_ned
    dists = []
    for j in range(len(v)):
        a, ab = v[j], v[(j + 1) % len(v)] - v[j]
        t = min(max(float((p - a) @ ab) / float(ab @ ab), 0.0), 1.0)
        dists.append(float(np.linalg.norm(p - a - t * ab)))
    return min(dists)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(8))
def test_that_raycasts_on_random_worlds_match_a_brute_force_reference(seed: int) -> None:
    gen = np.random.default_rng(seed)
    world = _random_world(gen, int(gen.integers(1, 9)))
    origin = gen.normal(size=3) * 3.0
    # rays in all directions, and rays toward points scattered around the facets
    centres = np.array([f.vertices_ned.mean(axis=0) for f in world.facets])
    near = centres[gen.integers(0, len(centres), 1500)] + gen.normal(size=(1500, 3)) * 1.5
    d = np.vstack([gen.normal(size=(1500, 3)), near - origin])
    idx, rng = world.raycast(origin, d)
    ref_idx, ref_rng = _reference_raycast(world, origin, d)
    assert 0.03 < float(np.mean(ref_idx >= 0)) < 0.97  # the set has hits and misses
    np.testing.assert_array_equal(idx, ref_idx)
    hit = ref_idx >= 0
    np.testing.assert_allclose(rng[hit], ref_rng[hit], rtol=1e-12, atol=1e-12)
    assert np.all(np.isinf(rng[~hit]))
    # one origin a ray, and the same origin repeated: the same answers, bit for bit
    origins = gen.normal(size=(len(d), 3)) * 3.0
    idx_o, rng_o = world.raycast(origins, d)
    ref_idx_o, ref_rng_o = _reference_raycast(world, origins, d)
    np.testing.assert_array_equal(idx_o, ref_idx_o)
    np.testing.assert_allclose(rng_o[ref_idx_o >= 0], ref_rng_o[ref_idx_o >= 0], rtol=1e-12, atol=1e-12)
    idx_r, rng_r = world.raycast(np.tile(origin, (len(d), 1)), d)
    np.testing.assert_array_equal(idx_r, idx)
    np.testing.assert_array_equal(rng_r, rng)


@pytest.mark.parametrize("seed", range(4))
def test_that_rays_grazing_edges_and_vertices_hit_within_the_edge_tolerance_only(seed: int) -> None:
    gen = np.random.default_rng(100 + seed)
    world = _random_world(gen, 1)
    f = world.facets[0]
    v = f.vertices_ned
    origin = v.mean(axis=0) + 2.0 * f.normal_ned + 0.3 * (v[0] - v.mean(axis=0))
    targets, expect_hit = [], []
    for (a, inward), b in zip(_inward_normals(f), np.roll(v, -1, axis=0), strict=True):
        for s in (0.0, 0.3, 1.0):  # a vertex, along the edge
            point = a + s * (b - a)
            for outside_m, hit in ((0.0, True), (0.3 * EDGE_TOL_M, True), (1e-8, False), (1e-6, False)):
                targets.append(point - outside_m * inward)
                # past a vertex a point just outside one edge may be outside the next one too
                expect_hit.append(hit)
    d = np.array(targets) - origin
    idx, rng = world.raycast(origin, d)
    np.testing.assert_array_equal(idx >= 0, expect_hit)
    np.testing.assert_allclose(rng[idx >= 0], np.linalg.norm(d, axis=1)[idx >= 0], rtol=1e-12)
    ref_idx, _ = _reference_raycast(world, origin, d)
    np.testing.assert_array_equal(idx, ref_idx)
    # from behind the facet the same rays hit nothing: a facet is seen from its free side only
    behind = origin - 4.0 * f.normal_ned
    back_d = np.array(targets) - behind
    assert np.all(world.raycast(behind, back_d)[0] == -1)
    assert np.all(world.raycast(behind, -back_d)[0] == -1)  # the facet is not in front either


def test_that_rays_parallel_to_a_facet_or_without_a_direction_hit_nothing() -> None:
    world = flat_ground()
    on_plane = np.array([1.0, 2.0, 0.0])
    above = np.array([1.0, 2.0, -1.0])
    along = np.array([[1.0, 0.0, 0.0], [0.3, -0.7, 0.0], [0.0, 0.0, 0.0], [math.nan, 0.0, 1.0]])
    for o in (on_plane, above):
        idx, rng = world.raycast(o, along)
        assert idx.tolist() == [-1, -1, -1, -1] and np.all(np.isinf(rng))
    # from a point on the plane a ray into the solid hits at range 0, one into the free space misses
    idx, rng = world.raycast(on_plane, [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    assert idx.tolist() == [0, -1] and rng[0] == 0.0
    # a crease: a ray at the floor/wall line of a room corner hits one of them at the true range
    corner = room_corner(front_x_m=5.0, side_y_m=3.0)
    idx, rng = corner.raycast([0.0, 0.0, -1.0], [[5.0, 1.0, 1.0], [5.0, 3.0, 1.0]])
    assert {corner.facets[int(i)].name for i in idx} <= {"floor", "front", "side"}
    np.testing.assert_allclose(rng, [math.sqrt(27.0), math.sqrt(35.0)], rtol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(4))
def test_that_clearance_and_the_nearest_facet_on_random_worlds_match_a_brute_force_reference(
    seed: int,
) -> None:
    gen = np.random.default_rng(200 + seed)
    world = _random_world(gen, int(gen.integers(1, 9)))
    points = [*(gen.normal(size=(300, 3)) * 3.0)]
    # and points above the facets' vertices and edges, where the nearest feature changes
    for f in world.facets:
        for a, b in zip(f.vertices_ned, np.roll(f.vertices_ned, -1, axis=0), strict=True):
            points += [a + 0.5 * f.normal_ned, 0.5 * (a + b) - 0.2 * f.normal_ned, a.copy()]
    for p in points:
        ref = [_reference_distance(f, p) for f in world.facets]
        assert world.clearance(p) == pytest.approx(min(ref), abs=1e-12)
        i, d = world.nearest_facet(p)
        assert d == world.clearance(p)
        assert ref[i] == pytest.approx(min(ref), abs=1e-12)


def test_that_queries_on_an_empty_world_or_a_non_finite_point_say_so() -> None:
    empty = World(())
    assert empty.clearance([0.0, 0.0, 0.0]) == math.inf
    assert empty.nearest_facet([0.0, 0.0, 0.0]) == (-1, math.inf)
    idx, rng = empty.raycast([0.0, 0.0, 0.0], np.eye(3))
    assert idx.tolist() == [-1, -1, -1] and np.all(np.isinf(rng))
    world = room_corner(front_x_m=5.0, side_y_m=3.0)
    assert math.isnan(world.clearance([0.0, math.nan, -1.0]))
    assert math.isnan(world.nearest_facet((0.0, 0.0, math.nan))[1])
    assert world.raycast([0.0, 0.0, math.nan], [0.0, 0.0, 1.0])[0].tolist() == [-1]
    with pytest.raises(ValueError):
        world.raycast(np.zeros((2, 3)), np.ones((3, 3)))
    with pytest.raises(ValueError):
        world.clearance([0.0, 0.0])


def test_that_a_world_round_trips_through_a_plain_dict() -> None:
    world = ramp(x0_m=2.0, percent=20.0, rise_m=1.0, seed=4) + corridor(width_m=3.0, seed=5)
    fields = ("texture_seed", "contrast", "mean_grey", "name")
    plain = [
        {"vertices_ned": f.vertices_ned.tolist()} | {k: getattr(f, k) for k in fields} for f in world.facets
    ]
    again = World.from_dict({"facets": plain})
    assert len(again) == len(world)
    for a, b in zip(world.facets, again.facets, strict=True):
        np.testing.assert_array_equal(a.vertices_ned, b.vertices_ned)
        np.testing.assert_array_equal(a.normal_ned, b.normal_ned)
        assert (a.texture_seed, a.contrast, a.mean_grey, a.name) == (
            b.texture_seed,
            b.contrast,
            b.mean_grey,
            b.name,
        )


def test_that_shapes_in_a_dict_build_the_same_world_as_the_builders() -> None:
    spec = {
        "shapes": [{"kind": "ramp", "x0_m": 5, "percent": 25, "seed": 3}],
        "facets": [
            {"vertices_ned": [[0, 5, 0], [0, 5, -2], [10, 5, -2], [10, 5, 0]], "normal_ned": [0, -1, 0]}
        ],
    }
    world = World.from_dict(spec)
    built = ramp(x0_m=5.0, percent=25.0, seed=3)
    assert len(world) == len(built) + 1
    for a, b in zip(world.facets, built.facets, strict=False):
        np.testing.assert_array_equal(a.vertices_ned, b.vertices_ned)
        assert a.texture_seed == b.texture_seed
    np.testing.assert_allclose(world.facets[-1].normal_ned, [0, -1, 0], atol=1e-15)


@pytest.mark.parametrize(
    ("spec", "field", "problem"),
    [
        ({"shapes": [{"kind": "ramp", "x0_m": 5, "percent": "steep"}]}, "shapes[0].percent", "number"),
        ({"shapes": [{"kind": "hill"}]}, "shapes[0].kind", "one of"),
        ({"shapes": [{"kind": "ramp", "percent": 20}]}, "shapes[0].x0_m", "missing"),
        ({"shapes": [{"kind": "ramp", "x0_m": 1, "percent": 20, "slope": 3}]}, "shapes[0].slope", "unknown"),
        (
            {"shapes": [{"kind": "ramp", "x0_m": 1, "percent": 20, "angle_rad": 0.2}]},
            "shapes[0]",
            "exactly one",
        ),
        (
            {"shapes": [{"kind": "corridor", "width_m": 2, "with_floor": "yes"}]},
            "shapes[0].with_floor",
            "true",
        ),
        ({"facets": [{"vertices_ned": [[0, 0, 0], [1, 0, 0]]}]}, "facets[0].vertices_ned", "at least 3"),
        (
            {"facets": [{"vertices_ned": [[0, 0, 0], [1, 0, 0], [1, 1, 1], [0, 1, 0]]}]},
            "facets[0].vertices_ned",
            "coplanar",
        ),
        (
            {"facets": [{"vertices_ned": [[0, 0, 0], [1, 0, 0], [0, 1, "a"]]}]},
            "facets[0].vertices_ned[2]",
            "number",
        ),
        (
            {"facets": [{"vertices_ned": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "colour": 3}]},
            "facets[0].colour",
            "unknown",
        ),
        (
            {"facets": [{"vertices_ned": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "normal_ned": [1, 0, 0]}]},
            "facets[0].normal_ned",
            "perpendicular",
        ),
        (
            {"facets": [{"vertices_ned": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "contrast": -1}]},
            "facets[0].contrast",
            "range",
        ),
        (
            {"facets": [{"vertices_ned": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "texture_seed": 1.5}]},
            "facets[0].texture_seed",
            "integer",
        ),
        ({"facet": []}, "facet", "unknown"),
        ([1, 2], "", "mapping"),
    ],
)
def test_that_a_bad_world_dict_names_the_bad_field(spec: object, field: str, problem: str) -> None:
    with pytest.raises(ConfigError) as e:
        World.from_dict(spec, source="scenario.yaml")  # type: ignore[arg-type]
    assert e.value.field == field
    assert problem in e.value.problem
    assert str(e.value).startswith("scenario.yaml")


def test_that_one_point_queries_are_cheap_enough_for_a_lockstep_loop() -> None:
    """Not a benchmark: catches an accidental O(rays × facets) Python loop (limit is 20× the target)."""
    import time

    world = steps(x0_m=3.0, n_steps=5, rise_m=0.2, run_m=0.5) + corridor(width_m=6.0)
    p = np.array([1.0, 0.5, -1.0])
    d = np.array([0.3, 0.0, 1.0])
    for _ in range(50):
        world.clearance(p)
        world.raycast(p, d)
    n = 500
    t0 = time.perf_counter()
    for _ in range(n):
        world.clearance(p)
        world.raycast(p, d)
    per_call_s = (time.perf_counter() - t0) / (2 * n)
    assert per_call_s < 1e-3
