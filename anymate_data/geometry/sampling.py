"""Surface samples with barycentric skinning weights (the paper's 8192 training points).

Faces are drawn with probability proportional to their area (not area squared), then a point uniform
inside each drawn triangle: ``r1, r2 ~ U[0, 1)``, reflected into the triangle when ``r1 + r2 > 1``,
barycentric ``(1 - r1 - r2, r1, r2)``. Faces whose area is at most `DEGENERATE_AREA_RTOL` times the
squared bounding-box diagonal are never drawn (their normal is noise).

``trimesh.sample.sample_surface`` (5.2) does the same area weighting and returns barycentrics, but it
draws with ``searchsorted(side='left')`` so a zero-area first face can still be drawn when the
generator returns exactly 0, needs a ``Trimesh`` (build with ``process=False`` or vertex order breaks),
and the project's pin (trimesh >= 4.0) admits versions we have not checked for ``return_barycentric``.
This module needs ~20 lines of numpy and gives those guarantees directly.

Weights. A point's weight for bone j is ``sum_k bary_k * w(corner_k, j)`` over the triangle's three
corners, computed in float32 as one sparse product (`point_weights`), negatives clipped to 0, then
renormalized to sum to 1 and returned as CSR arrays. Corners without weights contribute nothing,
so a point with one weighted corner takes that corner's weights. A point none of whose corners (with
non-zero barycentric) carries weight takes the weights of the *nearest weighted vertex* (Euclidean)
and is flagged in ``weight_fallback``; if the mesh has no weighted vertex at all, such rows stay empty.

Seeding: pass `asset_seed(asset_id, run_seed)` so each asset's samples are reproducible and
independent of processing order.
"""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import scipy.sparse

#: A face with area <= this * (bbox diagonal)^2 is degenerate and never sampled.
DEGENERATE_AREA_RTOL = 1e-14


@dataclasses.dataclass(frozen=True)
class SurfaceSample:
    """Points sampled on a mesh surface, with their skinning weights.

    Attributes
    ----------
    points : (n, 3) float32
    normals : (n, 3) float32
        Unit face normals of the faces the points lie on (right-hand rule on the face's corner order).
    face_index : (n,) int64
    barycentric : (n, 3) float32
        Coordinates on ``faces[face_index]``; non-negative, rows sum to 1.
    weight_indptr : (n + 1,) int64
        CSR row pointers of the point weights.
    weight_bones : (nnz,) int32
        Bone index of each stored weight, ascending within a row.
    weight_values : (nnz,) float32
        Positive weights; each non-empty row sums to 1 (within float32 rounding, ~1e-7).
    weight_fallback : (n,) bool
        The point's corners carried no weight; its weights come from the nearest weighted vertex
        (or are empty when the mesh has none).
    n_bones : int
    """

    points: np.ndarray
    normals: np.ndarray
    face_index: np.ndarray
    barycentric: np.ndarray
    weight_indptr: np.ndarray
    weight_bones: np.ndarray
    weight_values: np.ndarray
    weight_fallback: np.ndarray
    n_bones: int

    def dense_weights(self) -> np.ndarray:
        """(n, n_bones) float32 weights."""
        return densify_weights(self.weight_indptr, self.weight_bones, self.weight_values, self.n_bones)


def asset_seed(asset_id: str, run_seed: int = 0) -> int:
    """A 63-bit seed from an asset id and a run seed (stable across processes and platforms)."""
    digest = hashlib.blake2b(f"{run_seed}:{asset_id}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") >> 1


def densify_weights(indptr: np.ndarray, bones: np.ndarray, values: np.ndarray, n_bones: int) -> np.ndarray:
    """CSR weights -> dense (n, n_bones) float32 (n = len(indptr) - 1)."""
    indptr = np.asarray(indptr, dtype=np.int64)
    n = indptr.size - 1
    dense = np.zeros((n, int(n_bones)), dtype=np.float32)
    rows = np.repeat(np.arange(n), np.diff(indptr))
    dense[rows, np.asarray(bones, dtype=np.int64)] = values
    return dense


def cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (n, 3) arrays (column arithmetic: ~3x faster than np.cross here)."""
    return np.column_stack(
        [
            a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
        ]
    )


def bounds(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(3,) low and high corners of (n, 3) points' bounding box, per column: numpy's reductions over
    axis 0 of an (n, 3) array are many times slower than over each strided column."""
    low = np.array([points[:, c].min() for c in range(3)], dtype=points.dtype)
    high = np.array([points[:, c].max() for c in range(3)], dtype=points.dtype)
    return low, high


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) float64 triangle areas."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    v0 = vertices[faces[:, 0]]
    doubled = cross_rows(vertices[faces[:, 1]] - v0, vertices[faces[:, 2]] - v0)
    return 0.5 * np.sqrt(np.einsum("ij,ij->i", doubled, doubled))


