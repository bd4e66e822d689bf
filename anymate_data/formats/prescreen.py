"""The extract pre-screen: which files certainly cannot have a skin, decided from their structure (no bpy).

`prescreen(path)` reads the file (at most `MAX_BYTES`) and gives a `Verdict`: the reason Blender's
extract path would give (`no_armature`, `no_skinned_mesh`, anymate_data.blender.scene) or None, which
means "unknown: let Blender decide". A verdict is given only when the file shows, by the rules below,
that the importer can make no armature with bones (`no_armature`), or bones but no mesh that an
Armature modifier binds or a bone carries (`no_skinned_mesh`); anything the reader does not follow
with certainty is unknown. The rules follow what Blender 4.5's importers build:

* glTF / GLB: bones come only from `skins[].joints` (and the nodes between them and their armature).
  No skin: no armature. Skins that no mesh node uses, no mesh node above or below a joint (it would
  become or hang from a bone), no JOINTS_n / WEIGHTS_n attributes: no skinned mesh.
* Collada: bones come from skin controllers and from `<node type="JOINT">`. No controller and no joint:
  no armature. Joints with nothing but joints below them, in the one visual scene: no skinned mesh.
* FBX (binary): bones are `Model` objects of class `LimbNode` / `Limb`; binding goes through `Deformer`
  objects `Skin` and `Cluster`. No bone and no skin deformer: no armature. Bones, no skin deformer, no
  model below a bone: no skinned mesh. ASCII FBX is unknown (the container check refuses it).

Unknown as well: a file over the byte cap, anything a parse or a bound check rejects, an extension,
a compression or a value the reader does not know, and any sign that the importer would stop before
finding the rig missing (no node or object at all, an index out of range, a node cycle, a glTF mesh
that would import far short of the vertices it declares: extract's `mesh_truncated` comes first).

A file whose bytes carry the marker of a skin binding (`SKIN_MARKERS`) is unknown before it is parsed:
every verdict needs the binding absent, and most rigged files are decided that way in microseconds.

The pre-screen does not repeat the pre-import checks (anymate_data.formats.prepare): its caller runs
them before it drops a file, so a file those checks refuse keeps their reason.
"""

from __future__ import annotations

import dataclasses
import os
import stat
from pathlib import Path

import numpy as np

from anymate_data.formats.gltf import (
    GLB_MAGIC,
    TRUNCATION_RATIO,
    declared_gltf_vertices,
    glb_binary_chunk,
    json_objects,
    parse_gltf_document,
)

# Files larger than this are left to Blender: the pre-screen never reads more.
MAX_BYTES = 64 << 20
# The messages Blender's scene reader gives with each reason (anymate_data.blender.scene uses these).
NO_ARMATURE_MESSAGE = "no armature with bones"
NO_SKINNED_MESH_MESSAGE = "no mesh is deformed by or parented to a bone"
MESSAGES = {"no_armature": NO_ARMATURE_MESSAGE, "no_skinned_mesh": NO_SKINNED_MESH_MESSAGE}
# glTF extensions that cannot add bones, a binding or geometry the reader does not see.
GLTF_KNOWN_EXTENSION_PREFIXES = ("KHR_materials_",)
GLTF_KNOWN_EXTENSIONS = frozenset({"KHR_texture_transform", "KHR_lights_punctual"})
# Deeper node hierarchies are left to the importer (it walks them recursively).
MAX_NODE_DEPTH = 64
ANIMATION_PATHS = frozenset({"translation", "rotation", "scale", "weights"})
# Bytes that a file with a skin binding carries: FBX's `Skin` deformer class (a length-prefixed
# string property), Collada's `<skin>` element. Every verdict needs the binding absent, so a file
# holding these bytes is unknown at once; a file without them is parsed as before (a match is never a
# reason to drop). glTF has no such shortcut: a skin that no mesh uses is a verdict.
SKIN_MARKERS = {".fbx": b"S\x04\x00\x00\x00Skin", ".dae": b"<skin"}
TRIANGLES = 4


@dataclasses.dataclass(frozen=True)
class Verdict:
    """reason: `no_armature` / `no_skinned_mesh`, or None (unknown); detail: why, in a few words."""

    reason: str | None
    detail: str

    @property
    def message(self) -> str:
        """The message Blender's path gives with the reason."""
        return MESSAGES.get(self.reason or "", "")


class Unknown(Exception):
    """The reader cannot decide with certainty; the message says why."""


