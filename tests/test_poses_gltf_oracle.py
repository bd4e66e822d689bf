"""Keyframe poses as glTF defines them, against an oracle computed from the file with numpy alone.

The file is built in code: a chain whose nodes' default TRS differ from the bind pose (the inverse bind
matrices describe the straight chain; some nodes are rotated by default) and whose two actions each key
only some of the joints. glTF says a channel an animation does not target keeps the node's own TRS. The
expected posed vertices come from the JSON and the binary chunk (node TRS, the animation samplers at
their keys, inverse bind matrices, joints and weights), owing nothing to Blender or to our posing code.
"""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
from hostile_assets import chain_gltf, write_glb

pytest.importorskip("bpy")

from anymate_data.blender import poses  # noqa: E402 (after the bpy skip)
from anymate_data.blender.extract import extract_asset  # noqa: E402
from anymate_data.blender.scene import clear_pose  # noqa: E402
from anymate_data.geometry.skinning import linear_blend_skinning  # noqa: E402
from anymate_data.rig import read_rig  # noqa: E402

pytestmark = pytest.mark.blender

N_JOINTS = 8
KEYFRAMES = 6
# Action 0 keys joints 1, 3, 5, 7; action 1 keys joints 2 and 3. Joints 2, 4, 6 have default rotations.
KEYED = [(1, 3, 5, 7), (2, 3)]
DEFAULT_ROTATIONS = {j: [math.sin(0.35 * j), 0.0, 0.0, math.cos(0.35 * j)] for j in (2, 3, 4, 6)}
COMPONENTS = {5126: np.float32, 5123: np.uint16, 5125: np.uint32}
WIDTH = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}


# ---- the oracle: the glTF's own numbers -------------------------------------------------------------


def read_glb(path):
    data = path.read_bytes()
    json_length = struct.unpack_from("<I", data, 12)[0]
    document = json.loads(data[20:20 + json_length])
    bin_start = 20 + json_length
    bin_length = struct.unpack_from("<I", data, bin_start)[0]
    return document, data[bin_start + 8: bin_start + 8 + bin_length]


def accessor(document, blob, index):
    info = document["accessors"][index]
    view = document["bufferViews"][info["bufferView"]]
    width = WIDTH[info["type"]]
    values = np.frombuffer(blob, COMPONENTS[info["componentType"]], info["count"] * width, view["byteOffset"])
    return values.reshape(info["count"], width).astype(np.float64)


def quaternion_matrix(x, y, z, w):
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def local_matrix(translation, rotation, scale):
    matrix = np.eye(4)
    matrix[:3, :3] = quaternion_matrix(*rotation) * np.asarray(scale)[None, :]
    matrix[:3, 3] = translation
    return matrix


