"""Area-uniform surface samples with barycentric weights."""

import numpy as np
import pytest
import scipy.sparse
import trimesh

from anymate_data.geometry import sampling


def csr_from_dense(dense):
    matrix = scipy.sparse.csr_matrix(np.asarray(dense, dtype=np.float64))
    matrix.sort_indices()
    return matrix.indptr.astype(np.int64), matrix.indices.astype(np.int32), matrix.data.astype(np.float32)


def skinned_sphere(n_bones=5, seed=0):
    """An icosphere with random sparse normalized weights (some vertices unweighted)."""
    mesh = trimesh.creation.icosphere(subdivisions=3)
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    rng = np.random.default_rng(seed)
    dense = rng.random((len(vertices), n_bones)) * (rng.random((len(vertices), n_bones)) < 0.4)
    dense[rng.random(len(vertices)) < 0.05] = 0.0
    sums = dense.sum(axis=1, keepdims=True)
    dense = np.divide(dense, sums, out=np.zeros_like(dense), where=sums > 0)
    return vertices, faces, dense


def reference_weights(sample, faces, dense):
    """Barycentric interpolation by a dense matrix product, renormalized (the definition)."""
    corners = faces[sample.face_index]
    mixed = np.einsum("nk,nkb->nb", sample.barycentric.astype(np.float64), dense[corners])
    total = mixed.sum(axis=1, keepdims=True)
    return np.divide(mixed, total, out=np.zeros_like(mixed), where=total > 0)


def test_points_lie_on_their_faces_inside_the_triangle():
    vertices, faces, dense = skinned_sphere()
    sample = sampling.sample_surface_points(
        vertices, faces, *csr_from_dense(dense), n_bones=5, count=4096, seed=7
    )
    assert sample.points.shape == (4096, 3) and sample.points.dtype == np.float32
    assert sample.normals.dtype == np.float32 and sample.barycentric.shape == (4096, 3)
    corners = vertices[faces[sample.face_index]]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    plane_distance = np.abs(np.einsum("ij,ij->i", sample.points - corners[:, 0], normal))
    assert plane_distance.max() < 1e-6
    # Inside the triangle: barycentric coordinates non-negative, summing to 1, reproducing the point.
    assert sample.barycentric.min() >= 0.0
    np.testing.assert_allclose(sample.barycentric.sum(axis=1), 1.0, atol=1e-6)
    recomputed = trimesh.triangles.points_to_barycentric(corners, sample.points.astype(np.float64))
    assert recomputed.min() > -1e-5
    np.testing.assert_allclose(np.einsum("nk,nkj->nj", sample.barycentric, corners), sample.points, atol=1e-6)
    # Normals are the unit face normals.
    np.testing.assert_allclose(np.linalg.norm(sample.normals, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(sample.normals, normal, atol=1e-6)


def test_weights_are_barycentric_interpolation_renormalized():
    vertices, faces, dense = skinned_sphere(seed=1)
    sample = sampling.sample_surface_points(
        vertices, faces, *csr_from_dense(dense), n_bones=5, count=4096, seed=3
    )
    weights = sample.dense_weights()
    assert weights.shape == (4096, 5)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-6)
    assert np.all(sample.weight_values > 0)
    assert np.all(np.diff(sample.weight_indptr) >= 1)
    # Bones ascending within each row.
    rows = np.repeat(np.arange(4096), np.diff(sample.weight_indptr))
    assert np.all((np.diff(sample.weight_bones) > 0) | (np.diff(rows) > 0))
    regular = ~sample.weight_fallback
    np.testing.assert_allclose(weights[regular], reference_weights(sample, faces, dense)[regular], atol=1e-6)
    np.testing.assert_array_equal(
        sampling.densify_weights(sample.weight_indptr, sample.weight_bones, sample.weight_values, 5), weights
    )


def test_same_seed_same_sample_different_seed_different_sample():
    vertices, faces, dense = skinned_sphere()
    csr = csr_from_dense(dense)
    a = sampling.sample_surface_points(vertices, faces, *csr, n_bones=5, count=1000, seed=11)
    b = sampling.sample_surface_points(vertices, faces, *csr, n_bones=5, count=1000, seed=11)
    c = sampling.sample_surface_points(vertices, faces, *csr, n_bones=5, count=1000, seed=12)
    for field in (
        "points",
        "normals",
        "face_index",
        "barycentric",
        "weight_indptr",
        "weight_bones",
        "weight_values",
    ):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert not np.array_equal(a.points, c.points)
    assert sampling.asset_seed("asset-1", 0) == sampling.asset_seed("asset-1", 0)
    assert (
        len(
            {
                sampling.asset_seed("asset-1", 0),
                sampling.asset_seed("asset-2", 0),
                sampling.asset_seed("asset-1", 1),
            }
        )
        == 3
    )
    assert 0 <= sampling.asset_seed("x") < 2**63


def test_area_uniform_and_degenerate_faces_never_chosen():
    vertices = np.array(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0], [3, 0, 0], [4, 0, 0], [3, 3, 0], [9, 9, 9], [5, 5, 5], [6, 6, 6]],
        float,
    )
    faces = np.array(
        [
            [6, 6, 6],  # degenerate first face (a single point): never drawn, even for random() == 0
            [0, 1, 2],  # area 0.5
            [7, 8, 6],  # collinear: zero area
            [3, 4, 5],  # area 1.5 = 3x
        ]
    )
    indptr = np.arange(10, dtype=np.int64)
    sample = sampling.sample_surface_points(
        vertices, faces, indptr, np.zeros(9, np.int32), np.ones(9, np.float32), n_bones=1, count=40000, seed=5
    )
    counts = np.bincount(sample.face_index, minlength=4)
    assert counts[0] == 0 and counts[2] == 0
    expected = np.array([0.25, 0.75]) * 40000
    chi2 = np.sum((counts[[1, 3]] - expected) ** 2 / expected)
    assert chi2 < 10.83  # chi-square, 1 degree of freedom, p = 0.001
    assert 2.8 < counts[3] / counts[1] < 3.2


