"""Joints and connectivity of a skeleton, in the paper's convention.

The paper (Anymate, §4.3 "Connectivity Prediction") predicts a matrix ``C`` of shape (K, K) over the
K joints, where ``C[i, j] = 1`` means a bone goes from joint ``i`` (its *head*) to joint ``j`` (its
*tail*). Because a Blender bone has at most one parent, each joint is the tail of at most one bone,
so every column of ``C`` holds exactly one 1:

* column ``j`` has its 1 in row ``i`` when ``j`` is the tail of a bone whose head is ``i``;
* column ``j`` has its 1 on the diagonal, ``C[j, j] = 1``, when ``j`` is a *root* joint (the tail of
  no bone).

So ``connectivity = C.argmax(axis=0)`` (the "column argmax") is a (K,) vector holding, for each joint,
the index of its head joint, or its own index for a root. That vector is what this module returns;
`connectivity_matrix` turns it into ``C`` and `connectivity_from_matrix` back.

Joints are the bone heads and tails merged within `JOINT_MERGE_TOLERANCE`, numbered by first
appearance in ``concatenate([heads, tails])`` (bone 0's head is joint 0; the public Anymate pipeline
orders them the same way). A merged joint sits at the position of its first-appearing member, so a
tail placed exactly on a child's head (see `tails.repair_tails`) is one joint.

Children whose head is no bone's tail. In a skeleton whose tails were not repaired, a child bone's
head may float free of its parent's tail. With ``parents`` given (and ``link_children=True``, the
default) such a head joint is linked to the parent's tail joint, as the paper's pipeline does with its
"extra bones" (Fig. S1, red case). After `tails.repair_tails` this never happens: the extra bones are
explicit bones there, so the link comes from a real bone.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

#: Two bone ends closer than this (in the rig's normalized [-1, 1] space) are one joint. Float32 noise
#: on coordinates of magnitude <= 1 is ~1e-7; real joints of a skeleton are >= 1e-3 apart.
JOINT_MERGE_TOLERANCE = 1e-5


@dataclasses.dataclass(frozen=True)
class JointGraph:
    """Joints of a skeleton and the paper's connectivity vector.

    Attributes
    ----------
    joints : (K, 3) float32
        Unique joint positions (bone heads and tails merged within tolerance).
    connectivity : (K,) int32
        For each joint the index of its head joint; its own index for a root joint.
    bone_head_joint : (B,) int32
        Joint index of each bone's head.
    bone_tail_joint : (B,) int32
        Joint index of each bone's tail.
    conflicts : int
        Bones whose tail joint was already the tail of another bone with a different head, plus
        zero-length bones (head joint == tail joint). Their edge is dropped; 0 for a clean skeleton.
    is_forest : bool
        Following `connectivity` from every joint reaches a root (no cycles).
    """

    joints: np.ndarray
    connectivity: np.ndarray
    bone_head_joint: np.ndarray
    bone_tail_joint: np.ndarray
    conflicts: int
    is_forest: bool

    @property
    def n_joints(self) -> int:
        return int(self.joints.shape[0])

    @property
    def roots(self) -> np.ndarray:
        """(R,) int64 indices of root joints (``connectivity[j] == j``)."""
        return np.flatnonzero(self.connectivity == np.arange(self.n_joints))


def merge_points(
    points: np.ndarray, tolerance: float = JOINT_MERGE_TOLERANCE
) -> tuple[np.ndarray, np.ndarray]:
    """Merge points closer than ``tolerance`` (transitively), numbered by first appearance.

    Parameters
    ----------
    points : (n, 3) float
    tolerance : float

    Returns
    -------
    unique : (k, 3) same dtype as points
        Position of the first-appearing member of each group.
    inverse : (n,) int64
        Group index of each input point; ``unique[inverse]`` is within ``tolerance`` (per link) of
        ``points``.
    """
    points = np.asarray(points)
    n = points.shape[0]
    if n == 0:
        return points.reshape(0, 3), np.zeros(0, dtype=np.int64)
    pairs = cKDTree(points).query_pairs(r=tolerance, output_type="ndarray")
    # Union-find with the smallest index as each group's root, so a root is its group's first
    # appearance. Over joints (a few hundred at most) and their close pairs, plain Python beats
    # building a scipy graph for connected_components, whose set-up dominated at this size.
    root = list(range(n))

    def find(i: int) -> int:
        while root[i] != i:
            root[i] = root[root[i]]
            i = root[i]
        return i

    for a, b in pairs.tolist():
        ra, rb = find(a), find(b)
        if ra != rb:
            root[max(ra, rb)] = min(ra, rb)
    labels = np.array([find(i) for i in range(n)], dtype=np.int64)
    first = np.unique(labels)  # ascending = order of first appearance
    return points[first], np.searchsorted(first, labels)


def _is_above(connectivity: np.ndarray, joint: int, start: int) -> bool:
    """True when ``joint`` is ``start`` or one of its ancestors (-1 = no parent yet)."""
    node = start
    for _ in range(connectivity.shape[0] + 1):  # bounded even if the input already has a cycle
        if node == joint:
            return True
        if node == -1:
            return False
        node = int(connectivity[node])
    return False


def _reaches_root(connectivity: np.ndarray) -> bool:
    """True when pointer-chasing `connectivity` from every node ends at a fixed point (a forest)."""
    k = connectivity.shape[0]
    if k == 0:
        return True
    jump = connectivity.copy()
    # After ceil(log2 k) + 1 squarings every node of a tree sits on its root; a cycle never settles.
    for _ in range(int(np.ceil(np.log2(max(k, 2)))) + 1):
        jump = jump[jump]
    return bool(np.all(jump[jump] == jump) and np.all(connectivity[jump] == jump))


def joints_and_connectivity(
    heads: np.ndarray,
    tails: np.ndarray,
    parents: np.ndarray | None = None,
    tolerance: float = JOINT_MERGE_TOLERANCE,
    link_children: bool = True,
) -> JointGraph:
    """Unique joints of a skeleton and, for each joint, the index of its head joint.

    Parameters
    ----------
    heads, tails : (B, 3) float
        Bone heads and tails.
    parents : (B,) int or None
        Parent bone index, -1 for a root. Only used to link a child's free-floating head joint to its
        parent's tail joint (see the module docstring); bone edges alone need no parents.
    tolerance : float
        Merge distance for joints (`JOINT_MERGE_TOLERANCE`).
    link_children : bool
        Link free child heads to their parent's tail joint (the paper's extra-bone rule).

    Returns
    -------
    JointGraph
        ``connectivity[bone_tail_joint[b]] == bone_head_joint[b]`` for every bone without conflict.
    """
    heads = np.asarray(heads, dtype=np.float32).reshape(-1, 3)
    tails = np.asarray(tails, dtype=np.float32).reshape(-1, 3)
    n_bones = heads.shape[0]
    joints, inverse = merge_points(np.concatenate([heads, tails], axis=0), tolerance)
    head_joint = inverse[:n_bones]
    tail_joint = inverse[n_bones:]
    k = joints.shape[0]

    connectivity = np.full(k, -1, dtype=np.int64)
    valid = head_joint != tail_joint
    # First bone (in bone order) to claim a tail joint wins: assign in reverse so earlier bones overwrite.
    order = np.flatnonzero(valid)[::-1]
    connectivity[tail_joint[order]] = head_joint[order]
    # A bone conflicts when another bone already owns its tail joint with a different head.
    owner_head = connectivity[tail_joint]
    conflicts = int(np.count_nonzero(~valid) + np.count_nonzero(valid & (owner_head != head_joint)))

    if parents is not None and link_children and n_bones:
        parents = np.asarray(parents, dtype=np.int64).reshape(-1)
        child = np.flatnonzero(parents >= 0)
        free = connectivity[head_joint[child]] == -1
        child = child[free]
        target = tail_joint[parents[child]]
        # One link per free joint (the first child in bone order decides), and never one that closes
        # a loop: a child whose head coincides with its parent's head, or any ancestor's, is already
        # above its parent's tail.
        for joint, link in zip(head_joint[child].tolist(), target.tolist()):  # free children only (few)
            if connectivity[joint] == -1 and not _is_above(connectivity, joint, link):
                connectivity[joint] = link

    roots = connectivity == -1
    connectivity[roots] = np.flatnonzero(roots)
    connectivity = connectivity.astype(np.int32)
    return JointGraph(
        joints=joints.astype(np.float32),
        connectivity=connectivity,
        bone_head_joint=head_joint.astype(np.int32),
        bone_tail_joint=tail_joint.astype(np.int32),
        conflicts=conflicts,
        is_forest=_reaches_root(connectivity.astype(np.int64)),
    )


def bone_joint_indices(
    heads: np.ndarray,
    tails: np.ndarray,
    joints: np.ndarray,
    tolerance: float = JOINT_MERGE_TOLERANCE,
) -> tuple[np.ndarray, np.ndarray]:
    """Index of the joint at each bone's head and tail.

    Parameters
    ----------
    heads, tails : (B, 3) float
    joints : (K, 3) float
        A joint set, e.g. `JointGraph.joints`.
    tolerance : float
        Largest accepted distance between a bone end and its joint.

    Returns
    -------
    head_index, tail_index : (B,) int32
        Nearest joint within ``tolerance``; -1 where no joint is that close.
    """
    joints = np.asarray(joints, dtype=np.float64).reshape(-1, 3)
    ends = np.concatenate(
        [np.asarray(heads, np.float64).reshape(-1, 3), np.asarray(tails, np.float64).reshape(-1, 3)]
    )
    n_bones = ends.shape[0] // 2
    if joints.shape[0] == 0:
        missing = np.full(n_bones, -1, dtype=np.int32)
        return missing, missing.copy()
    distance, index = cKDTree(joints).query(ends, k=1, distance_upper_bound=tolerance * (1 + 1e-9))
    index = np.where(np.isfinite(distance), index, -1).astype(np.int32)
    return index[:n_bones], index[n_bones:]


def connectivity_matrix(connectivity: np.ndarray) -> np.ndarray:
    """The paper's (K, K) matrix ``C``: ``C[connectivity[j], j] = 1``; roots on the diagonal.

    Parameters
    ----------
    connectivity : (K,) int

    Returns
    -------
    (K, K) uint8, every column sums to exactly 1.
    """
    connectivity = np.asarray(connectivity, dtype=np.int64)
    k = connectivity.shape[0]
    matrix = np.zeros((k, k), dtype=np.uint8)
    matrix[connectivity, np.arange(k)] = 1
    return matrix


def connectivity_from_matrix(matrix: np.ndarray) -> np.ndarray:
    """Column argmax of a (K, K) connectivity (or score) matrix: (K,) int32 head joint per joint."""
    return np.asarray(matrix).argmax(axis=0).astype(np.int32)