def prescreen(path: Path, asset_root: Path | None = None) -> Verdict:
    """The verdict on the asset file at `path` (see the module doc); `asset_root` bounds a .gltf's
    buffer files (default: its folder). Never raises for what the file holds."""
    path = Path(path)
    try:
        data = _read_capped(path)
        suffix = path.suffix.lower()
        marker = SKIN_MARKERS.get(suffix)
        if marker is not None and marker in data:  # most rigged files end here, before any parse
            return Verdict(None, f"the bytes name a skin ({marker!r}): left to Blender")
        if suffix in (".gltf", ".glb"):
            reason, detail = _gltf_verdict(path, data, Path(asset_root) if asset_root else path.parent)
        elif suffix == ".dae":
            from anymate_data.formats.collada import collada_rig_facts

            reason, detail = _collada_verdict(collada_rig_facts(data))
        elif suffix == ".fbx":
            from anymate_data.formats.fbx import read_fbx_rig_facts

            reason, detail = _fbx_verdict(read_fbx_rig_facts(data))
        else:
            raise Unknown(f"not a format the pre-screen reads: {suffix or 'no suffix'}")
    except Unknown as unknown:
        return Verdict(None, str(unknown))
    except Exception as error:  # noqa: BLE001 (whatever stops the reader makes the file unknown, never dropped)
        return Verdict(None, f"unreadable: {type(error).__name__}")
    return Verdict(reason, detail)


def _read_capped(path: Path) -> bytes:
    """The file's bytes, when it is a regular file (no symlink followed, no FIFO waited on) within the cap."""
    descriptor = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    with open(descriptor, "rb") as handle:
        info = os.fstat(handle.fileno())
        if not stat.S_ISREG(info.st_mode):
            raise Unknown("not a regular file")
        if info.st_size > MAX_BYTES:
            raise Unknown(f"{info.st_size} bytes, over the pre-screen's {MAX_BYTES}")
        data = handle.read(MAX_BYTES + 1)
    if len(data) > MAX_BYTES:
        raise Unknown(f"over the pre-screen's {MAX_BYTES} bytes")
    return data


# ---- glTF ------------------------------------------------------------------------------------------


def _gltf_verdict(path: Path, data: bytes, asset_root: Path) -> tuple[str | None, str]:
    from anymate_data.formats.gltf_values import BufferSource, read_accessor, read_indices
    from anymate_data.formats.references import resolve_reference

    document = parse_gltf_document(data)
    nodes = _entries(document, "nodes")
    if not nodes:
        raise Unknown("no node: the importer makes no object")
    parents = _gltf_parents(document, nodes)
    mesh_nodes = [i for i, node in enumerate(nodes) if "mesh" in node]
    # The structure decides first (cheap, and it ends most rigged files); every other check, and the
    # values, are read only for a file about to be decided.
    reason, detail = _gltf_rig_verdict(document, nodes, parents, mesh_nodes)
    _check_gltf_extensions(document)
    _check_gltf_scenes(document, len(nodes))
    lengths = sum(_int_at(buffer, "byteLength", 0) for buffer in _entries(document, "buffers"))
    if lengths > MAX_BYTES:
        raise Unknown(f"buffers of {lengths} bytes, over the pre-screen's {MAX_BYTES}")
    folder = path.parent
    buffers = BufferSource(document, glb_binary_chunk(data) if data[:4] == GLB_MAGIC else None,
                           lambda uri: resolve_reference(uri, folder, asset_root))

    for i in mesh_nodes:
        _check_gltf_primitives(document, nodes[i]["mesh"])

    def readable(index) -> np.ndarray:
        values = read_accessor(document, index, buffers)
        if values is None:
            raise Unknown(f"accessor {index} cannot be read")
        return values

    for skin in _entries(document, "skins") if "skins" in document else []:
        if "inverseBindMatrices" in skin:
            readable(skin["inverseBindMatrices"])
    present = sum(_gltf_mesh_vertices(document, nodes[i]["mesh"], readable,
                                      lambda index: read_indices(document, index, buffers)) for i in mesh_nodes)
    _check_gltf_animations(document, len(nodes), readable)
    _check_gltf_materials(document)
    if present < TRUNCATION_RATIO * declared_gltf_vertices(document):
        raise Unknown("the mesh nodes would import short of the vertices they declare")
    return reason, detail


def _gltf_rig_verdict(document: dict, nodes: list[dict], parents: dict[int, int],
                      mesh_nodes: list[int]) -> tuple[str, str]:
    skins = _entries(document, "skins") if "skins" in document else []
    if not skins:
        return "no_armature", "glTF: no skin, so no armature"
    joints = set()
    for skin in skins:
        skin_joints = skin.get("joints")
        if not isinstance(skin_joints, list) or not skin_joints or not all(_is_index(j, len(nodes)) for j in skin_joints):
            raise Unknown("a skin without valid joints")
        if "skeleton" in skin:
            if not _is_index(skin["skeleton"], len(nodes)):
                raise Unknown("a skin's skeleton is not a node")
            joints.add(skin["skeleton"])
        joints.update(skin_joints)
    if any("skin" in node for node in nodes):
        raise Unknown("a node uses a skin")
    if any(_has_joint_attributes(document, nodes[i]["mesh"]) for i in mesh_nodes):
        raise Unknown("a mesh has JOINTS_n / WEIGHTS_n attributes")
    related = set(joints)
    for joint in joints:
        related.update(_ancestors(joint, parents))
        related.update(_descendants(joint, nodes))
    if related.intersection(mesh_nodes):
        raise Unknown("a mesh node lies above or below a joint (it could hang from a bone)")
    return "no_skinned_mesh", "glTF: skins that no mesh uses, no mesh node among the joints"


