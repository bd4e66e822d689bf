"""Clustering of raw joint predictions into the final joints (paper §4.2: DBSCAN, Ester et al. 1996).

The joint head always predicts a fixed number of raw joints (the paper's K_pred = 96); several land on
the same true joint. DBSCAN groups them and each cluster's mean becomes one output joint, so the
output count adapts to the shape. numpy + scipy only (scikit-learn is not a dependency).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

#: Neighborhood radius and core size of the authors' inference code (normalized [-1, 1] space).
CLUSTER_EPS = 0.03
CLUSTER_MIN_SAMPLES = 1


def dbscan_labels(points: np.ndarray, eps: float = CLUSTER_EPS,
                  min_samples: int = CLUSTER_MIN_SAMPLES) -> np.ndarray:
    """DBSCAN cluster label of each point, -1 for noise.

    points : (K, 3) float. A point is a core point when at least ``min_samples`` points (itself
    included) lie within ``eps``; clusters are the connected groups of core points, and a non-core
    point within ``eps`` of a core point joins that core's cluster (the first such core, by index).
    Returns (K,) int64 labels numbered by first appearance.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    count = len(points)
    if count == 0:
        return np.zeros(0, dtype=np.int64)
    pairs = cKDTree(points).query_pairs(eps, output_type="ndarray")  # (P, 2), i < j, distance <= eps
    neighbor_counts = 1 + np.bincount(pairs.ravel(), minlength=count)
    core = neighbor_counts >= min_samples

    core_pairs = pairs[core[pairs[:, 0]] & core[pairs[:, 1]]]
    graph = coo_matrix((np.ones(len(core_pairs)), (core_pairs[:, 0], core_pairs[:, 1])), shape=(count, count))
    _, component = connected_components(graph, directed=False)

    labels = np.full(count, -1, dtype=np.int64)
    labels[core] = component[core]
    # Border points: reachable from a core point without being one.
    for a, b in pairs[core[pairs[:, 0]] != core[pairs[:, 1]]]:
        border, anchor = (b, a) if core[a] else (a, b)
        if labels[border] == -1:
            labels[border] = component[anchor]
    return _renumber(labels)


def _renumber(labels: np.ndarray) -> np.ndarray:
    """Labels 0, 1, ... in order of first appearance; noise stays -1."""
    out = np.full_like(labels, -1)
    mapping: dict[int, int] = {}
    for i, label in enumerate(labels):
        if label >= 0:
            out[i] = mapping.setdefault(int(label), len(mapping))
    return out


def cluster_joints(raw_joints: np.ndarray, eps: float = CLUSTER_EPS,
                   min_samples: int = CLUSTER_MIN_SAMPLES) -> np.ndarray:
    """(C, 3) float32 cluster centers (means) of raw joint predictions (K, 3), in label order.

    When every point is noise (only possible with ``min_samples > 1``) the raw joints are returned
    unchanged, so a prediction is never empty.
    """
    raw_joints = np.asarray(raw_joints, dtype=np.float64).reshape(-1, 3)
    labels = dbscan_labels(raw_joints, eps, min_samples)
    if labels.max(initial=-1) < 0:
        return raw_joints.astype(np.float32)
    clustered = labels >= 0
    count = labels.max() + 1
    sums = np.zeros((count, 3))
    np.add.at(sums, labels[clustered], raw_joints[clustered])
    sizes = np.bincount(labels[clustered], minlength=count)
    return (sums / sizes[:, None]).astype(np.float32)
