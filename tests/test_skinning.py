"""Skin weights, LBS and bone pruning against hand-computed values (pure numpy)."""

from __future__ import annotations

import numpy as np
import pytest

from anymate_data.geometry.skinning import (
    MIN_TOTAL_WEIGHT,
    affine_inverse,
    linear_blend_skinning,
    normalize_skin_weights,
    prune_unweighted_bones,
    topological_order,
)


def translation(x: float, y: float, z: float) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, 3] = (x, y, z)
    return matrix


def rotation_z_90() -> np.ndarray:
    matrix = np.eye(4)
    matrix[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
    return matrix


def csr(rows: list[list[tuple[int, float]]]):
    indptr = np.cumsum([0] + [len(row) for row in rows])
    bones = np.array([bone for row in rows for bone, _ in row], dtype=np.int32)
    values = np.array([value for row in rows for _, value in row], dtype=np.float32)
    return indptr, bones, values


def test_lbs_blends_two_translations_by_weight():
    vertices = np.array([[1.0, 2.0, 3.0]])
    matrices = np.stack([translation(4, 0, 0), translation(0, 8, 0)])
    posed = linear_blend_skinning(vertices, *csr([[(0, 0.25), (1, 0.75)]]), matrices)
    np.testing.assert_allclose(posed, [[1 + 0.25 * 4, 2 + 0.75 * 8, 3]])


def test_lbs_applies_a_rotation_about_the_origin():
    vertices = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 5.0]])
    posed = linear_blend_skinning(vertices, *csr([[(0, 1.0)], [(0, 1.0)]]), rotation_z_90()[None])
    np.testing.assert_allclose(posed, [[0, 1, 0], [-2, 0, 5]], atol=1e-12)


def test_lbs_mixes_rotation_and_translation_per_vertex():
    # v = (1, 0, 0); rotation gives (0, 1, 0), translation (1, 0, 2); half and half: (0.5, 0.5, 1).
    vertices = np.array([[1.0, 0.0, 0.0]])
    matrices = np.stack([rotation_z_90(), translation(0, 0, 2)])
    posed = linear_blend_skinning(vertices, *csr([[(0, 0.5), (1, 0.5)]]), matrices)
    np.testing.assert_allclose(posed, [[0.5, 0.5, 1.0]], atol=1e-12)


def test_lbs_leaves_unweighted_vertices_at_rest_as_blender_does():
    vertices = np.array([[1.0, 1.0, 1.0], [2.0, 2.0, 2.0], [3.0, 3.0, 3.0]])
    rows = [[], [(0, MIN_TOTAL_WEIGHT / 2)], [(0, 1.0)]]
    posed = linear_blend_skinning(vertices, *csr(rows), translation(10, 0, 0)[None])
    np.testing.assert_allclose(posed, [[1, 1, 1], [2, 2, 2], [13, 3, 3]])


def test_lbs_divides_by_the_total_weight_like_the_armature_modifier():
    # Weights 0.2 + 0.2 on one bone: Blender divides by their sum, so the vertex moves fully.
    vertices = np.array([[0.0, 0.0, 0.0]])
    matrices = np.stack([translation(1, 0, 0), translation(1, 0, 0)])
    posed = linear_blend_skinning(vertices, *csr([[(0, 0.2), (1, 0.2)]]), matrices)
    np.testing.assert_allclose(posed, [[1.0, 0.0, 0.0]])


def test_lbs_with_identity_matrices_is_the_rest_mesh():
    rng = np.random.default_rng(0)
    vertices = rng.normal(size=(50, 3))
    rows = [[(b, float(w)) for b, w in zip(rng.choice(4, 2, replace=False), rng.random(2) + 0.1)] for _ in range(50)]
    posed = linear_blend_skinning(vertices, *csr(rows), np.tile(np.eye(4), (4, 1, 1)))
    np.testing.assert_allclose(posed, vertices, atol=1e-12)