def _check_gltf_extensions(document: dict) -> None:
    if document.get("extensionsRequired"):
        raise Unknown("the file requires extensions")
    names = set(document.get("extensionsUsed") or [])
    for item in json_objects(document):
        extensions = item.get("extensions")
        if isinstance(extensions, dict):
            names.update(extensions)
    unknown = sorted(name for name in names if not _known_extension(name))
    if unknown:
        raise Unknown(f"extensions the pre-screen does not read: {', '.join(map(str, unknown[:3]))}")


def _known_extension(name) -> bool:
    return isinstance(name, str) and (name in GLTF_KNOWN_EXTENSIONS or name.startswith(GLTF_KNOWN_EXTENSION_PREFIXES))


def _gltf_parents(document: dict, nodes: list[dict]) -> dict[int, int]:
    """child -> parent, after checking the nodes form a forest of bounded depth with valid indices."""
    parents: dict[int, int] = {}
    counts = {key: len(_entries(document, key)) for key in ("meshes", "cameras", "skins")}
    for index, node in enumerate(nodes):
        for key, count in (("mesh", counts["meshes"]), ("camera", counts["cameras"]), ("skin", counts["skins"])):
            if key in node and not _is_index(node[key], count):
                raise Unknown(f"node {index} names a {key} that is not there")
        for key, length in (("translation", 3), ("rotation", 4), ("scale", 3), ("matrix", 16)):
            if key in node and not _numbers(node[key], length):
                raise Unknown(f"node {index} has a malformed {key}")
        children = node.get("children", [])
        if not isinstance(children, list):
            raise Unknown(f"node {index} has malformed children")
        for child in children:
            if not _is_index(child, len(nodes)) or child in parents or child == index:
                raise Unknown(f"node {index} has a child that is not a node of its own")
            parents[child] = index
    for index in range(len(nodes)):
        depth, node = 0, index
        while node in parents:
            node, depth = parents[node], depth + 1
            if depth > MAX_NODE_DEPTH:
                raise Unknown("the node hierarchy is deeper than the pre-screen follows (or has a cycle)")
    return parents


def _check_gltf_scenes(document: dict, n_nodes: int) -> None:
    scenes = _entries(document, "scenes") if "scenes" in document else []
    if "scene" in document and not _is_index(document["scene"], len(scenes)):
        raise Unknown("the default scene is not there")
    for scene in scenes:
        scene_nodes = scene.get("nodes", [])
        if not isinstance(scene_nodes, list) or not all(_is_index(node, n_nodes) for node in scene_nodes):
            raise Unknown("a scene names a node that is not there")


def _check_gltf_primitives(document: dict, mesh_index: int) -> None:
    """The mesh's primitives are triangles with POSITION, valid materials and morph targets."""
    mesh = _entries(document, "meshes")[mesh_index]
    primitives = mesh.get("primitives")
    if not isinstance(primitives, list) or not primitives:
        raise Unknown(f"mesh {mesh_index} has no primitives")
    n_materials = len(_entries(document, "materials"))
    for primitive in primitives:
        attributes = primitive.get("attributes") if isinstance(primitive, dict) else None
        if not isinstance(attributes, dict) or "POSITION" not in attributes:
            raise Unknown(f"mesh {mesh_index} has a primitive without POSITION")
        if primitive.get("mode", TRIANGLES) != TRIANGLES:
            raise Unknown(f"mesh {mesh_index} has a primitive that is not triangles")
        if "material" in primitive and not _is_index(primitive["material"], n_materials):
            raise Unknown(f"mesh {mesh_index} names a material that is not there")
        targets = primitive.get("targets", [])
        if not isinstance(targets, list) or not all(isinstance(target, dict) for target in targets):
            raise Unknown(f"mesh {mesh_index} has malformed morph targets")


