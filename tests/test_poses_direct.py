"""Poses read by writing an action's channel values directly (poses.visit_frames) against Blender's
animation system evaluating the action itself, the oracle here: the same bone and object matrices,
bit for bit, at every keyframe.

The F-curve arithmetic (`straight_values`) is checked against `FCurve.evaluate`, Blender's own
evaluation, on random curves: linear, constant and Bezier keys, times on keys, near them and far
from them. The scenes are real assets of ../shared/assets/real (skipped when absent) and rigs built
in code whose bones are keyed at different times, at subframes, in Euler and quaternion modes, with
constant channels and an animated armature object.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np
import pytest
from conftest import REAL_ASSETS

bpy = pytest.importorskip("bpy")

from anymate_data.blender import poses  # noqa: E402 (after the bpy skip)
from anymate_data.blender.importers import import_asset, reset_scene  # noqa: E402
from anymate_data.blender.scene import (  # noqa: E402
    armature_modifiers,
    classify_scene,
    enter_rest_state,
    read_rest_state,
)

pytestmark = [pytest.mark.blender, pytest.mark.timeout(300)]

ANIMATED_ASSETS = ["khronos_CesiumMan.glb", "quaternius_KnightCharacter.fbx", "quaternius_Horse.glb",
                   "assimp_huesitos.fbx", "assimp_library_animation_clips.dae", "godot_mannequiny.glb"]


# ---- F-curve arithmetic against FCurve.evaluate ---------------------------------------------------


def random_curves(rng, count: int):
    """F-curves with random keys (some all of one value, some at fractional frames), and the
    (curve, time) queries to ask of them: random times in and around their range, keys, near keys."""
    action = bpy.data.actions.new("random")
    curves, queries = [], []
    for index in range(count):
        fcurve = action.fcurves.new(f'["p{index}"]', index=0)
        n_keys = int(rng.integers(1, 30))
        times = np.sort(rng.choice(np.arange(-40, 300), n_keys, replace=False)).astype(np.float32)
        if index % 2:
            times += rng.random(n_keys).astype(np.float32) * 0.9
        values = (rng.standard_normal(n_keys) * 10 ** rng.uniform(-3, 3)).astype(np.float32)
        if index % 5 == 0:
            values[:] = values[0]
        points = np.empty(2 * n_keys, dtype=np.float32)
        points[0::2], points[1::2] = times, values
        fcurve.keyframe_points.add(n_keys)
        fcurve.keyframe_points.foreach_set("co", points)
        for key in fcurve.keyframe_points:
            key.interpolation = str(rng.choice(["CONSTANT", "LINEAR", "LINEAR", "BEZIER"]))
        fcurve.update()
        span = times[-1] - times[0]
        asked = np.concatenate([times[0] - 20 + (span + 40) * rng.random(40), times, times + 2e-5, times - 4e-5,
                                times + 1e-4, times - 3e-4]).astype(np.float32)
        curves.append(fcurve)
        queries.extend((index, float(t)) for t in asked)
    return curves, queries


def curve_arrays(curves):
    keys, values, modes, counts = [], [], [], []
    for fcurve in curves:
        points = np.empty(2 * len(fcurve.keyframe_points), dtype=np.float32)
        fcurve.keyframe_points.foreach_get("co", points)
        keys.append(points[0::2])
        values.append(points[1::2])
        modes.append(poses._interpolations(fcurve))
        counts.append(len(fcurve.keyframe_points))
    return np.concatenate(keys), np.concatenate(values), np.concatenate(modes), np.array(counts)


def test_straight_values_are_blenders_own():
    reset_scene()
    curves, queries = random_curves(np.random.default_rng(7), 300)
    which = np.array([q[0] for q in queries])
    times = np.array([q[1] for q in queries], dtype=np.float32)
    keys, key_values, modes, counts = curve_arrays(curves)
    values, solved = poses.straight_values(keys, key_values, modes, counts, which, times)
    blender = np.array([curves[c].evaluate(float(t)) for c, t in zip(which, times)], dtype=np.float32)
    assert solved.mean() > 0.6  # most queries are answered here, so the comparison covers them
    assert not solved.all()  # Bezier segments and times near a key are left to Blender
    np.testing.assert_array_equal(values[solved], blender[solved])
    # The comparison is sharp: interpolating in another order of the same terms would differ.
    segment = np.array([np.searchsorted(keys[c0:c0 + n], t, side="right") - 1
                        for c0, n, t in zip((np.cumsum(counts) - counts)[which], counts[which], times)])
    linear = solved & (segment >= 0) & (segment < counts[which] - 1)
    first = (np.cumsum(counts) - counts)[which][linear] + segment[linear]
    t0, t1, v0, v1 = keys[first], keys[first + 1], key_values[first], key_values[first + 1]
    reordered = v0 + (v1 - v0) * ((times[linear] - t0) / (t1 - t0))
    assert np.any(reordered != blender[linear])


# ---- whole scenes: direct writes against the action evaluated by Blender --------------------------


def prepared_scene(path: Path | None = None, build=None):
    """A scene at rest as extraction has it before posing: imported from `path`, or made by `build`."""
    if path is not None:
        imported = import_asset(path, path.parent)
    else:
        reset_scene()
        build()
    scene = bpy.context.scene
    rig = classify_scene(scene)
    for armature in rig.armatures:
        armature.default_pose = imported.default_poses.get(armature.obj.name) if path is not None else None
    animations = poses.armature_actions(rig)
    enter_rest_state(scene, rig)
    read_rest_state(rig)
    return scene, rig, animations


DIRECT_TAKEN: dict[str, bool] = {}  # by action name: whether visit_frames wrote the channels itself


@pytest.fixture(autouse=True)
def note_direct_path(monkeypatch):
    found = poses.DirectChannels.of

    def noted(animation):
        direct = found(animation)
        DIRECT_TAKEN[animation.action.name] = direct is not None
        return direct

    monkeypatch.setattr(poses.DirectChannels, "of", noted)
    DIRECT_TAKEN.clear()


def frames_read(scene, rig, animations, direct: bool, hide: bool = True) -> tuple[list, int]:
    """read_frame at every keyframe of every action; and how many actions took the direct path.
    With `hide` false, every object stays in the depsgraph."""
    read, direct_count = [], 0
    hidden = poses.unread_objects_hidden(rig) if hide else contextlib.nullcontext()
    with armature_modifiers(rig, enabled=False), hidden:
        for animation in animations:
            if direct:
                read.append([poses.read_frame(rig) for _ in poses.visit_frames(scene, rig, animation)])
                direct_count += DIRECT_TAKEN.pop(animation.action.name, False)
            else:
                with poses.posed(rig, animation):
                    frames = []
                    for frame in animation.frames:
                        poses.go_to_frame(scene, frame)
                        frames.append(poses.read_frame(rig))
                read.append(frames)
    return read, direct_count


def assert_same_frames(expected: list, got: list) -> None:
    assert len(expected) == len(got)
    for action_expected, action_got in zip(expected, got):
        assert len(action_expected) == len(action_got)
        for frame_expected, frame_got in zip(action_expected, action_got):
            for armature_expected, armature_got in zip(frame_expected, frame_got, strict=True):
                for array_expected, array_got in zip(armature_expected, armature_got, strict=True):
                    np.testing.assert_array_equal(array_got, array_expected)


def compare_paths(path: Path | None = None, build=None) -> int:
    """Both ways from fresh scenes; returns how many actions took the direct path."""
    expected, _ = frames_read(*prepared_scene(path, build), direct=False)
    got, direct_count = frames_read(*prepared_scene(path, build), direct=True)
    assert expected and sum(len(action) for action in expected) > 0
    assert_same_frames(expected, got)
    return direct_count


@pytest.mark.parametrize("name", ANIMATED_ASSETS)
def test_real_assets_pose_alike_both_ways(name):
    path = REAL_ASSETS / name
    if not path.is_file():
        pytest.skip(f"{path} is not present")
    assert compare_paths(path) > 0


def keyed_rig(extra=None) -> None:
    """Three bones (quaternion, Euler, quaternion) keyed at different frames and subframes, linear and
    constant keys, one channel constant throughout, one Bezier key, and the armature object moving."""
    armature = bpy.data.objects.new("Rig", bpy.data.armatures.new("Rig"))
    bpy.context.scene.collection.objects.link(armature)
    bpy.context.view_layer.objects.active = armature
    bpy.ops.object.mode_set(mode="EDIT")
    parent = None
    for index, name in enumerate(("root", "mid", "tip")):
        bone = armature.data.edit_bones.new(name)
        bone.head, bone.tail = (0, 0, index), (0.1 * index, 0, index + 1)
        bone.parent = parent
        parent = bone
    bpy.ops.object.mode_set(mode="OBJECT")
    mesh = bpy.data.meshes.new("Body")
    mesh.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 2), (1, 1, 3)], [], [(0, 1, 2), (1, 3, 2)])
    body = bpy.data.objects.new("Body", mesh)
    bpy.context.scene.collection.objects.link(body)
    body.parent = armature
    for name in ("root", "mid", "tip"):
        group = body.vertex_groups.new(name=name)
        group.add([0, 1, 2, 3], 0.5 if name != "tip" else 0.25, "REPLACE")
    body.modifiers.new("Armature", "ARMATURE").object = armature
    pose = armature.pose.bones
    pose["mid"].rotation_mode = "XYZ"
    rng = np.random.default_rng(3)
    for frame in (1.0, 4.25, 9.0, 13.5):
        pose["root"].rotation_quaternion = rng.normal(size=4)
        pose["root"].keyframe_insert("rotation_quaternion", frame=frame)
    for frame in (2.0, 6.0, 7.3333, 12.0):
        pose["mid"].rotation_euler = rng.normal(size=3)
        pose["mid"].keyframe_insert("rotation_euler", frame=frame)
        pose["mid"].scale = (1.0, 1.5, 1.0)  # one value throughout: its curves are constant
        pose["mid"].keyframe_insert("scale", frame=frame)
    for frame in (3.0, 10.0):
        pose["tip"].location = rng.normal(size=3) * 0.2
        pose["tip"].keyframe_insert("location", frame=frame)
    for frame in (1.0, 8.0, 14.0):
        armature.location = rng.normal(size=3)
        armature.keyframe_insert("location", frame=frame)
    channelbag = armature.animation_data.action.layers[0].strips[0].channelbag(armature.animation_data.action_slot)
    for fcurve in channelbag.fcurves:
        for key in fcurve.keyframe_points:
            key.interpolation = "LINEAR"
        if fcurve.data_path.endswith("rotation_euler") and fcurve.array_index == 1:
            fcurve.keyframe_points[1].interpolation = "CONSTANT"
        if fcurve.data_path.endswith('["tip"].location') and fcurve.array_index == 2:
            fcurve.keyframe_points[0].interpolation = "BEZIER"
    if extra is not None:
        extra(armature, channelbag)
    bpy.context.scene.frame_set(0)


def test_rig_built_in_code_poses_alike_both_ways():
    assert compare_paths(build=keyed_rig) == 1


def test_a_channel_that_is_no_transform_leaves_posing_to_blender():
    def custom_property(armature, channelbag):
        armature.pose.bones["tip"]["stretch"] = 1.0
        armature.pose.bones["tip"].keyframe_insert('["stretch"]', frame=5.0)

    assert compare_paths(build=lambda: keyed_rig(custom_property)) == 0


def test_drivers_leave_posing_to_blender():
    def driven(armature, channelbag):
        driver = armature.pose.bones["tip"].driver_add("scale", 0).driver
        driver.expression = "1.0 + frame / 100"

    assert compare_paths(build=lambda: keyed_rig(driven)) == 0


# ---- objects no bone matrix depends on are out of the depsgraph while poses are read ---------------


def empty(name: str):
    obj = bpy.data.objects.new(name, None)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def rig_among_bystanders(constrained: bool = False) -> None:
    """keyed_rig under an empty, with an empty on its tip bone (as glTF leaves on leaf bones) and a
    camera; with `constrained`, the camera tracks the tip's empty."""
    keyed_rig()
    armature = bpy.data.objects["Rig"]
    armature.parent = empty("Holder")
    tip_end = empty("TipEnd")
    tip_end.parent, tip_end.parent_type, tip_end.parent_bone = armature, "BONE", "tip"
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    bpy.context.scene.collection.objects.link(camera)
    if constrained:
        camera.constraints.new("TRACK_TO").target = tip_end


