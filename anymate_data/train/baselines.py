"""Trivial baselines the reference model must beat, numpy only.

* mean skeleton (joints): the same joints for every shape, averaged over the training skeletons;
* uniform weights (skinning): every bone gets 1 / B at every point;
* nearest bone (skinning): weight 1 on the bone whose segment is closest to the point.

Like the model's skinning head, the skinning baselines are given the GT bones (the paper scores each
module on GT inputs).
"""

from __future__ import annotations

from collections import Counter

import numpy as np


def point_segment_distances(points: np.ndarray, heads: np.ndarray, tails: np.ndarray) -> np.ndarray:
    """(N, B) Euclidean distance from each point (N, 3) to each bone segment from heads (B, 3) to
    tails (B, 3). A zero-length bone is a point."""
    points = np.asarray(points, dtype=np.float64)
    heads = np.asarray(heads, dtype=np.float64)
    axis = np.asarray(tails, dtype=np.float64) - heads  # (B, 3)
    length2 = np.einsum("bd,bd->b", axis, axis)
    offset = points[:, None, :] - heads[None, :, :]  # (N, B, 3)
    along = np.einsum("nbd,bd->nb", offset, axis) / np.where(length2 > 0, length2, 1.0)
    nearest = heads[None] + np.clip(along, 0.0, 1.0)[..., None] * axis[None]
    return np.linalg.norm(points[:, None, :] - nearest, axis=-1)


def uniform_weights(num_points: int, num_bones: int) -> np.ndarray:
    """(N, B) float32, every entry 1 / B."""
    return np.full((num_points, num_bones), 1.0 / num_bones, dtype=np.float32)


def nearest_bone_weights(points: np.ndarray, heads: np.ndarray, tails: np.ndarray) -> np.ndarray:
    """(N, B) float32 one-hot rows: the bone whose segment is nearest to each point (the first one
    on a tie)."""
    distances = point_segment_distances(points, heads, tails)
    weights = np.zeros(distances.shape, dtype=np.float32)
    weights[np.arange(len(distances)), distances.argmin(axis=1)] = 1.0
    return weights


class MeanSkeleton:
    """The training skeletons' mean, joint by joint, among those with the most common joint count.

    Joints are averaged by index in the order the shards give them (bone 0's head first, then bone
    order), which lines up skeletons that share a topology; its connectivity is the most common one
    among them. Fit in one streaming pass: `add` each training skeleton, then `finish`.
    """

    def __init__(self) -> None:
        self._sums: dict[int, np.ndarray] = {}
        self._counts: Counter[int] = Counter()
        self._topologies: dict[int, Counter] = {}
        self.joints: np.ndarray | None = None
        self.connectivity: np.ndarray | None = None
        self.num_samples = 0

    def add(self, joints: np.ndarray, connectivity: np.ndarray) -> None:
        """joints (J, 3), connectivity (J,) of one training sample."""
        joints = np.asarray(joints, dtype=np.float64).reshape(-1, 3)
        count = len(joints)
        self._sums[count] = self._sums.get(count, 0.0) + joints
        self._counts[count] += 1
        self._topologies.setdefault(count, Counter())[tuple(int(c) for c in connectivity)] += 1

    @property
    def rows_seen(self) -> int:
        """How many skeletons were added (of every joint count)."""
        return sum(self._counts.values())

    def finish(self) -> MeanSkeleton:
        if not self._counts:
            raise ValueError("the mean skeleton needs at least one training skeleton")
        # The most common joint count; ties go to the smaller count, so the result is deterministic.
        count = min(self._counts, key=lambda c: (-self._counts[c], c))
        self.joints = (self._sums[count] / self._counts[count]).astype(np.float32)
        topologies = self._topologies[count]
        self.connectivity = np.asarray(min(topologies, key=lambda t: (-topologies[t], t)), dtype=np.int64)
        self.num_samples = self._counts[count]
        return self

    def to_dict(self) -> dict:
        """Plain lists (stored in the checkpoint, which holds no numpy objects)."""
        return {"joints": self.joints.tolist(), "connectivity": self.connectivity.tolist(),
                "num_samples": self.num_samples}

    @classmethod
    def from_dict(cls, data: dict) -> MeanSkeleton:
        skeleton = cls()
        skeleton.joints = np.asarray(data["joints"], dtype=np.float32).reshape(-1, 3)
        skeleton.connectivity = np.asarray(data["connectivity"], dtype=np.int64)
        skeleton.num_samples = int(data["num_samples"])
        return skeleton
