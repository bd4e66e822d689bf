"""Joints and the paper's connectivity convention (column argmax; roots on the diagonal)."""

import numpy as np

from anymate_data.geometry import joints


def test_three_bone_chain_has_four_joints_in_a_line():
    heads = np.array([[0, 0, 0], [0, 0, 1], [0, 0, 2]], np.float32)
    tails = np.array([[0, 0, 1], [0, 0, 2], [0, 0, 3]], np.float32)
    graph = joints.joints_and_connectivity(heads, tails, [-1, 0, 1])
    np.testing.assert_array_equal(graph.joints, [[0, 0, 0], [0, 0, 1], [0, 0, 2], [0, 0, 3]])
    np.testing.assert_array_equal(graph.connectivity, [0, 0, 1, 2])
    np.testing.assert_array_equal(graph.bone_head_joint, [0, 1, 2])
    np.testing.assert_array_equal(graph.bone_tail_joint, [1, 2, 3])
    np.testing.assert_array_equal(graph.roots, [0])
    assert graph.conflicts == 0 and graph.is_forest
    matrix = joints.connectivity_matrix(graph.connectivity)
    np.testing.assert_array_equal(matrix.sum(axis=0), 1)  # each joint is the tail of one bone, or a root
    expected = np.zeros((4, 4), np.uint8)
    expected[0, 0] = expected[0, 1] = expected[1, 2] = expected[2, 3] = 1  # C[head, tail]; root on diagonal
    np.testing.assert_array_equal(matrix, expected)
    np.testing.assert_array_equal(joints.connectivity_from_matrix(matrix), graph.connectivity)


def test_branching_tree_and_a_second_root():
    heads = np.array([[0, 0, 0], [0, 0, 1], [0, 0, 1], [5, 5, 5]], np.float32)
    tails = np.array([[0, 0, 1], [1, 0, 2], [-1, 0, 2], [5, 5, 6]], np.float32)
    graph = joints.joints_and_connectivity(heads, tails, [-1, 0, 0, -1])
    # Joint order: first appearance in heads then tails: (0,0,0), (0,0,1), (5,5,5), (1,0,2), (-1,0,2), (5,5,6).
    np.testing.assert_array_equal(graph.bone_head_joint, [0, 1, 1, 2])
    np.testing.assert_array_equal(graph.bone_tail_joint, [1, 3, 4, 5])
    np.testing.assert_array_equal(graph.connectivity, [0, 0, 2, 1, 1, 2])
    np.testing.assert_array_equal(graph.roots, [0, 2])
    # A noisy score matrix whose argmax per column is the truth decodes to the truth.
    scores = joints.connectivity_matrix(graph.connectivity) + np.random.default_rng(0).uniform(0, 0.4, (6, 6))
    np.testing.assert_array_equal(joints.connectivity_from_matrix(scores), graph.connectivity)


def test_joints_merge_within_tolerance_only():
    heads = np.array([[0, 0, 0], [0, 0, 1]], np.float32)
    near = joints.joints_and_connectivity(heads, [[0, 0, 1 + 1e-7], [0, 0, 2]], [-1, 0])
    assert near.n_joints == 3
    np.testing.assert_array_equal(near.connectivity, [0, 0, 1])
    np.testing.assert_array_equal(near.joints[1], heads[1])  # the first appearance stays exact
    # Far apart: the child's head joint is no bone's tail; with parents it hangs off the parent's tail.
    far_tails = np.array([[0, 0, 0.9], [0, 0, 2]], np.float32)
    linked = joints.joints_and_connectivity(heads, far_tails, [-1, 0])
    assert linked.n_joints == 4
    assert linked.connectivity[linked.bone_head_joint[1]] == linked.bone_tail_joint[0]
    unlinked = joints.joints_and_connectivity(heads, far_tails, [-1, 0], link_children=False)
    np.testing.assert_array_equal(unlinked.roots, [0, 1])
    no_parents = joints.joints_and_connectivity(heads, far_tails)
    np.testing.assert_array_equal(no_parents.connectivity, unlinked.connectivity)


def test_child_at_the_parent_head_is_not_linked_into_a_loop():
    heads = np.array([[0, 0, 0], [0, 0, 0]], np.float32)
    tails = np.array([[0, 0, 1], [0, 1, 0]], np.float32)
    graph = joints.joints_and_connectivity(heads, tails, [-1, 0])
    np.testing.assert_array_equal(graph.connectivity, [0, 0, 0])
    assert graph.is_forest


def test_conflicts_and_cycles_are_reported():
    # Two bones ending at one joint from different heads: the first (bone order) keeps it.
    heads = np.array([[0, 0, 0], [1, 0, 0]], np.float32)
    tails = np.array([[0, 0, 1], [0, 0, 1]], np.float32)
    graph = joints.joints_and_connectivity(heads, tails, [-1, -1])
    assert graph.conflicts == 1
    assert graph.connectivity[graph.bone_tail_joint[0]] == graph.bone_head_joint[0]
    # A zero-length bone is a conflict too.
    assert joints.joints_and_connectivity([[0, 0, 0]], [[0, 0, 0]], [-1]).conflicts == 1
    # Two bones pointing at each other's head: a cycle, not a forest.
    loop = joints.joints_and_connectivity(
        [[0, 0, 0], [0, 0, 1]], [[0, 0, 1], [0, 0, 0]], [-1, 0], link_children=False
    )
    assert not loop.is_forest
    assert joints.joints_and_connectivity(np.zeros((0, 3)), np.zeros((0, 3))).n_joints == 0


def test_bone_joint_indices_and_merge_points():
    heads = np.array([[0, 0, 0], [0, 0, 1]], np.float32)
    tails = np.array([[0, 0, 1], [0, 0, 2]], np.float32)
    graph = joints.joints_and_connectivity(heads, tails, [-1, 0])
    head_index, tail_index = joints.bone_joint_indices(heads, tails, graph.joints)
    np.testing.assert_array_equal(head_index, graph.bone_head_joint)
    np.testing.assert_array_equal(tail_index, graph.bone_tail_joint)
    missing_head, _ = joints.bone_joint_indices([[9, 9, 9]], [[0, 0, 1]], graph.joints)
    np.testing.assert_array_equal(missing_head, [-1])
    unique, inverse = joints.merge_points(np.array([[1, 0, 0], [0, 0, 0], [1, 0, 1e-6], [0, 0, 0]], float))
    np.testing.assert_array_equal(unique, [[1, 0, 0], [0, 0, 0]])
    np.testing.assert_array_equal(inverse, [0, 1, 0, 1])
