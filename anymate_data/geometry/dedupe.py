"""Exact and near-duplicate skeletons, at 10^6 assets, without comparing all pairs.

Exact duplicates: assets sharing any key (file sha256, `mesh_hash` of the normalized mesh, ...) are one
group (`exact_duplicate_groups`).

Near duplicates (`find_near_duplicates`) go through three stages:

1. **Bucket** by ``Fingerprint.bucket = (bone count, topology signature, point count)``. The topology
   signature is a canonical rooted-forest hash (AHU: a node's digest is the hash of its children's
   sorted digests; the forest's is the hash of its roots' sorted digests), so it is independent of bone
   order and names, and two skeletons share it iff their bone trees are isomorphic (up to 64-bit hash
   collisions). Different topologies are never duplicates.
2. **Pre-index** inside a bucket: each fingerprint has a 20-number descriptor, the order statistics
   (10/30/50/70/90 % ranks) of its normalized joints' x, y, z and distance to the center. If the joints
   of two skeletons can be paired one-to-one with every pair closer than d, every descriptor entry
   differs by at most d (sorting is 1-Lipschitz). One `cKDTree` over all descriptors (Chebyshev
   metric), with the bucket as an extra coordinate spaced `BUCKET_SEPARATION` apart, returns the
   candidate pairs within ``radius_factor * threshold`` (`DESCRIPTOR_RADIUS_FACTOR` = 1.5); only these
   are compared. So a pair whose joints all moved less than 1.5 x the threshold is always found; a pair
   under the Chamfer threshold whose joints moved more (Chamfer is a mean, a few joints may move far)
   can be missed when that shifts an order statistic by more than the radius: the price of not being
   quadratic. ``radius_factor=None`` compares every pair inside each bucket (exact, quadratic per
   bucket).
3. **Verify** candidates by the symmetric Chamfer distance between normalized joint sets,
   ``0.5 * (mean_a min_b |a - b| + mean_b min_a |a - b|)`` (Euclidean, not squared, so the threshold is a
   length in units of the joint set's bounding-box diagonal: filter passes `filter.duplicate_threshold`),
   batched in numpy.

Accepted pairs are joined transitively (connected components = union-find; single linkage, so a chain
of near duplicates is one cluster). Each cluster's representative is the member with the smallest
``(priority, id)``; every other member maps to it. The result depends on neither input order nor
bucket processing order.

Normalized joint set: bone heads (and, with ``use_tails=True``, tails), translated so their bounding box
is centered at the origin and scaled so its diagonal is 1. Heads are the default: FBX and glTF store
no tails, so importers guess them, and re-exports of one rig through two formats differ in their tails
but not in their heads. Not rotation invariant (assets are compared in their world orientation).

Complexity, for n fingerprints with P points each and c candidate pairs: time O(n log n) to build
and query the tree (plus the pairs it returns) + O(c P^2) for Chamfer, in batches of
`CHAMFER_CHUNK_ELEMENTS`, + O(n) per verification round for union-find; memory O(n P) for the joint
sets + O(c). Candidates are verified most-similar first in rounds of `CANDIDATE_CHUNK`, skipping
pairs that earlier rounds already joined, so a dense cluster of s copies costs about one round plus s
verifications, not s^2 (the candidate list itself is still O(s^2) integers). `make bench` measures the
time and the memory at 100K fingerprints (`filter_dedupe_*`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

#: Descriptor search radius (Chebyshev) as a multiple of the threshold (see the module docstring).
DESCRIPTOR_RADIUS_FACTOR = 1.5
#: Order statistics of the sorted x, y, z and |p| profiles that make up the descriptor (4 x 5 numbers).
DESCRIPTOR_QUANTILES = (0.1, 0.3, 0.5, 0.7, 0.9)
#: Candidate pairs verified per round; pairs already joined by earlier rounds are skipped.
CANDIDATE_CHUNK = 2**16
#: Distance between buckets along the descriptor tree's bucket axis (far above any search radius).
BUCKET_SEPARATION = 1.0e3
#: Pairs x P x P distances computed per Chamfer batch.
CHAMFER_CHUNK_ELEMENTS = 2**22
#: A joint set whose bbox diagonal is below this is not scaled.
MIN_DIAGONAL = 1e-9
#: Decimals kept by `mesh_hash` (normalized [-1, 1] space: float32 noise is ~1e-7).
MESH_HASH_DECIMALS = 5


@dataclasses.dataclass(frozen=True, eq=False)
class Fingerprint:
    """What dedupe needs from one skeleton.

    Attributes
    ----------
    n_bones : int
    topology : str
        16 hex chars, canonical hash of the bone forest (`topology_signature`).
    points : (P, 3) float32
        Normalized joint set: bbox centered at 0, bbox diagonal 1.
    descriptor : (20,) float64
        Order statistics of ``points`` (`normalize_joint_sets`).
    """

    n_bones: int
    topology: str
    points: np.ndarray
    descriptor: np.ndarray

    @property
    def bucket(self) -> tuple[int, str, int]:
        """Only fingerprints with equal buckets can be near duplicates."""
        return (self.n_bones, self.topology, int(self.points.shape[0]))


def topology_signature(parents: np.ndarray) -> str:
    """Canonical hash of a bone forest: equal iff the rooted forests are isomorphic (up to collisions).

    Parameters
    ----------
    parents : (B,) int
        Parent index, -1 (any negative) for a root; any bone order.

    Returns
    -------
    str, 16 hex chars.

    Raises
    ------
    ValueError
        When ``parents`` has a cycle or an index out of range.
    """
    parents = [int(p) for p in np.asarray(parents).reshape(-1)]
    n = len(parents)
    children: list[list[int]] = [[] for _ in range(n)]
    roots = []
    for bone, parent in enumerate(parents):  # loop over bones (B < 64)
        if parent >= n:
            raise ValueError(f"parent index {parent} out of range")
        (roots if parent < 0 else children[parent]).append(bone)
    order, stack = [], list(roots)
    while stack:
        bone = stack.pop()
        order.append(bone)
        stack.extend(children[bone])
    if len(order) != n:
        raise ValueError("parents contain a cycle")
    digest = [b""] * n
    for bone in reversed(order):  # children before parents
        body = b"(" + b"".join(sorted(digest[c] for c in children[bone])) + b")"
        digest[bone] = hashlib.blake2b(body, digest_size=8).digest()
    return hashlib.blake2b(b"".join(sorted(digest[r] for r in roots)), digest_size=8).hexdigest()


def normalize_joint_sets(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Center each set's bbox at 0 and scale its diagonal to 1; descriptors of the result.

    Parameters
    ----------
    points : (m, P, 3) float

    Returns
    -------
    normalized : (m, P, 3) float32
    descriptor : (m, 4 * len(DESCRIPTOR_QUANTILES)) float64
        For each of x, y, z and the distance to the center, the sorted values of the set at the
        `DESCRIPTOR_QUANTILES` ranks. If the points of two sets can be paired one-to-one with every
        pair closer than d, every descriptor entry differs by at most d (sorting is 1-Lipschitz).
    """
    points = np.asarray(points, dtype=np.float64)
    low, high = points.min(axis=1, keepdims=True), points.max(axis=1, keepdims=True)
    diagonal = np.linalg.norm(high - low, axis=2, keepdims=True)
    scale = np.where(diagonal > MIN_DIAGONAL, diagonal, 1.0)
    normalized = ((points - 0.5 * (low + high)) / scale).astype(np.float32)
    as64 = normalized.astype(np.float64)
    profiles = np.concatenate([as64, np.linalg.norm(as64, axis=2, keepdims=True)], axis=2)  # x, y, z, r
    n_points = points.shape[1]
    if n_points == 0:
        return normalized, np.zeros((points.shape[0], 4 * len(DESCRIPTOR_QUANTILES)))
    rank = np.rint(np.asarray(DESCRIPTOR_QUANTILES) * (n_points - 1)).astype(np.int64)
    descriptor = np.sort(profiles, axis=1)[:, rank, :]  # (m, Q, 4)
    return normalized, descriptor.transpose(0, 2, 1).reshape(points.shape[0], -1)


