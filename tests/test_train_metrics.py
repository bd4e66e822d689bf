"""The paper's metrics, the joint clustering and the baselines, against values computed by hand.

No torch needed: these modules are numpy only, and the last test proves they import without torch.
"""

import math
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from conftest import REPO

from anymate_data.train.baselines import (
    MeanSkeleton,
    nearest_bone_weights,
    point_segment_distances,
    uniform_weights,
)
from anymate_data.train.clustering import cluster_joints, dbscan_labels
from anymate_data.train.metrics import (
    ALL_KEYS,
    CE_EPSILON,
    MetricAccumulator,
    bone_pairs,
    connectivity_from_matrix,
    connectivity_metrics,
    connectivity_precision_recall,
    joint_chamfer_distance,
    joint_earth_movers_distance,
    joint_metrics,
    joint_precision_recall,
    skin_cosine_similarity,
    skin_cross_entropy,
    skin_mean_absolute_error,
    skin_precision_recall,
    skinning_metrics,
)


def on_x(*xs):
    """Joints on the x axis: (K, 3)."""
    return np.array([[x, 0.0, 0.0] for x in xs])


# --- joints -------------------------------------------------------------------------------------

def test_chamfer_is_the_sum_of_both_mean_squared_nearest_distances():
    # pred {0, 1}, gt {0}: pred side (0 + 1) / 2, gt side 0.
    assert joint_chamfer_distance(on_x(0, 1), on_x(0)) == pytest.approx(0.5)
    # pred {0}, gt {0.1, 0.3}: pred side 0.1^2, gt side (0.1^2 + 0.3^2) / 2.
    assert joint_chamfer_distance(on_x(0), on_x(0.1, 0.3)) == pytest.approx(0.01 + 0.05)
    assert joint_chamfer_distance(on_x(0, 2), on_x(0, 2)) == 0.0


def test_emd_is_the_optimal_transport_cost_with_uniform_masses():
    # pred {0, 1}, gt {0}: each pred joint sends its mass 1/2 to the one GT joint: 1/2 * 0 + 1/2 * 1.
    assert joint_earth_movers_distance(on_x(0, 1), on_x(0)) == pytest.approx(0.5)
    # Equal sizes: the best matching 0->0.1, 2->2.2, mean squared distance (0.01 + 0.04) / 2.
    assert joint_earth_movers_distance(on_x(0, 2), on_x(0.1, 2.2)) == pytest.approx(0.025)
    # pred {0, 3} (mass 1/2 each), gt {0, 1, 3} (mass 1/3 each): 0 sends 1/3 to 0 and 1/6 to 1 (d=1),
    # 3 sends 1/3 to 3 and 1/6 to 1 (d=4): cost 1/6 + 4/6. A nearest-neighbour assignment could not
    # split the middle joint's mass this way.
    assert joint_earth_movers_distance(on_x(0, 3), on_x(0, 1, 3)) == pytest.approx(5 / 6)


def test_emd_does_not_reward_repeating_predictions():
    # Why the text's extra 1 / K_pred is left out: with it, ten copies of each joint would score 10x
    # better. As a transport cost, copies change nothing.
    rng = np.random.default_rng(0)
    predicted, truth = rng.random((5, 3)), rng.random((8, 3))
    assert joint_earth_movers_distance(np.repeat(predicted, 10, axis=0), truth) == pytest.approx(
        joint_earth_movers_distance(predicted, truth))


def test_joint_precision_and_recall_count_nearest_distances_below_the_threshold():
    # pred nearest-GT distances 0, 0.04, 0.5 -> 2 of 3 under 0.05; GT nearest-pred 0, 0.46 -> 1 of 2.
    precision, recall = joint_precision_recall(on_x(0, 0.04, 1.0), on_x(0, 0.5))
    assert (precision, recall) == (pytest.approx(2 / 3), 0.5)
    # The threshold is strict: a joint exactly 0.05 away is not a hit; 0.0499 is.
    assert joint_precision_recall(on_x(0.05), on_x(0.0)) == (0.0, 0.0)
    assert joint_precision_recall(on_x(0.0499), on_x(0.0)) == (1.0, 1.0)


