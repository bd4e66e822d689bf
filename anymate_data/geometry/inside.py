"""Is the skeleton inside the mesh? Generalized winding numbers on triangle soups.

The winding number of a point ``q`` with respect to a triangle mesh is the sum of the signed solid
angles its triangles subtend at ``q``, divided by 4π (Jacobson et al. 2013). For a closed, outward
oriented surface it is 1 inside and 0 outside; unlike ray parity it degrades gracefully on open,
non-watertight and self-intersecting meshes (a hole lowers it smoothly near the hole, two overlapping
closed parts give 2 where they overlap), which is what Objaverse assets are.

Two evaluators:

* `winding_numbers_exact`: every (point, triangle) pair, van Oosterom & Strackee's closed form
  ``tan(Ω/2) = det[a b c] / (|a||b||c| + (a·b)|c| + (b·c)|a| + (c·a)|b|)``. O(N·F) time, memory bounded
  by `EXACT_CHUNK_PAIRS` pairs at a time. The reference.
* `winding_numbers_fast`: the tree approximation of Barill et al. 2018 ("Fast Winding Numbers for Soups
  and Clouds"). Triangles go into a balanced binary tree (median splits of the triangle centroids along
  the longest axis). Each node keeps its area-weighted normal sum ``N``, area-weighted centroid ``p̃``,
  first moment ``M = Σ_t a_t (c_t - p̃) ⊗ n_t``, second moment ``T = Σ_t n_t ⊗ ∫_t (x - p̃)(x - p̃)ᵀ dA``
  (exact triangle integrals, as Barill et al.) and a bounding radius ``r``. A node farther than
  ``beta * r`` from the query contributes the Taylor expansion of the solid-angle kernel
  ``K(x) = x / |x|³`` around ``x = p̃ - q`` to second order, ``N·K + tr(M ∇K) + ½ T:∇²K``; near leaves
  are evaluated exactly. The error falls as ``beta⁻³`` (measured). The traversal is breadth-first over
  (point, node) pairs, all in numpy. Cost ~O(F log F) to build, O(N·(log F + near triangles)) to
  query. Error: see `FAST_WINDING_TOLERANCE`.

`skeleton_outside_ratio` samples points along the bones and counts those with ``|w| < 0.5``. The
absolute value makes a consistently inward-oriented mesh (flipped normals, seen in the wild) count as
the inside it is.
"""

from __future__ import annotations

import numpy as np

#: Exact evaluation handles at most this many (point, triangle) pairs per numpy pass. Small enough
#: that the ~20 float64 temporaries stay in cache (measured here: 33 ns/pair at 2**13, 96 at 2**18,
#: 170 at 2**19); memory is O(this), whatever the mesh and query sizes.
EXACT_CHUNK_PAIRS = 2**13
#: Triangles per leaf of the fast tree (the tree depth is chosen so leaves hold 1x-2x this many).
FAST_LEAF_SIZE = 32
#: Far-field acceptance: a node is approximated when the query is farther than beta * node radius.
FAST_BETA = 2.0
#: Bound on |fast - exact| with the defaults above, asserted by the tests. Measured maxima: 3.1e-3 on
#: the tests' closed, open and self-overlapping 20K-face blobs, 1.7e-3 on a 60K-vertex (120K-face)
#: blob with 512 bone points; mean errors are ~4x smaller.
FAST_WINDING_TOLERANCE = 1e-2
#: Queries handled per traversal pass of the fast evaluator (bounds the frontier and near-pair
#: index arrays to tens of MB).
FAST_QUERY_CHUNK = 256
#: A mesh with fewer triangles than this is evaluated exactly (tree overhead is not worth it).
FAST_MIN_FACES = 2048
#: Points with |winding number| below this count as outside.
INSIDE_THRESHOLD = 0.5

_FOUR_PI = 4.0 * np.pi


