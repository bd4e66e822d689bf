"""Actions, poses and skinning matrices of an imported scene (see anymate_data.blender.scene for the rig).

Poses (`ArmatureAction`, `posed`): an action is evaluated by making it the active action of the
armature(s) it animates, with its slot, the NLA off (the glTF importer parks every animation in muted
NLA tracks) and the pose channels set to the file's default pose first (anymate_data.blender.default_pose),
so that channels the action does not key sit where the format says (a glTF node's own TRS, an FBX
model's Lcl transform) instead of at the bind pose or at another action's values. Other armatures stay
at rest meanwhile.

Skinning matrices (`skinning_matrices`) map rest world positions to posed world positions:
`S_b = A_w @ P_b @ inverse(L_b) @ inverse(A_w) @ D`, where A_w is the armature's `matrix_world` at the
frame, P_b the pose bone's `matrix`, L_b the bone's `matrix_local`, and D = `M(t) @ inverse(M(rest))`
of the armature's first skinned mesh (identity unless objects move; for an armature with only
bone-parented parts, `A_w(t) @ inverse(A_w(rest))`). This is what Blender's armature modifier does to a
mesh whose own object may move too.
"""

from __future__ import annotations

import contextlib
import dataclasses
import re
from collections.abc import Iterator

import bpy
import numpy as np

from anymate_data.blender.default_pose import restore_default_pose
from anymate_data.blender.scene import (
    ArmaturePart,
    SceneRig,
    clear_pose,
    foreach_array,
    foreach_matrices,
    to_world,
)
from anymate_data.geometry.skinning import affine_inverse

POSE_BONE_PATH = re.compile(r'^pose\.bones\["((?:[^"\\]|\\.)*)"\]')
FRAME_DECIMALS = 4  # keyframe times closer than 1e-4 frames are the same keyframe
MOTION_TOLERANCE = 1e-5  # object motions of an armature's parts that differ more cannot share matrices


@dataclasses.dataclass
class ArmatureAction:
    """An action and the armatures (with the slot for each) it animates."""

    action: bpy.types.Action
    targets: list[tuple[ArmaturePart, bpy.types.ActionSlot]]
    frames: np.ndarray  # (k,) float64, sorted, the frames where the action has keys


def armature_actions(rig: SceneRig) -> list[ArmatureAction]:
    """Every action that animates one of the rig's armatures, by action name.

    An action is tied to an armature when the importer assigned it (active action or NLA strip: FBX
    and glTF), else when one of its slots is named for the armature object (`OB<name>`), else when its
    F-curves key that armature's pose bones (the armature whose bones it names most). Call before
    `enter_rest_state`, which detaches the assignments.
    """
    by_action: dict[str, dict[str, tuple[ArmaturePart, bpy.types.ActionSlot]]] = {}
    actions: dict[str, bpy.types.Action] = {}

    def tie(action, slot, armature):
        if action is None or slot is None:
            return
        actions[action.name] = action
        by_action.setdefault(action.name, {}).setdefault(armature.obj.name, (armature, slot))

    for armature in rig.armatures:
        data = armature.obj.animation_data
        if data is None:
            continue
        tie(data.action, data.action_slot or _object_slot(data.action, armature), armature)
        for track in data.nla_tracks:
            for strip in track.strips:
                tie(strip.action, strip.action_slot or _object_slot(strip.action, armature), armature)

    for action in bpy.data.actions:  # actions no object holds: FBX keeps all but the first this way
        if action.name in by_action:
            continue
        for slot in action.slots:
            if slot.target_id_type not in ("OBJECT", "UNSPECIFIED"):
                continue
            armature = _armature_for_slot(action, slot, rig.armatures)
            if armature is not None:
                tie(action, slot, armature)

    found = []
    for name in sorted(by_action):
        targets = sorted(by_action[name].values(), key=lambda target: target[0].offset)
        frames = np.unique(np.concatenate([keyframe_times(actions[name], slot) for _, slot in targets]))
        if frames.size:
            found.append(ArmatureAction(action=actions[name], targets=targets, frames=frames))
    return found