def skeleton_fingerprint(
    heads: np.ndarray, tails: np.ndarray, parents: np.ndarray, use_tails: bool = False
) -> Fingerprint:
    """Fingerprint of one skeleton.

    Parameters
    ----------
    heads, tails : (B, 3) float
    parents : (B,) int, -1 for a root
    use_tails : bool
        Include tails in the joint set (default: heads only, see the module docstring).

    Returns
    -------
    Fingerprint
    """
    heads = np.asarray(heads, dtype=np.float64).reshape(-1, 3)
    joint_set = np.concatenate([heads, np.asarray(tails, np.float64).reshape(-1, 3)]) if use_tails else heads
    if joint_set.shape[0] == 0:
        return Fingerprint(
            0,
            topology_signature(parents),
            np.zeros((0, 3), np.float32),
            np.zeros(4 * len(DESCRIPTOR_QUANTILES)),
        )
    normalized, descriptor = normalize_joint_sets(joint_set[None])
    return Fingerprint(heads.shape[0], topology_signature(parents), normalized[0], descriptor[0])


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer distance ``0.5 * (mean_a min_b |a-b| + mean_b min_a |a-b|)``; a (n, 3), b (m, 3)."""
    return float(_batched_chamfer(np.asarray(a, np.float32)[None], np.asarray(b, np.float32)[None])[0])


def _batched_chamfer(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(m, P, 3) x (m, Q, 3) -> (m,) float64 symmetric Chamfer distances."""
    a = a.astype(np.float64)
    b = b.astype(np.float64)
    # |a - b|^2 = |a|^2 + |b|^2 - 2 a.b through one batched matmul (BLAS); exact enough in float64
    # for coordinates <= 1 (error ~1e-16 on squares, i.e. ~1e-8 on distances near 0).
    squared = np.einsum("mpk,mpk->mp", a, a)[:, :, None] + np.einsum("mqk,mqk->mq", b, b)[:, None, :]
    squared -= 2.0 * (a @ b.transpose(0, 2, 1))
    np.maximum(squared, 0.0, out=squared)
    # min before sqrt: sqrt is monotonic, so only 2 * P square roots per pair.
    a_to_b = np.sqrt(squared.min(axis=2)).mean(axis=1)
    b_to_a = np.sqrt(squared.min(axis=1)).mean(axis=1)
    return 0.5 * (a_to_b + b_to_a)


