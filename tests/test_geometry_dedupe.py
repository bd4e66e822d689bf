"""Exact and near-duplicate skeletons."""

import numpy as np
import pytest

from anymate_data.config import FilterSection
from anymate_data.geometry import dedupe

THRESHOLD = FilterSection().duplicate_threshold


def random_skeleton(rng, n_bones=24):
    parents = np.r_[-1, rng.integers(0, np.arange(1, n_bones))]
    heads = np.zeros((n_bones, 3))
    for bone in range(1, n_bones):  # a random walk down the tree
        heads[bone] = heads[parents[bone]] + rng.normal(0, 0.3, 3)
    return heads, heads + [0, 0, 0.1], parents


def moved(points, rng, distance):
    """Every point moved by exactly ``distance`` in a random direction."""
    step = rng.normal(size=points.shape)
    return points + distance * step / np.linalg.norm(step, axis=1, keepdims=True)


def fingerprint(heads, tails, parents):
    return dedupe.skeleton_fingerprint(heads, tails, parents)


def normalized_copy(heads, rng, distance):
    """A copy whose *normalized* joints are each moved by ``distance`` (diagonal of the copy = 1)."""
    base = fingerprint(heads, heads, np.r_[-1, np.zeros(len(heads) - 1, int)]).points.astype(np.float64)
    return moved(base, rng, distance)


def test_topology_signature_ignores_order_and_names_but_not_shape():
    parents = np.array([-1, 0, 0, 1, 1, 2])
    permutation = np.array([3, 0, 5, 1, 4, 2])  # new index of each old bone
    permuted = np.empty_like(parents)
    permuted[permutation] = np.where(parents < 0, -1, permutation[parents])
    assert dedupe.topology_signature(parents) == dedupe.topology_signature(permuted)
    assert dedupe.topology_signature(parents) != dedupe.topology_signature([-1, 0, 1, 2, 3, 4])
    assert dedupe.topology_signature([-1, 0, -1, 2]) == dedupe.topology_signature([-1, -1, 0, 1])
    with pytest.raises(ValueError):
        dedupe.topology_signature([1, 0])


def test_fingerprint_is_normalized_and_invariant_to_translation_and_scale():
    rng = np.random.default_rng(0)
    heads, tails, parents = random_skeleton(rng)
    fp = fingerprint(heads, tails, parents)
    low, high = fp.points.min(axis=0), fp.points.max(axis=0)
    np.testing.assert_allclose((low + high) / 2, 0, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(high - low), 1.0, atol=1e-6)
    other = fingerprint(heads * 7.5 + [3, -2, 1], tails * 7.5 + [3, -2, 1], parents)
    assert other.bucket == fp.bucket
    np.testing.assert_allclose(other.points, fp.points, atol=1e-6)
    with_tails = dedupe.skeleton_fingerprint(heads, tails, parents, use_tails=True)
    assert with_tails.points.shape == (2 * len(heads), 3) and with_tails.bucket != fp.bucket


def test_chamfer_distance_definition():
    a = np.array([[0, 0, 0], [1, 0, 0]], float)
    b = np.array([[0, 0, 0], [1, 0, 0], [1, 0.3, 0]], float)
    # a -> b: both exact (0); b -> a: 0, 0, 0.3 -> mean 0.1; symmetric: 0.5 * (0 + 0.1).
    assert dedupe.chamfer_distance(a, b) == pytest.approx(0.05, abs=1e-7)
    assert dedupe.chamfer_distance(b, a) == dedupe.chamfer_distance(a, b)


def test_jitter_below_threshold_clusters_and_above_does_not():
    rng = np.random.default_rng(1)
    heads, tails, parents = random_skeleton(rng)
    base = fingerprint(heads, tails, parents)
    small = fingerprint(normalized_copy(heads, rng, 0.25 * THRESHOLD), tails, parents)
    large = fingerprint(normalized_copy(heads, rng, 5.0 * THRESHOLD), tails, parents)
    assert dedupe.chamfer_distance(base.points, small.points) < THRESHOLD
    assert dedupe.chamfer_distance(base.points, large.points) > THRESHOLD
    for radius_factor in (dedupe.DESCRIPTOR_RADIUS_FACTOR, None):
        found = dedupe.find_near_duplicates(
            ["a", "b", "c"], [base, small, large], radius_factor=radius_factor
        , threshold=THRESHOLD)
        assert found == {"b": "a"}


def test_decision_is_exactly_chamfer_below_threshold():
    rng = np.random.default_rng(2)
    heads, tails, parents = random_skeleton(rng, 16)
    base = fingerprint(heads, tails, parents)
    copies = [
        fingerprint(normalized_copy(heads, rng, d), tails, parents) for d in np.linspace(0.005, 0.05, 10)
    ]
    for copy in copies:
        distance = dedupe.chamfer_distance(base.points, copy.points)
        found = dedupe.find_near_duplicates(["a", "b"], [base, copy], radius_factor=None, threshold=THRESHOLD)
        assert (found == {"b": "a"}) == (distance <= THRESHOLD)


