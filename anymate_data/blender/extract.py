"""The `extract` handler: one asset file -> one rig record (anymate_data.rig), inside a Blender worker.

params: `path` (the main file), `asset_root` (the folder the asset may read), `out` (the rig .npz to
write), `fidelity_tolerance` (default 1e-4: an LBS max error above it sets `lbs_mismatch`; the asset
stays ok), `fidelity_frames` (default 3 keyframe poses checked), `max_keyframes_per_action`
(default: config's; an action with more keyframes is sampled evenly down to it, warning
`keyframes_sampled`), `expected_counts` (optional `{"vertices": int}` that an upstream stage knows; a
mesh far smaller than that is truncated).

Returns counts, fidelity, lbs_mismatch, warnings, timings, blender_version, output_sha256
(JSON-serializable).

How an asset ends when there is no rig to write. The rule: a valid file that simply holds no rig is
*dropped* (it does not belong in the dataset); a file the importer could not read whole, or read
wrongly, is *failed* (something is broken, and a person may want to look).

| reason | outcome | when |
|---|---|---|
| unsupported_format | failed | not .fbx / .glb / .gltf / .dae |
| external_reference_rejected | failed | a reference the policy refuses (docs/SECURITY.md): a glTF buffer URI, a Collada document reference, the file itself outside asset_root or reached through a symlink |
| missing_sidecar | failed | a glTF buffer file that is not in the asset's folder |
| non_finite_bind_matrix | failed | a glTF skin's inverse bind matrix holds NaN or Inf |
| unweighted_vertices | dropped | a glTF skinned primitive leaves vertices with all-zero or non-finite weights (Blender would invent weight 1 on the first joint) |
| ascii_fbx, unsupported_fbx_version | failed | FBX that Blender cannot read (text, older than 7.1) |
| import_error | failed | the importer raised, or the file is malformed / truncated |
| empty_scene | failed | the importer "finished" but made no object (e.g. XML that is not Collada) |
| mesh_truncated | failed | far fewer vertices than the file declares (corrupted Draco: 5 of 3538) |
| skin_unbound | failed | vertex groups name bones but no Armature modifier binds them (Collada) |
| non_finite_geometry | failed | NaN or infinite coordinates (for glTF read from the file: the importer turns them into 0) |
| no_armature | dropped | no armature with bones (a static mesh) |
| no_skinned_mesh | dropped | armature(s) but no mesh deformed by or parented to a bone |
| no_vertex_groups | dropped | the Armature modifier has no vertex groups to use (a bare skeleton) |
| no_skin_weights | dropped | vertex groups exist but no vertex carries deform weight |
| no_faces, degenerate_mesh | dropped | nothing to sample a surface from, or a zero-size mesh |
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from pathlib import Path

import bpy
import numpy as np

from anymate_data.formats import names as node_names
from anymate_data.blender.fidelity import check_fidelity
from anymate_data.blender.importers import ImportedAsset, import_asset, warm_up_importers
from anymate_data.blender.poses import (
    ArmatureAction,
    armature_actions,
    unread_objects_hidden,
    read_frame,
    skinning_matrices,
    visit_frames,
)
from anymate_data.blender.scene import (
    RestGeometry,
    SceneRig,
    armature_modifiers,
    asset_objects,
    classify_scene,
    enter_rest_state,
    read_rest_state,
    rest_weight_warnings,
    to_world,
)
from anymate_data.blender.shape_keys import PartShapeKeys, moving_poses, shape_key_animations
from anymate_data.config import ExtractSection
from anymate_data.errors import AssetDropped, AssetFailed
from anymate_data.formats.gltf import TRUNCATION_RATIO, declared_gltf_vertices
from anymate_data.geometry.poses import normalize_to_unit_box
from anymate_data.geometry.skinning import affine_inverse, normalize_skin_weights, prune_unweighted_bones
from anymate_data.rig import Rig, write_rig

# A caller that names no option gets the configuration's defaults (the stage always names them).
DEFAULTS = ExtractSection()
# An action whose skinning matrices all stay this close to identity (normalized space) moves nothing.
STILL_TOLERANCE = 1e-5
# Original weight sums this far from 1 mean the file's weights were not normalized (a triage hint).
UNNORMALIZED_TOLERANCE = 1e-3


def extract_asset(params: dict) -> dict:
    """Import `params["path"]`, write its rig to `params["out"]`, return the summary (see module doc)."""
    tolerance = float(params.get("fidelity_tolerance", DEFAULTS.fidelity_tolerance))
    n_checks = int(params.get("fidelity_frames", DEFAULTS.fidelity_frames))
    max_keyframes = int(params.get("max_keyframes_per_action", DEFAULTS.max_keyframes_per_action))
    imported = import_asset(Path(params["path"]), Path(params["asset_root"]))

    started = time.perf_counter()
    scene = bpy.context.scene
    check_not_truncated(imported, scene, params.get("expected_counts") or {})
    scene_rig = classify_scene(scene)
    for armature in scene_rig.armatures:
        armature.default_pose = imported.default_poses.get(armature.obj.name)
    animations = armature_actions(scene_rig)
    sampled = cap_keyframes(animations, max_keyframes)
    shape_keys = shape_key_animations(scene_rig)
    enter_rest_state(scene, scene_rig)
    rest = read_rest_state(scene_rig)
    rig, built = build_rig(scene, scene_rig, rest, animations, imported, shape_keys, tolerance)
    extract_s = time.perf_counter() - started

    started = time.perf_counter()
    fidelity = check_fidelity(scene, scene_rig, built.animations, built.pose_frames, rig, n_checks)
    fidelity_s = time.perf_counter() - started

    warnings = set(scene_rig.warnings) | set(built.warnings)
    if sampled:
        warnings.add("keyframes_sampled")
    if imported.stripped:
        warnings.add("texture_references_stripped")
    if imported.error_lines:
        warnings.add("importer_errors")
    summary = {
        "counts": built.counts,
        "fidelity": fidelity,
        "lbs_mismatch": bool(fidelity["checked"] and fidelity["max"] > tolerance),
        "warnings": sorted(warnings),
        "timings": {"import_s": imported.import_s, "extract_s": extract_s, "fidelity_s": fidelity_s},
        "blender_version": bpy.app.version_string,
        "source": {"format": imported.format, "file": imported.path.name},
        "importer_errors": imported.error_lines,
    }
    # The rig's bytes depend only on the asset: timings go to the record, not into the file, and so do
    # importer lines (they may name absolute paths). A resumed run's outputs then equal a whole run's.
    rig.meta = {key: value for key, value in summary.items() if key not in ("timings", "importer_errors")}
    data = write_rig(Path(params["out"]), rig)
    return dict(summary, output_sha256=hashlib.sha256(data).hexdigest())


def warm_up() -> None:
    """Called by a worker that preloads this handler (anymate_data/blender/worker.py), before its first
    job: the importers' one-time costs, so that they are start-up and not the first asset's time."""
    warm_up_importers()


def cap_keyframes(animations: list[ArmatureAction], max_keyframes: int) -> int:
    """Keep at most `max_keyframes` keyframes per action, evenly spread from the first to the last.

    Posing costs a frame change per keyframe, so a file declaring 200,000 keyframes would take minutes;
    the cap bounds it. Returns how many actions were sampled down.
    """
    sampled = 0
    for animation in animations:
        n_frames = animation.frames.size
        if n_frames > max_keyframes:
            chosen = np.unique(np.round(np.linspace(0, n_frames - 1, max_keyframes)).astype(np.int64))
            animation.frames = animation.frames[chosen]
            sampled += 1
    return sampled


def check_not_truncated(imported: ImportedAsset, scene, expected_counts: dict) -> None:
    """AssetFailed("mesh_truncated") when the scene's meshes hold far fewer vertices than declared."""
    declared = int(expected_counts.get("vertices") or 0)
    if imported.gltf_document is not None:
        declared = max(declared, declared_gltf_vertices(imported.gltf_document))
    if declared <= 0:
        return
    present = sum(len(obj.data.vertices) for obj in asset_objects(scene) if obj.type == "MESH")
    if present < TRUNCATION_RATIO * declared:
        raise AssetFailed("mesh_truncated", f"{present} vertices imported, the file declares {declared}")


