"""Tail repair rules (paper Fig. S1) on hand-built trees with known answers."""

import numpy as np
import scipy.sparse

from anymate_data.geometry import joints, sampling, tails

TOL = joints.JOINT_MERGE_TOLERANCE


def names(n):
    return np.array([f"b{i}" for i in range(n)])


def assert_valid(result):
    """Invariants every repaired skeleton holds."""
    lengths = np.linalg.norm(result.tails - result.heads, axis=1)
    assert lengths.min() > TOL  # non-zero
    distance = np.linalg.norm(result.tails[:, None] - result.tails[None], axis=2)
    np.fill_diagonal(distance, np.inf)
    assert distance.min() > TOL  # unique
    assert np.all(result.parents < np.arange(len(result.parents)))  # parents precede children
    assert len(set(result.names.tolist())) == len(result.names)
    graph = joints.joints_and_connectivity(result.heads, result.tails, result.parents)
    assert graph.conflicts == 0 and graph.is_forest


def test_chain_tails_go_to_the_child_and_the_leaf_follows_its_skin():
    heads = np.array([[0, 0, 0], [0, 0, 1], [0, 0, 2]], np.float32)
    points = np.array([[0, 0, 0.5], [0, 0, 1.5], [0, 0, 2.8]])
    result = tails.repair_tails(heads, heads + 0.3, [-1, 0, 1], names(3), points, np.eye(3))
    np.testing.assert_array_equal(result.tails[:2], heads[1:])  # bit-exact: one joint each
    np.testing.assert_allclose(result.tails[2], [0, 0, 2 + 1.25 * 0.8], atol=1e-6)
    np.testing.assert_array_equal(result.rule, [tails.RULE_CHILD, tails.RULE_CHILD, tails.RULE_LEAF])
    assert result.summary["tails_to_child"] == 2 and result.summary["tails_skin_leaf"] == 1
    assert result.summary["bones_added"] == 0 and result.summary["tails_moved"] == 3
    assert_valid(result)
    graph = joints.joints_and_connectivity(result.heads, result.tails, result.parents)
    assert graph.n_joints == 4
    np.testing.assert_array_equal(graph.connectivity, [0, 0, 1, 2])


def test_branch_takes_the_skin_direction_and_adds_extra_bones_to_its_children():
    heads = np.array([[0, 0, 0], [1, 0, 0.5], [-1, 0, 0.5]], np.float32)
    points = np.array([[0, 0, 0.4], [1, 0, 1.0], [-1, 0, 1.0]])
    result = tails.repair_tails(
        heads, heads, [-1, 0, 0], np.array(["root", "left", "right"]), points, np.eye(3)
    )
    np.testing.assert_allclose(result.tails[0], [0, 0, 0.5], atol=1e-6)  # head + 1.25 * 0.4
    np.testing.assert_allclose(result.tails[1], [1, 0, 1.125], atol=1e-6)
    assert len(result.heads) == 5
    np.testing.assert_array_equal(result.is_extra, [False, False, False, True, True])
    np.testing.assert_array_equal(result.parents, [-1, 0, 0, 0, 0])
    np.testing.assert_array_equal(result.heads[3:], np.tile(result.tails[0], (2, 1)))  # from the root's tail
    np.testing.assert_array_equal(result.tails[3:], heads[1:])  # to each child's head
    np.testing.assert_array_equal(result.names[3:], ["root>left", "root>right"])
    np.testing.assert_array_equal(result.rule, [1, 2, 2, 3, 3])
    assert result.summary["bones_added"] == 2 and result.summary["tails_skin_branch"] == 1
    assert_valid(result)
    # In joint space each child's head hangs off the root's tail, as the paper's pipeline connects them.
    graph = joints.joints_and_connectivity(result.heads, result.tails, result.parents)
    root_tail = graph.bone_tail_joint[0]
    assert graph.connectivity[graph.bone_head_joint[1]] == root_tail
    assert graph.connectivity[graph.bone_head_joint[2]] == root_tail
    # The same connectivity as linking the unrepaired children to the root tail (no extra bones).
    plain = joints.joints_and_connectivity(result.heads[:3], result.tails[:3], result.parents[:3])
    np.testing.assert_array_equal(plain.connectivity, graph.connectivity)