def _ranks(ids: Sequence[str], priority: Mapping[str, Any] | None) -> np.ndarray:
    """(n,) int64 rank of each id under (priority, id) ordering: rank 0 is the preferred one."""
    if priority is None:
        order = sorted(range(len(ids)), key=ids.__getitem__)
    else:
        order = sorted(range(len(ids)), key=lambda i: (priority[ids[i]], ids[i]))
    rank = np.empty(len(ids), dtype=np.int64)
    rank[np.asarray(order, dtype=np.int64)] = np.arange(len(ids))
    return rank


def _clusters_to_map(
    ids: Sequence[str], rows: np.ndarray, cols: np.ndarray, priority: Mapping[str, Any] | None
) -> dict[str, str]:
    """Connected components of the (rows, cols) edges -> {member id: representative id} (members only)."""
    n = len(ids)
    if rows.size == 0:
        return {}
    graph = coo_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    rank = _ranks(ids, priority)
    best = np.full(labels.max() + 1, n, dtype=np.int64)
    np.minimum.at(best, labels, rank)
    by_rank = np.argsort(rank)
    representative = by_rank[best[labels]]
    members = np.flatnonzero(representative != np.arange(n))
    return {ids[i]: ids[representative[i]] for i in members.tolist()}


def _check_ids(ids: Sequence[str]) -> list[str]:
    ids = [str(i) for i in ids]
    if len(set(ids)) != len(ids):
        raise ValueError("ids must be unique")
    return ids


def candidate_pairs(fingerprints: Sequence[Fingerprint], radius: float | None) -> np.ndarray:
    """(c, 2) int64 index pairs (i < j) in the same bucket, within ``radius`` in descriptor space
    (every same-bucket pair when ``radius`` is None)."""
    keys: dict[tuple, int] = {}
    bucket = np.fromiter(
        (keys.setdefault(f.bucket, len(keys)) for f in fingerprints), dtype=np.int64, count=len(fingerprints)
    )
    if bucket.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    size = np.bincount(bucket)
    shared = np.flatnonzero(size[bucket] > 1)
    if shared.size < 2:
        return np.zeros((0, 2), dtype=np.int64)
    if radius is None:
        order = shared[np.argsort(bucket[shared], kind="stable")]
        pairs = []
        starts = np.flatnonzero(np.r_[True, np.diff(bucket[order]) != 0, True])
        for lo, hi in itertools.pairwise(starts.tolist()):  # one iteration per shared bucket
            i, j = np.triu_indices(hi - lo, k=1)
            pairs.append(np.column_stack([order[lo + i], order[lo + j]]))
        pairs = np.concatenate(pairs)
    else:
        descriptors = np.stack([fingerprints[i].descriptor for i in shared.tolist()])
        coordinates = np.column_stack([descriptors, bucket[shared] * BUCKET_SEPARATION])
        local = cKDTree(coordinates).query_pairs(r=radius, p=np.inf, output_type="ndarray")
        pairs = shared[local.reshape(-1, 2)]
    return np.sort(pairs, axis=1)


