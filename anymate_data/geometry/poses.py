"""Keyframe poses for augmentation: pose the skeleton, measure pose variation, choose distinct poses.

Pose variation between two poses of one skeleton is the root-mean-square distance between their bone
heads after removing each pose's centroid, so a pose that only moves the whole character (a walk
cycle's translation) does not count as different. Selection is farthest-point: start from the rest
pose, repeatedly take the keyframe farthest from everything chosen so far, and stop at `max_count` or
when the farthest is closer than `min_variation` (in the normalized [-1, 1] space).

A keyframe sample reuses the rest sample's points: `posed_surfaces` moves them, and their faces' normals,
with the mesh that the pose's skinning matrices deform (`SampledCorners`: only the vertices under the
sampled faces are posed).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from anymate_data.geometry.sampling import bounds, cross_rows
from anymate_data.geometry.skinning import linear_blend_skinning


def transform_points(matrices: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply one 4x4 matrix per point. matrices (..., N, 4, 4), points (N, 3) -> (..., N, 3) float64."""
    m = np.asarray(matrices, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    return np.einsum("...nij,nj->...ni", m[..., :3, :3], p) + m[..., :3, 3]


def posed_bones(heads: np.ndarray, tails: np.ndarray, matrices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bone heads and tails moved by their own skinning matrices (a bone is rigid with itself).

    heads, tails : (B, 3); matrices : (K, B, 4, 4) or (B, 4, 4). Returns two (K, B, 3) / (B, 3) float64.
    """
    return transform_points(matrices, heads), transform_points(matrices, tails)


def pose_distances(poses: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """RMS centroid-free distance of each pose to a reference. poses (K, B, 3), reference (B, 3) -> (K,)."""
    centered = poses - poses.mean(axis=1, keepdims=True)
    ref = reference - reference.mean(axis=0, keepdims=True)
    return np.sqrt(np.mean(np.sum((centered - ref) ** 2, axis=-1), axis=-1))


def select_keyframes(rest_heads: np.ndarray, posed_heads: np.ndarray, max_count: int,
                     min_variation: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices of at most `max_count` keyframes that differ notably from the rest pose and each other.

    rest_heads : (B, 3); posed_heads : (K, B, 3). Returns (chosen indices in selection order,
    (K,) distance of every keyframe to the rest pose). Deterministic: ties go to the lower index.
    """
    k = posed_heads.shape[0]
    to_rest = pose_distances(posed_heads, rest_heads) if k else np.zeros(0)
    nearest = to_rest.copy()  # distance of each keyframe to the closest chosen pose (rest included)
    chosen: list[int] = []
    while len(chosen) < max_count and k:
        candidate = int(np.argmax(nearest))
        if nearest[candidate] < min_variation:
            break
        chosen.append(candidate)
        nearest = np.minimum(nearest, pose_distances(posed_heads, posed_heads[candidate]))
        nearest[chosen] = -1.0
    return np.asarray(chosen, dtype=np.int64), to_rest


def normalize_to_unit_box(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Center and scale so the points fit [-1, 1]: returns (center (3,), scale)."""
    low, high = bounds(np.asarray(points))
    center = (low + high) / 2.0
    half = float(np.max(high - low) / 2.0)
    return center, (1.0 / half if half > 0 else 1.0)


@dataclasses.dataclass(frozen=True)
class SampledCorners:
    """The vertices under a sample's faces, with their weights (CSR): posing only these is enough."""

    vertices: np.ndarray  # (U, 3)
    weight_indptr: np.ndarray  # (U + 1,)
    weight_bones: np.ndarray
    weight_values: np.ndarray
    corners: np.ndarray  # (N, 3) index into `vertices` of each point's face corners

    @classmethod
    def of(cls, mesh, face_index: np.ndarray) -> "SampledCorners":
        """mesh: what has `vertices`, `faces` and CSR weights (`weight_indptr`, `weight_bones`,
        `weight_values`), e.g. a `Rig`; face_index: (N,) the face of each sample point."""
        used, corners = np.unique(mesh.faces[face_index], return_inverse=True)
        counts = np.diff(mesh.weight_indptr)[used]
        indptr = np.zeros(used.size + 1, dtype=np.int64)
        np.cumsum(counts, out=indptr[1:])
        entries = np.repeat(mesh.weight_indptr[used] - indptr[:-1], counts) + np.arange(indptr[-1])
        return cls(mesh.vertices[used], indptr, mesh.weight_bones[entries], mesh.weight_values[entries],
                   corners.reshape(-1, 3))


def posed_surfaces(corners: SampledCorners, matrices: np.ndarray, sample) -> tuple[np.ndarray, np.ndarray]:
    """The rest sample's surface points and face normals on the mesh posed by each of `matrices`
    (K, B, 4, 4): two (K, N, 3) float64 arrays."""
    n_poses = matrices.shape[0]
    p0, p1, p2 = _posed_corners(corners, matrices)
    points = _at_barycentric(sample.barycentric, n_poses, p0, p1, p2)
    normals = cross_rows(p1 - p0, p2 - p0)
    length = np.sqrt(np.einsum("ij,ij->i", normals, normals))[:, None]
    # A face collapsed by the pose has no normal of its own: keep the rest normal there.
    rest = np.tile(sample.normals, (n_poses, 1))
    normals = np.where(length > 0, normals / np.where(length > 0, length, 1.0), rest)
    return points.reshape(n_poses, -1, 3), normals.reshape(n_poses, -1, 3)


def posed_points(corners: SampledCorners, matrices: np.ndarray, barycentric: np.ndarray) -> np.ndarray:
    """`posed_surfaces`'s points alone: (K, N, 3) float64, the points at ``barycentric`` (N, 3) of the
    sampled faces on each posed mesh."""
    return _at_barycentric(barycentric, matrices.shape[0], *_posed_corners(corners, matrices)).reshape(
        matrices.shape[0], -1, 3)


def _posed_corners(corners: SampledCorners, matrices: np.ndarray) -> list[np.ndarray]:
    """The three corners of each sampled face on each posed mesh: three (K * N, 3) arrays."""
    posed = linear_blend_skinning(corners.vertices, corners.weight_indptr, corners.weight_bones,
                                  corners.weight_values, matrices)  # (K, U, 3)
    return [posed[:, corners.corners[:, k]].reshape(-1, 3) for k in range(3)]


def _at_barycentric(barycentric: np.ndarray, n_poses: int, p0, p1, p2) -> np.ndarray:
    bary = np.tile(np.asarray(barycentric).astype(np.float64), (n_poses, 1))
    return bary[:, 0, None] * p0 + bary[:, 1, None] * p1 + bary[:, 2, None] * p2
