"""Skin weights and linear blend skinning as Blender's armature modifier computes them (pure numpy).

Weights are sparse, in CSR form over vertices: vertex v's weights are the entries
`[weight_indptr[v], weight_indptr[v + 1])` of `weight_bones` / `weight_values`.

Blender's armature modifier (armature_deform.cc) sums `w_b * (M_b @ v - v)` over the vertex's groups that
name deform bones, divides by the total weight `contrib` and adds it to `v`; a vertex whose total is not
above 1e-4 is left where it is. `normalize_skin_weights` and `linear_blend_skinning` follow that rule, so
a mesh posed here matches Blender's evaluated mesh to float noise.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix

# Blender leaves a vertex undeformed unless its total deform weight exceeds this (armature_deform.cc).
MIN_TOTAL_WEIGHT = 1e-4


def normalize_skin_weights(
    vertex_index: np.ndarray, bone_index: np.ndarray, weight: np.ndarray, n_vertices: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """CSR weights normalized per vertex from (vertex, bone, weight) triplets over deform bones.

    vertex_index, bone_index : (n,) int; the pairs must be unique (one vertex-group entry each).
    weight : (n,) float, the file's weights; entries <= 0 are dropped (Blender skips zero weights).
    Returns indptr (V+1,) int64, bones (nnz,) int32, values (nnz,) float32 summing to 1 per non-empty
    row, and the original per-vertex sums (V,) float32. Vertices whose total is at most
    MIN_TOTAL_WEIGHT get empty rows, as Blender leaves them at rest. Entries are sorted by vertex, then
    by bone.
    """
    vertex_index = np.asarray(vertex_index, dtype=np.int64)
    bone_index = np.asarray(bone_index, dtype=np.int64)
    weight = np.asarray(weight, dtype=np.float64)
    positive = weight > 0
    vertex_index, bone_index, weight = vertex_index[positive], bone_index[positive], weight[positive]

    sums = np.bincount(vertex_index, weights=weight, minlength=n_vertices)
    weighted = sums > MIN_TOTAL_WEIGHT
    keep = weighted[vertex_index]
    vertex_index, bone_index, weight = vertex_index[keep], bone_index[keep], weight[keep]

    order = np.lexsort((bone_index, vertex_index))
    vertex_index, bone_index, weight = vertex_index[order], bone_index[order], weight[order]
    values = weight / sums[vertex_index]
    indptr = np.zeros(n_vertices + 1, dtype=np.int64)
    np.cumsum(np.bincount(vertex_index, minlength=n_vertices), out=indptr[1:])
    return indptr, bone_index.astype(np.int32), values.astype(np.float32), sums.astype(np.float32)


def linear_blend_skinning(
    vertices: np.ndarray,
    weight_indptr: np.ndarray,
    weight_bones: np.ndarray,
    weight_values: np.ndarray,
    matrices: np.ndarray,
) -> np.ndarray:
    """Posed vertices: v' = v + sum_b w_b (M_b v - v) / sum_b w_b, computed in float64.

    vertices : (V, 3) float; weight_indptr : (V+1,) int; weight_bones : (nnz,) int;
    weight_values : (nnz,) float; matrices : (B, 4, 4) float skinning matrices (rest -> posed, the
    same space as `vertices`), or (K, B, 4, 4) for K poses at once. Returns (V, 3) float64, or
    (K, V, 3). Rows whose total weight is not above MIN_TOTAL_WEIGHT (including empty rows) stay at
    rest, as in Blender.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    matrices = np.asarray(matrices, dtype=np.float64)
    single = matrices.ndim == 3
    poses = matrices[None] if single else matrices  # (K, B, 4, 4)
    n_poses, n_bones = poses.shape[:2]
    n_vertices = vertices.shape[0]
    weights = csr_matrix((np.asarray(weight_values, dtype=np.float64), np.asarray(weight_bones),
                          np.asarray(weight_indptr)), shape=(n_vertices, n_bones))
    # v + sum_b w_b (M_b v - v) / sum_b w_b  ==  (sum_b w_b M_b / sum_b w_b) v: blend the (3 x 4)
    # matrices per vertex with one sparse product (all poses side by side), then apply one matrix per
    # vertex. Per weight entry this touches 12 numbers per pose instead of gathering a 4 x 4 matrix
    # and transforming a point.
    totals = np.asarray(weights.sum(axis=1)).ravel()
    deformed = np.flatnonzero(totals > MIN_TOTAL_WEIGHT)
    if deformed.size < n_vertices:
        weights = weights[deformed]
    columns = poses[:, :, :3, :].transpose(1, 0, 2, 3).reshape(n_bones, n_poses * 12)
    blended = ((weights @ columns) / totals[deformed, None]).reshape(-1, n_poses, 3, 4)
    posed = np.repeat(vertices[None], n_poses, axis=0)
    posed[:, deformed] = (np.einsum("nkij,nj->kni", blended[..., :3], vertices[deformed])
                          + blended[..., 3].transpose(1, 0, 2))
    return posed[0] if single else posed


