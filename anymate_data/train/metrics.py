"""The paper's evaluation metrics (Anymate supp. "Additional Technical Details"), numpy only.

Every function scores one sample; `MetricAccumulator` averages the per-sample values over a data set
(the paper reports means over test instances). The definitions follow the supplementary text
equation by equation; where the text is terse, the reading chosen is stated in the docstring.

The supplementary text and the authors' public evaluation code differ in normalization, and the
magnitudes in the paper's tables fit the code's conventions. For comparing against those tables,
know that the code uses Euclidean (not squared) distances and ``0.5 * (mean + mean)`` for CD,
Point-Cloud-Utils' Sinkhorn EMD on Euclidean distances, a joint threshold of 0.1, ``>=`` for the
skinning threshold, and a CE summed (not averaged) over bones. We implement the text, with one
exception argued in `joint_earth_movers_distance` (a stray ``1 / K_pred``).

Shapes: joints (K, 3) float, connectivity (K,) int (head joint of each joint, itself for a root),
weights (N, B) float (rows sum to 1).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linprog
from scipy.sparse import coo_matrix

#: Joint precision / recall threshold (supp.: "The threshold is set to 0.05 here"), normalized space.
JOINT_THRESHOLD = 0.05
#: A bone "influences" a point when its weight exceeds this (supp., skinning precision / recall).
SKIN_THRESHOLD = 0.05
#: Added inside the CE's logarithm so that a zero predicted weight (the nearest-bone baseline's)
#: costs a large finite amount instead of infinity; the authors' code uses the same 1e-6.
CE_EPSILON = 1e-6

JOINT_KEYS = ("joint_cd", "joint_emd", "joint_precision", "joint_recall")
CONNECTIVITY_KEYS = ("conn_precision", "conn_recall")
SKINNING_KEYS = ("skin_ce", "skin_cos", "skin_mae", "skin_precision", "skin_recall")
ALL_KEYS = JOINT_KEYS + CONNECTIVITY_KEYS + SKINNING_KEYS


def _points(array) -> np.ndarray:
    points = np.asarray(array, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        raise ValueError("a joint set must hold at least one joint")
    return points


def squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P, Q) squared Euclidean distances between a (P, 3) and b (Q, 3)."""
    diff = a[:, None, :] - b[None, :, :]
    return np.einsum("pqd,pqd->pq", diff, diff)


# --- joints -------------------------------------------------------------------------------------

def joint_chamfer_distance(predicted, ground_truth) -> float:
    """Supp. Eq. (S1): mean squared distance from each predicted joint to its nearest GT joint, plus
    the mean squared distance from each GT joint to its nearest predicted joint.

    predicted (K_pred, 3), ground_truth (K_gt, 3).
    """
    d = squared_distances(_points(predicted), _points(ground_truth))
    return float(d.min(axis=1).mean() + d.min(axis=0).mean())