def test_lbs_of_several_poses_at_once_is_each_pose_on_its_own():
    rng = np.random.default_rng(1)
    vertices = rng.normal(size=(40, 3))
    rows = [[(b, float(w)) for b, w in zip(rng.choice(5, 3, replace=False), rng.random(3))] for _ in range(39)] + [[]]
    poses = np.tile(np.eye(4), (3, 5, 1, 1))
    poses[..., :3, :] += rng.normal(scale=0.3, size=(3, 5, 3, 4))
    together = linear_blend_skinning(vertices, *csr(rows), poses)
    assert together.shape == (3, 40, 3)
    for k in range(3):
        np.testing.assert_allclose(together[k], linear_blend_skinning(vertices, *csr(rows), poses[k]), atol=1e-12)
    np.testing.assert_array_equal(together[:, -1], np.tile(vertices[-1], (3, 1)))  # unweighted: at rest

def test_normalize_skin_weights_builds_sorted_normalized_rows_and_keeps_the_original_sums():
    vertex = np.array([2, 0, 0, 2, 1])
    bone = np.array([1, 3, 0, 0, 2])
    weight = np.array([0.5, 0.3, 0.1, 0.5, 0.0])  # vertex 1's only weight is zero
    indptr, bones, values, sums = normalize_skin_weights(vertex, bone, weight, n_vertices=4)
    np.testing.assert_array_equal(indptr, [0, 2, 2, 4, 4])
    np.testing.assert_array_equal(bones, [0, 3, 0, 1])
    np.testing.assert_allclose(values, [0.25, 0.75, 0.5, 0.5], rtol=1e-6)
    np.testing.assert_allclose(sums, [0.4, 0.0, 1.0, 0.0], rtol=1e-6)
    assert indptr.dtype == np.int64 and bones.dtype == np.int32 and values.dtype == np.float32


def test_normalize_skin_weights_empties_rows_at_or_below_blenders_threshold():
    indptr, _, values, sums = normalize_skin_weights([0, 1], [0, 0], [MIN_TOTAL_WEIGHT, 0.5], 2)
    np.testing.assert_array_equal(indptr, [0, 0, 1])
    np.testing.assert_allclose(values, [1.0])
    np.testing.assert_allclose(sums, [MIN_TOTAL_WEIGHT, 0.5], rtol=1e-6)


def test_pruning_reparents_children_of_a_pruned_bone_to_its_parent():
    #   0 -> 1 -> 2 -> 3, and 1 -> 4; bone 1 carries no weight.
    parents = np.array([-1, 0, 1, 2, 1])
    kept, new_parents = prune_unweighted_bones(parents, np.array([True, False, True, True, True]))
    np.testing.assert_array_equal(kept, [0, 2, 3, 4])
    np.testing.assert_array_equal(new_parents, [-1, 0, 1, 0])


def test_pruning_a_root_makes_its_kept_descendants_roots():
    parents = np.array([-1, 0, 1, 0])  # 0 -> 1 -> 2, 0 -> 3; bones 0 and 1 unweighted
    kept, new_parents = prune_unweighted_bones(parents, np.array([False, False, True, True]))
    np.testing.assert_array_equal(kept, [2, 3])
    np.testing.assert_array_equal(new_parents, [-1, -1])


def test_pruning_skips_several_unweighted_generations():
    parents = np.array([-1, 0, 1, 2, 3])  # a chain; only the ends carry weight
    kept, new_parents = prune_unweighted_bones(parents, np.array([True, False, False, False, True]))
    np.testing.assert_array_equal(kept, [0, 4])
    np.testing.assert_array_equal(new_parents, [-1, 0])


def test_topological_order_lists_parents_first():
    parents = np.array([2, -1, 1, 0, -1])  # 1 -> 2 -> 0 -> 3, and 4 alone
    order = topological_order(parents)
    position = {int(bone): index for index, bone in enumerate(order)}
    assert sorted(order.tolist()) == [0, 1, 2, 3, 4]
    assert all(position[parent] < position[child] for child, parent in enumerate(parents) if parent >= 0)


def test_topological_order_rejects_a_cycle():
    with pytest.raises(ValueError):
        topological_order(np.array([1, 0, -1]))


def test_affine_inverse_matches_a_general_inverse():
    rng = np.random.default_rng(1)
    matrices = np.tile(np.eye(4), (10, 1, 1))
    matrices[:, :3, :] = rng.normal(size=(10, 3, 4))
    np.testing.assert_allclose(affine_inverse(matrices), np.linalg.inv(matrices), atol=1e-9)
    np.testing.assert_allclose(affine_inverse(matrices[0]) @ matrices[0], np.eye(4), atol=1e-9)