def prune_unweighted_bones(parents: np.ndarray, used: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop bones that no weight uses; children move up to their nearest kept ancestor (the paper's rule).

    parents : (B,) int, -1 for a root, topological order (parent < child).
    used : (B,) bool, bones to keep.
    Returns kept (K,) int64 (old indices, ascending) and new_parents (K,) int32 indexing into kept,
    -1 for a root; the order stays topological.
    """
    parents = np.asarray(parents, dtype=np.int64)
    used = np.asarray(used, dtype=bool)
    nearest_kept = np.full(parents.shape[0], -1, dtype=np.int64)  # kept ancestor-or-self, old index
    for bone, parent in enumerate(parents):  # bones, not vertices: a few hundred at most
        if used[bone]:
            nearest_kept[bone] = bone
        elif parent >= 0:
            nearest_kept[bone] = nearest_kept[parent]
    kept = np.flatnonzero(used)
    new_index = np.full(parents.shape[0], -1, dtype=np.int64)
    new_index[kept] = np.arange(kept.shape[0])
    kept_parents = parents[kept]
    ancestor = np.where(kept_parents >= 0, nearest_kept[np.maximum(kept_parents, 0)], -1)
    new_parents = np.where(ancestor >= 0, new_index[np.maximum(ancestor, 0)], -1)
    return kept, new_parents.astype(np.int32)


def topological_order(parents: np.ndarray) -> np.ndarray:
    """A permutation listing each parent before its children (depth-first, stable in index order).

    parents : (B,) int, -1 for a root, any order. Raises ValueError on a cycle or an out-of-range parent.
    """
    parents = np.asarray(parents, dtype=np.int64)
    n_bones = parents.shape[0]
    if np.any((parents < -1) | (parents >= n_bones)):
        raise ValueError("parent index out of range")
    children: list[list[int]] = [[] for _ in range(n_bones)]
    for bone, parent in enumerate(parents):
        if parent >= 0:
            children[parent].append(bone)
    order: list[int] = []
    stack = [int(b) for b in np.flatnonzero(parents < 0)][::-1]
    while stack:
        bone = stack.pop()
        order.append(bone)
        stack.extend(reversed(children[bone]))
    if len(order) != n_bones:
        raise ValueError("bone parents contain a cycle")
    return np.asarray(order, dtype=np.int64)


def affine_inverse(matrices: np.ndarray) -> np.ndarray:
    """Inverse of affine 4x4 matrices (..., 4, 4) float64 whose last row is [0, 0, 0, 1].

    Closed form (adjugate of the 3x3 part), no LAPACK call: inside a Blender process a LAPACK call on a
    4x4 matrix cost ~1 ms here (OpenBLAS threads contending with Blender's), 100x the arithmetic.
    """
    m = np.asarray(matrices, dtype=np.float64)
    a, b, c = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    d, e, f = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    g, h, i = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    cofactor_a, cofactor_b, cofactor_c = e * i - f * h, f * g - d * i, d * h - e * g
    determinant = a * cofactor_a + b * cofactor_b + c * cofactor_c
    inverse = np.zeros(m.shape)
    linear = inverse[..., :3, :3]
    linear[..., 0, 0], linear[..., 0, 1], linear[..., 0, 2] = cofactor_a, c * h - b * i, b * f - c * e
    linear[..., 1, 0], linear[..., 1, 1], linear[..., 1, 2] = cofactor_b, a * i - c * g, c * d - a * f
    linear[..., 2, 0], linear[..., 2, 1], linear[..., 2, 2] = cofactor_c, b * g - a * h, a * e - b * d
    linear /= np.asarray(determinant)[..., None, None]
    inverse[..., :3, 3] = -np.einsum("...ij,...j->...i", linear, m[..., :3, 3])
    inverse[..., 3, 3] = 1.0
    return inverse
