"""LBS fidelity: does the stored rig reproduce Blender's own deformation?

At a few keyframe poses, the *stored* rest mesh (float32, normalized) is posed with the stored weights
and matrices (`linear_blend_skinning`) and compared with Blender's evaluated mesh at the same frame
(depsgraph, world space, normalized the same way). Errors are per-vertex distances as fractions of the
rest mesh's bounding-box diagonal. Correct extraction gives float32 noise (~1e-7); a missed parent
transform, unnormalized weights or a non-deform bone shows up as 1e-2 or more.
"""

from __future__ import annotations

import numpy as np

from anymate_data.blender.poses import ArmatureAction, evaluated_world_vertices, go_to_frame, posed
from anymate_data.blender.scene import SceneRig, armature_modifiers
from anymate_data.geometry.skinning import linear_blend_skinning
from anymate_data.rig import Rig

NOT_CHECKED = {"checked": False, "frames": [], "max": None, "p99": None}


def spread_poses(n_poses: int, n_checks: int) -> list[int]:
    """Up to `n_checks` pose indices spread evenly over all poses (so over actions and frames),
    taken at the middle of equal bins: the first keyframe of an action is often its rest pose."""
    if n_poses == 0 or n_checks <= 0:
        return []
    picks = ((np.arange(min(n_checks, n_poses)) + 0.5) * n_poses / min(n_checks, n_poses)).astype(int)
    return sorted({int(p) for p in picks})


def check_fidelity(
    scene,
    scene_rig: SceneRig,
    animations: list[ArmatureAction],
    pose_frames: np.ndarray,
    rig: Rig,
    n_checks: int,
) -> dict:
    """Max and p99 LBS error over `n_checks` spread keyframe poses; `{"checked": False}` without poses.

    animations : the actions that `rig.pose_action` indexes. pose_frames : (K,) float64, the exact frame
    of each pose (rig.pose_frame holds it as float32).
    """
    picks = spread_poses(rig.n_poses, n_checks)
    if not picks:
        return dict(NOT_CHECKED)
    rest = rig.vertices.astype(np.float64)
    diagonal = float(np.linalg.norm(rest.max(axis=0) - rest.min(axis=0)))
    frames, errors = [], []
    with armature_modifiers(scene_rig, enabled=True):
        for k in picks:
            animation = animations[int(rig.pose_action[k])]
            with posed(scene_rig, animation):
                go_to_frame(scene, float(pose_frames[k]))
                blender = (evaluated_world_vertices(scene_rig) - rig.center) * rig.scale
            if blender.shape != rest.shape:
                return dict(NOT_CHECKED, reason="evaluated mesh has another vertex count")
            ours = linear_blend_skinning(
                rig.vertices, rig.weight_indptr, rig.weight_bones, rig.weight_values, rig.pose_matrices[k]
            )
            error = np.linalg.norm(ours - blender, axis=1) / diagonal
            errors.append(error)
            frames.append(
                {
                    "action": animation.action.name,
                    "frame": float(pose_frames[k]),
                    "max": float(error.max()),
                    "p99": float(np.percentile(error, 99)),
                }
            )
    every = np.concatenate(errors)
    return {
        "checked": True,
        "frames": frames,
        "max": float(every.max()),
        "p99": float(np.percentile(every, 99)),
    }