def test_joint_metrics_have_the_product_keys():
    values = joint_metrics(on_x(0, 1), on_x(0))
    assert set(values) == {"joint_cd", "joint_emd", "joint_precision", "joint_recall"}
    assert values["joint_precision"] == 0.5 and values["joint_recall"] == 1.0


# --- connectivity -------------------------------------------------------------------------------

def test_connectivity_pairs_leave_roots_out():
    # joint 0 is a root; 1 hangs from 0; 2 and 3 hang from 1.
    assert bone_pairs([0, 0, 1, 1]) == {(0, 1), (1, 2), (1, 3)}


def test_connectivity_precision_recall_by_hand():
    truth = [0, 0, 1, 1]
    # predicted bones (0,1), (1,2), (2,3): two of three are right, both ways.
    assert connectivity_precision_recall([0, 0, 1, 2], truth) == (pytest.approx(2 / 3), pytest.approx(2 / 3))
    # joint 2 predicted as a root: bones (0,1), (1,3), both right, one GT bone missed.
    assert connectivity_precision_recall([0, 0, 2, 1], truth) == (1.0, pytest.approx(2 / 3))
    # a reversed bone is wrong: (1,0) instead of (0,1).
    assert connectivity_precision_recall([1, 1, 1, 1], truth) == (pytest.approx(2 / 3), pytest.approx(2 / 3))
    # all roots: no predicted pairs -> precision 0, recall 0.
    assert connectivity_metrics([0, 1, 2, 3], truth) == {"conn_precision": 0.0, "conn_recall": 0.0}


def test_column_argmax_of_the_matrix_gives_each_joints_head():
    # C[i, j] scores a bone from head i to tail j; the diagonal marks roots.
    matrix = np.array([[0.9, 0.8, 0.1],
                       [0.0, 0.1, 0.7],
                       [0.1, 0.0, 0.2]])
    assert connectivity_from_matrix(matrix).tolist() == [0, 0, 1]


# --- skinning -----------------------------------------------------------------------------------

PRED = np.array([[0.5, 0.5], [1.0, 0.0]])
TRUTH = np.array([[1.0, 0.0], [0.0, 1.0]])


def test_skin_cosine_is_the_mean_over_points():
    # row 0: 0.5 / (sqrt(0.5) * 1) = 1/sqrt(2); row 1: 0.
    assert skin_cosine_similarity(PRED, TRUTH) == pytest.approx(1 / math.sqrt(2) / 2)
    assert skin_cosine_similarity(TRUTH, TRUTH) == pytest.approx(1.0)


def test_skin_mae_averages_over_points_and_bones():
    # |0.5-1| + |0.5-0| + |1-0| + |0-1| = 3 over N*B = 4 entries.
    assert skin_mean_absolute_error(PRED, TRUTH) == pytest.approx(0.75)


def test_skin_cross_entropy_averages_over_points_and_bones():
    pred = np.array([[0.25, 0.75], [0.5, 0.5]])
    truth = np.array([[0.0, 1.0], [1.0, 0.0]])
    expected = (-math.log(0.75 + CE_EPSILON) - math.log(0.5 + CE_EPSILON)) / 4
    assert skin_cross_entropy(pred, truth) == pytest.approx(expected)
    # A zero predicted weight where the truth has weight costs -log(epsilon), not infinity.
    expected = (-math.log(0.5 + CE_EPSILON) - math.log(CE_EPSILON)) / 4
    assert skin_cross_entropy(PRED, TRUTH) == pytest.approx(expected)


def test_skin_precision_recall_per_point_then_averaged():
    # point 0: predicted {0, 1}, true {0} -> precision 1/2, recall 1; point 1: predicted {0},
    # true {1} -> 0 and 0. Means: 1/4 and 1/2.
    assert skin_precision_recall(PRED, TRUTH) == (pytest.approx(0.25), pytest.approx(0.5))
    # The threshold is strict: weights of exactly 0.05 (float64 uniform over 20 bones) influence
    # nothing, so precision is 0 and every true influence is missed.
    truth = np.eye(20)[:3]
    assert skin_precision_recall(np.full((3, 20), 0.05), truth) == (0.0, 0.0)
    # Uniform over 25 bones (0.04 each): the same; over 10 bones (0.1): every bone counts.
    assert skin_precision_recall(uniform_weights(3, 25), np.eye(25)[:3]) == (0.0, 0.0)
    assert skin_precision_recall(uniform_weights(3, 10), np.eye(10)[:3]) == (pytest.approx(0.1), 1.0)