def test_children_sharing_one_head_count_as_one_child():
    heads = np.array([[0, 0, 0], [0, 0, 1], [0, 0, 1]], np.float32)
    points = np.array([[0, 0, 0.5], [0.5, 0, 1.5], [-0.5, 0, 1.5]])
    result = tails.repair_tails(heads, heads, [-1, 0, 0], names(3), points, np.eye(3))
    np.testing.assert_array_equal(result.tails[0], heads[1])
    assert result.summary["bones_added"] == 0 and result.rule[0] == tails.RULE_CHILD
    assert_valid(result)


def test_child_at_the_parent_head_is_ignored():
    heads = np.array([[0, 0, 0], [0, 0, 0]], np.float32)
    points = np.array([[0, 0, 0.8], [0, 0.8, 0]])
    result = tails.repair_tails(heads, heads, [-1, 0], names(2), points, np.eye(2))
    np.testing.assert_array_equal(result.rule, [tails.RULE_LEAF, tails.RULE_LEAF])
    np.testing.assert_allclose(result.tails, [[0, 0, 1.0], [0, 1.0, 0]], atol=1e-6)
    assert_valid(result)


def test_unweighted_bones_fall_back_to_the_parent_direction_then_up():
    heads = np.array([[0, 0, 0], [0, 1, 0]], np.float32)  # root, then a leaf nobody weights
    points = np.array([[0, 0.5, 0]])
    weights = np.array([[1.0, 0.0]])
    result = tails.repair_tails(heads, heads, [-1, 0], names(2), points, weights)
    np.testing.assert_array_equal(result.tails[0], heads[1])
    np.testing.assert_allclose(result.tails[1], [0, 1 + tails.PARENT_FALLBACK_LENGTH, 0], atol=1e-7)
    assert result.direction_source[1] == tails.DIRECTION_PARENT and result.summary["fallback_parent"] == 1
    # A lone unweighted root: a tiny +Z.
    alone = tails.repair_tails([[0.2, 0.3, 0.4]], [[0.2, 0.3, 0.4]], [-1], names(1), points, np.zeros((1, 1)))
    np.testing.assert_allclose(alone.tails[0], [0.2, 0.3, 0.401], atol=1e-7)
    assert alone.summary["fallback_up"] == 1
    # Points whose weighted mean sits on the head: also up.
    centered = tails.repair_tails(
        [[0, 0, 0]], [[0, 0, 1]], [-1], names(1), [[1, 0, 0], [-1, 0, 0]], np.ones((2, 1))
    )
    np.testing.assert_allclose(centered.tails[0], tails.UP_FALLBACK, atol=1e-7)
    for repaired in (result, alone, centered):
        assert_valid(repaired)


def test_colliding_fallback_tails_are_nudged_apart():
    # Two unweighted leaves at one head below one parent get the same parent-direction tail.
    heads = np.array([[0, 0, 0], [0, 0, 1], [0, 0, 1]], np.float32)
    points = np.array([[0, 0, 0.5]])
    weights = np.array([[1.0, 0.0, 0.0]])
    result = tails.repair_tails(heads, heads, [-1, 0, 0], names(3), points, weights)
    assert result.summary["tails_nudged"] == 1
    np.testing.assert_allclose(result.tails[1], [0, 0, 1.01], atol=1e-7)
    assert result.tails[2, 2] > 1.01 + TOL
    assert_valid(result)


def test_skin_tail_never_lands_on_a_head():
    # The leaf's skinning tail would be exactly another bone's head.
    heads = np.array([[0, 0, 0], [0, 0, 1], [1, 0, 0]], np.float32)
    points = np.array([[0, 0, 0.5], [0, 0, 1.8], [1, 0, 0.5]])  # leaf 1 -> (0, 0, 2); bone 2 ...
    heads[2] = [0, 0, 2]  # ... now sits exactly there (a separate root)
    result = tails.repair_tails(heads, heads, [-1, 0, -1], names(3), points, np.eye(3))
    assert result.summary["tails_nudged"] >= 1
    assert_valid(result)


def test_two_parents_with_children_at_one_point_lose_one_link():
    # Bones 0 and 1 are roots whose single children (2 and 3) both start at (0, 0, 1).
    heads = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 1], [0, 0, 1]], np.float32)
    points = np.array([[0, 0, 0.5], [1, 0, 0.5], [0, 0.5, 1.5], [0, -0.5, 1.5]])
    result = tails.repair_tails(heads, heads, [-1, -1, 0, 1], names(4), points, np.eye(4))
    np.testing.assert_array_equal(result.tails[0], heads[2])
    assert result.rule[1] == tails.RULE_LEAF and result.summary["links_lost"] == 1
    np.testing.assert_allclose(result.tails[1], [1, 0, 0.625], atol=1e-6)
    assert_valid(result)