def bone_sample_points(heads: np.ndarray, tails: np.ndarray, per_bone: int) -> np.ndarray:
    """Evenly spaced points along each bone, both ends included.

    Parameters
    ----------
    heads, tails : (B, 3) float
    per_bone : int
        Points per bone; 1 gives the midpoints.

    Returns
    -------
    (B * per_bone, 3) float64
        Bone-major: rows ``b * per_bone ... (b + 1) * per_bone - 1`` go from head to tail of bone b.
    """
    heads = np.asarray(heads, dtype=np.float64).reshape(-1, 3)
    tails = np.asarray(tails, dtype=np.float64).reshape(-1, 3)
    if per_bone < 1:
        raise ValueError("per_bone must be >= 1")
    t = np.array([0.5]) if per_bone == 1 else np.linspace(0.0, 1.0, per_bone)
    points = heads[:, None, :] + t[None, :, None] * (tails - heads)[:, None, :]
    return points.reshape(-1, 3)


def _solid_angles(q: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Signed solid angles (van Oosterom & Strackee) of triangles seen from query points.

    q : (..., 3) float64 query points; tri : (3 corners, 3 coords, ...) float64 triangles, broadcast
    against q's leading shape (e.g. q (p, 1, 3) with tri (3, 3, F) gives (p, F)).
    Returns the broadcast shape, float64. A query on a corner or edge gives 0 (atan2(0, 0)).
    Written per coordinate on flat arrays: ~5x faster than (n, 3) einsum/cross forms.
    """
    qx, qy, qz = q[..., 0], q[..., 1], q[..., 2]
    ax, ay, az = tri[0, 0] - qx, tri[0, 1] - qy, tri[0, 2] - qz
    bx, by, bz = tri[1, 0] - qx, tri[1, 1] - qy, tri[1, 2] - qz
    cx, cy, cz = tri[2, 0] - qx, tri[2, 1] - qy, tri[2, 2] - qz
    la = np.sqrt(ax * ax + ay * ay + az * az)
    lb = np.sqrt(bx * bx + by * by + bz * bz)
    lc = np.sqrt(cx * cx + cy * cy + cz * cz)
    det = ax * (by * cz - bz * cy)
    det += ay * (bz * cx - bx * cz)
    det += az * (bx * cy - by * cx)
    den = la * lb * lc
    den += (ax * bx + ay * by + az * bz) * lc
    den += (bx * cx + by * cy + bz * cz) * la
    den += (cx * ax + cy * ay + cz * az) * lb
    return 2.0 * np.arctan2(det, den)


def _pair_winding(
    points: np.ndarray, tri: np.ndarray, point_index: np.ndarray, tri_index: np.ndarray, out: np.ndarray
) -> None:
    """Add the exact solid angles of (point, triangle) pairs to ``out`` (per point), in chunks.

    tri : (3, 3, F) float64 triangles (corner, coordinate, face).
    """
    for start in range(0, point_index.size, EXACT_CHUNK_PAIRS):
        pi = point_index[start : start + EXACT_CHUNK_PAIRS]
        ti = tri_index[start : start + EXACT_CHUNK_PAIRS]
        omega = _solid_angles(points[pi], tri[:, :, ti])
        out += np.bincount(pi, weights=omega, minlength=out.size)


def _as_corners(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3 corners, 3 coords) float64 triangle corners."""
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    return vertices[faces]


def _corner_major(corners: np.ndarray) -> np.ndarray:
    """(F, 3, 3) -> (3 corners, 3 coords, F) contiguous, the layout `_solid_angles` reads fastest."""
    return np.ascontiguousarray(corners.transpose(1, 2, 0))


def winding_numbers_exact(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Generalized winding numbers by summing every triangle's solid angle.

    Parameters
    ----------
    points : (N, 3) float
        Query points.
    vertices : (V, 3) float
    faces : (F, 3) int
        Triangles; orientation counter-clockwise seen from outside gives +1 inside.

    Returns
    -------
    (N,) float64
        Winding numbers; exact to float64 rounding (~1e-12 for meshes of 1e5 faces).
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    tri = _corner_major(_as_corners(vertices, faces))
    out = np.zeros(points.shape[0])
    n_faces = tri.shape[2]
    if n_faces == 0 or points.shape[0] == 0:
        return out
    # A block of whole points against every face: (p, F) grids, p * F <= EXACT_CHUNK_PAIRS.
    face_block = min(n_faces, EXACT_CHUNK_PAIRS)
    points_per_block = max(1, EXACT_CHUNK_PAIRS // face_block)
    for start in range(0, points.shape[0], points_per_block):
        q = points[start : start + points_per_block, None, :]
        for f0 in range(0, n_faces, face_block):
            out[start : start + points_per_block] += _solid_angles(q, tri[:, :, f0 : f0 + face_block]).sum(
                axis=1
            )
    return out / _FOUR_PI


class _FaceTree:
    """Balanced binary tree over triangles for the far-field winding number (heap-indexed).

    Level l has 2**l nodes; node k of level l holds the triangles at tree order positions
    ``[floor(k F / 2**l), floor((k + 1) F / 2**l))``. Node arrays are indexed ``2**l - 1 + k``.
    """

    def __init__(self, corners: np.ndarray, leaf_size: int = FAST_LEAF_SIZE):
        n = corners.shape[0]
        self.depth = int(max(0, np.floor(np.log2(max(n / leaf_size, 1.0)))))
        centroids = corners.mean(axis=1)
        order = np.arange(n)
        for level in range(self.depth):
            starts = self.level_starts(level, n)
            segment = np.repeat(np.arange(starts.size - 1), np.diff(starts))
            c = centroids[order]
            low = np.minimum.reduceat(c, starts[:-1], axis=0)
            extent = np.maximum.reduceat(c, starts[:-1], axis=0) - low
            axis = extent.argmax(axis=1)
            rows = np.arange(starts.size - 1)
            # Sort within segments along each segment's longest axis with one float argsort:
            # key = segment index + position along the axis scaled into [0, 1).
            span = extent[rows, axis] * (1.0 + 1e-9) + 1e-300
            fraction = (c[np.arange(n), axis[segment]] - low[rows, axis][segment]) / span[segment]
            order = order[np.argsort(segment + fraction)]  # deterministic; ties are harmless
        self.corners = corners[order]
        self.tri = _corner_major(self.corners)
        self.n_faces = n

        # Per-triangle moments about the origin; they add up over any set of triangles, so leaves are
        # reduced from triangles and every inner node is the sum of its two children.
        area_vectors = 0.5 * np.cross(
            self.corners[:, 1] - self.corners[:, 0], self.corners[:, 2] - self.corners[:, 0]
        )
        areas = np.linalg.norm(area_vectors, axis=1)
        unit_normals = area_vectors / np.where(areas > 0.0, areas, 1.0)[:, None]
        centroids = self.corners.mean(axis=1)
        local = self.corners - centroids[:, None, :]
        # Q_t = integral over the triangle of x x^T dA = a/12 sum_v (v - c)(v - c)^T + a c c^T.
        gram = np.einsum("tvi,tvj->tij", local, local) * (areas / 12.0)[:, None, None]
        gram += areas[:, None, None] * centroids[:, :, None] * centroids[:, None, :]
        additive = np.concatenate(
            [
                np.ones((n, 1)),  # triangle count
                areas[:, None],
                centroids,  # for the plain mean when a node has no area
                centroids * areas[:, None],
                area_vectors,  # N
                (centroids[:, :, None] * area_vectors[:, None, :]).reshape(n, 9),  # R1_ij = sum c_i N_j
                # R2_ijk = sum n_i Q_jk
                (unit_normals[:, :, None, None] * gram[:, None, :, :]).reshape(n, 27),
            ],
            axis=1,
        )
        self.leaf_starts = self.level_starts(self.depth, n)
        n_nodes = 2 ** (self.depth + 1) - 1
        sums = np.empty((n_nodes, additive.shape[1]))
        first_leaf = 2**self.depth - 1
        sums[first_leaf:] = np.add.reduceat(additive, self.leaf_starts[:-1], axis=0)
        for level in range(self.depth - 1, -1, -1):
            below = sums[2 ** (level + 1) - 1 : 2 ** (level + 2) - 1]
            sums[2**level - 1 : 2 ** (level + 1) - 1] = below[0::2] + below[1::2]

        count, area = sums[:, 0], sums[:, 1]
        has_area = area > 0.0
        center = np.where(
            has_area[:, None],
            sums[:, 5:8] / np.where(has_area, area, 1.0)[:, None],
            sums[:, 2:5] / count[:, None],
        )
        normal = sums[:, 8:11]
        r1 = sums[:, 11:20].reshape(-1, 3, 3)
        r2 = sums[:, 20:47].reshape(-1, 3, 3, 3)
        # Shift to the node center p: M_ij = sum a (c - p)_i n_j; T_ijk = sum n_i integral (x - p)_j (x - p)_k dA.
        self.center = center
        self.normal = normal
        self.moment = r1 - center[:, :, None] * normal[:, None, :]
        r1t = np.swapaxes(r1, 1, 2)  # sum N_i c_k
        self.second = (
            r2
            - center[:, None, :, None] * r1t[:, :, None, :]
            - center[:, None, None, :] * r1t[:, :, :, None]
            + normal[:, :, None, None] * center[:, None, :, None] * center[:, None, None, :]
        )
        # Radius: exact at the leaves, then a bound (child radius + center offset) going up.
        radius = np.empty(n_nodes)
        leaf_of = np.repeat(np.arange(first_leaf, n_nodes), np.diff(self.leaf_starts))
        corner_distance = np.linalg.norm(self.corners - center[leaf_of][:, None, :], axis=2).max(axis=1)
        radius[first_leaf:] = np.maximum.reduceat(corner_distance, self.leaf_starts[:-1])
        for level in range(self.depth - 1, -1, -1):
            nodes = np.arange(2**level - 1, 2 ** (level + 1) - 1)
            children = np.stack([2 * nodes + 1, 2 * nodes + 2], axis=1)
            reach = radius[children] + np.linalg.norm(center[children] - center[nodes][:, None, :], axis=2)
            radius[nodes] = reach.max(axis=1)
        self.radius = radius

    @staticmethod
    def level_starts(level: int, n: int) -> np.ndarray:
        return (np.arange(2**level + 1, dtype=np.int64) * n) // (2**level)

    def _far_field(self, x: np.ndarray, dist2: np.ndarray, node: np.ndarray) -> np.ndarray:
        """Solid angle of nodes seen from queries at ``center - x``, Taylor-expanded to second order.

        With K(x) = x / |x|^3 (the solid-angle kernel), a node contributes
        N.K(x) + tr(M J(x)) + 1/2 T:H(x), J = dK/dx, H = d2K/dx2, whose contractions are written out.
        """
        inv3 = dist2**-1.5
        inv5 = inv3 / dist2
        moment, second = self.moment[node], self.second[node]
        order0 = np.einsum("ij,ij->i", self.normal[node], x) * inv3
        order1 = np.einsum("ijj->i", moment) * inv3 - 3.0 * np.einsum("ij,ijk,ik->i", x, moment, x) * inv5
        u = np.einsum("iaak->ik", second)  # sum_a T_aak
        v = np.einsum("iakk->ia", second)  # sum_k T_akk
        cubic = np.einsum("iabc,ia,ib,ic->i", second, x, x, x)
        order2 = 0.5 * (
            -3.0 * inv5 * (2.0 * np.einsum("ij,ij->i", u, x) + np.einsum("ij,ij->i", v, x))
            + 15.0 * inv5 / dist2 * cubic
        )
        return order0 + order1 + order2

    def winding(self, points: np.ndarray, beta: float) -> np.ndarray:
        out = np.zeros(points.shape[0])
        query = np.arange(points.shape[0])
        node = np.zeros(points.shape[0], dtype=np.int64)
        for level in range(self.depth + 1):
            x = self.center[node] - points[query]
            dist2 = np.einsum("ij,ij->i", x, x)
            far = dist2 > (beta * self.radius[node]) ** 2
            if np.any(far):
                out += np.bincount(
                    query[far], weights=self._far_field(x[far], dist2[far], node[far]), minlength=out.size
                )
            query, node = query[~far], node[~far]
            if level < self.depth:
                query = np.repeat(query, 2)
                node = (2 * np.repeat(node, 2) + 1) + np.tile([0, 1], node.size)
        # Near leaves: exact over their triangles.
        leaf = node - (2**self.depth - 1)
        start = self.leaf_starts[leaf]
        count = self.leaf_starts[leaf + 1] - start
        pair = np.repeat(np.arange(leaf.size), count)
        offset = np.arange(pair.size) - np.repeat(np.cumsum(count) - count, count)
        _pair_winding(points, self.tri, query[pair], start[pair] + offset, out)
        return out / _FOUR_PI


def winding_numbers_fast(
    points: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    beta: float = FAST_BETA,
    leaf_size: int = FAST_LEAF_SIZE,
) -> np.ndarray:
    """Generalized winding numbers by the Barill et al. tree approximation.

    Parameters
    ----------
    points : (N, 3) float
    vertices : (V, 3) float
    faces : (F, 3) int
    beta : float
        Far-field acceptance ratio (larger: more accurate, slower).
    leaf_size : int
        Target triangles per tree leaf.

    Returns
    -------
    (N,) float64
        Within `FAST_WINDING_TOLERANCE` of `winding_numbers_exact` with the defaults (measured).
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    corners = _as_corners(vertices, faces)
    if corners.shape[0] < FAST_MIN_FACES:
        return winding_numbers_exact(points, vertices, faces)
    tree = _FaceTree(corners, leaf_size)
    out = np.empty(points.shape[0])
    for start in range(0, points.shape[0], FAST_QUERY_CHUNK):
        out[start : start + FAST_QUERY_CHUNK] = tree.winding(points[start : start + FAST_QUERY_CHUNK], beta)
    return out


def winding_numbers(
    points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, exact: bool = False
) -> np.ndarray:
    """Generalized winding numbers of ``points`` with respect to a triangle mesh.

    Parameters
    ----------
    points : (N, 3) float
    vertices : (V, 3) float
    faces : (F, 3) int
    exact : bool
        True: every triangle exactly (`winding_numbers_exact`); False (default): the tree
        approximation (`winding_numbers_fast`, within `FAST_WINDING_TOLERANCE`; exact anyway below
        `FAST_MIN_FACES` faces).

    Returns
    -------
    (N,) float64
    """
    if exact:
        return winding_numbers_exact(points, vertices, faces)
    return winding_numbers_fast(points, vertices, faces)


def skeleton_outside_ratio(
    heads: np.ndarray,
    tails: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    per_bone: int,
    inside_threshold: float = INSIDE_THRESHOLD,
    exact: bool = False,
) -> float:
    """Fraction of bone sample points that lie outside the mesh.

    Parameters
    ----------
    heads, tails : (B, 3) float
    vertices : (V, 3) float
    faces : (F, 3) int
    per_bone : int
        Points per bone (`bone_sample_points`).
    inside_threshold : float
        A point is outside when its |winding number| is below this.
    exact : bool
        Use the exact evaluator.

    Returns
    -------
    float in [0, 1]; 1.0 for a skeleton without bones or a mesh without faces.
    """
    points = bone_sample_points(heads, tails, per_bone)
    if points.shape[0] == 0:
        return 1.0
    w = winding_numbers(points, vertices, faces, exact=exact)
    return float(np.mean(np.abs(w) < inside_threshold))