def hidden_while_reading(rig) -> set[str]:
    with poses.unread_objects_hidden(rig):
        hidden = {obj.name for obj in bpy.context.scene.objects if obj.hide_viewport}
    assert not any(obj.hide_viewport for obj in bpy.context.scene.objects)  # all back as they were
    return hidden


def test_objects_no_bone_depends_on_are_hidden_while_poses_are_read():
    _, rig, _ = prepared_scene(build=rig_among_bystanders)
    assert hidden_while_reading(rig) == {"TipEnd", "Camera", "Body"}  # not the armature, nor its parent


def test_with_a_constraint_in_the_scene_only_mesh_parts_are_hidden():
    _, rig, _ = prepared_scene(build=lambda: rig_among_bystanders(constrained=True))
    assert hidden_while_reading(rig) == {"Body"}


@pytest.mark.parametrize("name", ["quaternius_Horse.glb", "quaternius_Spider.glb", None])
def test_hiding_what_no_bone_depends_on_changes_no_matrix(name):
    path = None if name is None else REAL_ASSETS / name
    if path is not None and not path.is_file():
        pytest.skip(f"{path} is not present")
    build = rig_among_bystanders if path is None else None
    expected, _ = frames_read(*prepared_scene(path, build), direct=False, hide=False)  # Blender, all objects in
    got, _ = frames_read(*prepared_scene(path, build), direct=True)
    assert sum(len(action) for action in expected) > 0
    assert_same_frames(expected, got)
    if path is not None:  # the importer hung empties on its leaf bones: those were out
        _, rig, _ = prepared_scene(path)
        assert any(bpy.data.objects[name].type == "EMPTY" for name in hidden_while_reading(rig))