def test_weight_formats_give_identical_results():
    rng = np.random.default_rng(0)
    heads = np.array([[0, 0, 0], [0, 0, 1], [0.5, 0, 1], [-0.5, 0, 1], [0, 0, 2]], np.float32)
    parents = np.array([-1, 0, 0, 0, 1])
    points = rng.normal(size=(300, 3))
    dense = rng.random((300, 5)) * (rng.random((300, 5)) < 0.5)
    sparse = scipy.sparse.csr_matrix(dense)
    triple = (sparse.indptr, sparse.indices, sparse.data)
    results = [
        tails.repair_tails(heads, heads, parents, names(5), points, w) for w in (dense, sparse, triple)
    ]
    for other in results[1:]:
        np.testing.assert_array_equal(other.tails, results[0].tails)
        np.testing.assert_array_equal(other.heads, results[0].heads)
        assert other.summary == results[0].summary
    assert results[0].summary["bones_added"] == 3  # bone 0 has children at 3 distinct heads
    assert_valid(results[0])


def test_unchanged_tails_are_not_counted_as_moved_and_repair_is_idempotent_on_originals():
    heads = np.array([[0, 0, 0], [0, 0, 1]], np.float32)
    points = np.array([[0, 0, 0.5], [0, 0, 1.8]])
    first = tails.repair_tails(heads, heads, [-1, 0], names(2), points, np.eye(2))
    again = tails.repair_tails(first.heads, first.tails, first.parents, first.names, points, np.eye(2))
    assert again.summary["tails_moved"] == 0
    np.testing.assert_array_equal(again.tails, first.tails)


def test_repair_with_sampled_surface_weights():
    # A box along +Z skinned to a 3-bone chain by height; tails from the sampled points.
    vertices = np.array([[x, y, z] for z in (0.0, 1.0, 2.0, 3.0) for x in (-0.2, 0.2) for y in (-0.2, 0.2)])
    layer = np.array([[0, 1, 5], [0, 5, 4], [1, 3, 7], [1, 7, 5], [3, 2, 6], [3, 6, 7], [2, 0, 4], [2, 4, 6]])
    faces = np.concatenate([layer + 4 * k for k in range(3)])
    bone_of_vertex = np.minimum(np.arange(16) // 4, 2)
    indptr = np.arange(17)
    sample = sampling.sample_surface_points(
        vertices, faces, indptr, bone_of_vertex, np.ones(16), 3, count=4096, seed=0
    )
    heads = np.array([[0, 0, 0], [0, 0, 1], [0, 0, 2]], np.float32)
    triple = (sample.weight_indptr, sample.weight_bones, sample.weight_values)
    result = tails.repair_tails(heads, heads, [-1, 0, 1], names(3), sample.points, triple)
    np.testing.assert_array_equal(result.tails[:2], heads[1:])
    # Bone 2's weight ramps 0 -> 1 over z in [1, 2] and is 1 over [2, 3]: weighted mean z = 20 / 9.
    np.testing.assert_allclose(result.tails[2], [0, 0, 2 + 1.25 * (20 / 9 - 2)], atol=0.03)
    assert_valid(result)


def test_random_skeletons_always_end_valid():
    # Random trees with coincident heads, unweighted bones and shared child positions.
    rng = np.random.default_rng(42)
    for _ in range(30):
        n = int(rng.integers(2, 60))
        parents = np.r_[-1, rng.integers(-1, np.arange(1, n))]  # some extra roots
        grid = rng.integers(-3, 4, size=(n, 3)) * 0.1  # a coarse grid: many coincident heads
        heads = grid.astype(np.float32)
        points = rng.uniform(-0.5, 0.5, size=(500, 3))
        weights = rng.random((500, n)) * (rng.random((500, n)) < 0.05)
        weights[:, rng.random(n) < 0.3] = 0.0  # unweighted bones
        result = tails.repair_tails(heads, heads, parents, names(n), points, weights)
        assert_valid(result)
        assert result.summary["bones_out"] == n + result.summary["bones_added"]
        np.testing.assert_array_equal(result.heads[:n], heads)
        np.testing.assert_array_equal(result.parents[:n], parents)
