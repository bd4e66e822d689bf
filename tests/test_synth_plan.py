"""synth plans (pure numpy, no bpy): determinism, topologies, bone and vertex bounds, the plants' claims,
actions, and the mesh recipe's geometry."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest

from anymate_data.config import FilterSection
from anymate_data.errors import UserError
from anymate_data.synth import (
    PLANTS,
    TOPOLOGIES,
    AssetSpec,
    build_geometry,
    expected,
    plan_asset,
    plan_assets,
)

PLANTS_TWO_EACH = {kind: 2 for kind in PLANTS}


@pytest.fixture(scope="module")
def planted_plan() -> list[AssetSpec]:
    return plan_assets(40, seed=11, plants=PLANTS_TWO_EACH)


@pytest.fixture(scope="module")
def planted_geometry(planted_plan):
    return {spec.name: build_geometry(spec) for spec in planted_plan}


def deform_bones_after_pruning(geometry) -> int:
    return len(np.unique(geometry.weight_bones[geometry.weight_bones >= 0]))


def outside_fraction(spec: AssetSpec, samples: int = 12) -> float:
    """Length-weighted fraction of points along the deform bones that no capsule of the mesh recipe holds,
    computed here from the recipe's fields (independently of the planner's own check)."""
    heads, tails = np.asarray(spec.bone_heads), np.asarray(spec.bone_tails)
    bones = np.flatnonzero(spec.bone_deform)
    t = np.linspace(0, 1, samples)[None, :, None]
    points = (heads[bones, None] + t * (tails[bones] - heads[bones])[:, None]).reshape(-1, 3)
    pivot, scale = np.asarray(spec.mesh.pivot), spec.mesh.scale
    inside = np.zeros(len(points), dtype=bool)
    for bone, (r_head, r_tail) in zip(spec.mesh.tube_bones, spec.mesh.radii):
        a, b = pivot + scale * (heads[bone] - pivot), pivot + scale * (tails[bone] - pivot)
        along = np.clip((points - a) @ (b - a) / np.dot(b - a, b - a), 0, 1)
        distance = np.linalg.norm(points - (a + along[:, None] * (b - a)), axis=1)
        inside |= distance <= scale * (r_head + along * (r_tail - r_head))
    lengths = np.linalg.norm(tails[bones] - heads[bones], axis=1)
    outside_per_bone = 1 - inside.reshape(len(bones), samples).mean(axis=1)
    return float(np.sum(lengths * outside_per_bone) / lengths.sum())


# --- determinism ---------------------------------------------------------------------------------------


def test_same_seed_gives_identical_specs_and_json_round_trips():
    first = plan_assets(12, seed=3, plants={"too_few_bones": 1, "duplicate_skeleton": 1})
    second = plan_assets(12, seed=3, plants={"too_few_bones": 1, "duplicate_skeleton": 1})
    assert [s.to_dict() for s in first] == [s.to_dict() for s in second]
    through_json = [AssetSpec.from_dict(d) for d in json.loads(json.dumps([s.to_dict() for s in first]))]
    assert through_json == first
    other_seed = plan_assets(12, seed=4, plants={"too_few_bones": 1, "duplicate_skeleton": 1})
    assert all(a.bone_heads != b.bone_heads for a, b in zip(first, other_seed))


def test_asset_i_does_not_change_when_count_grows():
    small = plan_assets(12, seed=8, plants={"skeleton_outside": 2, "unweighted_vertices": 1})
    large = plan_assets(60, seed=8, plants={"skeleton_outside": 2, "unweighted_vertices": 1})
    assert [s.to_dict() for s in small] == [s.to_dict() for s in large[:12]]
    assert plan_asset(8, 7) == plan_assets(8, seed=8)[7]


def test_geometry_is_deterministic():
    spec = plan_assets(3, seed=2)[2]
    first, second = build_geometry(spec), build_geometry(AssetSpec.from_dict(spec.to_dict()))
    for field in ("vertices", "face_sizes", "face_corners", "weight_bones", "weight_values"):
        np.testing.assert_array_equal(getattr(first, field), getattr(second, field))


# --- coverage and bounds -------------------------------------------------------------------------------


def test_a_plan_of_20_covers_every_topology_and_format():
    specs = plan_assets(20, seed=0)
    assert Counter(s.topology for s in specs) == {topology: 4 for topology in TOPOLOGIES}
    assert {s.format for s in specs} == {"fbx", "glb", "dae"}
    assert len({s.name for s in specs}) == 20


def test_every_skeleton_is_a_well_formed_forest(planted_plan):
    for spec in planted_plan:
        n = len(spec.bone_names)
        assert 4 <= n <= 80, spec.name
        assert len(set(spec.bone_names)) == n
        assert all(parent < child for child, parent in enumerate(spec.bone_parents)), "topological order"
        assert spec.bone_parents[0] == -1
        lengths = np.linalg.norm(np.subtract(spec.bone_tails, spec.bone_heads), axis=1)
        assert lengths.min() > 1e-4, spec.name


def test_clean_assets_pass_the_papers_filters():
    specs = plan_assets(60, seed=5)
    bone_counts, vertex_counts = [], []
    for spec in specs:
        geometry = build_geometry(spec)
        bones = deform_bones_after_pruning(geometry)
        assert 8 < bones < 64, (spec.name, bones)
        assert 128 < len(geometry.vertices) < 65535, spec.name
        assert outside_fraction(spec) == 0.0, spec.name
        weighted = geometry.weight_bones >= 0
        assert weighted.any(axis=1).all(), "every vertex is weighted"
        np.testing.assert_allclose(geometry.weight_values.sum(axis=1), 1.0, atol=1e-12)
        assert (geometry.weight_values[weighted] > 0).all() and (geometry.weight_values[~weighted] == 0).all()
        assert weighted.sum(axis=1).max() >= 2, "neighbouring bones blend"
        assert weighted.sum(axis=1).max() <= 4
        bone_counts.append(bones)
        vertex_counts.append(len(geometry.vertices))
    # Varied, not one size: vertex counts span more than an order of magnitude.
    assert max(vertex_counts) > 10 * min(vertex_counts)
    assert max(bone_counts) - min(bone_counts) > 20


# --- plants --------------------------------------------------------------------------------------------


def test_plants_are_present_as_requested(planted_plan):
    assert Counter(s.plant for s in planted_plan if s.plant) == PLANTS_TWO_EACH
    # With count >= 2 * planted, plants sit on odd indices and vary in topology.
    assert all(s.index % 2 == 1 for s in planted_plan if s.plant)
    for kind in PLANTS:
        assert len({s.topology for s in planted_plan if s.plant == kind}) == 2, kind


def test_bone_count_plants(planted_plan, planted_geometry):
    for spec in planted_plan:
        bones = deform_bones_after_pruning(planted_geometry[spec.name])
        if spec.plant == "too_few_bones":
            assert 4 <= bones <= 8, (spec.name, bones)
        elif spec.plant == "too_many_bones":
            assert 64 <= bones <= 80, (spec.name, bones)
        else:
            assert 8 < bones < 64, (spec.name, bones)


def test_skeleton_outside_plant(planted_plan):
    for spec in planted_plan:
        fraction = outside_fraction(spec)
        if spec.plant == "skeleton_outside":
            assert fraction > 0.7, (spec.name, fraction)
            assert spec.mesh.scale < 1.0
        else:
            assert fraction == 0.0, (spec.name, fraction)


def test_duplicate_skeleton_plant(planted_plan, planted_geometry):
    by_name = {s.name: s for s in planted_plan}
    duplicates = [s for s in planted_plan if s.plant == "duplicate_skeleton"]
    for duplicate in duplicates:
        original = by_name[duplicate.duplicate_of]
        assert original.plant is None and original.name != duplicate.name
        for field in ("bone_names", "bone_parents", "bone_heads", "bone_tails", "bone_deform", "topology"):
            assert getattr(duplicate, field) == getattr(original, field), field
        assert duplicate.mesh.radii != original.mesh.radii
        a, b = planted_geometry[duplicate.name], planted_geometry[original.name]
        assert a.vertices.shape != b.vertices.shape or not np.allclose(a.vertices, b.vertices)
    assert all(s.duplicate_of is None for s in planted_plan if s.plant != "duplicate_skeleton")


def test_unweighted_vertices_plant(planted_plan, planted_geometry):
    for spec in planted_plan:
        geometry = planted_geometry[spec.name]
        unweighted = np.all(geometry.weight_bones < 0, axis=1)
        if spec.plant == "unweighted_vertices":
            assert spec.format != "glb", "glTF would bind them to an added neutral_bone"
            assert unweighted.mean() == pytest.approx(0.3, abs=0.01)
            rows = ~unweighted
            np.testing.assert_allclose(geometry.weight_values[rows].sum(axis=1), 1.0, atol=1e-12)
            assert expected(spec, geometry)["unweighted_vertices"] == unweighted.sum()
        else:
            assert not unweighted.any(), spec.name


def test_the_filters_own_inside_test_agrees():
    """The filter stage's winding-number test sees the planted skeleton outside and clean ones inside."""
    inside = pytest.importorskip("anymate_data.geometry.inside")
    specs = [
        s
        for s in plan_assets(16, seed=21, plants={"skeleton_outside": 3})
        if len(build_geometry(s).vertices) < 6000
    ]
    checked = Counter()
    for spec in specs[:6]:
        geometry = build_geometry(spec)
        ratio = inside.skeleton_outside_ratio(
            np.asarray(spec.bone_heads)[spec.bone_deform],
            np.asarray(spec.bone_tails)[spec.bone_deform],
            geometry.vertices,
            geometry.triangles(),
            per_bone=FilterSection().bone_samples,
        )
        if spec.plant == "skeleton_outside":
            assert ratio > 0.7, (spec.name, ratio)
        else:
            assert ratio < 0.05, (spec.name, ratio)
        checked[spec.plant] += 1
    assert checked["skeleton_outside"] >= 1 and checked[None] >= 1


