"""Tail repair: the paper's bone correction (Anymate supp. §S1.2, Fig. S1).

File formats disagree on tails (FBX and glTF store none; importers guess them), so the paper replaces
every tail by a rule on the bone tree. For a bone ``p`` with head ``h_p``, let its *child heads* be the
heads of its children that are not at ``h_p`` (within `JOINT_MERGE_TOLERANCE`), merged by position:

* one child head position ``x`` (green case): ``tail_p = x``, so the child's head *is* the parent's
  tail joint;
* two or more positions (red case): ``tail_p = h_p + d_p`` along the skinning direction ``d_p``, and
  one *extra bone* is added per child head position ``x``, from ``tail_p`` to ``x``, parented to
  ``p``. In joint space the extra bone substitutes the parent-child link of the dashed line in Fig. S1:
  ``x``'s head joint is ``tail_p``, which is the connectivity the public Anymate pipeline writes for
  this case. The children keep ``p`` as their parent bone, so weights and poses need no remapping;
  extra bones are appended after the original bones (parents still precede children), carry no
  weight and are marked ``is_extra``;
* no child head position, i.e. a leaf, or only children sitting at ``h_p`` (blue case):
  ``tail_p = h_p + d_p``.

Skinning direction (as the public pipeline's ``get_skin_direction``): ``d_p = 1.25 * (m_p - h_p)``
where ``m_p`` is the mean of the sample points weighted by their weight for bone ``p``. Fallbacks: a
bone that no point is weighted to points ``PARENT_FALLBACK_LENGTH`` along its parent's head-to-head
direction; a root, or a bone at its parent's head, or a direction shorter than `MIN_SKIN_DIRECTION`,
gets ``UP_FALLBACK`` (a tiny +Z).

Tails end unique and non-zero: two bones never share a tail joint (a joint is the tail of at most one
bone, the paper's connectivity convention), and a skinning-direction tail never lands on any bone's
head. Collisions are rare and resolved deterministically in bone order:

* two one-child bones whose children sit at the same point: the later bone takes its skinning tail
  (its child stays attached, in joint space, to the earlier bone; counted in ``links_lost``);
* a child whose head coincides with an ancestor's head (seen with IK/helper bones stacked on one
  point): linking it would make a joint cycle, so its parent takes its skinning tail (``links_lost``);
* an extra bone whose target point is already another bone's tail, or an ancestor: not added
  (``links_lost``);
* a skinning tail within tolerance of a head or an earlier tail: lengthened in steps of
  ``max(NUDGE_FRACTION * |d|, NUDGE_MIN_STEP)`` until free (``tails_nudged``).

The input tails are only compared against (``tails_moved``); the rules never read them.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import scipy.sparse

from anymate_data.geometry.joints import JOINT_MERGE_TOLERANCE, merge_points

#: The public pipeline scales the weighted mean direction by 1.25 so a leaf tail reaches past the
#: centroid of the part it moves (e.g. the top of a head, not its middle).
SKIN_DIRECTION_SCALE = 1.25
#: Length of the parent-direction fallback (normalized [-1, 1] space; the public pipeline's 0.01).
PARENT_FALLBACK_LENGTH = 0.01
#: The last-resort tail offset (the public pipeline's (0, 0, 0.001)).
UP_FALLBACK = np.array([0.0, 0.0, 0.001])
#: A weighted mean direction shorter than this falls back to `UP_FALLBACK`. The public pipeline uses
#: 1e-5; we keep 10x the joint merge tolerance so a tail can never merge with its own head.
MIN_SKIN_DIRECTION = 1e-4
#: Sum of a bone's sample weights below which it counts as carrying no weight.
MIN_WEIGHT_SUM = 1e-12
#: Colliding skinning tails are lengthened by this fraction of their length per step ...
NUDGE_FRACTION = 0.01
#: ... and by at least this much, so one step always clears the merge tolerance.
NUDGE_MIN_STEP = 4 * JOINT_MERGE_TOLERANCE

RULE_CHILD = 0  #: tail at the single child head position
RULE_BRANCH = 1  #: several child head positions: skinning direction, extra bones added
RULE_LEAF = 2  #: no child head position: skinning direction
RULE_EXTRA = 3  #: an added bone from a branch tail to one of its child heads

DIRECTION_SKIN = 0
DIRECTION_PARENT = 1
DIRECTION_UP = 2


@dataclasses.dataclass(frozen=True)
class TailRepair:
    """A skeleton with repaired tails (B' = B + extra bones).

    Attributes
    ----------
    heads, tails : (B', 3) float32
        Original bones first (same order and heads as the input), then extra bones.
    parents : (B',) int32
        Original parents unchanged; an extra bone's parent is the branch bone it starts from.
    names : (B',) str
        Original names, then ``"<parent>><child>"`` for extra bones (made unique).
    is_extra : (B',) bool
    rule : (B',) int8
        `RULE_CHILD`, `RULE_BRANCH`, `RULE_LEAF` or `RULE_EXTRA` per bone.
    direction_source : (B',) int8
        For skinning-direction tails: `DIRECTION_SKIN`, `DIRECTION_PARENT` or `DIRECTION_UP`;
        -1 for child-rule and extra bones.
    summary : dict[str, int]
        Per-asset counts: bones_in, bones_out, bones_added, tails_moved, tails_to_child,
        tails_skin_branch, tails_skin_leaf, fallback_parent, fallback_up, tails_nudged, links_lost.
    """

    heads: np.ndarray
    tails: np.ndarray
    parents: np.ndarray
    names: np.ndarray
    is_extra: np.ndarray
    rule: np.ndarray
    direction_source: np.ndarray
    summary: dict[str, int]


def as_sparse_weights(weights: Any, n_points: int, n_bones: int) -> scipy.sparse.csr_matrix:
    """Point weights as an (n_points, n_bones) float64 CSR matrix.

    ``weights`` is a dense (N, B) array, a scipy sparse matrix, or a CSR triple
    ``(indptr (N+1,), bones (nnz,), values (nnz,))`` as `sampling.SurfaceSample` stores them.
    """
    if isinstance(weights, tuple) and len(weights) == 3:
        indptr, bones, values = (np.asarray(a) for a in weights)
        matrix = scipy.sparse.csr_matrix(
            (values.astype(np.float64), bones.astype(np.int64), indptr.astype(np.int64)),
            shape=(n_points, n_bones),
        )
    elif scipy.sparse.issparse(weights):
        matrix = scipy.sparse.csr_matrix(weights, dtype=np.float64)
    else:
        matrix = scipy.sparse.csr_matrix(np.asarray(weights, dtype=np.float64).reshape(n_points, n_bones))
    if matrix.shape != (n_points, n_bones):
        raise ValueError(f"weights have shape {matrix.shape}, expected {(n_points, n_bones)}")
    return matrix


def skinning_directions(
    heads: np.ndarray,
    parents: np.ndarray,
    sample_points: np.ndarray,
    sample_weights: Any,
    scale: float = SKIN_DIRECTION_SCALE,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-bone skinning direction with the public pipeline's fallbacks.

    Parameters
    ----------
    heads : (B, 3) float
    parents : (B,) int, -1 for a root
    sample_points : (N, 3) float
        Points carrying weights (surface samples or mesh vertices).
    sample_weights : dense (N, B), scipy sparse (N, B), or CSR triple
        Non-negative weights.
    scale : float
        Multiplier of the weighted mean offset (`SKIN_DIRECTION_SCALE`).

    Returns
    -------
    directions : (B, 3) float64
        ``scale * (weighted mean of points - head)``, or a fallback; never shorter than
        `MIN_SKIN_DIRECTION`.
    source : (B,) int8
        `DIRECTION_SKIN`, `DIRECTION_PARENT` or `DIRECTION_UP`.
    """
    heads = np.asarray(heads, dtype=np.float64).reshape(-1, 3)
    parents = np.asarray(parents, dtype=np.int64).reshape(-1)
    points = np.asarray(sample_points, dtype=np.float64).reshape(-1, 3)
    n_bones = heads.shape[0]
    weights = as_sparse_weights(sample_weights, points.shape[0], n_bones)

    weight_sum = np.asarray(weights.sum(axis=0)).reshape(-1)
    weighted = np.asarray(weights.T @ points).reshape(n_bones, 3)
    has_weight = weight_sum > MIN_WEIGHT_SUM
    mean = weighted / np.where(has_weight, weight_sum, 1.0)[:, None]
    directions = scale * (mean - heads)
    source = np.full(n_bones, DIRECTION_SKIN, dtype=np.int8)

    parent_offset = heads - heads[np.maximum(parents, 0)]
    parent_length = np.linalg.norm(parent_offset, axis=1)
    use_parent = ~has_weight & (parents >= 0) & (parent_length > MIN_SKIN_DIRECTION)
    directions[use_parent] = (
        parent_offset[use_parent] / parent_length[use_parent, None] * PARENT_FALLBACK_LENGTH
    )
    source[use_parent] = DIRECTION_PARENT

    use_up = (~has_weight & ~use_parent) | (np.linalg.norm(directions, axis=1) < MIN_SKIN_DIRECTION)
    directions[use_up] = UP_FALLBACK
    source[use_up] = DIRECTION_UP
    return directions, source


def _link(joint_parent: np.ndarray, target: int, source: int) -> bool:
    """Hang head position ``target`` below head position ``source`` in the joint forest, if allowed.

    Refused when ``target`` already hangs below something (a joint is the tail of at most one bone) or
    when ``target`` is ``source`` or one of its ancestors (the joint graph would get a cycle, which
    happens when a child's head coincides with an ancestor's head).
    """
    if joint_parent[target] != -1:
        return False
    node = source
    while node != -1:  # walk up: at most the number of head positions
        if node == target:
            return False
        node = joint_parent[node]
    joint_parent[target] = source
    return True


def _unique_names(names: list[str], taken: set[str]) -> list[str]:
    out = []
    for name in names:
        candidate, suffix = name, 1
        while candidate in taken:
            candidate = f"{name}.extra{suffix}"
            suffix += 1
        taken.add(candidate)
        out.append(candidate)
    return out


def repair_tails(
    heads: np.ndarray,
    tails: np.ndarray,
    parents: np.ndarray,
    names: np.ndarray,
    sample_points: np.ndarray,
    sample_weights: Any,
    tolerance: float = JOINT_MERGE_TOLERANCE,
) -> TailRepair:
    """Replace tails by the paper's rules (module docstring) and add the extra bones they need.

    Parameters
    ----------
    heads, tails : (B, 3) float
        Rest-pose bones; ``tails`` only feeds the ``tails_moved`` count.
    parents : (B,) int
        Parent index, -1 for a root.
    names : (B,) str
        Bone names (used to name extra bones).
    sample_points : (N, 3) float
        Points carrying skinning weights (the 8192 surface samples, or the mesh vertices).
    sample_weights : dense (N, B), scipy sparse (N, B), or CSR triple ``(indptr, bones, values)``
    tolerance : float
        Distance under which two positions are one joint (`JOINT_MERGE_TOLERANCE`).

    Returns
    -------
    TailRepair
    """
    heads32 = np.asarray(heads, dtype=np.float32).reshape(-1, 3)
    heads64 = heads32.astype(np.float64)
    old_tails = np.asarray(tails, dtype=np.float64).reshape(-1, 3)
    parents = np.asarray(parents, dtype=np.int64).reshape(-1)
    names = [str(n) for n in np.asarray(names).reshape(-1)]
    n_bones = heads32.shape[0]
    if not (parents.shape[0] == old_tails.shape[0] == len(names) == n_bones):
        raise ValueError("heads, tails, parents and names must have one entry per bone")

    # --- classify each bone by the distinct head positions of its children -----------------------
    _, head_label = merge_points(heads64, tolerance)
    child = np.flatnonzero(parents >= 0)
    child = child[head_label[child] != head_label[parents[child]]]
    # Distinct (parent, child position) pairs; keep the first child (lowest index) per pair.
    pair_key = parents[child] * n_bones + head_label[child]
    _, first = np.unique(pair_key, return_index=True)
    link_parent = parents[child[first]]
    link_child = child[first]  # a representative child bone per (parent, position)
    positions_per_bone = np.bincount(link_parent, minlength=n_bones)

    rule = np.where(
        positions_per_bone == 1, RULE_CHILD, np.where(positions_per_bone >= 2, RULE_BRANCH, RULE_LEAF)
    )
    rule = rule.astype(np.int8)

    directions, source = skinning_directions(heads64, parents, sample_points, sample_weights)
    new_tails = heads64 + directions
    links_lost = 0

    # --- one-child tails: the child's head, unless that point already ends a bone or is an ancestor --
    # ``joint_parent`` is the joint forest restricted to head positions: X -> the head position it hangs
    # from (through a one-child tail, or an extra bone whose fresh start point is collapsed away).
    joint_parent = np.full(int(head_label.max()) + 1 if n_bones else 0, -1, dtype=np.int64)
    single = rule[link_parent] == RULE_CHILD
    child_tail_bone = link_parent[single]
    child_tail_source = link_child[single]
    order = np.argsort(child_tail_bone, kind="stable")
    child_tail_bone, child_tail_source = child_tail_bone[order], child_tail_source[order]
    claims = np.zeros(child_tail_bone.size, dtype=bool)
    for i, (bone, source_child) in enumerate(zip(child_tail_bone.tolist(), child_tail_source.tolist())):
        if _link(joint_parent, int(head_label[source_child]), int(head_label[bone])):
            claims[i] = True
    new_tails[child_tail_bone[claims]] = heads64[child_tail_source[claims]]
    demoted = child_tail_bone[~claims]
    rule[demoted] = RULE_LEAF
    links_lost += int(demoted.size)

    # --- skinning tails must land on no head and no earlier tail --------------------------------
    skin_bones = np.flatnonzero(rule != RULE_CHILD)
    occupied = [heads64, new_tails[rule == RULE_CHILD]]
    nudged = 0
    for b in skin_bones:  # loop over bones (B < 64 by the filter); each check is vectorized
        taken = np.concatenate(occupied)
        length = np.linalg.norm(directions[b])
        step = max(NUDGE_FRACTION * length, NUDGE_MIN_STEP) / length
        k = 0
        tail = new_tails[b]
        # 2x margin: the float32 cast of the output must still keep them apart.
        while np.any(np.linalg.norm(taken - tail, axis=1) <= 2.0 * tolerance):
            k += 1
            tail = heads64[b] + directions[b] * (1.0 + k * step)
        nudged += int(k > 0)
        new_tails[b] = tail
        occupied.append(tail[None, :])

    # --- extra bones from each branch tail to each of its child head positions -------------------
    branch = rule[link_parent] == RULE_BRANCH
    extra_parent = link_parent[branch]
    extra_child = link_child[branch]
    order = np.lexsort((extra_child, extra_parent))
    extra_parent, extra_child = extra_parent[order], extra_child[order]
    keep = np.zeros(extra_parent.size, dtype=bool)
    for i, (parent, child_bone) in enumerate(zip(extra_parent.tolist(), extra_child.tolist())):  # few
        keep[i] = _link(joint_parent, int(head_label[child_bone]), int(head_label[parent]))
    links_lost += int(np.count_nonzero(~keep))
    extra_parent, extra_child = extra_parent[keep], extra_child[keep]

    extra_heads = new_tails[extra_parent].astype(np.float32)
    extra_tails = heads32[extra_child]
    extra_names = _unique_names(
        [f"{names[p]}>{names[c]}" for p, c in zip(extra_parent, extra_child)], set(names)
    )
    n_extra = int(extra_parent.size)

    out_tails = new_tails.astype(np.float32)
    # One-child tails are the child's head bit-for-bit, so joints merge exactly.
    out_tails[child_tail_bone[claims]] = heads32[child_tail_source[claims]]
    moved = np.linalg.norm(out_tails.astype(np.float64) - old_tails, axis=1) > tolerance

    skin = rule != RULE_CHILD
    direction_source = np.where(skin, source, -1).astype(np.int8)
    summary = {
        "bones_in": n_bones,
        "bones_out": n_bones + n_extra,
        "bones_added": n_extra,
        "tails_moved": int(np.count_nonzero(moved)),
        "tails_to_child": int(np.count_nonzero(rule == RULE_CHILD)),
        "tails_skin_branch": int(np.count_nonzero(rule == RULE_BRANCH)),
        "tails_skin_leaf": int(np.count_nonzero(rule == RULE_LEAF)),
        "fallback_parent": int(np.count_nonzero(skin & (source == DIRECTION_PARENT))),
        "fallback_up": int(np.count_nonzero(skin & (source == DIRECTION_UP))),
        "tails_nudged": nudged,
        "links_lost": links_lost,
    }
    return TailRepair(
        heads=np.concatenate([heads32, extra_heads]),
        tails=np.concatenate([out_tails, extra_tails]),
        parents=np.concatenate([parents, extra_parent]).astype(np.int32),
        names=np.asarray(names + extra_names, dtype=np.str_),
        is_extra=np.concatenate([np.zeros(n_bones, bool), np.ones(n_extra, bool)]),
        rule=np.concatenate([rule, np.full(n_extra, RULE_EXTRA, np.int8)]),
        direction_source=np.concatenate([direction_source, np.full(n_extra, -1, np.int8)]),
        summary=summary,
    )