def keyframe_times(action: bpy.types.Action, slot: bpy.types.ActionSlot) -> np.ndarray:
    """(k,) float64: the distinct frames where the slot's F-curves have keys."""
    times = [np.zeros(0)]
    for fcurve in _slot_fcurves(action, slot):
        points = np.empty(2 * len(fcurve.keyframe_points), dtype=np.float32)
        fcurve.keyframe_points.foreach_get("co", points)
        times.append(points[0::2].astype(np.float64))
    return np.unique(np.round(np.concatenate(times), FRAME_DECIMALS))


def _slot_fcurves(action, slot) -> list:
    return [fcurve for channelbag in _slot_channelbags(action, slot) for fcurve in channelbag.fcurves]


def _slot_channelbags(action, slot) -> list:
    bags = (strip.channelbag(slot) for layer in action.layers for strip in layer.strips)
    return [bag for bag in bags if bag is not None]


def _keyed_bone(data_path: str) -> tuple[str, str] | None:
    """(bone name, the rest of the path) of an F-curve path into a pose bone; None for other paths."""
    match = POSE_BONE_PATH.match(data_path)
    if match is None:
        return None
    return match.group(1).replace('\\"', '"').replace("\\\\", "\\"), data_path[match.end():]


def _object_slot(action, armature: ArmaturePart):
    if action is None:
        return None
    object_slots = [slot for slot in action.slots if slot.target_id_type in ("OBJECT", "UNSPECIFIED")]
    for slot in object_slots:
        if slot.identifier == "OB" + armature.obj.name:
            return slot
    return object_slots[0] if len(object_slots) == 1 else None


def _armature_for_slot(action, slot, armatures: list[ArmaturePart]) -> ArmaturePart | None:
    for armature in armatures:
        if slot.identifier == "OB" + armature.obj.name:
            return armature
    keyed = set()
    for fcurve in _slot_fcurves(action, slot):
        keyed_bone = _keyed_bone(fcurve.data_path)
        if keyed_bone is not None:
            keyed.add(keyed_bone[0])
    best, best_count = None, 0
    for armature in armatures:
        count = len(keyed.intersection(armature.names))
        if count > best_count:
            best, best_count = armature, count
    return best


@contextlib.contextmanager
def posed(rig: SceneRig, animation: ArmatureAction) -> Iterator[None]:
    """Make `animation` the active action of the armatures it animates; rest again afterwards."""
    saved = {armature.obj.name: armature.obj.matrix_basis.copy() for armature, _ in animation.targets}
    for armature, slot in animation.targets:
        obj = armature.obj
        enter_default_pose(armature)
        obj.data.pose_position = "POSE"
        data = obj.animation_data or obj.animation_data_create()
        data.use_nla = False
        data.action_blend_type = "REPLACE"
        data.action_influence = 1.0
        data.action_extrapolation = "HOLD"
        data.action = animation.action
        data.action_slot = slot
    try:
        yield
    finally:
        for armature, _ in animation.targets:
            obj = armature.obj
            obj.animation_data.action = None
            obj.data.pose_position = "REST"
            clear_pose(obj)
            obj.matrix_basis = saved[obj.name]


def enter_default_pose(armature: ArmaturePart) -> None:
    """Pose channels as the file leaves them where no action keys them (rest when unknown)."""
    if armature.default_pose is None:
        clear_pose(armature.obj)
    else:
        restore_default_pose(armature.obj, armature.default_pose)


def go_to_frame(scene: bpy.types.Scene, frame: float) -> None:
    whole = int(np.floor(frame))
    scene.frame_set(whole, subframe=float(frame - whole))


def visit_frames(scene: bpy.types.Scene, rig: SceneRig, animation: ArmatureAction) -> Iterator[float]:
    """Pose the rig at each of `animation.frames` in turn (as `posed` does), yielding each frame once
    Blender has evaluated it.

    Blender's animation system costs most of a frame change: it resolves and evaluates every F-curve
    of the action each time. When the action only keys transform channels (`DirectChannels`), the
    values are worked out for all frames first and written straight into the channels, and the frame
    change evaluates the pose alone. The values are Blender's own: on a key, that key's value (what
    Blender's evaluation returns there); between linear or constant keys and beyond the ends, its
    float32 arithmetic (`straight_values`); elsewhere `FCurve.evaluate` at the frame's evaluation
    time. tests/test_poses_direct.py compares the matrices with those of the action itself, assigned
    and evaluated by Blender; docs/POSES.md states the rule.
    """
    with posed(rig, animation):
        direct = DirectChannels.of(animation)
        if direct is None:
            for frame in animation.frames:
                go_to_frame(scene, frame)
                yield frame
            return
        for armature, _ in animation.targets:
            armature.obj.animation_data.action = None
        times = []
        for frame in animation.frames:  # with no action assigned, a frame change evaluates nothing
            go_to_frame(scene, frame)
            times.append(scene.frame_current_final)  # the time Blender evaluates F-curves at
        direct.evaluate(np.array(times, dtype=np.float32))
        for index, frame in enumerate(animation.frames):
            direct.write(index)
            for armature, _ in animation.targets:
                armature.obj.update_tag(refresh=POSE_CHANGED)
            go_to_frame(scene, frame)
            yield frame


