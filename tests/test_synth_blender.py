"""synth in Blender: build one small asset of each topology in each format (plus planted ones), export,
re-import each file after a factory reset with Blender's own importer, and check what survives.

What survives per format is documented in anymate_data/blender/synth.py; in short: bones, mesh and
weights everywhere; all actions in fbx and glb, only the first action in dae.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from anymate_data.blender.synth import synth_asset  # noqa: E402  (after the bpy skip)
from anymate_data.synth import TOPOLOGIES, AssetSpec, build_geometry, expected, plan_assets  # noqa: E402
from anymate_data.synth.meshes import capsule_counts  # noqa: E402

pytestmark = pytest.mark.blender

SEED = 2024
#: Small assets keep the module quick: at most this many vertices for the clean ones.
MAX_TEST_VERTICES = 2500


@dataclasses.dataclass
class Scene:
    """What a scene holds, in world space. Per action: the keyframe frames and the posed bone heads
    (K, B, 3) in `bone_names` order."""

    bone_names: list[str]
    parents: dict[str, str | None]
    rest_heads: np.ndarray
    rest_tails: np.ndarray
    vertices: np.ndarray
    n_triangles: int
    weight_sums: np.ndarray
    influences: np.ndarray
    skinned_to_armature: bool
    n_armatures: int
    n_meshes: int
    actions: dict[str, tuple[list[float], np.ndarray]]


def pick_specs() -> list[AssetSpec]:
    """One small clean asset per (topology, format), two `unweighted_vertices` and one `too_many_bones`."""
    plan = plan_assets(150, seed=SEED, plants={"unweighted_vertices": 2, "too_many_bones": 1})
    chosen: dict[tuple, AssetSpec] = {}
    for spec in plan:
        n_vertices = sum(capsule_counts(r, s)[0] for r, s in zip(spec.mesh.rings, spec.mesh.segments))
        key = (spec.topology, spec.format) if spec.plant is None else (spec.plant, spec.index)
        if key not in chosen and (spec.plant is not None or n_vertices <= MAX_TEST_VERTICES):
            chosen[key] = spec
    assert all((t, f) in chosen for t in TOPOLOGIES for f in ("fbx", "glb", "dae"))
    return list(chosen.values())


def read_scene() -> Scene:
    """Collect the one armature and its skinned mesh of the current scene, and pose every action."""
    scene = bpy.context.scene
    armatures = [o for o in scene.objects if o.type == "ARMATURE"]
    meshes = [o for o in scene.objects if o.type == "MESH"]
    armature, mesh = armatures[0], meshes[0]
    world = np.array(armature.matrix_world)
    names = [bone.name for bone in armature.data.bones]
    heads = np.array([bone.head_local for bone in armature.data.bones])
    tails = np.array([bone.tail_local for bone in armature.data.bones])

    vertices = np.empty(len(mesh.data.vertices) * 3)
    mesh.data.vertices.foreach_get("co", vertices)
    mesh_world = np.array(mesh.matrix_world)
    vertices = vertices.reshape(-1, 3) @ mesh_world[:3, :3].T + mesh_world[:3, 3]
    sizes = np.empty(len(mesh.data.polygons), dtype=np.int32)
    mesh.data.polygons.foreach_get("loop_total", sizes)

    bone_groups = {g.index for g in mesh.vertex_groups if g.name in set(names)}
    sums = np.zeros(len(vertices))
    influences = np.zeros(len(vertices), dtype=int)
    for vertex in mesh.data.vertices:
        for element in vertex.groups:
            if element.group in bone_groups and element.weight > 0:
                sums[vertex.index] += element.weight
                influences[vertex.index] += 1
    skinned = any(m.type == "ARMATURE" and m.object == armature for m in mesh.modifiers)

    actions = {}
    animation = armature.animation_data
    if animation is not None:
        animation.use_nla = False  # evaluate the assigned action alone, whatever tracks an importer made
        for action in list(bpy.data.actions):
            animation.action = action
            if animation.action_slot is None:
                animation.action_slot = action.slots[0]
            frames = sorted(
                {round(key.co[0], 3) for curve in action.fcurves for key in curve.keyframe_points}
            )
            posed = []
            for frame in frames:
                scene.frame_set(int(np.floor(frame)), subframe=float(frame - np.floor(frame)))
                posed.append([armature.matrix_world @ pose_bone.head for pose_bone in armature.pose.bones])
            actions[action.name] = (frames, np.array(posed, dtype=np.float64))
    return Scene(
        bone_names=names,
        parents={b.name: b.parent.name if b.parent else None for b in armature.data.bones},
        rest_heads=heads @ world[:3, :3].T + world[:3, 3],
        rest_tails=tails @ world[:3, :3].T + world[:3, 3],
        vertices=vertices,
        n_triangles=int(np.sum(sizes - 2)),
        weight_sums=sums,
        influences=influences,
        skinned_to_armature=skinned,
        n_armatures=len(armatures),
        n_meshes=len(meshes),
        actions=actions,
    )


def import_file(path: Path) -> Scene:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if path.suffix == ".fbx":
        bpy.ops.import_scene.fbx(filepath=str(path), ignore_leaf_bones=False, use_image_search=False)
    elif path.suffix == ".glb":
        bpy.ops.import_scene.gltf(filepath=str(path), import_pack_images=False, disable_bone_shape=True)
    else:
        bpy.ops.wm.collada_import(filepath=str(path))
    return read_scene()


def authored_name(spec: AssetSpec, imported_name: str) -> str:
    """FBX imports `rig|rig|walk`, glTF `walk`, Collada `rigAction` (its one action is the first)."""
    if spec.format == "dae":
        return spec.actions[0].name
    return imported_name.split("|")[-1]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """spec name -> (spec, handler result, the scene as built, the scene read back from the file)."""
    out_dir = tmp_path_factory.mktemp("synth")
    results = {}
    for spec in pick_specs():
        bpy.ops.wm.read_factory_settings(use_empty=True)
        result = synth_asset({"spec": spec.to_dict(), "out_dir": str(out_dir)})
        source = read_scene()
        results[spec.name] = (spec, result, source, import_file(out_dir / result["files"][0]))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return out_dir, results


def test_files_are_written_whole_with_their_expected_counts(built):
    out_dir, results = built
    names = sorted(path.name for path in out_dir.iterdir())
    assert not [name for name in names if name.startswith(".tmp-")]
    assert names == sorted(f"{spec.name}.{spec.format}" for spec, *_ in results.values())
    for spec, result, _, _ in results.values():
        assert result["files"] == [f"{spec.name}.{spec.format}"]
        assert result["expected"] == expected(spec)
        assert result["seconds"] > 0


def test_bones_survive_with_names_parents_and_rest_heads(built):
    for spec, _, _, back in built[1].values():
        # One armature; no `_end` leaf bones from FBX, no extra glTF neutral bone, nothing dropped.
        assert back.n_armatures == 1 and back.n_meshes == 1, spec.name
        assert sorted(back.bone_names) == sorted(spec.bone_names), spec.name
        for name, parent in zip(spec.bone_names, spec.bone_parents):
            assert back.parents[name] == (spec.bone_names[parent] if parent >= 0 else None), (spec.name, name)
        order = [back.bone_names.index(name) for name in spec.bone_names]
        np.testing.assert_allclose(back.rest_heads[order], spec.bone_heads, atol=1e-4, err_msg=spec.name)
        if spec.format == "dae":  # only Collada (Blender profile) keeps tails; the others recompute them
            np.testing.assert_allclose(back.rest_tails[order], spec.bone_tails, atol=1e-4, err_msg=spec.name)
    assert any(len(spec.bone_names) >= 64 for spec, *_ in built[1].values())


def test_mesh_survives_vertex_for_vertex(built):
    from scipy.spatial import cKDTree

    for spec, result, _, back in built[1].values():
        assert len(back.vertices) == result["expected"]["vertices"], spec.name
        assert back.n_triangles == result["expected"]["triangles"], spec.name
        # Same positions (importers may reorder vertices): each imported vertex sits on a planned one.
        planned = build_geometry(spec).vertices
        distance, nearest = cKDTree(planned).query(back.vertices)
        assert distance.max() < 1e-4, (spec.name, distance.max())
        assert len(np.unique(nearest)) == len(planned), spec.name
        assert back.skinned_to_armature, spec.name


def test_weights_survive(built):
    for spec, result, _, back in built[1].values():
        unweighted = back.weight_sums == 0
        if spec.plant == "unweighted_vertices":
            assert spec.format in ("fbx", "dae")
            assert unweighted.sum() == result["expected"]["unweighted_vertices"] > 0.25 * len(back.vertices)
        else:
            assert not unweighted.any(), spec.name
        np.testing.assert_allclose(back.weight_sums[~unweighted], 1.0, atol=1e-5, err_msg=spec.name)
        assert back.influences.max() <= 4 and back.influences.max() >= 2, spec.name


def test_actions_survive_as_documented_per_format(built):
    for spec, result, _, back in built[1].values():
        wanted = result["expected"]
        assert len(back.actions) == wanted["actions"] == (1 if spec.format == "dae" else len(spec.actions))
        keyframes = {authored_name(spec, name): len(frames) for name, (frames, _) in back.actions.items()}
        assert keyframes == dict(zip(wanted["action_names"], wanted["keyframes_per_action"])), spec.name


def test_keyframe_poses_survive(built):
    """The posed bone heads at every keyframe of the file equal those of the scene that was exported,
    and keyframes of one action are distinct poses."""
    for spec, _, source, back in built[1].values():
        order = [back.bone_names.index(name) for name in source.bone_names]
        for name, (frames, posed) in back.actions.items():
            source_frames, source_posed = source.actions[authored_name(spec, name)]
            assert len(frames) == len(source_frames)
            np.testing.assert_allclose(
                posed[:, order], source_posed, atol=2e-4, err_msg=f"{spec.name} {name}"
            )
            moved = np.abs(np.diff(source_posed, axis=0)).max(axis=(1, 2))
            assert (moved > 1e-3).all(), (spec.name, name)


def test_exports_are_byte_identical_from_export_to_export(tmp_path):
    """Within one process (dates fixed, the FBX exporter's id caches emptied before each export)."""
    specs = {}
    for spec in plan_assets(60, seed=SEED + 1):
        small = sum(capsule_counts(r, s)[0] for r, s in zip(spec.mesh.rings, spec.mesh.segments)) < 1500
        if small and spec.format not in specs:
            specs[spec.format] = spec
    assert set(specs) == {"fbx", "glb", "dae"}
    for fmt, spec in specs.items():
        files = []
        for run in ("first", "second"):
            bpy.ops.wm.read_factory_settings(use_empty=True)
            result = synth_asset({"spec": spec.to_dict(), "out_dir": str(tmp_path / run)})
            files.append(tmp_path / run / result["files"][0])
        assert files[0].read_bytes() == files[1].read_bytes(), fmt
    dae = (tmp_path / "first" / f"{specs['dae'].name}.dae").read_bytes()
    assert re.findall(rb"<(?:created|modified)>([^<]*)<", dae) == [b"2025-01-01T00:00:00"] * 2


def test_a_seed_gives_the_same_files_in_other_processes_and_worker_counts(tmp_path):
    """The asset ids (sha256 of the files), and so the splits, of a seed do not change between runs:
    two synth runs in fresh worker processes, with one worker and with two, write the same bytes."""
    from anymate_data.config import Config, RunSection
    from anymate_data.stages.synth import make_assets

    for name, workers in (("one", 1), ("two", 2)):
        make_assets(tmp_path / name, count=5, seed=SEED, formats=("fbx", "glb", "dae"), plants={},
                    config=Config(run=RunSection(workers=workers)), quiet=True)
    written = sorted(p.name for p in (tmp_path / "one").iterdir() if p.is_file())
    assert {Path(n).suffix for n in written} >= {".fbx", ".glb", ".dae"}
    for name in written:
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes(), name