def test_bad_options_are_user_errors():
    with pytest.raises(UserError):
        plan_assets(3, seed=0, plants={"too_few_bones": 4})
    with pytest.raises(UserError):
        plan_assets(3, seed=0, plants={"no_such_plant": 1})
    with pytest.raises(UserError):
        plan_assets(3, seed=0, formats=("obj",))
    with pytest.raises(UserError):
        plan_assets(3, seed=0, formats=("glb",), plants={"unweighted_vertices": 1})
    with pytest.raises(UserError):
        plan_assets(1, seed=0, plants={"duplicate_skeleton": 1})


# --- actions -------------------------------------------------------------------------------------------


def test_actions_have_distinct_keyframe_poses(planted_plan):
    for spec in planted_plan:
        assert 2 <= len(spec.actions) <= 4
        assert len({a.name for a in spec.actions}) == len(spec.actions)
        deform = np.array(spec.bone_deform)
        for action in spec.actions:
            rotations = np.asarray(action.rotations)
            assert rotations.shape == (len(action.frames), len(spec.bone_names), 4)
            assert action.frames == list(range(1, len(action.frames) + 1)), "consecutive frames"
            np.testing.assert_allclose(np.linalg.norm(rotations, axis=-1), 1.0, atol=1e-5)
            for i in range(len(action.frames)):
                for j in range(i + 1, len(action.frames)):
                    dots = np.abs(np.sum(rotations[i, deform] * rotations[j, deform], axis=-1))
                    angle = np.mean(2 * np.arccos(np.clip(dots, 0, 1)))
                    assert angle >= 0.25, (spec.name, action.name, i, j, angle)