def _stack_points(
    fingerprints: Sequence[Fingerprint], involved: np.ndarray, point_count: np.ndarray
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """{P: (sorted fingerprint indices with P points, their points stacked (n_P, P, 3) float32)}."""
    table = {}
    for p in np.unique(point_count[involved]).tolist():  # one per distinct point count (< 128)
        members = involved[point_count[involved] == p]
        table[p] = (members, np.stack([fingerprints[i].points for i in members.tolist()]))
    return table


def _verify_pairs(
    table: dict[int, tuple[np.ndarray, np.ndarray]],
    pairs: np.ndarray,
    point_count: np.ndarray,
    threshold: float,
) -> np.ndarray:
    """(c,) bool: Chamfer distance of each candidate pair <= threshold (batched by point count)."""
    accepted = np.zeros(len(pairs), dtype=bool)
    pair_points = point_count[pairs[:, 0]]
    for p in np.unique(pair_points).tolist():  # one iteration per distinct point count (< 128)
        members, stack = table[p]
        group = np.flatnonzero(pair_points == p)
        step = max(1, CHAMFER_CHUNK_ELEMENTS // max(1, p * p))
        for start in range(0, group.size, step):
            sel = group[start : start + step]
            a = stack[np.searchsorted(members, pairs[sel, 0])]
            b = stack[np.searchsorted(members, pairs[sel, 1])]
            accepted[sel] = _batched_chamfer(a, b) <= threshold
    return accepted


def find_near_duplicates(
    ids: Sequence[str],
    fingerprints: Sequence[Fingerprint],
    threshold: float,
    priority: Mapping[str, Any] | None = None,
    radius_factor: float | None = DESCRIPTOR_RADIUS_FACTOR,
) -> dict[str, str]:
    """Cluster near-duplicate skeletons; map every non-representative member to its representative.

    Parameters
    ----------
    ids : sequence of str, unique
    fingerprints : sequence of Fingerprint, one per id
    threshold : float
        Largest symmetric Chamfer distance (normalized units) of a duplicate pair.
    priority : mapping id -> sortable, optional
        Lower is preferred as representative; ties and the default fall back to the id.
    radius_factor : float or None
        Descriptor pre-index radius in units of ``threshold``; None compares all same-bucket pairs.

    Returns
    -------
    dict[str, str]
        ``{duplicate id: representative id}``; ids that are their own cluster's representative (or
        have no duplicate) are absent. filter drops a duplicate with reason ``duplicate`` and the
        representative as its record's ``duplicate_of``.
    """
    ids = _check_ids(ids)
    fingerprints = list(fingerprints)
    if len(ids) != len(fingerprints):
        raise ValueError("one fingerprint per id")
    radius = None if radius_factor is None else radius_factor * threshold
    pairs = candidate_pairs(fingerprints, radius)
    n = len(ids)
    # Orient each pair by id, not by input position, so that the (floating point) Chamfer value of a
    # pair, and hence the result, cannot depend on the input order.
    id_rank = _ranks(ids, None)
    swap = id_rank[pairs[:, 0]] > id_rank[pairs[:, 1]]
    pairs[swap] = pairs[swap][:, ::-1]
    if len(pairs):
        # Likely duplicates first, so a dense cluster is joined early and its remaining pairs skipped.
        descriptors = np.stack([fingerprints[i].descriptor for i in np.unique(pairs).tolist()])
        slot = np.searchsorted(np.unique(pairs), pairs)
        gap = np.abs(descriptors[slot[:, 0]] - descriptors[slot[:, 1]]).max(axis=1)
        pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0], gap))]
    point_count = np.array([f.points.shape[0] for f in fingerprints], dtype=np.int64)
    table = _stack_points(fingerprints, np.unique(pairs), point_count)
    labels = np.arange(n)
    edges: list[np.ndarray] = []
    for start in range(0, len(pairs), CANDIDATE_CHUNK):  # rounds of verification
        chunk = pairs[start : start + CANDIDATE_CHUNK]
        chunk = chunk[labels[chunk[:, 0]] != labels[chunk[:, 1]]]
        if chunk.size == 0:
            continue
        accepted = _verify_pairs(table, chunk, point_count, threshold)
        if np.any(accepted):
            edges.append(chunk[accepted])
            joined = np.concatenate(edges)
            graph = coo_matrix((np.ones(len(joined), np.int8), (joined[:, 0], joined[:, 1])), shape=(n, n))
            labels = connected_components(graph, directed=False)[1]
    pairs = np.concatenate(edges) if edges else np.zeros((0, 2), np.int64)
    return _clusters_to_map(ids, pairs[:, 0], pairs[:, 1], priority)


