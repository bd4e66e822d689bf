"""Winding numbers and the skeleton-inside-mesh ratio, on meshes built in code."""

import numpy as np
import pytest
import trimesh

from anymate_data.geometry import inside

# Outward-facing (counter-clockwise seen from outside) unit cube [0, 1]^3, two triangles per side.
CUBE_VERTICES = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], dtype=np.float64
)
CUBE_SIDES = {
    "-z": [[0, 2, 1], [0, 3, 2]],
    "+z": [[4, 5, 6], [4, 6, 7]],
    "-y": [[0, 1, 5], [0, 5, 4]],
    "+y": [[3, 7, 6], [3, 6, 2]],
    "-x": [[0, 4, 7], [0, 7, 3]],
    "+x": [[1, 2, 6], [1, 6, 5]],
}


def cube_faces(*sides):
    return np.array([f for side in (sides or CUBE_SIDES) for f in CUBE_SIDES[side]], dtype=np.int64)


def sphere(subdivisions=3):
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def random_points_in_shell(rng, n, r_min, r_max):
    directions = rng.normal(size=(n, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return directions * rng.uniform(r_min, r_max, size=(n, 1))


def test_bone_sample_points_cover_both_ends_evenly():
    heads = np.array([[0, 0, 0], [1, 1, 1]], float)
    tails = np.array([[0, 0, 7], [1, 1, 1 + 14]], float)
    points = inside.bone_sample_points(heads, tails, per_bone=8)
    assert points.shape == (16, 3)
    np.testing.assert_allclose(points[0], heads[0])
    np.testing.assert_allclose(points[7], tails[0])
    np.testing.assert_allclose(points[8], heads[1])
    np.testing.assert_allclose(points[15], tails[1])
    np.testing.assert_allclose(np.diff(points[:8, 2]), 1.0)
    np.testing.assert_allclose(np.diff(points[8:, 2]), 2.0)
    np.testing.assert_allclose(inside.bone_sample_points(heads, tails, per_bone=1), (heads + tails) / 2)


def test_closed_cube_is_one_inside_zero_outside():
    rng = np.random.default_rng(0)
    inner = rng.uniform(0.05, 0.95, size=(200, 3))
    outer = np.concatenate([rng.uniform(1.05, 3.0, size=(100, 3)), rng.uniform(-3.0, -0.05, size=(100, 3))])
    w = inside.winding_numbers_exact(np.concatenate([inner, outer]), CUBE_VERTICES, cube_faces())
    np.testing.assert_allclose(w[:200], 1.0, atol=1e-6)
    np.testing.assert_allclose(w[200:], 0.0, atol=1e-6)


def test_closed_sphere_is_one_inside_zero_outside():
    vertices, faces = sphere()
    rng = np.random.default_rng(1)
    w_in = inside.winding_numbers_exact(random_points_in_shell(rng, 200, 0.0, 0.9), vertices, faces)
    w_out = inside.winding_numbers_exact(random_points_in_shell(rng, 200, 1.1, 5.0), vertices, faces)
    np.testing.assert_allclose(w_in, 1.0, atol=1e-6)
    np.testing.assert_allclose(w_out, 0.0, atol=1e-6)


def test_half_open_box_center_is_one_half():
    # Three of six sides removed: each side subtends exactly 1/6 of the sphere seen from the center.
    center = np.array([[0.5, 0.5, 0.5]])
    w = inside.winding_numbers_exact(center, CUBE_VERTICES, cube_faces("-x", "-y", "-z"))
    np.testing.assert_allclose(w, 0.5, atol=1e-9)
    # An open-top box: 5/6 at the center (ray parity would say 0 or 1 depending on the ray).
    w_open_top = inside.winding_numbers_exact(center, CUBE_VERTICES, cube_faces("-z", "-y", "+y", "-x", "+x"))
    np.testing.assert_allclose(w_open_top, 5 / 6, atol=1e-9)


def test_sphere_with_a_hole_is_the_closed_value_minus_the_hole():
    vertices, faces = sphere()
    rng = np.random.default_rng(2)
    points = np.concatenate(
        [random_points_in_shell(rng, 100, 0.0, 0.5), random_points_in_shell(rng, 100, 1.2, 3.0)]
    )
    hole = np.linalg.norm(vertices[faces].mean(axis=1) - [0, 0, 1], axis=1) < 0.3  # a cap around +Z
    assert 5 < hole.sum() < len(faces) // 10
    w_open = inside.winding_numbers_exact(points, vertices, faces[~hole])
    w_cap = inside.winding_numbers_exact(points, vertices, faces[hole])
    np.testing.assert_allclose(w_open + w_cap, np.r_[np.ones(100), np.zeros(100)], atol=1e-9)  # additivity
    assert np.all(w_open[:100] > 0.9) and np.all(w_open[:100] < 1.0)  # still clearly inside
    assert np.all(np.abs(w_open[100:]) < 0.1)  # still clearly outside
    assert inside.skeleton_outside_ratio([[0, 0, -0.5]], [[0, 0, 0.5]], vertices, faces[~hole], per_bone=8) == 0.0


def test_self_intersecting_boxes_count_each_layer():
    second = CUBE_VERTICES + [0.5, 0.0, 0.0]  # overlaps the first cube on x in [0.5, 1]
    vertices = np.concatenate([CUBE_VERTICES, second])
    faces = np.concatenate([cube_faces(), cube_faces() + 8])
    points = np.array(
        [[0.25, 0.5, 0.5], [0.75, 0.5, 0.5], [1.25, 0.5, 0.5], [2.0, 0.5, 0.5], [0.75, 0.5, 1.5]]
    )
    w = inside.winding_numbers_exact(points, vertices, faces)
    np.testing.assert_allclose(w, [1.0, 2.0, 1.0, 0.0, 0.0], atol=1e-6)
    assert np.all(w[:3] >= 1.0 - 1e-6)
    assert inside.skeleton_outside_ratio(
        points[:3], points[1:4], vertices, faces, per_bone=2
    ) == pytest.approx(1 / 6)


def test_inward_facing_mesh_counts_as_inside():
    vertices, faces = sphere()
    flipped = faces[:, ::-1]
    w = inside.winding_numbers_exact([[0, 0, 0]], vertices, flipped)
    np.testing.assert_allclose(w, -1.0, atol=1e-6)
    assert inside.skeleton_outside_ratio([[0, 0, 0]], [[0, 0, 0.5]], vertices, flipped, per_bone=8) == 0.0


def test_fast_matches_exact_within_tolerance():
    rng = np.random.default_rng(3)
    vertices, faces = sphere(subdivisions=5)  # 20480 faces: the tree path
    vertices = vertices * (1.0 + 0.1 * np.sin(7 * vertices[:, [0]]) * np.cos(5 * vertices[:, [1]]))
    assert len(faces) >= inside.FAST_MIN_FACES
    points = np.concatenate(
        [
            random_points_in_shell(rng, 120, 0.0, 0.85),
            random_points_in_shell(rng, 120, 0.85, 1.15),
            rng.uniform(-2, 2, (60, 3)),
        ]
    )
    hole = np.linalg.norm(vertices[faces].mean(axis=1) - [1, 0, 0], axis=1) < 0.4
    overlap = np.concatenate([vertices, vertices * 0.7 + [0.5, 0, 0]])
    cases = [
        (vertices, faces),  # closed
        (vertices, faces[~hole]),  # open
        (overlap, np.concatenate([faces, faces + len(vertices)])),  # self-intersecting
    ]
    for v, f in cases:
        exact = inside.winding_numbers_exact(points, v, f)
        fast = inside.winding_numbers_fast(points, v, f)
        assert np.max(np.abs(fast - exact)) < inside.FAST_WINDING_TOLERANCE
        clear = np.abs(np.abs(exact) - 0.5) > inside.FAST_WINDING_TOLERANCE  # not on the fence
        np.testing.assert_array_equal((np.abs(exact) < 0.5)[clear], (np.abs(fast) < 0.5)[clear])
    np.testing.assert_array_equal(
        inside.winding_numbers(points, vertices, faces), inside.winding_numbers_fast(points, vertices, faces)
    )


def test_fast_falls_back_to_exact_on_small_meshes():
    vertices, faces = sphere(subdivisions=2)
    assert len(faces) < inside.FAST_MIN_FACES
    points = np.random.default_rng(4).uniform(-1.5, 1.5, size=(50, 3))
    np.testing.assert_array_equal(
        inside.winding_numbers_fast(points, vertices, faces),
        inside.winding_numbers_exact(points, vertices, faces),
    )


def test_fast_tree_converges_to_exact_with_large_beta():
    vertices, faces = sphere(subdivisions=4)
    points = np.random.default_rng(5).uniform(-1.5, 1.5, size=(40, 3))
    exact = inside.winding_numbers_exact(points, vertices, faces)
    errors = [
        np.max(np.abs(inside.winding_numbers_fast(points, vertices, faces, beta=b) - exact))
        for b in (2.0, 4.0, 1e6)
    ]
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 1e-12


def test_skeleton_half_outside_has_ratio_one_half():
    vertices, faces = sphere()
    heads = np.array([[0.0, 0.0, -0.5], [0.2, 0.0, 0.0], [0.0, 0.0, 1.5], [2.0, 0.0, 0.0]])
    tails = np.array([[0.0, 0.0, 0.5], [0.2, 0.5, 0.0], [0.0, 0.0, 3.0], [2.0, 1.0, 0.0]])
    assert inside.skeleton_outside_ratio(heads, tails, vertices, faces, per_bone=8) == 0.5
    assert inside.skeleton_outside_ratio(heads, tails, vertices, faces, exact=True, per_bone=8) == 0.5
    # One bone crossing the surface: 4 of its 8 samples in, 4 out.
    assert inside.skeleton_outside_ratio([[0, 0, 0]], [[0, 0, 2]], vertices, faces, per_bone=8) == 0.5


def test_outside_ratio_of_nothing_is_one():
    vertices, faces = sphere(subdivisions=1)
    assert inside.skeleton_outside_ratio(np.zeros((0, 3)), np.zeros((0, 3)), vertices, faces, per_bone=8) == 1.0
    assert inside.skeleton_outside_ratio([[0, 0, 0]], [[0, 0, 0.1]], vertices, np.zeros((0, 3), int), per_bone=8) == 1.0
