"""The worker's reset between assets: whatever an asset left (objects, actions, a second scene, scene
settings the importers change, edit mode, script auto-execution switched on) is gone, and the state is
the one Blender's own factory reset gives, the oracle here, whichever of the two resets it took."""

from __future__ import annotations

import pytest

bpy = pytest.importorskip("bpy")

from anymate_data.blender import worker  # noqa: E402 (after the bpy skip)

pytestmark = [pytest.mark.blender, pytest.mark.timeout(120)]

SCENE_SETTINGS = ("render.fps", "render.fps_base", "frame_current", "frame_start", "frame_end", "render.engine",
                  "unit_settings.system", "unit_settings.scale_length", "unit_settings.length_unit",
                  "render.frame_map_old", "render.frame_map_new")


def state() -> dict:
    """Every data-block by collection and name, the scene settings importers read or write, the mode."""
    found = {}
    for attribute in dir(bpy.data):
        collection = getattr(bpy.data, attribute, None)
        if isinstance(collection, bpy.types.bpy_prop_collection):
            found[attribute] = sorted(block.name for block in collection)
    scene = bpy.context.scene
    for path in SCENE_SETTINGS:
        owner, _, name = path.rpartition(".")
        found[path] = getattr(scene.path_resolve(owner) if owner else scene, name)
    found["mode"] = bpy.context.mode
    found["auto_execute"] = bpy.context.preferences.filepaths.use_scripts_auto_execute
    return found


def dirty_blender() -> None:
    """What an asset's import can leave behind, and worse."""
    scene = bpy.context.scene
    armature = bpy.data.objects.new("Rig", bpy.data.armatures.new("Rig"))
    scene.collection.objects.link(armature)
    mesh = bpy.data.meshes.new("Body")
    mesh.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [(0, 1, 2)])
    body = bpy.data.objects.new("Body", mesh)
    scene.collection.objects.link(body)
    body.vertex_groups.new(name="root")
    action = bpy.data.actions.new("Walk")
    action.use_fake_user = True
    bpy.data.texts.new("script.py").write("print('an asset never runs code')")
    bpy.data.scenes.new("Second")
    scene.render.fps, scene.render.fps_base, scene.frame_current, scene.frame_end = 60, 1.001, 17, 480
    scene.unit_settings.system, scene.unit_settings.scale_length = "IMPERIAL", 0.01
    bpy.context.view_layer.objects.active = armature
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.context.preferences.filepaths.use_scripts_auto_execute = True


@pytest.fixture(scope="module")
def clean_state() -> dict:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.context.preferences.filepaths.use_scripts_auto_execute = False
    return state()


@pytest.mark.parametrize("first_in_process", [True, False], ids=["first reset", "later reset"])
def test_reset_leaves_what_a_factory_reset_leaves(clean_state, monkeypatch, first_in_process):
    monkeypatch.setattr(worker, "_factory_reset_done", not first_in_process)
    dirty_blender()
    assert state() != clean_state  # the dirt is visible to the comparison
    worker.reset_blender(bpy)
    assert state() == clean_state
    assert worker._factory_reset_done
    assert bpy.context.preferences.filepaths.use_scripts_auto_execute is False


def test_dirt_is_gone_after_many_resets(clean_state, monkeypatch):
    monkeypatch.setattr(worker, "_factory_reset_done", True)
    for _ in range(3):
        dirty_blender()
        worker.reset_blender(bpy)
    assert state() == clean_state