def test_area_not_area_squared_on_a_real_mesh():
    # A mesh of many triangles of different sizes: counts per face track area, not area^2.
    mesh = trimesh.creation.box(extents=[4.0, 1.0, 0.25])
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    areas = sampling.face_areas(vertices, faces)
    n = 120000
    sample = sampling.sample_surface_points(
        vertices,
        faces,
        np.arange(len(vertices) + 1),
        np.zeros(len(vertices), np.int32),
        np.ones(len(vertices)),
        1,
        n,
        seed=2,
    )
    counts = np.bincount(sample.face_index, minlength=len(faces))
    expected = n * areas / areas.sum()
    chi2 = np.sum((counts - expected) ** 2 / expected)
    assert chi2 < 40.0  # 11 degrees of freedom: p ~ 1e-4
    assert sample.weight_fallback.sum() == 0


def test_single_weighted_corner_gives_weight_one():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 0, 0], [6, 0, 0], [5, 1, 0]], float)
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    # Face 0: only corner 0 weighted (bone 2). Face 1: all corners weighted to bone 1 only.
    dense = np.zeros((6, 3))
    dense[0, 2] = 1.0
    dense[3:, 1] = 1.0
    sample = sampling.sample_surface_points(
        vertices, faces, *csr_from_dense(dense), n_bones=3, count=2000, seed=0
    )
    weights = sample.dense_weights()
    on_first = sample.face_index == 0
    assert on_first.any() and (~on_first).any()
    np.testing.assert_array_equal(weights[on_first], np.tile([0, 0, 1], (on_first.sum(), 1)))
    np.testing.assert_array_equal(weights[~on_first], np.tile([0, 1, 0], ((~on_first).sum(), 1)))
    assert not sample.weight_fallback.any()


def test_points_with_no_weighted_corner_take_the_nearest_weighted_vertex():
    vertices = np.array(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0], [10, 0, 0], [11, 0, 0], [10, 1, 0], [13, 0, 0]], float
    )
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    dense = np.zeros((7, 2))
    dense[[0, 1, 2], 0] = 1.0  # face 0 weighted to bone 0
    dense[6, 1] = 1.0  # a far vertex, weighted to bone 1, nearer to face 1 than face 0 is
    sample = sampling.sample_surface_points(
        vertices, faces, *csr_from_dense(dense), n_bones=2, count=500, seed=1
    )
    on_second = sample.face_index == 1
    np.testing.assert_array_equal(sample.weight_fallback, on_second)
    weights = sample.dense_weights()
    np.testing.assert_array_equal(weights[on_second], np.tile([0, 1], (on_second.sum(), 1)))
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-6)


def test_mesh_without_weights_flags_every_point_and_mesh_without_area_raises():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    faces = np.array([[0, 1, 2]])
    empty = (np.zeros(4, np.int64), np.zeros(0, np.int32), np.zeros(0, np.float32))
    sample = sampling.sample_surface_points(vertices, faces, *empty, n_bones=2, count=10, seed=0)
    assert sample.weight_fallback.all() and sample.weight_values.size == 0
    with pytest.raises(ValueError, match="positive area"):
        sampling.sample_surface_points(vertices, np.array([[0, 1, 1]]), *empty, n_bones=2, count=10, seed=0)
