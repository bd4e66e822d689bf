"""Solid voxel grids (`anymate_data.geometry.voxels`), on meshes built in code."""

import itertools
import time

import numpy as np
import pytest
import trimesh

from anymate_data.geometry import voxels
from anymate_data.geometry.inside import winding_numbers_exact

R = 64
H = 2.0 / R
DIAGONAL = np.sqrt(3.0) * H  # one voxel diagonal: the tolerance of the analytic comparisons


def centers(resolution=R, low=-1.0, high=1.0):
    c = voxels.voxel_centers(resolution, low, high)
    return np.stack(np.meshgrid(c, c, c, indexing="ij"), axis=-1)


def sphere(radius=0.6, subdivisions=3):
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def tube(inner=0.3, outer=0.6, half_height=0.6, segments=64):
    """Closed annular cylinder around z, outward oriented: vertex rings outer bottom/top, inner bottom/top."""
    theta = 2 * np.pi * np.arange(segments) / segments
    ring = np.stack([np.cos(theta), np.sin(theta), np.zeros(segments)], axis=1)
    up = np.array([0.0, 0.0, half_height])
    vertices = np.concatenate([outer * ring - up, outer * ring + up, inner * ring - up, inner * ring + up])
    i = np.arange(segments)
    j = (i + 1) % segments
    ob, ot, ib, it = i, i + segments, i + 2 * segments, i + 3 * segments
    jb, jt, kb, kt = j, j + segments, j + 2 * segments, j + 3 * segments
    faces = np.concatenate([
        np.stack([ob, jb, jt], 1), np.stack([ob, jt, ot], 1),  # outer wall, normal away from the axis
        np.stack([ib, kt, kb], 1), np.stack([ib, it, kt], 1),  # inner wall, normal towards the axis
        np.stack([it, ot, jt], 1), np.stack([it, jt, kt], 1),  # top, +z
        np.stack([ib, jb, ob], 1), np.stack([ib, kb, jb], 1),  # bottom, -z
    ])
    return vertices, faces


def tube_distance(points, inner=0.3, outer=0.6, half_height=0.6):
    """Signed distance to the analytic tube (negative inside), a 2-D box in (radius, z)."""
    rho = np.linalg.norm(points[..., :2], axis=-1)
    q = np.stack([np.abs(rho - (inner + outer) / 2) - (outer - inner) / 2, np.abs(points[..., 2]) - half_height], -1)
    return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)


def assert_within_one_layer(grid, distance):
    """Occupied wherever the center is deeper than a diagonal inside, empty farther than one outside."""
    missing = (distance < -DIAGONAL) & ~grid
    extra = (distance > DIAGONAL) & grid
    assert not missing.any(), f"{missing.sum()} cells deep inside are empty"
    assert not extra.any(), f"{extra.sum()} cells well outside are occupied"


def reference_solid(vertices, faces, resolution, low=-1.0, high=1.0):
    """The definition, cell by cell: surface cells, plus every center in the bbox with |w| >= 0.5."""
    grid = voxels.surface_voxels(vertices, faces, resolution, low, high)
    points = centers(resolution, low, high).reshape(-1, 3)
    lo, hi = vertices[faces].reshape(-1, 3).min(0), vertices[faces].reshape(-1, 3).max(0)
    in_box = np.all((points >= lo) & (points <= hi), axis=1)
    w = np.zeros(points.shape[0])
    w[in_box] = winding_numbers_exact(points[in_box], vertices, faces)
    return grid | (np.abs(w) >= 0.5).reshape(grid.shape)


# ---------------------------------------------------------------------------------------------------
# Analytic shapes at the official resolution.


def test_sphere_matches_the_analytic_ball_within_one_layer():
    vertices, faces = sphere()
    grid = voxels.solid_voxels(vertices, faces)
    assert grid.shape == (R, R, R) and grid.dtype == bool
    assert_within_one_layer(grid, np.linalg.norm(centers(), axis=-1) - 0.6)
    # and about the right volume: (4/3) pi 0.6^3 / h^3 cells, give or take the surface layer
    assert abs(grid.sum() * H**3 / (4 / 3 * np.pi * 0.6**3) - 1) < 0.15