def oracle_vertices(document, blob, animation=None, key=0):
    """(V, 3) world positions, glTF frame, of the skinned mesh at `key` of `animation` (None: bind pose)."""
    nodes = document["nodes"]
    trs = [[node.get("translation", [0, 0, 0]), node.get("rotation", [0, 0, 0, 1]), node.get("scale", [1, 1, 1])]
           for node in nodes]
    if animation is not None:
        for channel in animation["channels"]:
            sampler = animation["samplers"][channel["sampler"]]
            value = accessor(document, blob, sampler["output"])[key]
            trs[channel["target"]["node"]][{"translation": 0, "rotation": 1, "scale": 2}[channel["target"]["path"]]] = value
    parents = {child: index for index, node in enumerate(nodes) for child in node.get("children", [])}
    world = {}

    def world_of(index):
        if index not in world:
            own = local_matrix(*trs[index])
            world[index] = world_of(parents[index]) @ own if index in parents else own
        return world[index]

    primitive = document["meshes"][0]["primitives"][0]
    positions = accessor(document, blob, primitive["attributes"]["POSITION"])
    if animation is None:
        return positions
    skin = document["skins"][0]
    binds = accessor(document, blob, skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
    joint_matrices = np.stack([world_of(node) @ bind for node, bind in zip(skin["joints"], binds)])
    joints = accessor(document, blob, primitive["attributes"]["JOINTS_0"]).astype(int)
    weights = accessor(document, blob, primitive["attributes"]["WEIGHTS_0"])
    homogeneous = np.concatenate([positions, np.ones((len(positions), 1))], axis=1)
    posed = np.einsum("vc,vcij,vj->vi", weights, joint_matrices[joints], homogeneous)
    return posed[:, :3]


def to_normalized(points, rest):
    """glTF Y-up to Blender's Z-up ((x, y, z) -> (x, -z, y)), then the rig's [-1, 1] box of `rest`."""
    def blender(p):
        return np.stack([p[:, 0], -p[:, 2], p[:, 1]], axis=1)
    low, high = blender(rest).min(0), blender(rest).max(0)
    return (blender(points) - (low + high) / 2) / ((high - low).max() / 2)


# ---- the tests -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def asset(tmp_path_factory):
    folder = tmp_path_factory.mktemp("oracle")
    document, blob = chain_gltf(N_JOINTS, keyframes=KEYFRAMES, actions=2, animated_joints=KEYED,
                                default_rotations=DEFAULT_ROTATIONS)
    path = write_glb(folder / "partly_keyed.glb", document, blob)
    return path, *read_glb(path)


def extracted(path, out):
    return extract_asset({"path": str(path), "asset_root": str(path.parent), "out": str(out)}), read_rig(out)


def lbs_error_against_oracle(rig, document, blob):
    """Max distance, as a fraction of the bbox diagonal, between the rig's poses and the oracle."""
    rest = oracle_vertices(document, blob)
    np.testing.assert_allclose(rig.vertices, to_normalized(rest, rest), atol=1e-6)  # same vertices, same order
    diagonal = float(np.linalg.norm(rig.vertices.max(0) - rig.vertices.min(0)))
    worst = 0.0
    by_name = {animation["name"]: animation for animation in document["animations"]}
    for action_index, name in enumerate(rig.action_names):
        poses_of_action = np.flatnonzero(rig.pose_action == action_index)
        assert len(poses_of_action) == KEYFRAMES  # one pose per key, in time order
        order = poses_of_action[np.argsort(rig.pose_frame[poses_of_action])]
        for key, k in enumerate(order):
            ours = linear_blend_skinning(rig.vertices, rig.weight_indptr, rig.weight_bones, rig.weight_values,
                                         rig.pose_matrices[k])
            expected = to_normalized(oracle_vertices(document, blob, by_name[str(name)], key), rest)
            worst = max(worst, float(np.linalg.norm(ours - expected, axis=1).max()) / diagonal)
    return worst


def test_the_file_is_what_the_test_means(asset):
    path, document, blob = asset
    animations = document["animations"]
    keyed = [{channel["target"]["node"] for channel in animation["channels"]} for animation in animations]
    assert keyed == [set(joints) for joints in KEYED]
    # Default TRS is not the bind pose: with no action at all the skinned mesh is bent.
    still = {"channels": [], "samplers": []}
    rest = oracle_vertices(document, blob)
    assert np.abs(oracle_vertices(document, blob, still) - rest).max() > 0.05


def test_poses_match_the_gltf_oracle(asset, tmp_path):
    path, document, blob = asset
    summary, rig = extracted(path, tmp_path / "rig.npz")
    assert sorted(str(name) for name in rig.action_names) == ["bend", "bend_1"]
    assert lbs_error_against_oracle(rig, document, blob) < 1e-6
    assert summary["fidelity"]["checked"] and summary["fidelity"]["max"] < 1e-6
    assert summary["lbs_mismatch"] is False


def test_the_fidelity_check_catches_a_wrong_pose_rule(asset, tmp_path, monkeypatch):
    # The rule of old: channels an action does not key sit at the bind pose. The posing code is made
    # to follow it; the check, which sets up its own reference scene, must disagree.
    path, document, blob = asset
    monkeypatch.setattr(poses, "enter_default_pose", lambda armature: clear_pose(armature.obj))
    summary, rig = extracted(path, tmp_path / "rig.npz")
    assert lbs_error_against_oracle(rig, document, blob) > 1e-2
    assert summary["fidelity"]["max"] > 1e-2
    assert summary["lbs_mismatch"] is True