def test_different_topology_is_never_a_duplicate():
    rng = np.random.default_rng(3)
    heads, tails, parents = random_skeleton(rng)
    other_parents = np.r_[-1, np.arange(len(heads) - 1)]  # a chain, same joints
    assert dedupe.topology_signature(other_parents) != dedupe.topology_signature(parents)
    fps = [fingerprint(heads, tails, parents), fingerprint(heads, tails, other_parents)]
    assert dedupe.find_near_duplicates(["a", "b"], fps, threshold=10.0) == {}
    assert dedupe.find_near_duplicates(["a", "b"], fps, threshold=10.0, radius_factor=None) == {}
    # Different bone counts: different buckets too.
    fewer = fingerprint(heads[:-1], tails[:-1], parents[:-1])
    assert dedupe.find_near_duplicates(["a", "c"], [fps[0], fewer], threshold=10.0, radius_factor=None) == {}


def test_clusters_are_transitive_with_the_smallest_id_as_representative():
    rng = np.random.default_rng(4)
    heads, tails, parents = random_skeleton(rng)
    base = fingerprint(heads, tails, parents).points.astype(np.float64)
    direction = rng.normal(size=base.shape)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    chain = [fingerprint(base + k * 0.012 * direction, tails, parents) for k in range(3)]
    d01 = dedupe.chamfer_distance(chain[0].points, chain[1].points)
    d12 = dedupe.chamfer_distance(chain[1].points, chain[2].points)
    d02 = dedupe.chamfer_distance(chain[0].points, chain[2].points)
    assert d01 <= THRESHOLD and d12 <= THRESHOLD and d02 > THRESHOLD  # only the chain joins a and c
    found = dedupe.find_near_duplicates(["m", "z", "b"], chain, threshold=THRESHOLD)
    assert found == {"m": "b", "z": "b"}
    with_priority = dedupe.find_near_duplicates(["m", "z", "b"], chain, priority={"m": 2, "z": 0, "b": 1}, threshold=THRESHOLD)
    assert with_priority == {"m": "z", "b": "z"}


def test_result_does_not_depend_on_input_order():
    ids, fps = dedupe.synthetic_fingerprints(600, seed=5, n_topologies=6, duplicate_fraction=0.3)
    reference = dedupe.find_near_duplicates(ids, fps, threshold=THRESHOLD)
    assert 100 < len(reference) < 250
    order = np.random.default_rng(6).permutation(len(ids))
    shuffled = dedupe.find_near_duplicates([ids[i] for i in order], [fps[i] for i in order], threshold=THRESHOLD)
    assert shuffled == reference
    assert all(reference[d] < d for d in reference)  # the smallest id represents its cluster
    # The descriptor pre-index finds every duplicate the all-pairs comparison finds.
    assert dedupe.find_near_duplicates(ids, fps, radius_factor=None, threshold=THRESHOLD) == reference


def test_exact_duplicate_groups_are_transitive_over_keys():
    keys = {
        "d": ("sha:1", "mesh:x"),
        "a": ("sha:2", "mesh:x"),  # same mesh as d
        "c": ("sha:2", None),  # same file as a
        "b": "sha:9",
        "e": (None, ""),
    }
    assert dedupe.exact_duplicate_groups(keys) == {"d": "a", "c": "a"}
    assert dedupe.exact_duplicate_groups(keys, priority={"a": 3, "c": 1, "d": 2, "b": 0, "e": 0}) == {
        "a": "c",
        "d": "c",
    }
    with pytest.raises(ValueError):
        dedupe.find_near_duplicates(["a", "a"], [None, None], threshold=THRESHOLD)


def test_merge_duplicate_maps_unions_clusters():
    exact = {"b": "a"}
    near = {"c": "b", "e": "d"}
    assert dedupe.merge_duplicate_maps(exact, near) == {"b": "a", "c": "a", "e": "d"}


def test_mesh_hash():
    vertices = np.array([[0.0, -0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    faces = np.array([[0, 1, 2]])
    assert dedupe.mesh_hash(vertices, faces) == dedupe.mesh_hash(np.abs(vertices), faces)
    assert dedupe.mesh_hash(vertices, faces) == dedupe.mesh_hash(
        vertices.astype(np.float32), faces.astype(np.int32)
    )
    assert dedupe.mesh_hash(vertices, faces) != dedupe.mesh_hash(vertices, faces[:, ::-1])
    assert dedupe.mesh_hash(vertices, faces) != dedupe.mesh_hash(vertices + 1e-3, faces)