def test_expected_counts():
    specs = plan_assets(6, seed=9)
    for spec in specs:
        geometry = build_geometry(spec)
        counts = expected(spec)
        assert counts["vertices"] == len(geometry.vertices)
        assert counts["triangles"] == len(geometry.triangles()) == geometry.n_triangles
        assert counts["bones"] == len(spec.bone_names)
        assert counts["deform_bones"] == sum(spec.bone_deform)
        if spec.format == "dae":
            assert counts["actions"] == 1 and counts["action_names"] == [spec.actions[0].name]
        else:
            assert counts["actions"] == len(spec.actions)
        assert counts["keyframes_per_action"] == [len(a.frames) for a in spec.actions[: counts["actions"]]]


# --- mesh recipe geometry ------------------------------------------------------------------------------


def test_capsules_are_closed_and_face_outward():
    spec = plan_assets(4, seed=1)[3]
    geometry = build_geometry(spec)
    triangles = geometry.triangles()
    # Closed: every undirected edge is shared by exactly two triangles, once in each direction.
    directed = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed)
    undirected = np.sort(directed, axis=1)
    _, uses = np.unique(undirected, axis=0, return_counts=True)
    assert (uses == 2).all()
    # Outward: the signed volume of every capsule is positive (the sum of origin tetrahedra).
    corners = geometry.vertices[triangles]
    signed = np.einsum("ij,ij->i", corners[:, 0], np.cross(corners[:, 1], corners[:, 2])) / 6
    assert signed.sum() > 0
    assert np.isfinite(geometry.vertices).all()