def test_skinning_metrics_have_the_product_keys():
    keys = {"skin_ce", "skin_cos", "skin_mae", "skin_precision", "skin_recall"}
    assert set(skinning_metrics(PRED, TRUTH)) == keys


def test_accumulator_averages_per_sample_values_in_product_order():
    accumulator = MetricAccumulator()
    accumulator.add({"skin_cos": 0.5, "joint_cd": 1.0})
    accumulator.add({"skin_cos": 1.0, "joint_cd": 3.0})
    means = accumulator.means()
    assert means == {"joint_cd": 2.0, "skin_cos": 0.75}
    assert list(means) == [k for k in ALL_KEYS if k in means]
    assert accumulator.samples == 2


# --- clustering ---------------------------------------------------------------------------------

def test_dbscan_chains_neighbours_within_eps_and_cluster_centers_are_means():
    raw = on_x(0.0, 0.02, 0.04, 1.0)  # 0 - 0.02 - 0.04 chain within eps 0.03; 1.0 alone
    assert dbscan_labels(raw, eps=0.03, min_samples=1).tolist() == [0, 0, 0, 1]
    np.testing.assert_allclose(cluster_joints(raw, eps=0.03), on_x(0.02, 1.0), atol=1e-7)


def test_dbscan_min_samples_makes_isolated_points_noise_and_keeps_border_points():
    raw = on_x(0.0, 0.02, 0.04, 0.065, 1.0)
    # Neighbour counts (self included): 2, 3, 3, 2, 1. With min_samples 3, cores are 0.02 and 0.04;
    # 0.0 and 0.065 are border points of that cluster; 1.0 is noise.
    assert dbscan_labels(raw, eps=0.03, min_samples=3).tolist() == [0, 0, 0, 0, -1]
    np.testing.assert_allclose(cluster_joints(raw, eps=0.03, min_samples=3), on_x(0.03125), atol=1e-6)


# --- baselines ----------------------------------------------------------------------------------

def test_point_segment_distance_and_nearest_bone():
    heads = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    tails = np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    points = np.array([[0.5, 0.2, 0.0],  # above bone 0's middle: 0.2 from it, 0.5 from bone 1
                       [1.3, 0.8, 0.0],  # beside bone 1: 0.3 from it
                       [-1.0, 0.0, 0.0]])  # beyond bone 0's head: 1.0 from it
    distances = point_segment_distances(points, heads, tails)
    np.testing.assert_allclose(distances[:, 0], [0.2, math.hypot(0.3, 0.8), 1.0], atol=1e-12)
    np.testing.assert_allclose(distances[:, 1], [0.5, 0.3, math.hypot(2.0, 0.0)], atol=1e-12)
    assert nearest_bone_weights(points, heads, tails).tolist() == [[1, 0], [0, 1], [1, 0]]
    np.testing.assert_allclose(uniform_weights(2, 4), 0.25)


def test_mean_skeleton_averages_the_most_common_joint_count():
    skeleton = MeanSkeleton()
    skeleton.add(on_x(0, 1), [0, 0])
    skeleton.add(on_x(2, 3), [0, 0])
    skeleton.add(on_x(1, 1), [1, 1])
    skeleton.add(on_x(0, 0, 0), [0, 0, 1])  # a minority joint count: ignored
    skeleton.finish()
    np.testing.assert_allclose(skeleton.joints, on_x(1, 5 / 3), atol=1e-6)
    assert skeleton.connectivity.tolist() == [0, 0]  # the most common topology of the three
    assert skeleton.num_samples == 3
    restored = MeanSkeleton.from_dict(skeleton.to_dict())
    np.testing.assert_array_equal(restored.joints, skeleton.joints)


def test_numpy_modules_import_without_torch():
    code = textwrap.dedent(
        """
        import importlib.abc, sys

        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] == "torch":
                    raise ImportError("torch blocked for this test")
                return None

        sys.meta_path.insert(0, Block())
        import anymate_data.train
        import anymate_data.train.metrics, anymate_data.train.baselines, anymate_data.train.clustering
        import anymate_data.train.sources, anymate_data.train.synthetic
        """
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=False)
    assert proc.returncode == 0, proc.stderr