POSE_CHANGED = {"OBJECT", "DATA"}  # what a write of pose channels tags for the depsgraph
TRANSFORM_WIDTHS = {"location": 3, "rotation_quaternion": 4, "rotation_euler": 3, "rotation_axis_angle": 4,
                    "scale": 3}
# Keys closer than this are not told apart by the key shortcut (Blender's key search has a tolerance).
DISTINCT_KEYS = 1e-3


@dataclasses.dataclass
class Channel:
    """One transform property of an armature's pose bones (`bones` set) or of its object: its values
    before any frame (the default pose) and the flat indices that F-curves write."""

    obj: bpy.types.Object
    name: str
    bones: bool
    base: np.ndarray  # (n,) float32
    slots: list[int] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class DirectChannels:
    """The channels an action writes, the F-curves that write them (in `Channel.slots` order, channel
    after channel) and their keys, and, after `evaluate`, each channel's values at each frame."""

    channels: list[Channel]
    fcurves: list
    keys: np.ndarray  # (total keys,) float32 times, F-curve after F-curve
    key_values: np.ndarray  # (total keys,) float32
    key_counts: np.ndarray  # (len(fcurves),) int64
    channel_values: list[np.ndarray] = dataclasses.field(default_factory=list)  # per channel (frames, n) float32

    @classmethod
    def of(cls, animation: ArmatureAction) -> DirectChannels | None:
        """None unless writing the channels directly is what Blender's animation system would do.

        That requires one layer and strip; F-curves that each key a component of a pose bone's or the
        armature object's transform (of two on one component, the later is what Blender leaves), with
        constant extrapolation, no modifiers, not muted, with finite keys; no constraints on the
        armatures or their bones; and no drivers anywhere (they could read the frame, or the bones).
        """
        action = animation.action
        if len(action.layers) > 1 or any(len(layer.strips) > 1 for layer in action.layers) or _scene_has_drivers():
            return None
        channels: dict[tuple[str, str, bool], Channel] = {}
        written: dict[tuple[str, str, bool], list] = {}
        for armature, slot in animation.targets:
            obj = armature.obj
            if obj.constraints or any(bone.constraints for bone in obj.pose.bones):
                return None
            bone_index = {bone.name: index for index, bone in enumerate(obj.pose.bones)}
            for bag in _slot_channelbags(action, slot):
                if any(group.mute for group in bag.groups):
                    return None
                fcurves = list(bag.fcurves)
                flags = {name: np.empty(len(fcurves), dtype=np.int32) for name in ("mute", "extrapolation", "array_index")}
                for name, buffer in flags.items():
                    bag.fcurves.foreach_get(name, buffer)
                if flags["mute"].any() or (flags["extrapolation"] != CONSTANT_EXTRAPOLATION).any():
                    return None
                for fcurve, array_index in zip(fcurves, flags["array_index"].tolist()):
                    if not fcurve.keyframe_points:
                        continue  # Blender skips an empty F-curve
                    if len(fcurve.modifiers):
                        return None
                    keyed_bone = _keyed_bone(fcurve.data_path)
                    if keyed_bone is None:
                        name, is_bone, offset = fcurve.data_path, False, 0
                    else:
                        bone, rest = keyed_bone
                        name, is_bone = rest[1:], True
                        if bone not in bone_index or not rest.startswith("."):
                            return None
                    width = TRANSFORM_WIDTHS.get(name)
                    if width is None or not 0 <= array_index < width:
                        return None
                    if is_bone:
                        offset = bone_index[bone] * width
                    key = (obj.name, name, is_bone)
                    if key not in channels:
                        if is_bone:
                            base = np.empty(width * len(bone_index), dtype=np.float32)
                            obj.pose.bones.foreach_get(name, base)
                        else:
                            base = np.array(getattr(obj, name), dtype=np.float32)
                        channels[key], written[key] = Channel(obj=obj, name=name, bones=is_bone, base=base), []
                    slots = channels[key].slots
                    if offset + array_index in slots:  # Blender writes F-curves in order: the last one stays
                        written[key][slots.index(offset + array_index)] = fcurve
                    else:
                        slots.append(offset + array_index)
                        written[key].append(fcurve)
        fcurves = [fcurve for key in channels for fcurve in written[key]]
        counts = np.array([len(fcurve.keyframe_points) for fcurve in fcurves], dtype=np.int64)
        points = np.empty(2 * int(counts.sum()), dtype=np.float32)
        start = 0
        for fcurve, count in zip(fcurves, counts):
            fcurve.keyframe_points.foreach_get("co", points[2 * start:2 * (start + count)])
            start += count
        if not np.isfinite(points).all():
            return None
        return cls(list(channels.values()), fcurves, points[0::2], points[1::2], counts)

    def evaluate(self, times: np.ndarray) -> None:
        """Every F-curve's value at each of `times` ((frames,) float32, non-decreasing)."""
        n_frames, n_curves = times.size, len(self.fcurves)
        first = np.cumsum(self.key_counts) - self.key_counts  # each F-curve's first key
        owner = np.repeat(np.arange(n_curves), self.key_counts)
        values = np.zeros((n_frames, n_curves), dtype=np.float32)
        known = np.zeros((n_frames, n_curves), dtype=bool)
        # At a time equal to a key's, the F-curve's value is that key's (when its keys are apart).
        close = np.zeros(n_curves, dtype=bool)
        same_owner = owner[1:] == owner[:-1]
        np.logical_or.at(close, owner[1:][same_owner], np.diff(self.keys)[same_owner] <= DISTINCT_KEYS)
        at = np.minimum(np.searchsorted(times, self.keys), n_frames - 1)
        on_time = (times[at] == self.keys) & ~close[owner]
        values[at[on_time], owner[on_time]] = self.key_values[on_time]
        known[at[on_time], owner[on_time]] = True
        # The rest, for F-curves whose keys are apart: Blender's arithmetic, term for term.
        rows, columns = np.nonzero(~known & ~close)
        if rows.size:
            pending = np.unique(columns)
            spans = [slice(first[c], first[c] + self.key_counts[c]) for c in pending]
            found, solved = straight_values(
                np.concatenate([self.keys[span] for span in spans]),
                np.concatenate([self.key_values[span] for span in spans]),
                np.concatenate([_interpolations(self.fcurves[c]) for c in pending]),
                self.key_counts[pending], np.searchsorted(pending, columns), times[rows])
            values[rows[solved], columns[solved]] = found[solved]
            known[rows[solved], columns[solved]] = True
        for frame, column in zip(*np.nonzero(~known)):
            values[frame, column] = self.fcurves[column].evaluate(float(times[frame]))
        self.channel_values, column = [], 0
        for channel in self.channels:
            full = np.tile(channel.base, (n_frames, 1))
            full[:, channel.slots] = values[:, column:column + len(channel.slots)]
            column += len(channel.slots)
            self.channel_values.append(full)

    def write(self, index: int) -> None:
        """Set the channels to their values at frame number `index` (after `evaluate`)."""
        for channel, values in zip(self.channels, self.channel_values):
            if channel.bones:
                channel.obj.pose.bones.foreach_set(channel.name, values[index])
            else:
                setattr(channel.obj, channel.name, values[index].tolist())