@dataclasses.dataclass
class BuiltRig:
    """What build_rig learned besides the rig: counts, warnings, and the poses' exact sources."""

    counts: dict = dataclasses.field(default_factory=dict)
    warnings: set[str] = dataclasses.field(default_factory=set)
    animations: list[ArmatureAction] = dataclasses.field(default_factory=list)  # what pose_action indexes
    pose_frames: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))  # (K,) float64


def build_rig(
    scene, scene_rig: SceneRig, rest: RestGeometry, animations: list[ArmatureAction], imported: ImportedAsset,
    shape_keys: list[PartShapeKeys] = (), tolerance: float = DEFAULTS.fidelity_tolerance,
) -> tuple[Rig, BuiltRig]:
    """Normalize, weight, prune and pose: the Rig of anymate_data.rig (meta is filled in later)."""
    built = BuiltRig()
    built.warnings.update(rest_weight_warnings(scene_rig))
    vertices = rest.vertices
    if not np.isfinite(vertices).all():
        raise AssetFailed("non_finite_geometry", "the rest mesh has NaN or infinite coordinates")
    if rest.faces.shape[0] == 0:
        raise AssetDropped("no_faces", "the skinned meshes have no faces")
    center, scale = normalization(vertices)
    to_normalized = normalization_matrix(center, scale)

    n_vertices = vertices.shape[0]
    indptr, weight_bones, weight_values, sums = normalize_skin_weights(
        rest.weight_vertex, rest.weight_bone, rest.weight_value, n_vertices
    )
    if weight_bones.size == 0:
        raise AssetDropped("no_skin_weights", "no vertex carries weight on a deform bone")
    weighted = np.diff(indptr) > 0
    if np.any(np.abs(sums[weighted] - 1.0) > UNNORMALIZED_TOLERANCE):
        built.warnings.add("weights_not_normalized")

    parents = np.concatenate([np.where(a.parents >= 0, a.parents + a.offset, -1) for a in scene_rig.armatures])
    used = np.zeros(scene_rig.n_bones, dtype=bool)
    used[weight_bones] = True
    kept, kept_parents = prune_unweighted_bones(parents, used)
    new_index = np.full(scene_rig.n_bones, -1, dtype=np.int64)
    new_index[kept] = np.arange(kept.size)

    names = bone_names(scene_rig, imported, kept, built.warnings)
    heads = np.concatenate([to_world(a.rest_world, a.heads) for a in scene_rig.armatures])[kept]
    tails = np.concatenate([to_world(a.rest_world, a.tails) for a in scene_rig.armatures])[kept]
    rest_frames = np.concatenate([a.rest_world @ a.matrix_local for a in scene_rig.armatures])[kept]

    poses, pose_action, pose_frame, moving, representable = sample_poses(
        scene, scene_rig, animations, kept, to_normalized
    )
    if not representable:
        built.warnings.add("object_motion_not_representable")
    shape_key_poses = 0
    if shape_keys and len(pose_frame):
        diagonal = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
        moving_shapes = moving_poses(scene_rig, list(shape_keys), moving, pose_action, pose_frame, tolerance, diagonal)
        if moving_shapes.any():
            built.warnings.add("shape_key_motion")
            shape_key_poses = int(moving_shapes.sum())
            poses, pose_action, pose_frame, moving = keep_poses(poses, pose_action, pose_frame, moving, ~moving_shapes)
    built.animations = moving
    built.pose_frames = pose_frame

    rig = Rig(
        vertices=(vertices - center) * scale,
        faces=rest.faces,
        weight_indptr=indptr,
        weight_bones=new_index[weight_bones],
        weight_values=weight_values,
        weight_sums_original=sums,
        bone_names=names,
        bone_heads=(heads - center) * scale,
        bone_tails=(tails - center) * scale,
        bone_parents=kept_parents,
        bone_deform=np.ones(kept.size, dtype=bool),  # every kept bone carries weight (the rest are pruned)
        bone_rest_matrices=to_normalized @ rest_frames,
        pose_matrices=poses,
        pose_action=pose_action,
        pose_frame=pose_frame,
        action_names=[a.action.name for a in moving],
        center=center,
        scale=np.float64(scale),
    )
    # The rig stores float32: from here on, work with what a reader of the record gets.
    rig = Rig.from_arrays(rig.to_arrays())
    built.counts = {
        "vertices": n_vertices,
        "faces": int(rest.faces.shape[0]),
        "bones_before_pruning": scene_rig.n_bones,
        "bones": int(kept.size),
        "actions": len(moving),
        "keyframes": int(poses.shape[0]),
        "meshes_merged": len(scene_rig.parts),
        "loose_parts_dropped": scene_rig.loose_parts,
        "unweighted_vertices": int(n_vertices - weighted.sum()),
        "poses_left_out_for_shape_keys": shape_key_poses,
        "armatures": len(scene_rig.armatures),
    }
    return rig, built