def test_tube_matches_the_analytic_annulus_and_its_hole_stays_empty():
    vertices, faces = tube()
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    grid = voxels.solid_voxels(vertices, faces)
    points = centers()
    assert_within_one_layer(grid, tube_distance(points))
    hole = np.linalg.norm(points[..., :2], axis=-1) < 0.3 - DIAGONAL
    assert hole.sum() > 1000 and not grid[hole].any()


def test_open_sphere_with_faces_removed_still_fills():
    vertices, faces = sphere()
    around_vertex = np.flatnonzero((faces == 0).any(axis=1))  # a pentagonal hole
    scattered = np.array([100, 400, 700, 1000])
    open_faces = np.delete(faces, np.concatenate([around_vertex, scattered]), axis=0)
    assert not trimesh.Trimesh(vertices, open_faces, process=False).is_watertight
    assert not voxels.closed_surface(vertices, open_faces)
    grid = voxels.solid_voxels(vertices, open_faces)
    distance = np.linalg.norm(centers(), axis=-1) - 0.6
    assert_within_one_layer(grid, distance)
    # only the cells of the missing faces, in the surface layer, differ from the closed sphere's
    differ = grid != voxels.solid_voxels(vertices, faces)
    assert 0 < differ.sum() < 50 and np.all(np.abs(distance[differ]) <= DIAGONAL)