def sample_faces(
    vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform face indices and uniform barycentric coordinates.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
    count : int
    rng : numpy Generator

    Returns
    -------
    face_index : (count,) int64
        Never a degenerate face.
    barycentric : (count, 3) float64
        Non-negative, rows sum to 1.

    Raises
    ------
    ValueError
        When the mesh has no face of positive area.
    """
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    areas = face_areas(vertices, faces)
    diagonal2 = float(np.sum(np.ptp(vertices, axis=0) ** 2)) if vertices.size else 0.0
    candidates = np.flatnonzero(areas > DEGENERATE_AREA_RTOL * diagonal2)
    if candidates.size == 0:
        raise ValueError("mesh has no face of positive area to sample")
    cumulative = np.cumsum(areas[candidates])
    pick = rng.random(count) * cumulative[-1]
    # side='right': the first cumulative value strictly above the draw; clip guards the float
    # rounding of random() * total up to total.
    chosen = np.minimum(np.searchsorted(cumulative, pick, side="right"), candidates.size - 1)
    face_index = candidates[chosen]

    r = rng.random((count, 2))
    flip = r.sum(axis=1) > 1.0
    r[flip] = 1.0 - r[flip]
    barycentric = np.column_stack([1.0 - r[:, 0] - r[:, 1], r[:, 0], r[:, 1]])
    return face_index, barycentric


def point_weights(
    corner_vertices: np.ndarray, coefficients: np.ndarray, vertex_weights: scipy.sparse.csr_matrix
) -> scipy.sparse.csr_matrix:
    """``sum_k coefficients[:, k] * vertex_weights[corner_vertices[:, k]]``, negatives clipped to 0.

    One sparse product, (n x V, k entries per row) @ (V x B): it touches only the stored weights of
    the corners, never a dense (V, B) or (n, B) array (2x faster than gathering dense rows for 8192
    points). Accumulates in float32; bones ascending within a row; a bone listed twice in a vertex's
    row is summed.

    Parameters
    ----------
    corner_vertices : (n, k) int
    coefficients : (n, k) float
    vertex_weights : (V, B) CSR float32
    """
    n, k = corner_vertices.shape
    interpolation = scipy.sparse.csr_matrix(
        (np.asarray(coefficients, dtype=np.float32).reshape(-1), np.asarray(corner_vertices).reshape(-1),
         np.arange(0, n * k + 1, k)),
        shape=(n, vertex_weights.shape[0]),
    )
    weights = interpolation @ vertex_weights
    weights.sum_duplicates()  # also sorts the bones of each row
    np.maximum(weights.data, 0.0, out=weights.data)
    return weights


def _row_sums(matrix: scipy.sparse.csr_matrix) -> np.ndarray:
    """(n,) float64 sums of a CSR matrix's rows."""
    rows = np.repeat(np.arange(matrix.shape[0]), np.diff(matrix.indptr))
    return np.bincount(rows, weights=matrix.data.astype(np.float64), minlength=matrix.shape[0])


def sample_surface_points(
    vertices: np.ndarray,
    faces: np.ndarray,
    weight_indptr: np.ndarray,
    weight_bones: np.ndarray,
    weight_values: np.ndarray,
    n_bones: int,
    count: int,
    seed: int | np.random.SeedSequence | None = 0,
) -> SurfaceSample:
    """Sample ``count`` points uniformly by area, with face normals and interpolated weights.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
    weight_indptr : (V + 1,) int
        CSR row pointers of the per-vertex weights (the rig record's layout).
    weight_bones : (nnz,) int
    weight_values : (nnz,) float
    n_bones : int
    count : int
    seed : int or SeedSequence
        Use `asset_seed` for per-asset seeds. Same seed, same sample.

    Returns
    -------
    SurfaceSample
    """
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    face_index, barycentric = sample_faces(vertices, faces, count, rng)

    corners = vertices[faces[face_index]]  # (n, 3, 3)
    points = np.einsum("ni,nij->nj", barycentric, corners)
    normals = cross_rows(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)

    vertex_weights = scipy.sparse.csr_matrix(
        (np.asarray(weight_values, dtype=np.float32), np.asarray(weight_bones), np.asarray(weight_indptr)),
        shape=(vertices.shape[0], int(n_bones)),
    )
    corner_vertices, coefficients = faces[face_index], barycentric
    weights = point_weights(corner_vertices, coefficients, vertex_weights)
    row_sum = _row_sums(weights)
    fallback = row_sum <= 0.0
    if np.any(fallback):
        weighted = np.flatnonzero(_row_sums(vertex_weights) > 0.0)
        if weighted.size:
            from scipy.spatial import cKDTree  # here: the Blender workers import this module, never the tree

            _, nearest = cKDTree(vertices[weighted]).query(points[fallback], k=1)
            # A fallback point takes its nearest weighted vertex's row whole.
            corner_vertices, coefficients = corner_vertices.copy(), coefficients.copy()
            corner_vertices[fallback] = weighted[nearest][:, None]
            coefficients[fallback] = (1.0, 0.0, 0.0)
            weights = point_weights(corner_vertices, coefficients, vertex_weights)
            row_sum = _row_sums(weights)
    divisor = np.repeat(np.where(row_sum > 0.0, row_sum, 1.0), np.diff(weights.indptr))
    weights.data = (weights.data / divisor).astype(np.float32)
    weights.eliminate_zeros()
    indptr, bones, values = weights.indptr.astype(np.int64), weights.indices.astype(np.int32), weights.data

    return SurfaceSample(
        points=points.astype(np.float32),
        normals=normals.astype(np.float32),
        face_index=face_index.astype(np.int64),
        barycentric=barycentric.astype(np.float32),
        weight_indptr=indptr,
        weight_bones=bones,
        weight_values=values.astype(np.float32),
        weight_fallback=fallback,
        n_bones=int(n_bones),
    )
