"""Extraction inside Blender (bpy in the pytest process): real assets, broken inputs, assets built in code.

Real and broken assets come from ../shared/assets (skipped when absent); the assets built in code need
only bpy. One module-scoped fixture extracts the 19 real assets once for the tests that read them.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import BROKEN_ASSETS, REAL_ASSETS, REPO

bpy = pytest.importorskip("bpy")

from anymate_data.blender.extract import extract_asset  # noqa: E402 (after the bpy skip)
from anymate_data.blender.importers import reset_scene  # noqa: E402 (after the bpy skip)
from anymate_data.blender.scene import classify_scene  # noqa: E402 (after the bpy skip)
from anymate_data.errors import AssetDropped, AssetFailed, AssetOutcome  # noqa: E402 (after the bpy skip)
from anymate_data.rig import read_rig  # noqa: E402 (after the bpy skip)

pytestmark = pytest.mark.blender

P99_LIMIT = 1e-5
MAX_LIMIT = 1e-4
PASSWD = Path("/etc/passwd").read_bytes()

# What each broken input must end as (reason and outcome), see the extract module's docstring.
BROKEN_OUTCOMES = {
    "bad_chunk_length.glb": ("failed", "import_error"),
    "deep_node_chain_3000.gltf": ("failed", "import_error"),
    "draco_corrupted_payload.glb": ("failed", "mesh_truncated"),
    "external_buffer_uri_etc_passwd.glb": ("failed", "external_reference_rejected"),
    "fbx_magic_random_payload.fbx": ("failed", "import_error"),
    "malformed_xml_truncated.dae": ("failed", "import_error"),
    "malformed_xml_unclosed_tag.dae": ("failed", "import_error"),
    "node_cycle.gltf": ("failed", "import_error"),
    "not_collada_root.dae": ("failed", "empty_scene"),
    "real_ascii_fbx_heaps_Model.fbx": ("failed", "ascii_fbx"),
    "real_fbx_6100_binary_ufbx_max2009_blob.fbx": ("failed", "unsupported_fbx_version"),
    "real_rigged_no_skin_weights_unirig_bird.fbx": ("dropped", "no_vertex_groups"),
    "real_skeleton_only_no_mesh_kaykit_Med_General.glb": ("dropped", "no_skinned_mesh"),
    "real_static_mesh_no_rig_godot_mob.glb": ("dropped", "no_armature"),
    "real_static_mesh_no_rig_quaternius_Male_Standing.fbx": ("dropped", "no_armature"),
    "skin_joint_index_out_of_range.gltf": ("failed", "import_error"),
    "skin_joints_not_in_scene.dae": ("dropped", "no_vertex_groups"),
    "skin_missing_geometry.dae": ("dropped", "no_skinned_mesh"),
    "truncated_half_quaternius_Cat.fbx": ("failed", "import_error"),
    "truncated_header_only.fbx": ("failed", "import_error"),
    "zero_byte.glb": ("failed", "import_error"),
}


def extract(path: Path, out: Path, **params) -> dict:
    return extract_asset({"path": str(path), "asset_root": str(path.parent), "out": str(out), **params})


def outcome_of(path: Path, out: Path) -> AssetOutcome:
    with pytest.raises(AssetOutcome) as caught:
        extract(path, out)
    return caught.value


def without_timings(summary: dict) -> dict:
    return {key: value for key, value in summary.items() if key != "timings"}


# ---- the 19 real assets ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def manifest() -> list[dict]:
    if not REAL_ASSETS.is_dir():
        pytest.skip("../shared/assets/real is not present")
    return json.loads((REAL_ASSETS / "manifest.json").read_text())


@pytest.fixture(scope="module")
def extracted(manifest, tmp_path_factory) -> dict[str, tuple[dict, Path]]:
    """file (as the manifest names it) -> (extract result, rig path), for every real asset."""
    out = tmp_path_factory.mktemp("real")
    results = {}
    for entry in manifest:
        path = REAL_ASSETS / entry["file"]
        rig_path = out / (path.stem + ".npz")
        results[entry["file"]] = (extract(path, rig_path), rig_path)
    return results


def test_every_real_asset_gets_a_rig_and_a_json_summary(manifest, extracted):
    assert len(extracted) == len(manifest) == 19
    for result, rig_path in extracted.values():
        json.dumps(result)  # the worker sends it as one JSON line
        assert result["output_sha256"] == hashlib.sha256(rig_path.read_bytes()).hexdigest()
        assert result["blender_version"].startswith("4.5")
        assert set(result["timings"]) == {"import_s", "extract_s", "fidelity_s"}


def test_counts_agree_with_what_blender_reports_in_the_manifest(manifest, extracted):
    for entry in manifest:
        counts = extracted[entry["file"]][0]["counts"]
        assert counts["vertices"] == entry["verts"], entry["file"]
        assert counts["bones_before_pruning"] == sum(entry["bones"]), entry["file"]
        assert counts["armatures"] == entry["armatures"], entry["file"]
        assert counts["meshes_merged"] == entry["skinned_meshes"], entry["file"]
        assert counts["actions"] == entry["actions"], entry["file"]
        assert counts["unweighted_vertices"] == entry["unweighted_skinned_verts"], entry["file"]
        assert counts["loose_parts_dropped"] == 0, entry["file"]
        assert (counts["keyframes"] > 0) == (entry["actions"] > 0), entry["file"]
        assert 0 < counts["bones"] <= counts["bones_before_pruning"], entry["file"]
        assert counts["faces"] > 0, entry["file"]


def test_every_animated_asset_reproduces_blenders_own_deformation(manifest, extracted):
    for entry in manifest:
        result = extracted[entry["file"]][0]
        fidelity = result["fidelity"]
        if entry["actions"] == 0:
            assert fidelity["checked"] is False, entry["file"]
            continue
        assert fidelity["checked"] is True, entry["file"]
        assert len(fidelity["frames"]) == min(3, result["counts"]["keyframes"]), entry["file"]
        assert fidelity["p99"] <= P99_LIMIT, (entry["file"], fidelity)
        assert fidelity["max"] <= MAX_LIMIT, (entry["file"], fidelity)
        assert result["lbs_mismatch"] is False, entry["file"]


def test_rig_records_hold_the_invariants_readers_rely_on(extracted):
    for name, (result, rig_path) in extracted.items():
        rig = read_rig(rig_path)
        n_vertices, n_bones = rig.n_vertices, rig.n_bones
        assert rig.meta["counts"] == result["counts"], name
        assert "timings" not in rig.meta  # timings would make the same input give different bytes
        assert n_vertices == result["counts"]["vertices"] and n_bones == result["counts"]["bones"], name
        for array in (rig.vertices, rig.bone_heads, rig.bone_tails, rig.pose_matrices, rig.weight_values):
            assert np.isfinite(array).all(), name
        # Normalized: inside [-1, 1], touching it along the longest side, centered.
        assert np.abs(rig.vertices).max() == pytest.approx(1.0, abs=1e-6), name
        np.testing.assert_allclose((rig.vertices.max(0) + rig.vertices.min(0)) / 2, 0, atol=1e-6)
        assert rig.faces.min() >= 0 and rig.faces.max() < n_vertices, name
        assert np.all(rig.faces[:, 0] != rig.faces[:, 1]), name  # no degenerate index pairs
        # Weights: CSR rows over kept bones, each non-empty row sums to 1.
        assert rig.weight_indptr[0] == 0 and rig.weight_indptr[-1] == rig.weight_bones.size, name
        assert rig.weight_bones.min() >= 0 and rig.weight_bones.max() < n_bones, name
        row_sums = np.add.reduceat(rig.weight_values, rig.weight_indptr[:-1][np.diff(rig.weight_indptr) > 0])
        np.testing.assert_allclose(row_sums, 1.0, atol=1e-5)
        assert np.unique(rig.weight_bones).size == n_bones, name  # pruned: every bone carries weight
        # Bones: a forest in topological order, unique names, non-zero length.
        assert np.all(rig.bone_parents < np.arange(n_bones)) and rig.bone_parents.min() >= -1, name
        assert len(set(rig.bone_names.tolist())) == n_bones, name
        assert np.all(np.linalg.norm(rig.bone_tails - rig.bone_heads, axis=1) > 0), name
        # Poses: affine matrices, one action index and frame per pose.
        assert rig.pose_matrices.shape == (rig.n_poses, n_bones, 4, 4), name
        np.testing.assert_allclose(rig.pose_matrices[:, :, 3], np.tile([0, 0, 0, 1], (rig.n_poses, n_bones, 1)))
        assert rig.pose_action.shape == rig.pose_frame.shape == (rig.n_poses,), name
        if rig.n_poses:
            assert rig.pose_action.max() < rig.action_names.size, name
            assert np.unique(rig.pose_action).size == rig.action_names.size, name


def test_blender_made_fbx_end_bones_are_pruned_as_unweighted(extracted):
    for name in ("quaternius_KnightCharacter.fbx", "quaternius_Cat.fbx", "quaternius_Dragon.fbx"):
        names = read_rig(extracted[name][1]).bone_names.tolist()
        assert not [bone for bone in names if bone.endswith("_end")], name
    knight = extracted["quaternius_KnightCharacter.fbx"][0]["counts"]
    assert knight["bones_before_pruning"] == 42 and knight["bones"] == 28


def test_control_bones_without_weights_are_pruned(extracted):
    counts = extracted["chinedufn_leg_with_control_bones.dae"][0]["counts"]
    assert counts["bones_before_pruning"] == 9 and counts["bones"] == 4  # 4 deform vertex groups


def test_two_armatures_merge_into_one_forest_with_each_meshs_own_bones(tmp_path):
    dragon = REAL_ASSETS / "quaternius_Dragon.fbx"
    if not dragon.exists():
        pytest.skip("../shared/assets/real is not present")
    result = extract(dragon, tmp_path / "dragon.npz")
    rig = read_rig(tmp_path / "dragon.npz")
    scene = bpy.context.scene
    eye_bones = {bone.name for bone in scene.objects["EyeArmature"].data.bones}
    eye_vertices = len(scene.objects["Eyes"].data.vertices)
    assert result["counts"]["armatures"] == 2 and result["counts"]["meshes_merged"] == 2

    names = rig.bone_names.tolist()
    is_eye_bone = np.array([name in eye_bones for name in names])
    assert is_eye_bone.sum() == 1 and rig.bone_parents[is_eye_bone][0] == -1  # its own root
    # Parts are merged in object-name order: "Dragon" then "Eyes".
    rows = np.repeat(np.arange(rig.n_vertices), np.diff(rig.weight_indptr))
    from_eyes = rows >= rig.n_vertices - eye_vertices
    assert is_eye_bone[rig.weight_bones[from_eyes]].all()
    assert not is_eye_bone[rig.weight_bones[~from_eyes]].any()
    # The dragon's actions animate the dragon armature only: the eye bone stays at rest in every pose.
    np.testing.assert_allclose(
        rig.pose_matrices[:, is_eye_bone], np.broadcast_to(np.eye(4), (rig.n_poses, 1, 4, 4)), atol=1e-5
    )


# ---- broken inputs ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def broken() -> Path:
    if not BROKEN_ASSETS.is_dir():
        pytest.skip("../shared/assets/broken is not present")
    return BROKEN_ASSETS


@pytest.mark.parametrize("name", sorted(BROKEN_OUTCOMES))
def test_each_broken_input_ends_with_its_specific_reason(broken, tmp_path, name):
    status, reason = BROKEN_OUTCOMES[name]
    started = time.perf_counter()
    outcome = outcome_of(broken / name, tmp_path / "rig.npz")
    assert (outcome.status, outcome.reason) == (status, reason), outcome
    assert isinstance(outcome, AssetFailed if status == "failed" else AssetDropped)
    assert not list(tmp_path.iterdir())  # no rig, not even a temporary file
    assert time.perf_counter() - started < 20  # the 20 KB FBX memory bomb is refused before parsing


@pytest.mark.parametrize("name", ["malformed_xml_truncated.dae", "malformed_xml_unclosed_tag.dae"])
def test_a_collada_parse_failure_says_what_and_where(broken, tmp_path, name):
    # Blender's own exception says only "Parsing errors in Document (see Blender Console)".
    outcome = outcome_of(broken / name, tmp_path / "rig.npz")
    assert outcome.message.startswith("bad XML: ") and "(line " in outcome.message


def test_a_buffer_naming_etc_passwd_refuses_the_asset_and_nothing_is_read(broken, tmp_path):
    outcome = outcome_of(broken / "external_buffer_uri_etc_passwd.glb", tmp_path / "rig.npz")
    assert outcome.reason == "external_reference_rejected"
    lines = [line for line in PASSWD.splitlines() if line.strip()]
    assert not any(line.decode(errors="replace") in str(outcome) for line in lines)
    assert not list(tmp_path.rglob("*"))
    assert len(bpy.data.images) == 0  # nothing was imported


def test_an_image_naming_etc_passwd_is_stripped_and_the_rig_extracted(broken, tmp_path):
    # The Trex of this file is a whole rigged asset; only its texture points at /etc/passwd.
    result = extract(broken / "external_image_uri_etc_passwd.glb", tmp_path / "rig.npz")
    assert "texture_references_stripped" in result["warnings"]
    assert result["counts"]["bones"] > 8 and result["counts"]["vertices"] > 1000
    lines = [line for line in PASSWD.splitlines() if line.strip()]
    for path in tmp_path.rglob("*"):
        assert PASSWD not in path.read_bytes() and lines[0] not in path.read_bytes()
    # The importer never saw the URI: no image names the file, none holds its bytes.
    for image in bpy.data.images:
        assert "passwd" not in image.filepath
        assert image.packed_file is None or lines[0] not in bytes(image.packed_file.data)


def test_a_failed_import_leaves_nothing_behind(broken, tmp_path):
    fox = REAL_ASSETS / "khronos_Fox.glb"
    alone = extract(fox, tmp_path / "alone.npz")
    half_built = outcome_of(broken / "skin_joint_index_out_of_range.gltf", tmp_path / "broken.npz")
    assert half_built.reason == "import_error"
    assert len(bpy.context.scene.objects) > 0  # the importer did leave a partial scene behind
    after = extract(fox, tmp_path / "after.npz")
    # Byte for byte the same record (the rig holds no timings), hence the same output hash.
    assert (tmp_path / "alone.npz").read_bytes() == (tmp_path / "after.npz").read_bytes()
    assert alone["output_sha256"] == after["output_sha256"]
    assert without_timings(alone) == without_timings(after)


def test_expected_counts_far_above_the_mesh_mean_truncation(tmp_path):
    fox = REAL_ASSETS / "khronos_Fox.glb"
    if not fox.exists():
        pytest.skip("../shared/assets/real is not present")
    with pytest.raises(AssetFailed) as caught:
        extract(fox, tmp_path / "rig.npz", expected_counts={"vertices": 100_000})
    assert caught.value.reason == "mesh_truncated"


def test_an_lbs_error_above_the_tolerance_is_flagged_not_a_failure(tmp_path):
    cylinder = REAL_ASSETS / "blenderio_skinned_cylinder" / "03_skinned_cylinder.gltf"
    if not cylinder.exists():
        pytest.skip("../shared/assets/real is not present")
    result = extract(cylinder, tmp_path / "rig.npz", fidelity_tolerance=0.0, fidelity_frames=1)
    assert result["lbs_mismatch"] is True and len(result["fidelity"]["frames"]) == 1
    assert "lbs_mismatch" not in result["warnings"]  # one field, not also a warning
    assert (tmp_path / "rig.npz").exists()


# ---- assets built in code --------------------------------------------------------------------------

COLUMN_RINGS, COLUMN_SIDES = 9, 8


def build_column_rig(with_cap: bool = True, with_modifier: bool = True, with_loose_part: bool = False):
    """A 3-bone chain (root, mid, tip along +Z), a column skinned to root and mid, a cube cap parented
    to the tip bone, and a 20-frame action bending mid and tip."""
    from mathutils import Matrix

    reset_scene()
    scene = bpy.context.scene
    armature = bpy.data.objects.new("Rig", bpy.data.armatures.new("Rig"))
    scene.collection.objects.link(armature)
    bpy.context.view_layer.objects.active = armature
    bpy.ops.object.mode_set(mode="EDIT")
    parent = None
    for index, name in enumerate(("root", "mid", "tip")):
        bone = armature.data.edit_bones.new(name)
        bone.head, bone.tail = (0, 0, index), (0, 0, index + 1)
        bone.parent = parent
        parent = bone
    bpy.ops.object.mode_set(mode="OBJECT")

    angles = 2 * np.pi * np.arange(COLUMN_SIDES) / COLUMN_SIDES
    heights = np.linspace(0, 2, COLUMN_RINGS)
    vertices = [(0.2 * np.cos(a), 0.2 * np.sin(a), z) for z in heights for a in angles]
    faces = [
        (
            r * COLUMN_SIDES + k,
            r * COLUMN_SIDES + (k + 1) % COLUMN_SIDES,
            (r + 1) * COLUMN_SIDES + (k + 1) % COLUMN_SIDES,
            (r + 1) * COLUMN_SIDES + k,
        )
        for r in range(COLUMN_RINGS - 1)
        for k in range(COLUMN_SIDES)
    ]
    body = _mesh_object("Body", vertices, faces)
    body.parent = armature
    root_group, mid_group = body.vertex_groups.new(name="root"), body.vertex_groups.new(name="mid")
    for index, (_, _, z) in enumerate(vertices):
        blend = float(np.clip(z - 0.5, 0.0, 1.0))
        root_group.add([index], 1.0 - blend, "REPLACE")
        mid_group.add([index], blend, "REPLACE")
    if with_modifier:
        body.modifiers.new("Armature", "ARMATURE").object = armature

    cube = [(x, y, z) for x in (-0.15, 0.15) for y in (-0.15, 0.15) for z in (2.35, 2.65)]
    cube_faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    if with_cap:
        cap = _mesh_object("Cap", cube, cube_faces)
        cap.parent, cap.parent_type, cap.parent_bone = armature, "BONE", "tip"
        bpy.context.view_layer.update()
        cap.matrix_world = Matrix.Identity(4)
    if with_loose_part:
        _mesh_object("Pebble", [(x + 1, y, z - 2) for x, y, z in cube], cube_faces)

    for pose_bone in armature.pose.bones:
        pose_bone.rotation_mode = "XYZ"
    for frame, angle in ((1, 0.0), (10, 0.6), (20, -0.4)):
        armature.pose.bones["mid"].rotation_euler = (angle, 0, 0)
        armature.pose.bones["tip"].rotation_euler = (0, angle, 0)
        for name in ("mid", "tip"):
            armature.pose.bones[name].keyframe_insert("rotation_euler", frame=frame)
    armature.animation_data.action.name = "Bend"
    scene.frame_set(1)
    bpy.context.view_layer.update()
    return armature


def _mesh_object(name, vertices, faces):
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(vertices, [], faces)
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


@pytest.mark.parametrize("file_format", ["glb", "fbx"])
def test_a_mesh_parented_to_a_bone_is_included_with_weight_one_on_that_bone(tmp_path, file_format):
    build_column_rig()
    path = tmp_path / f"column.{file_format}"
    if file_format == "glb":
        bpy.ops.export_scene.gltf(filepath=str(path), export_format="GLB")
    else:
        bpy.ops.export_scene.fbx(filepath=str(path))
    result = extract(path, tmp_path / "rig.npz")
    rig = read_rig(tmp_path / "rig.npz")
    cap_vertices = len(bpy.context.scene.objects["Cap"].data.vertices)

    assert result["counts"]["meshes_merged"] == 2 and result["counts"]["loose_parts_dropped"] == 0
    tip = rig.bone_names.tolist().index("tip")
    cap_rows = np.arange(rig.n_vertices - cap_vertices, rig.n_vertices)  # "Body" < "Cap"
    assert np.all(np.diff(rig.weight_indptr)[cap_rows] == 1)
    assert np.all(rig.weight_bones[rig.weight_indptr[cap_rows]] == tip)
    assert np.all(rig.weight_values[rig.weight_indptr[cap_rows]] == 1.0)
    # The tip moves in the animation, the cap with it, and LBS reproduces that.
    assert np.abs(rig.pose_matrices[:, tip] - np.eye(4)).max() > 0.1
    assert result["fidelity"]["checked"] and result["fidelity"]["max"] <= MAX_LIMIT


def test_collada_round_trip_keeps_skin_and_animation(tmp_path):
    build_column_rig(with_cap=False)
    path = tmp_path / "column.dae"
    bpy.ops.wm.collada_export(filepath=str(path))
    result = extract(path, tmp_path / "rig.npz")
    assert result["counts"]["vertices"] == COLUMN_RINGS * COLUMN_SIDES
    # Every quad becomes two triangles (proper triangulation, not polygons cut to 3 indices).
    assert result["counts"]["faces"] == 2 * (COLUMN_RINGS - 1) * COLUMN_SIDES
    assert result["counts"]["actions"] == 1 and result["fidelity"]["max"] <= MAX_LIMIT


def test_bone_names_longer_than_blenders_63_bytes_come_from_the_file(tmp_path):
    build_column_rig()
    path = tmp_path / "column.gltf"
    bpy.ops.export_scene.gltf(filepath=str(path), export_format="GLTF_SEPARATE")
    # Two names that share their first 63 bytes: Blender keeps "x"*63 and "x"*59 + ".001".
    long_names = {
        "root": "r" * 40 + "_root_bone_with_a_long_descriptive_name",
        "mid": "x" * 70 + "_mid",
        "tip": "x" * 70 + "_tip",
    }
    document = json.loads(path.read_text())
    for node in document["nodes"]:
        node["name"] = long_names.get(node.get("name"), node.get("name"))
    path.write_text(json.dumps(document))

    result = extract(path, tmp_path / "rig.npz")
    names = read_rig(tmp_path / "rig.npz").bone_names.tolist()
    assert sorted(names) == sorted(long_names.values())
    assert "bone_names_truncated" in result["warnings"]
    assert max(len(bone.name.encode()) for bone in bpy.context.scene.objects["Rig"].data.bones) <= 63


def test_collada_bone_names_longer_than_63_bytes_come_from_the_file(tmp_path):
    build_column_rig(with_cap=False)
    path = tmp_path / "column.dae"
    bpy.ops.wm.collada_export(filepath=str(path))
    long_mid = "x" * 70 + "_mid"
    path.write_text(path.read_text().replace('name="mid"', f'name="{long_mid}"'))
    result = extract(path, tmp_path / "rig.npz")
    # (Blender's Collada importer then cannot find its own cut bone for the animation: the skin stays.)
    assert read_rig(tmp_path / "rig.npz").bone_names.tolist() == ["root", long_mid]
    assert "bone_names_truncated" in result["warnings"]


def test_two_animated_armatures_with_the_same_bone_names_get_unique_names(tmp_path):
    first = build_column_rig(with_cap=False)
    scene = bpy.context.scene
    second = first.copy()  # shares the action: both armatures bend
    second.data = first.data.copy()
    second.name = "Twin"
    scene.collection.objects.link(second)
    body = scene.objects["Body"].copy()
    body.data = scene.objects["Body"].data.copy()
    body.name = "TwinBody"
    scene.collection.objects.link(body)
    body.parent = second
    body.modifiers["Armature"].object = second
    second.location.x = 3.0
    path = tmp_path / "twins.glb"
    bpy.ops.export_scene.gltf(filepath=str(path), export_format="GLB")

    result = extract(path, tmp_path / "rig.npz")
    rig = read_rig(tmp_path / "rig.npz")
    names = rig.bone_names.tolist()
    assert result["counts"]["armatures"] == 2 and len(set(names)) == len(names) == 4  # root, mid twice
    assert "bone_names_deduplicated" in result["warnings"]
    assert sum(name.endswith("/root") for name in names) == 1
    assert result["fidelity"]["checked"] and result["fidelity"]["max"] <= MAX_LIMIT
    # glTF keeps one animation for both skins; Blender imports it as one action with a slot per
    # armature, and both slots are played together: both mid bones move (the roots are not keyed).
    assert rig.action_names.tolist() == ["Bend"]
    assert len(bpy.data.actions["Bend"].slots) == 2
    moved = np.abs(rig.pose_matrices - np.eye(4)).max(axis=(0, 2, 3)) > 1e-3
    assert moved.tolist() == [not name.endswith("root") for name in names]


def test_a_skin_without_an_armature_modifier_is_unbound():
    build_column_rig(with_cap=False, with_modifier=False)
    with pytest.raises(AssetFailed) as caught:
        classify_scene(bpy.context.scene)
    assert caught.value.reason == "skin_unbound"


def test_unskinned_loose_parts_are_dropped_and_counted(tmp_path):
    build_column_rig(with_loose_part=True)
    path = tmp_path / "column.glb"
    bpy.ops.export_scene.gltf(filepath=str(path), export_format="GLB")
    result = extract(path, tmp_path / "rig.npz")
    assert result["counts"]["loose_parts_dropped"] == 1 and result["counts"]["meshes_merged"] == 2
    # The pebble sat 2 units below the column; without it the mesh spans z in [0, 2.65] (world space).
    rig = read_rig(tmp_path / "rig.npz")
    world = rig.vertices / rig.scale + rig.center
    assert world[:, 2].min() == pytest.approx(0.0, abs=1e-5)
    assert world[:, 2].max() == pytest.approx(2.65, abs=1e-5)


def test_formats_other_than_the_four_are_refused(tmp_path):
    for name in ("scene.blend", "mesh.obj", "noextension"):
        (tmp_path / name).write_bytes(b"BLENDER-v300")
        with pytest.raises(AssetFailed) as caught:
            extract(tmp_path / name, tmp_path / "rig.npz")
        assert caught.value.reason == "unsupported_format"


def test_an_asset_file_outside_its_folder_is_refused(tmp_path):
    inside, outside = tmp_path / "asset", tmp_path / "elsewhere.glb"
    inside.mkdir()
    outside.write_bytes(b"glTF")
    (inside / "link.glb").symlink_to(outside)
    with pytest.raises(AssetFailed) as caught:
        extract_asset({"path": str(inside / "link.glb"), "asset_root": str(inside), "out": str(tmp_path / "r.npz")})
    assert caught.value.reason == "external_reference_rejected"


# The child process extracts an FBX and a Collada file whose texture paths name a FIFO; this process
# watches the FIFO. Opening it for reading would hang an importer, so the child runs apart.
FIFO_CHILD = textwrap.dedent(
    """
    import json, sys
    from anymate_data.blender.extract import extract_asset
    results = {}
    for path in sys.argv[2:]:
        result = extract_asset({"path": path, "asset_root": sys.argv[1], "out": path + ".npz"})
        results[path] = result["counts"]["vertices"]
    print("RESULTS " + json.dumps(results))
    """
)


def test_fbx_and_collada_texture_paths_are_never_opened(tmp_path):
    build_column_rig(with_cap=False)
    fbx, dae = tmp_path / "column.fbx", tmp_path / "column.dae"
    bpy.ops.wm.collada_export(filepath=str(dae))  # before the material: its texture would lack UVs
    placeholder = tmp_path / "tex" / "AAAA.png"  # does not exist at export; same length as the FIFO
    placeholder.parent.mkdir()
    image = bpy.data.images.new("skin", 4, 4)
    image.filepath = str(placeholder)
    image.source = "FILE"
    material = bpy.data.materials.new("skin")
    material.use_nodes = True
    texture = material.node_tree.nodes.new("ShaderNodeTexImage")
    texture.image = image
    material.node_tree.links.new(texture.outputs["Color"], material.node_tree.nodes["Principled BSDF"].inputs[0])
    bpy.context.scene.objects["Body"].data.materials.append(material)
    bpy.ops.export_scene.fbx(filepath=str(fbx), path_mode="RELATIVE")  # "tex/AAAA.png"
    fifo = placeholder.with_name("FIFO.png")
    os.mkfifo(fifo)
    data = fbx.read_bytes()
    assert b"AAAA.png" in data  # FBX strings carry their length: the new path has the same length
    fbx.write_bytes(data.replace(b"AAAA.png", b"FIFO.png"))
    # The Collada exporter leaves out images that do not exist: name the FIFO in the XML directly.
    image_xml = f'<image id="skin-image" name="skin"><init_from>{fifo}</init_from></image>'.encode()
    data = dae.read_bytes()
    if b"<library_images/>" in data:
        data = data.replace(b"<library_images/>", b"<library_images>" + image_xml + b"</library_images>")
    elif b"<library_images>" in data:
        data = data.replace(b"<library_images>", b"<library_images>" + image_xml, 1)
    else:
        data = data.replace(
            b"<library_geometries>",
            b"<library_images>" + image_xml + b"</library_images><library_geometries>",
            1,
        )
    assert str(fifo).encode() in data
    dae.write_bytes(data)

    child = subprocess.Popen(
        [sys.executable, "-c", FIFO_CHILD, str(tmp_path), str(fbx), str(dae)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    opened = False
    deadline = time.monotonic() + 120
    while child.poll() is None and time.monotonic() < deadline:
        try:  # succeeds only while some process holds the FIFO open for reading
            os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
            opened = True  # closing our end gives the reader EOF, so the child goes on
        except OSError:
            time.sleep(0.005)
    if child.poll() is None:
        child.kill()
    output = child.communicate()[0]
    assert not opened, "an importer opened a texture path"
    assert "RESULTS " in output, output[-3000:]
    results = json.loads(output.split("RESULTS ", 1)[1].splitlines()[0])
    assert set(results.values()) == {COLUMN_RINGS * COLUMN_SIDES}