def keep_poses(poses, pose_action, pose_frame, actions, keep):
    """The poses where `keep` (K,) bool holds, and the actions that still have one (renumbered)."""
    poses, pose_action, pose_frame = poses[keep], pose_action[keep], pose_frame[keep]
    used = np.unique(pose_action)
    renumber = np.full(len(actions), -1, dtype=np.int32)
    renumber[used] = np.arange(used.size, dtype=np.int32)
    return poses, renumber[pose_action], pose_frame, [actions[i] for i in used]


def normalization(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    """Center (3,) float64 of the bounding box and the uniform scale that fits it in [-1, 1]."""
    if not np.ptp(vertices, axis=0).max() > 0:
        raise AssetDropped("degenerate_mesh", "the mesh has zero size")
    return normalize_to_unit_box(vertices)


def normalization_matrix(center: np.ndarray, scale: float) -> np.ndarray:
    """(4, 4) float64 N with N @ [x, 1] = [(x - center) * scale, 1]."""
    matrix = np.eye(4) * scale
    matrix[3, 3] = 1.0
    matrix[:3, 3] = -center * scale
    return matrix


def bone_names(scene_rig: SceneRig, imported: ImportedAsset, kept: np.ndarray, warnings: set) -> list[str]:
    """Kept bones' names: the file's originals where Blender cut them, unique across armatures."""
    names = [name for armature in scene_rig.armatures for name in armature.names]
    if node_names.may_be_cut(names):
        file_names = node_names.file_node_names(imported.path, imported.format, imported.gltf_document)
        file_names, cut = node_names.capped_names(file_names)
        if cut:
            warnings.add("bone_name_cut")
        recovered = node_names.recover_long_names(names, file_names)
        if recovered != names:
            warnings.add("bone_names_truncated")
            names = recovered
    owners = [armature.obj.name for armature in scene_rig.armatures for _ in armature.names]
    unique, taken = [], set()
    for index in kept:
        name = names[index]
        if name in taken:
            # Several armatures (or a repeated long name): qualify by the armature, then number.
            name = f"{owners[index]}/{names[index]}"
            number = 2
            while name in taken:
                name, number = f"{owners[index]}/{names[index]}#{number}", number + 1
            warnings.add("bone_names_deduplicated")
        taken.add(name)
        unique.append(name)
    return unique


def sample_poses(
    scene, scene_rig: SceneRig, animations: list[ArmatureAction], kept: np.ndarray, to_normalized: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list, bool]:
    """Skinning matrices of the kept bones at every keyframe of every action that moves them.

    Returns poses (K, B, 4, 4) float64 in normalized space, pose_action (K,) int32 (index into the
    returned actions), pose_frame (K,) float64, the actions that move the armature, and False when some
    armature's parts moved differently at the object level (see scene.skinning_matrices).
    """
    from_normalized = affine_inverse(to_normalized)
    poses, pose_action, pose_frame, moving = [], [], [], []
    all_representable = True
    # Meshes need not deform, nor be evaluated at all, while only bone matrices are read.
    with armature_modifiers(scene_rig, enabled=False), unread_objects_hidden(scene_rig):
        for animation in animations:
            frames = [read_frame(scene_rig) for _ in visit_frames(scene, scene_rig, animation)]
            world, representable = skinning_matrices(scene_rig, frames)
            all_representable &= representable
            matrices = to_normalized @ world[:, kept] @ from_normalized
            if np.abs(matrices - np.eye(4)).max() <= STILL_TOLERANCE:
                continue  # keys nothing that moves a kept bone
            poses.append(matrices)
            pose_action.append(np.full(len(matrices), len(moving), dtype=np.int32))
            pose_frame.append(animation.frames)
            moving.append(animation)
    if not poses:
        return np.zeros((0, kept.size, 4, 4)), np.zeros(0, np.int32), np.zeros(0), [], all_representable
    return (
        np.concatenate(poses),
        np.concatenate(pose_action),
        np.concatenate(pose_frame),
        moving,
        all_representable,
    )