def _gltf_mesh_vertices(document: dict, mesh_index: int, readable, read_indices) -> int:
    """The vertices the importer keeps of one mesh (those its triangles use), after reading every
    accessor it reads; raises Unknown for anything it could not."""
    kept = 0
    for primitive in _entries(document, "meshes")[mesh_index]["primitives"]:
        attributes, targets = primitive["attributes"], primitive.get("targets", [])
        for accessor in [*attributes.values(), *(a for target in targets for a in target.values())]:
            readable(accessor)
        n_vertices = len(readable(attributes["POSITION"]))
        if "indices" in primitive:
            indices = read_indices(primitive["indices"])
            if indices is None or (indices.size and int(indices.max()) >= n_vertices):
                raise Unknown(f"mesh {mesh_index} has indices that cannot be read or name no vertex")
            kept += np.unique(indices[: indices.size // 3 * 3]).size
        else:
            kept += n_vertices // 3 * 3
    return kept


def _check_gltf_animations(document: dict, n_nodes: int, readable) -> None:
    for animation in _entries(document, "animations") if "animations" in document else []:
        samplers, channels = animation.get("samplers"), animation.get("channels")
        if not isinstance(samplers, list) or not isinstance(channels, list):
            raise Unknown("an animation without samplers or channels")
        for sampler in samplers:
            if not isinstance(sampler, dict) or sampler.get("interpolation", "LINEAR") not in (
                    "LINEAR", "STEP", "CUBICSPLINE"):
                raise Unknown("an animation sampler the pre-screen does not read")
            readable(sampler.get("input"))
            readable(sampler.get("output"))
        for channel in channels:
            target = channel.get("target") if isinstance(channel, dict) else None
            if (not isinstance(target, dict) or not _is_index(channel.get("sampler"), len(samplers))
                    or target.get("path") not in ANIMATION_PATHS
                    or ("node" in target and not _is_index(target["node"], n_nodes))):
                raise Unknown("an animation channel the pre-screen does not read")


def _check_gltf_materials(document: dict) -> None:
    """Texture references (every `index` below a material) name a texture; a texture's source and
    sampler exist; an image's bufferView exists."""
    n_textures, n_images = len(_entries(document, "textures")), len(_entries(document, "images"))
    stack: list = list(_entries(document, "materials"))
    while stack:
        item = stack.pop()
        if isinstance(item, dict):
            if "index" in item and not _is_index(item["index"], n_textures):
                raise Unknown("a material names a texture that is not there")
            stack.extend(value for value in item.values() if isinstance(value, (dict, list)))
        elif isinstance(item, list):
            stack.extend(item)
    n_samplers, n_views = len(_entries(document, "samplers")), len(_entries(document, "bufferViews"))
    for texture in _entries(document, "textures"):
        if ("source" in texture and not _is_index(texture["source"], n_images)) or (
                "sampler" in texture and not _is_index(texture["sampler"], n_samplers)):
            raise Unknown("a texture names an image or sampler that is not there")
    for image in _entries(document, "images"):
        if "bufferView" in image and not _is_index(image["bufferView"], n_views):
            raise Unknown("an image names a bufferView that is not there")


def _has_joint_attributes(document: dict, mesh_index: int) -> bool:
    mesh = _entries(document, "meshes")[mesh_index]
    return any(name.startswith(("JOINTS_", "WEIGHTS_"))
               for primitive in mesh["primitives"] for name in primitive["attributes"])


def _ancestors(node: int, parents: dict[int, int]) -> list[int]:
    found = []
    while node in parents:
        node = parents[node]
        found.append(node)
    return found


def _descendants(node: int, nodes: list[dict]) -> list[int]:
    found, stack = [], list(nodes[node].get("children", []))
    while stack:
        child = stack.pop()
        found.append(child)
        stack.extend(nodes[child].get("children", []))
    return found


def _entries(document: dict, key: str) -> list[dict]:
    """document[key], which must be a list of objects (else Unknown); [] when absent."""
    entries = document.get(key, [])
    if not isinstance(entries, list) or not all(isinstance(entry, dict) for entry in entries):
        raise Unknown(f"malformed {key}")
    return entries


def _is_index(value, length: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and 0 <= value < length


def _int_at(entry: dict, key: str, default: int) -> int:
    value = entry.get(key, default)
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise Unknown(f"malformed {key}")
    return value


def _numbers(value, length: int) -> bool:
    return (isinstance(value, list) and len(value) == length
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in value))


# ---- Collada and FBX: the facts come from collada.py / fbx.py ------------------------------------


def _collada_verdict(facts) -> tuple[str | None, str]:
    if facts.unknown:
        raise Unknown(f"Collada: {facts.unknown}")
    if not facts.joints:
        return "no_armature", "Collada: no skin controller and no JOINT node, so no armature"
    return "no_skinned_mesh", "Collada: JOINT nodes with only joints below them, no skin controller"


def _fbx_verdict(facts) -> tuple[str | None, str]:
    if facts.unknown:
        raise Unknown(f"FBX: {facts.unknown}")
    if not facts.bones:
        return "no_armature", "FBX: no LimbNode model and no skin deformer, so no armature"
    return "no_skinned_mesh", "FBX: LimbNode bones with no skin deformer and no model below a bone"