def exact_duplicate_groups(
    keys: Mapping[str, Any], priority: Mapping[str, Any] | None = None
) -> dict[str, str]:
    """Assets sharing any key are duplicates (transitively).

    Parameters
    ----------
    keys : mapping id -> key, or id -> sequence of keys
        E.g. ``{id: (file_sha256, mesh_hash)}``. None and empty keys are ignored. Keys of different
        kinds should not collide (prefix them, e.g. ``"sha256:..."``, ``"mesh:..."``).
    priority : mapping id -> sortable, optional
        Representative choice as in `find_near_duplicates`.

    Returns
    -------
    dict[str, str]
        ``{duplicate id: representative id}``.
    """
    ids = _check_ids(list(keys))
    first_owner: dict[Any, int] = {}
    rows, cols = [], []
    for i, asset in enumerate(ids):  # one pass over assets and their few keys
        value = keys[asset]
        for key in (value,) if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) else value:
            if key is None or key == "":
                continue
            owner = first_owner.setdefault(key, i)
            if owner != i:
                rows.append(owner)
                cols.append(i)
    return _clusters_to_map(ids, np.asarray(rows, np.int64), np.asarray(cols, np.int64), priority)


def merge_duplicate_maps(
    *maps: Mapping[str, str], priority: Mapping[str, Any] | None = None
) -> dict[str, str]:
    """Union several ``{duplicate: representative}`` maps (e.g. exact and near) into one, transitively,
    with representatives re-chosen over the merged clusters."""
    ids = sorted({i for m in maps for pair in m.items() for i in pair})
    index = {asset: i for i, asset in enumerate(ids)}
    rows = np.asarray([index[d] for m in maps for d in m], dtype=np.int64)
    cols = np.asarray([index[r] for m in maps for r in m.values()], dtype=np.int64)
    return _clusters_to_map(ids, rows, cols, priority)


def mesh_hash(vertices: np.ndarray, faces: np.ndarray, decimals: int = MESH_HASH_DECIMALS) -> str:
    """sha256 hex of a mesh's vertices (rounded to ``decimals``) and faces, in stored order."""
    vertices = np.round(np.asarray(vertices, dtype=np.float64), decimals) + 0.0  # + 0.0: -0.0 -> 0.0
    faces = np.asarray(faces, dtype=np.int64)
    digest = hashlib.sha256()
    digest.update(np.asarray(vertices.shape + faces.shape, dtype=np.int64).tobytes())
    digest.update(np.ascontiguousarray(vertices).tobytes())
    digest.update(np.ascontiguousarray(faces).tobytes())
    return digest.hexdigest()


def synthetic_fingerprints(
    count: int,
    seed: int = 0,
    n_topologies: int = 1000,
    duplicate_fraction: float = 0.2,
    jitter: float = 0.002,
    bone_range: tuple[int, int] = (9, 63),
) -> tuple[list[str], list[Fingerprint]]:
    """Random fingerprints for benchmarks: ``count`` assets over ``n_topologies`` random bone trees.

    A ``duplicate_fraction`` of the assets are copies of an earlier asset of the same topology with
    every joint moved by N(0, jitter^2) per axis (Chamfer ~1.6 * jitter, a near duplicate at the
    default threshold); the others have uniform random joints (never duplicates in practice).

    Returns
    -------
    ids : list of str (``"syn-000000"`` ...), fingerprints : list of Fingerprint
    """
    rng = np.random.default_rng(seed)
    n_bones = rng.integers(bone_range[0], bone_range[1] + 1, size=n_topologies)
    topologies = []
    for b in n_bones.tolist():  # one random tree per topology
        parents = np.r_[-1, rng.integers(0, np.arange(1, b))]
        topologies.append(topology_signature(parents))
    template = rng.integers(0, n_topologies, size=count)
    is_copy = rng.random(count) < duplicate_fraction
    fingerprints: list[Fingerprint | None] = [None] * count
    for t in range(n_topologies):  # batch all assets of one topology
        members = np.flatnonzero(template == t)
        if members.size == 0:
            continue
        b = int(n_bones[t])
        points = rng.uniform(-1.0, 1.0, size=(members.size, b, 3))
        source = np.maximum.accumulate(np.where(~is_copy[members], np.arange(members.size), 0))
        copies = is_copy[members] & (np.arange(members.size) > 0)
        points[copies] = points[source[copies]] + rng.normal(0.0, jitter, size=(int(copies.sum()), b, 3))
        normalized, descriptor = normalize_joint_sets(points)
        for k, i in enumerate(members.tolist()):
            fingerprints[i] = Fingerprint(b, topologies[t], normalized[k], descriptor[k])
    ids = [f"syn-{i:06d}" for i in range(count)]
    return ids, fingerprints  # type: ignore[return-value]