def joint_earth_movers_distance(predicted, ground_truth) -> float:
    """Supp. Eq. (S2-S3): the optimal transport cost ``min_f sum_ij d_ij f_ij`` with
    ``d_ij = ||J_pred_i - J_gt_j||^2`` and flows ``f_ij >= 0`` whose column sums are ``1 / K_gt`` and
    row sums ``1 / K_pred`` (so the total flow is 1). For equal set sizes this is the mean squared
    distance of the best one-to-one matching.

    The text also writes a factor ``1 / K_pred`` in front of the sum. We leave it out: the flows
    already carry the normalization (the factor is what the equal-size, 0/1-flow form needs), and
    with it the score would fall when a prediction is repeated (k copies of every joint divide it by
    k), the paper's tables could not show EMD above CD in every row as they do, and it would differ
    from the Point-Cloud-Utils EMD the text says was used. Solved exactly as a linear program (HiGHS),
    so unequal set sizes split a joint's mass across several partners.
    """
    pred, gt = _points(predicted), _points(ground_truth)
    k_pred, k_gt = len(pred), len(gt)
    cost = squared_distances(pred, gt).ravel()  # f is flattened row-major: f[i * k_gt + j]
    flow_index = np.arange(k_pred * k_gt)
    rows = np.concatenate([flow_index // k_gt, k_pred + flow_index % k_gt])
    equalities = coo_matrix((np.ones(2 * len(flow_index)), (rows, np.tile(flow_index, 2))),
                            shape=(k_pred + k_gt, k_pred * k_gt)).tocsr()
    marginals = np.concatenate([np.full(k_pred, 1.0 / k_pred), np.full(k_gt, 1.0 / k_gt)])
    solution = linprog(cost, A_eq=equalities, b_eq=marginals, bounds=(0, None), method="highs")
    if not solution.success:  # a transport problem with these marginals is always feasible
        raise RuntimeError(f"EMD linear program failed: {solution.message}")
    return float(solution.fun)


def joint_precision_recall(predicted, ground_truth,
                           threshold: float = JOINT_THRESHOLD) -> tuple[float, float]:
    """Supp. §"Joint Prediction": precision = share of predicted joints whose nearest GT joint is
    closer than ``threshold`` (Euclidean, strict); recall = share of GT joints whose nearest predicted
    joint is closer than ``threshold``."""
    distance = np.sqrt(squared_distances(_points(predicted), _points(ground_truth)))
    precision = float(np.mean(distance.min(axis=1) < threshold))
    recall = float(np.mean(distance.min(axis=0) < threshold))
    return precision, recall


def joint_metrics(predicted, ground_truth) -> dict[str, float]:
    """joint_cd, joint_emd, joint_precision, joint_recall of one sample."""
    precision, recall = joint_precision_recall(predicted, ground_truth)
    return {
        "joint_cd": joint_chamfer_distance(predicted, ground_truth),
        "joint_emd": joint_earth_movers_distance(predicted, ground_truth),
        "joint_precision": precision,
        "joint_recall": recall,
    }


# --- connectivity -------------------------------------------------------------------------------

def connectivity_from_matrix(matrix) -> np.ndarray:
    """(K,) head joint of each joint: the column argmax of a (K, K) connectivity matrix whose entry
    [i, j] scores "a bone goes from head joint i to tail joint j" (paper §4.3)."""
    return np.asarray(matrix).argmax(axis=0)


def bone_pairs(connectivity) -> set[tuple[int, int]]:
    """The (head joint, tail joint) pairs that a connectivity vector describes. A root (a joint that
    is its own head) is no pair: it is the diagonal convention for "no bone ends here"."""
    connectivity = np.asarray(connectivity).ravel()
    return {(int(head), int(tail)) for tail, head in enumerate(connectivity) if head != tail}


def connectivity_precision_recall(predicted, ground_truth) -> tuple[float, float]:
    """Supp. §"Connectivity Prediction": precision = correctly predicted pairs / predicted pairs,
    recall = correctly predicted pairs / GT pairs, over the same joint set (the paper scores this
    module with GT joints as its input).

    A pair is a directed (head, tail) bone; it is correct when the GT has the same bone in the same
    direction. A prediction of roots only has no pairs; its precision counts as 0.
    """
    if len(np.ravel(predicted)) != len(np.ravel(ground_truth)):
        raise ValueError("connectivity vectors must cover the same joints")
    predicted_pairs, true_pairs = bone_pairs(predicted), bone_pairs(ground_truth)
    correct = len(predicted_pairs & true_pairs)
    precision = correct / len(predicted_pairs) if predicted_pairs else 0.0
    recall = correct / len(true_pairs) if true_pairs else 0.0
    return float(precision), float(recall)


def connectivity_metrics(predicted, ground_truth) -> dict[str, float]:
    precision, recall = connectivity_precision_recall(predicted, ground_truth)
    return {"conn_precision": precision, "conn_recall": recall}


# --- skinning -----------------------------------------------------------------------------------

def _weights(predicted, ground_truth) -> tuple[np.ndarray, np.ndarray]:
    pred = np.asarray(predicted, dtype=np.float64)
    gt = np.asarray(ground_truth, dtype=np.float64)
    if pred.shape != gt.shape or pred.ndim != 2:
        raise ValueError(f"weights must be two (N, B) arrays of one shape, got {pred.shape} and {gt.shape}")
    return pred, gt


def skin_cross_entropy(predicted, ground_truth) -> float:
    """Supp. Eq. (S6): ``1 / (N * K) * sum_ij -w_ij * log(w_pred_ij)``, averaged over points and bones,
    with `CE_EPSILON` inside the logarithm."""
    pred, gt = _weights(predicted, ground_truth)
    return float(np.mean(-gt * np.log(pred + CE_EPSILON)))


def skin_cosine_similarity(predicted, ground_truth) -> float:
    """Mean over points of cos(W_pred_i, W_gt_i); the training loss (Eq. S4) is 1 minus this. A point
    whose predicted row is all zero has similarity 0."""
    pred, gt = _weights(predicted, ground_truth)
    norms = np.linalg.norm(pred, axis=1) * np.linalg.norm(gt, axis=1)
    dots = np.sum(pred * gt, axis=1)
    return float(np.mean(np.divide(dots, norms, out=np.zeros_like(dots), where=norms > 0)))


def skin_mean_absolute_error(predicted, ground_truth) -> float:
    """Supp. Eq. (S5): mean of |w_pred_ij - w_ij| over points and bones."""
    pred, gt = _weights(predicted, ground_truth)
    return float(np.mean(np.abs(pred - gt)))


def skin_precision_recall(predicted, ground_truth, threshold: float = SKIN_THRESHOLD) -> tuple[float, float]:
    """Supp. §"Skinning Weight Prediction": the bones that "influence" a point are those whose weight
    exceeds ``threshold`` (strict). Per point, precision = |pred ∩ gt| / |pred| and recall =
    |pred ∩ gt| / |gt| over those sets; both are averaged over all points, a point with an empty
    denominator set counting 0 (as the authors' code does)."""
    pred, gt = _weights(predicted, ground_truth)
    pred_influence, gt_influence = pred > threshold, gt > threshold
    both = np.sum(pred_influence & gt_influence, axis=1).astype(np.float64)
    n_pred, n_gt = pred_influence.sum(axis=1), gt_influence.sum(axis=1)
    precision = np.divide(both, n_pred, out=np.zeros_like(both), where=n_pred > 0)
    recall = np.divide(both, n_gt, out=np.zeros_like(both), where=n_gt > 0)
    return float(precision.mean()), float(recall.mean())


def skinning_metrics(predicted, ground_truth) -> dict[str, float]:
    precision, recall = skin_precision_recall(predicted, ground_truth)
    return {
        "skin_ce": skin_cross_entropy(predicted, ground_truth),
        "skin_cos": skin_cosine_similarity(predicted, ground_truth),
        "skin_mae": skin_mean_absolute_error(predicted, ground_truth),
        "skin_precision": precision,
        "skin_recall": recall,
    }


class MetricAccumulator:
    """Means of per-sample metrics: ``add`` one sample's dict at a time, ``means`` at the end."""

    def __init__(self) -> None:
        self._sums: dict[str, float] = {}
        self._counts: dict[str, int] = {}

    def add(self, values: dict[str, float]) -> None:
        for key, value in values.items():
            self._sums[key] = self._sums.get(key, 0.0) + float(value)
            self._counts[key] = self._counts.get(key, 0) + 1

    def means(self) -> dict[str, float]:
        """Metric name -> mean over the samples that reported it, in `ALL_KEYS` order."""
        order = {key: i for i, key in enumerate(ALL_KEYS)}
        keys = sorted(self._sums, key=lambda k: (order.get(k, len(order)), k))
        return {key: self._sums[key] / self._counts[key] for key in keys}

    @property
    def samples(self) -> int:
        return max(self._counts.values(), default=0)