# Blender's enums as foreach_get reads them: key interpolation modes, F-curve extrapolation.
CONSTANT_INTERPOLATION, LINEAR_INTERPOLATION = 0, 1
CONSTANT_EXTRAPOLATION = 0
# Blender takes a time within 1e-4 of a key for that key's value: times closer than ON_KEY get it here,
# times between ON_KEY and NEAR_KEY are left to Blender.
ON_KEY, NEAR_KEY = 5e-5, 2e-4


def straight_values(keys: np.ndarray, key_values: np.ndarray, interpolations: np.ndarray, key_counts: np.ndarray,
                    curves: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """F-curves (constant extrapolation), queried at (curve, time) pairs and computed as Blender
    does: returns (values, solved), both (queries,).

    keys, key_values, interpolations : (total keys,) the keys' times (float32, ascending and apart
    within each curve), values (float32) and modes, curve after curve; key_counts : (curves,) keys
    per curve (at least 1); curves : (queries,) int, times : (queries,) float32.

    Solved are the times on a key (its value), and those clear of every key: before the first key or
    after the last (the end key's value), and within a segment whose first key interpolates
    constantly (its value) or linearly (Blender's float32 `change * time / duration + begin`, term
    for term). Other modes, and times near a key but not on it, are not solved.
    """
    keys, key_values, times = (np.asarray(a, dtype=np.float32) for a in (keys, key_values, times))
    key_counts, curves = np.asarray(key_counts, dtype=np.int64), np.asarray(curves, dtype=np.int64)
    first = np.cumsum(key_counts) - key_counts
    last = first + key_counts - 1
    # The key at or before each time, by one sort of keys and times together (a key before an equal time).
    owner = np.repeat(np.arange(key_counts.size), key_counts)
    is_time = np.concatenate([np.zeros(keys.size, dtype=bool), np.ones(times.size, dtype=bool)])
    order = np.lexsort((is_time, np.concatenate([keys, times]), np.concatenate([owner, curves])))
    keys_so_far = np.cumsum(~is_time[order])
    before = np.empty(times.size, dtype=np.int64)
    before[order[is_time[order]] - keys.size] = keys_so_far[is_time[order]] - 1  # global key index
    lo, hi = first[curves], last[curves]
    left, right = np.clip(before, lo, hi), np.clip(before + 1, lo, hi)
    clear = np.minimum(np.abs(times - keys[left]), np.abs(keys[right] - times)) > NEAR_KEY
    values = np.zeros(times.size, dtype=np.float32)
    outside_first, outside_last = clear & (before < lo), clear & (before >= hi)
    values[outside_first], values[outside_last] = key_values[lo[outside_first]], key_values[hi[outside_last]]
    inside = clear & (before >= lo) & (before < hi)
    segment = before[inside]
    modes = interpolations[segment]
    begin = key_values[segment]
    change = key_values[segment + 1] - begin
    duration = keys[segment + 1] - keys[segment]
    elapsed = times[inside] - keys[segment]
    values[inside] = np.where(modes == LINEAR_INTERPOLATION, change * elapsed / duration + begin, begin)
    solved = outside_first | outside_last
    solved[inside] = np.isin(modes, (CONSTANT_INTERPOLATION, LINEAR_INTERPOLATION))
    for side in (left, right):
        on_key = np.abs(times - keys[side]) < ON_KEY
        values[on_key], solved[on_key] = key_values[side[on_key]], True
    return values, solved


def _interpolations(fcurve) -> np.ndarray:
    modes = np.empty(len(fcurve.keyframe_points), dtype=np.int32)
    fcurve.keyframe_points.foreach_get("interpolation", modes)
    return modes


def _scene_has_drivers() -> bool:
    owners = [*bpy.data.objects, *bpy.data.armatures, *bpy.data.meshes, *bpy.data.shape_keys, *bpy.data.scenes]
    return any(owner.animation_data is not None and len(owner.animation_data.drivers) for owner in owners)


def read_frame(rig: SceneRig) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """What the skinning matrices need at the current frame, per armature: its object's world matrix
    (4, 4), its pose bones' `matrix` in the rig's bone order (n, 4, 4) and the object-level motions of
    its parts (P, 4, 4; see `_part_motions`). Only reads: `skinning_matrices` does the arithmetic for
    all frames at once."""
    frame = []
    for armature in rig.armatures:
        world = np.array(armature.obj.matrix_world, dtype=np.float64)
        pose = foreach_matrices(armature.obj.pose.bones, "matrix", len(armature.obj.pose.bones))
        frame.append((world, pose[armature.pose_order], np.stack(_part_motions(rig, armature, world))))
    return frame


def skinning_matrices(rig: SceneRig, frames: list[list[tuple[np.ndarray, np.ndarray, np.ndarray]]]
                      ) -> tuple[np.ndarray, bool]:
    """(F, B, 4, 4) float64 world-space skinning matrices of the merged forest at each of F frames
    read by `read_frame`.

    Also returns False when at some frame an armature's parts move differently at the object level,
    so that no per-bone matrix can describe them all (the fidelity check will then show it).
    """
    matrices = np.empty((len(frames), rig.n_bones, 4, 4))
    representable = True
    for index, armature in enumerate(rig.armatures):
        world = np.stack([frame[index][0] for frame in frames])  # (F, 4, 4)
        pose = np.stack([frame[index][1] for frame in frames])  # (F, n, 4, 4)
        motions = np.stack([frame[index][2] for frame in frames])  # (F, P, 4, 4)
        motion = motions[:, 0]
        scale = MOTION_TOLERANCE * np.maximum(1.0, np.abs(motion).max(axis=(1, 2)))  # (F,)
        if np.any(np.abs(motions[:, 1:] - motion[:, None]).max(axis=(2, 3)) > scale[:, None]):
            representable = False
        block = slice(armature.offset, armature.offset + armature.n_bones)
        matrices[:, block] = (world[:, None] @ pose @ armature.matrix_local_inverse
                              @ (affine_inverse(world) @ motion)[:, None])
    return matrices, representable


def _part_motions(rig: SceneRig, armature: ArmaturePart, world: np.ndarray) -> list[np.ndarray]:
    """Object-level motion since rest, `M(t) @ inverse(M(rest))`, of each part of `armature`:
    skinned parts first (their motion enters the matrices), then bone-parented ones."""
    skinned, rigid = [], []
    for part in rig.parts:
        if part.armature is not armature:
            continue
        if part.rigid_bone is not None:
            rigid.append(world @ armature.rest_world_inverse)  # moves with its armature's object
        elif part.needs_evaluation:
            skinned.append(np.array(part.obj.matrix_world, dtype=np.float64) @ part.rest_world_inverse)
        elif part.moves_with is not None:
            anchor = part.moves_with
            skinned.append(np.array(anchor.obj.matrix_world, dtype=np.float64) @ anchor.rest_world_inverse)
        else:
            skinned.append(np.eye(4))
    return skinned + rigid or [world @ armature.rest_world_inverse]


@contextlib.contextmanager
def unread_objects_hidden(rig: SceneRig) -> Iterator[None]:
    """Take the objects that no bone matrix depends on out of the depsgraph while those are read.

    Evaluating a 12k-vertex mesh doubled the cost of a frame change even with its Armature modifier
    off, and the empties a glTF file hangs on its leaf bones cost about as much as the bones. Kept in:
    the armatures, the parts whose object motion only the depsgraph knows, and their ancestors. Where
    a constraint or a driver could read any other object, only mesh parts read by nothing (no
    evaluation needed, no children) are taken out.
    """
    scene_objects = list(bpy.context.scene.objects)
    if _scene_has_constraints(scene_objects) or _scene_has_drivers():
        hidden = [part.obj for part in rig.parts if not part.needs_evaluation and not part.obj.children]
    else:
        needed = set()
        for obj in [armature.obj for armature in rig.armatures] + [p.obj for p in rig.parts if p.needs_evaluation]:
            while obj is not None:  # it, and the chain of its parents
                needed.add(obj.name)
                obj = obj.parent
        hidden = [obj for obj in scene_objects if obj.name not in needed]
    before = [obj.hide_viewport for obj in hidden]
    for obj in hidden:
        obj.hide_viewport = True
    try:
        yield
    finally:
        for obj, hide in zip(hidden, before):
            obj.hide_viewport = hide


def _scene_has_constraints(objects) -> bool:
    return any(obj.constraints for obj in objects) or any(
        bone.constraints for obj in objects if obj.type == "ARMATURE" for bone in obj.pose.bones)


def evaluated_world_vertices(rig: SceneRig) -> np.ndarray:
    """(V, 3) float64: Blender's evaluated (deformed) meshes in world space, merged in part order."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    blocks = []
    for part in rig.parts:
        evaluated = part.obj.evaluated_get(depsgraph)
        mesh = evaluated.to_mesh()
        try:
            local = foreach_array(mesh.vertices, "co", len(mesh.vertices), 3)
        finally:
            evaluated.to_mesh_clear()
        blocks.append(to_world(np.array(evaluated.matrix_world, dtype=np.float64), local))
    return np.concatenate(blocks)