def test_flat_sheet_is_one_layer_of_surface_cells():
    vertices = np.array([[-0.49, -0.49, 0.01], [0.49, -0.49, 0.01], [0.49, 0.49, 0.01], [-0.49, 0.49, 0.01]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    grid = voxels.solid_voxels(vertices, faces)
    expected = np.zeros_like(grid)
    expected[16:48, 16:48, 32] = True  # cells whose boxes meet [-0.49, 0.49]^2 x {0.01}
    np.testing.assert_array_equal(grid, expected)


# ---------------------------------------------------------------------------------------------------
# The region shortcut against the cell-by-cell definition, on awkward meshes.


def awkward_meshes():
    v, f = sphere(0.6, subdivisions=2)
    bowl = f[v[f].mean(axis=1)[:, 2] < 0.35]  # a large hole on top
    flipped = f.copy()
    flipped[::2] = flipped[::2, ::-1]  # every other face reversed: the boundary is everywhere
    shifted = v + [0.3, 0.1, 0.0]
    tv, tf = tube(segments=24)
    sheet_v = np.array([[-0.7, -0.5, 0.1], [0.6, -0.4, -0.2], [0.1, 0.7, 0.3]])
    # At resolution 20 its edges pass through cell centers: the vertical rays from them are degenerate.
    on_centers = trimesh.creation.box(bounds=[[-0.45, -0.45, -0.3], [0.35, 0.35, 0.5]])
    return {
        "closed": (v, f),
        "inward": (v, f[:, ::-1]),
        "bowl": (v, bowl),
        "bowl_inward": (v, bowl[:, ::-1]),
        "mixed_orientation": (v, flipped),
        "two_overlapping_spheres": (np.concatenate([v, shifted]), np.concatenate([f, f + len(v)])),
        "tube": (tv, tf),
        "tube_without_top": (tv, tf[: 6 * 24]),
        "triangle": (sheet_v, np.array([[0, 1, 2]])),
        "duplicated_faces": (v, np.concatenate([f, f[:40]])),
        "box_with_edges_on_centers": (np.asarray(on_centers.vertices), np.asarray(on_centers.faces)),
    }


@pytest.mark.parametrize("name", sorted(awkward_meshes()))
def test_solid_voxels_equal_the_cell_by_cell_definition(name):
    vertices, faces = awkward_meshes()[name]
    got = voxels.solid_voxels(vertices, faces, resolution=20, exact_winding=True)
    np.testing.assert_array_equal(got, reference_solid(vertices, faces, 20))


def test_closing_cap_closes_open_meshes_and_adds_nothing_to_closed_ones():
    v, f = sphere(0.6, subdivisions=2)
    cap_v, cap_f = voxels.closing_cap(v, f)
    assert cap_f.shape == (0, 3)
    for faces in (f[v[f].mean(axis=1)[:, 2] < 0.35], np.delete(f, [3, 50, 51, 200], axis=0)):
        cap_v, cap_f = voxels.closing_cap(v, faces)
        assert cap_f.shape[0] == voxels.boundary_edges(v, faces)[1].shape[0] > 0
        closed_v = np.concatenate([v, cap_v])
        assert voxels.closed_surface(closed_v, np.concatenate([faces, cap_f + len(v)]))


def test_meshes_split_at_seams_count_as_closed():
    v, f = sphere(0.6, subdivisions=2)
    soup_v, soup_f = v[f].reshape(-1, 3), np.arange(f.size).reshape(-1, 3)  # every face its own corners
    assert voxels.closed_surface(soup_v, soup_f)
    np.testing.assert_array_equal(voxels.solid_voxels(soup_v, soup_f, 24), voxels.solid_voxels(v, f, 24))


# ---------------------------------------------------------------------------------------------------
# The exact surface test.


def clip_is_nonempty(triangle, center, half):
    """Oracle: clip the triangle by the six planes of the closed box; something left means overlap."""
    polygon = [p - center for p in triangle]
    for axis, sign in itertools.product(range(3), (1.0, -1.0)):
        out = []
        for k, p in enumerate(polygon):
            q = polygon[(k + 1) % len(polygon)]
            dp, dq = half - sign * p[axis], half - sign * q[axis]  # >= 0 inside
            if dp >= 0:
                out.append(p)
            if (dp >= 0) != (dq >= 0):
                out.append(p + (q - p) * (dp / (dp - dq)))
        polygon = out
        if not polygon:
            return False
    return True


def test_triangle_box_overlap_agrees_with_polygon_clipping():
    rng = np.random.default_rng(1)
    n = 3000
    tri = rng.uniform(-1, 1, size=(n, 3, 3)) * rng.uniform(0.05, 1.0, size=(n, 1, 1))
    box_centers = tri.mean(axis=1) + rng.normal(scale=0.2, size=(n, 3))
    half = 0.1
    got = voxels._overlaps(tri, box_centers, half)
    expected = np.array([clip_is_nonempty(t, c, half) for t, c in zip(tri, box_centers)])
    assert 0.15 < expected.mean() < 0.85
    np.testing.assert_array_equal(got, expected)


def test_surface_voxels_find_every_cell_a_triangle_meets():
    rng = np.random.default_rng(2)
    resolution = 10
    # small, large, needle-like and partly-outside triangles
    tri = np.concatenate([
        rng.uniform(-1, 1, size=(6, 1, 3)) + rng.normal(scale=0.1, size=(6, 3, 3)),
        rng.uniform(-1.2, 1.2, size=(6, 3, 3)),
        np.stack([a := rng.uniform(-1, 1, size=(4, 3)), -a, -a + 0.01], axis=1),
    ])
    vertices, faces = tri.reshape(-1, 3), np.arange(tri.shape[0] * 3).reshape(-1, 3)
    np.testing.assert_array_equal(voxels.surface_voxels(vertices, faces, resolution), all_pairs_surface(tri, resolution))


def all_pairs_surface(tri, resolution):
    """Oracle: the overlap test on every (triangle, cell) pair."""
    h = 2.0 / resolution
    cells = np.argwhere(np.ones((resolution,) * 3, dtype=bool))
    pairs = np.array(list(itertools.product(range(tri.shape[0]), range(cells.shape[0]))))
    hit = voxels._overlaps(tri[pairs[:, 0]], -1 + (cells[pairs[:, 1]] + 0.5) * h, h / 2)
    expected = np.zeros(resolution**3, dtype=bool)
    expected[pairs[hit, 1]] = True
    return expected.reshape((resolution,) * 3)


def test_surface_voxels_on_geometry_that_lies_on_the_grid():
    """Corners on grid planes, edges along grid lines, faces in grid planes, triangles finer than a cell
    and one that touches a cell only at its corner: where rounding would decide, the exact test does."""
    resolution = 8
    h = 2.0 / resolution
    box = trimesh.creation.box(extents=[4 * h, 2 * h, 6 * h])  # faces on grid planes
    box_tri = np.asarray(box.vertices)[np.asarray(box.faces)] + [0.0, h, -h]
    fine = np.asarray(trimesh.creation.icosphere(subdivisions=3, radius=0.3).triangles) + [0.1, -0.2, 0.15]
    touching = np.array([[[2 * h, 2 * h, 2 * h], [3 * h, 2.5 * h, 2.2 * h], [2.5 * h, 3 * h, 2.9 * h]]])
    in_plane = np.array([[[-h, -3 * h, 0.0], [2 * h, -3 * h, 0.0], [-h, 0.0, 0.0]]])
    tri = np.concatenate([box_tri, fine[::7], touching, in_plane])
    vertices, faces = tri.reshape(-1, 3), np.arange(tri.shape[0] * 3).reshape(-1, 3)
    np.testing.assert_array_equal(voxels.surface_voxels(vertices, faces, resolution), all_pairs_surface(tri, resolution))


def test_geometry_outside_the_cube_and_empty_meshes_give_empty_grids():
    vertices, faces = sphere()
    assert not voxels.solid_voxels(vertices + 5.0, faces).any()
    assert not voxels.solid_voxels(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)).any()
    # half outside: only the part in the cube, still solid
    grid = voxels.solid_voxels(vertices + [0.9, 0.0, 0.0], faces)
    assert grid[63, 31, 31] and grid[45, 31, 31] and not grid[20, 31, 31]


# ---------------------------------------------------------------------------------------------------
# Index form and the consumers' lattice.


def test_occupied_indices_round_trip_in_c_order():
    rng = np.random.default_rng(3)
    grid = rng.random((R, R, R)) < 0.1
    idx = voxels.occupied_indices(grid, voxels.OFFICIAL_INDEX_DTYPE)
    assert idx.dtype == np.int8 and idx.shape == (grid.sum(), 3)
    assert np.all(np.diff(idx.astype(int) @ [R * R, R, 1]) > 0)
    np.testing.assert_array_equal(voxels.indices_to_grid(idx, R), grid)
    with pytest.raises(ValueError):
        voxels.occupied_indices(np.zeros((200, 200, 200), bool), np.int8)


def test_lattice_voxels_put_index_i_at_minus_one_plus_i_over_32():
    vertices, faces = sphere()
    idx = voxels.lattice_voxels(vertices + [0.1, 0.0, 0.0], faces)
    assert idx.dtype == np.int8 and idx.ndim == 2 and idx.shape[1] == 3
    point = -1.0 + idx.astype(np.float64) / 32.0  # what the official readers take index i for
    radius = np.linalg.norm(point - [0.1, 0.0, 0.0], axis=1)
    assert radius.max() < 0.6 + DIAGONAL / 2 + 1e-9
    lattice = -1.0 + np.arange(R) / 32.0
    grid = np.stack(np.meshgrid(lattice, lattice, lattice, indexing="ij"), -1)
    deep = np.linalg.norm(grid - [0.1, 0.0, 0.0], axis=-1) < 0.6 - DIAGONAL
    assert voxels.indices_to_grid(idx, R)[deep].all()
    # a slab reaching +1 lands in the last index (the readers clip there)
    box = trimesh.creation.box(extents=[0.5, 0.5, 0.5])
    slab = voxels.lattice_voxels(np.asarray(box.vertices) + [0.75, 0.0, 0.0], np.asarray(box.faces))
    assert slab[:, 0].max() == 63 and slab[:, 0].min() == 48


def test_ten_thousand_face_mesh_timing():
    u = trimesh.creation.uv_sphere(radius=1.0, count=[51, 51])
    direction = np.asarray(u.vertices) / np.linalg.norm(u.vertices, axis=1, keepdims=True)
    vertices = direction * (0.8 + 0.15 * np.sin(3 * direction[:, 0]) * np.cos(2 * direction[:, 1]))[:, None]
    vertices /= np.abs(vertices).max()
    faces = np.asarray(u.faces)
    assert len(faces) > 10_000
    timings = {}
    for name, f in (("closed", faces), ("open", np.delete(faces, np.arange(0, len(faces), 500), axis=0))):
        start = time.perf_counter()
        grid = voxels.solid_voxels(vertices, f)
        timings[name] = time.perf_counter() - start
        assert grid.sum() > 0.25 * R**3
    print(f"solid_voxels 64^3 on {len(faces)} faces: " + ", ".join(f"{k} {v:.2f}s" for k, v in timings.items()))
