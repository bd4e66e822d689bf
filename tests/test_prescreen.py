"""The extract pre-screen (anymate_data.formats.prescreen) against the file formats and against Blender.

Expectations come from the files themselves (built here, or measured in ../shared/assets' manifests)
or from Blender's own extract path, never from the pre-screen: every file the pre-screen drops must be
dropped by Blender with the same reason, and files that carry a skin, however it is declared, must
reach Blender.
"""

from __future__ import annotations

import base64
import json
import os
import struct
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import BROKEN_ASSETS, REAL_ASSETS, cli

from anymate_data.formats.prescreen import MAX_BYTES, prescreen

ASSET_SUFFIXES = (".fbx", ".glb", ".gltf", ".dae")
UNRIGGED_REASONS = ("no_armature", "no_skinned_mesh")


# ---- assets built in code --------------------------------------------------------------------------


def _buffer(*arrays: np.ndarray) -> tuple[bytes, list[dict]]:
    """The arrays packed one after another (4-byte aligned), and a bufferView for each."""
    data, views = b"", []
    for array in arrays:
        raw = array.tobytes()
        views.append({"buffer": 0, "byteOffset": len(data), "byteLength": len(raw)})
        data += raw + b"\0" * (-len(raw) % 4)
    return data, views


def gltf_document(rig: str) -> dict:
    """A one-triangle glTF. rig: "static" (no skin), "skinned_deep" (the skinned mesh node sits five
    plain nodes deep, its joint elsewhere), "mesh_on_joint" (a skin no mesh uses, the mesh node a
    child of the joint: Blender parents it to the bone)."""
    positions = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.float32)
    joints = np.zeros((3, 4), dtype=np.uint8)
    weights = np.tile(np.float32([1, 0, 0, 0]), (3, 1))
    bind = np.eye(4, dtype=np.float32).reshape(1, 16)
    data, views = _buffer(positions, joints, weights, bind)
    accessors = [
        {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3", "min": [0, 0, 0], "max": [1, 1, 0]},
        {"bufferView": 1, "componentType": 5121, "count": 3, "type": "VEC4"},
        {"bufferView": 2, "componentType": 5126, "count": 3, "type": "VEC4"},
        {"bufferView": 3, "componentType": 5126, "count": 1, "type": "MAT4"},
    ]
    attributes = {"POSITION": 0}
    if rig == "skinned_deep":
        attributes.update(JOINTS_0=1, WEIGHTS_0=2)
    document = {
        "asset": {"version": "2.0"},
        "buffers": [{"byteLength": len(data),
                     "uri": "data:application/octet-stream;base64," + base64.b64encode(data).decode()}],
        "bufferViews": views, "accessors": accessors,
        "meshes": [{"primitives": [{"attributes": attributes}]}],
        "scene": 0,
    }
    if rig == "static":
        document.update(nodes=[{"mesh": 0}], scenes=[{"nodes": [0]}])
    elif rig == "skinned_deep":
        chain = [{"children": [i + 1]} for i in range(5)] + [{"mesh": 0, "skin": 0}]
        document.update(nodes=[*chain, {"name": "joint"}], scenes=[{"nodes": [0, 6]}],
                        skins=[{"joints": [6], "inverseBindMatrices": 3}])
    else:
        document.update(nodes=[{"name": "joint", "children": [1], "translation": [0, 0, 1]}, {"mesh": 0}],
                        scenes=[{"nodes": [0]}], skins=[{"joints": [0], "inverseBindMatrices": 3}])
    return document


def glb_bytes(document: dict) -> bytes:
    """The document as a GLB container, its buffer moved into the BIN chunk."""
    document = json.loads(json.dumps(document))
    uri = document["buffers"][0].pop("uri")
    binary = base64.b64decode(uri.split(";base64,")[1])
    binary += b"\0" * (-len(binary) % 4)
    text = json.dumps(document).encode()
    text += b" " * (-len(text) % 4)
    body = struct.pack("<I4s", len(text), b"JSON") + text + struct.pack("<I4s", len(binary), b"BIN\0") + binary
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


COLLADA_GEOMETRY = """
  <library_geometries><geometry id="tri"><mesh>
    <source id="tri-pos"><float_array id="tri-pos-array" count="9">0 0 0 1 0 0 0 1 0</float_array>
      <technique_common><accessor source="#tri-pos-array" count="3" stride="3">
        <param name="X" type="float"/><param name="Y" type="float"/><param name="Z" type="float"/>
      </accessor></technique_common></source>
    <vertices id="tri-vtx"><input semantic="POSITION" source="#tri-pos"/></vertices>
    <triangles count="1"><input semantic="VERTEX" source="#tri-vtx" offset="0"/><p>0 1 2</p></triangles>
  </mesh></geometry></library_geometries>"""


def collada_text(nodes: str) -> str:
    return (
        '<?xml version="1.0" encoding="utf-8"?>\n'
        '<COLLADA xmlns="http://www.collada.org/2005/11/COLLADASchema" version="1.4.1">\n'
        f'  <asset><unit name="meter" meter="1"/><up_axis>Z_UP</up_axis></asset>{COLLADA_GEOMETRY}\n'
        f'  <library_visual_scenes><visual_scene id="scene">{nodes}</visual_scene></library_visual_scenes>\n'
        '  <scene><instance_visual_scene url="#scene"/></scene>\n'
        '</COLLADA>\n'
    )


COLLADA_STATIC = collada_text('<node id="mesh" type="NODE"><instance_geometry url="#tri"/></node>')
# A mesh node below a JOINT node and no controller: it could hang from the bone, so the pre-screen leaves
# it to Blender (whose Collada importer, as it happens, makes no object of it and drops the file).
COLLADA_MESH_ON_JOINT = collada_text(
    '<node id="root" type="JOINT" sid="root"><translate>0 0 0</translate>'
    '<node id="tip" type="JOINT" sid="tip"><translate>0 0 1</translate></node>'
    '<node id="mesh" type="NODE"><instance_geometry url="#tri"/></node></node>')

# A rigged ASCII FBX: a Skin deformer with a Cluster binding a mesh to a LimbNode.
ASCII_FBX_RIGGED = textwrap.dedent("""\
    ; FBX 7.4.0 project file
    FBXHeaderExtension:  {
        FBXHeaderVersion: 1003
        FBXVersion: 7400
    }
    Objects:  {
        Geometry: 100, "Geometry::tri", "Mesh" {
            Vertices: *9 { a: 0,0,0,1,0,0,0,1,0 }
            PolygonVertexIndex: *3 { a: 0,1,-3 }
        }
        Model: 200, "Model::tri", "Mesh" { }
        Model: 300, "Model::bone", "LimbNode" { }
        Deformer: 400, "Deformer::skin", "Skin" { }
        Deformer: 500, "SubDeformer::bone", "Cluster" {
            Indexes: *3 { a: 0,1,2 }
            Weights: *3 { a: 1,1,1 }
        }
    }
    Connections:  {
        C: "OO",100,200
        C: "OO",200,0
        C: "OO",300,0
        C: "OO",400,100
        C: "OO",500,400
        C: "OO",300,500
    }
    """)


def write(folder: Path, name: str, content: str | bytes) -> Path:
    path = folder / name
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    return path


@pytest.fixture()
def built(tmp_path) -> dict[str, Path]:
    """name -> file, each in a folder of its own (the file is the whole asset)."""
    files = {
        "static.gltf": json.dumps(gltf_document("static")),
        "static.glb": glb_bytes(gltf_document("static")),
        "skinned_deep.gltf": json.dumps(gltf_document("skinned_deep")),
        "mesh_on_joint.gltf": json.dumps(gltf_document("mesh_on_joint")),
        "static.dae": COLLADA_STATIC,
        "mesh_on_joint.dae": COLLADA_MESH_ON_JOINT,
        "rigged_ascii.fbx": ASCII_FBX_RIGGED,
    }
    paths = {}
    for name, content in files.items():
        folder = tmp_path / name.replace(".", "_")
        folder.mkdir()
        paths[name] = write(folder, name, content)
    return paths


# ---- bpy-free: what the file says ------------------------------------------------------------------


def test_files_without_any_skin_are_decided_from_their_structure(built):
    for name in ("static.gltf", "static.glb", "static.dae"):
        verdict = prescreen(built[name])
        assert verdict.reason == "no_armature", (name, verdict)
        assert verdict.message == "no armature with bones" and verdict.detail


@pytest.mark.parametrize("name", ["skinned_deep.gltf", "mesh_on_joint.gltf", "mesh_on_joint.dae",
                                  "rigged_ascii.fbx"])
def test_a_skin_declared_in_an_unusual_way_is_left_to_blender(built, name):
    assert prescreen(built[name]).reason is None


def test_truncated_files_are_unknown(built, tmp_path):
    for name in ("static.gltf", "static.glb", "static.dae"):
        data = built[name].read_bytes()
        for cut in sorted({1, 12, 20, len(data) // 3, len(data) // 2, len(data) - 40, len(data) - 3}):
            path = write(tmp_path, f"cut{cut}_{name}", data[:cut])
            assert prescreen(path).reason is None, (name, cut)


def test_garbage_and_empty_files_are_unknown(tmp_path):
    rng = np.random.default_rng(0)
    for suffix in ASSET_SUFFIXES:
        for index, data in enumerate([b"", rng.bytes(4096), b"Kaydara FBX Binary  \x00\x1a\x00" + rng.bytes(200),
                                      b"glTF" + rng.bytes(100), b'{"asset": {"version": "2.0"}}', b"<COLLADA/>"]):
            assert prescreen(write(tmp_path, f"g{index}{suffix}", data)).reason is None, (suffix, index)


def test_what_the_reader_does_not_follow_is_unknown(built, tmp_path):
    document = gltf_document("static")
    cases = {
        "draco": dict(document, extensionsUsed=["KHR_draco_mesh_compression"],
                      extensionsRequired=["KHR_draco_mesh_compression"]),
        "unknown_extension": dict(document, nodes=[{"mesh": 0, "extensions": {"EXT_mesh_gpu_instancing": {}}}]),
        "no_nodes": dict(document, nodes=[], scenes=[{"nodes": []}]),
        "cycle": dict(document, nodes=[{"mesh": 0, "children": [1]}, {"children": [0]}]),
        "index_out_of_range": dict(document, nodes=[{"mesh": 3}]),
        "points": dict(document, meshes=[{"primitives": [{"attributes": {"POSITION": 0}, "mode": 0}]}]),
    }
    for name, case in cases.items():
        assert prescreen(write(tmp_path, f"{name}.gltf", json.dumps(case))).reason is None, name
    assert prescreen(write(tmp_path, "doctype.dae", '<!DOCTYPE COLLADA>' + COLLADA_STATIC.split("?>", 1)[1])).reason \
        is None
    link = tmp_path / "link.gltf"
    link.symlink_to(built["static.gltf"])
    assert prescreen(link).reason is None
    os.mkfifo(tmp_path / "fifo.gltf")
    assert prescreen(tmp_path / "fifo.gltf").reason is None  # and it does not wait for a writer
    big = tmp_path / "big.gltf"
    with open(big, "wb") as handle:
        handle.truncate(MAX_BYTES + 1)
    assert prescreen(big).reason is None


def test_real_rigged_assets_are_never_dropped(real_assets):
    """../shared/assets/real's manifest says what Blender found in each file: skinned meshes in all."""
    manifest = json.loads((real_assets / "manifest.json").read_text())
    for entry in manifest:
        path = real_assets / entry["file"]
        if path.suffix.lower() in ASSET_SUFFIXES and path.is_file() and entry.get("skinned_meshes"):
            assert prescreen(path).reason is None, entry["file"]
    for path in real_assets.rglob("*"):  # the folders of multi-file assets too
        if path.suffix.lower() in ASSET_SUFFIXES:
            assert prescreen(path).reason is None, path.name


def test_truncated_real_fbx_is_unknown(broken_assets, tmp_path):
    data = (broken_assets / "real_static_mesh_no_rig_quaternius_Male_Standing.fbx").read_bytes()
    for cut in range(64, len(data), max(1, len(data) // 23)):
        assert prescreen(write(tmp_path, f"cut{cut}.fbx", data[:cut])).reason is None, cut


# ---- against Blender -------------------------------------------------------------------------------


def blender_outcome(path: Path, tmp_path: Path) -> tuple[str, str | None]:
    """(status, reason) of our real extract path (import included) on the file."""
    from anymate_data.blender.extract import extract_asset
    from anymate_data.errors import AssetOutcome

    try:
        extract_asset({"path": str(path), "asset_root": str(path.parent), "out": str(tmp_path / "rig.npz")})
    except AssetOutcome as outcome:
        return outcome.status, outcome.reason
    return "ok", None


def synth_variants(out: Path) -> dict[str, Path]:
    """One small planned asset per format, exported skinned, static (no armature) and unbound (an
    armature beside a mesh it does not deform)."""
    import bpy

    from anymate_data.blender.synth import RIG_KINDS, synth_asset
    from anymate_data.synth import plan_assets

    specs = {}
    for spec in plan_assets(10, seed=7):
        specs.setdefault(spec.format, spec)
    files = {}
    for fmt, spec in specs.items():
        for rig in RIG_KINDS:
            bpy.ops.wm.read_factory_settings(use_empty=True)
            name = f"{rig}_{fmt}"
            result = synth_asset({"spec": dict(spec.to_dict(), name=name), "out_dir": str(out / name), "rig": rig})
            files[name] = out / name / result["files"][0]
    return files


@pytest.mark.blender
def test_synth_assets_of_every_format_agree_with_blender(tmp_path):
    pytest.importorskip("bpy")
    files = synth_variants(tmp_path)
    for name, path in files.items():
        outcome = blender_outcome(path, tmp_path)
        verdict = prescreen(path)
        if name.startswith("skinned"):
            assert outcome == ("ok", None) and verdict.reason is None, (name, outcome, verdict)
        else:
            # built without a skin, so Blender drops them; the pre-screen must decide them, as Blender does
            assert outcome[0] == "dropped" and outcome[1] in UNRIGGED_REASONS, (name, outcome)
            assert verdict.reason == outcome[1], (name, outcome, verdict)


@pytest.mark.blender
def test_built_assets_agree_with_blender(built, tmp_path):
    pytest.importorskip("bpy")
    for name, path in built.items():
        outcome = blender_outcome(path, tmp_path)
        verdict = prescreen(path)
        if verdict.reason is not None:
            assert outcome == ("dropped", verdict.reason), (name, outcome, verdict)
    # The unusual skins reached Blender, and Blender extracts them: the pre-screen had to leave them.
    for name in ("skinned_deep.gltf", "mesh_on_joint.gltf"):
        assert blender_outcome(built[name], tmp_path) == ("ok", None), name
    # The ASCII FBX keeps the container check's outcome.
    assert blender_outcome(built["rigged_ascii.fbx"], tmp_path) == ("failed", "ascii_fbx")


@pytest.mark.blender
def test_every_shared_asset_the_prescreen_drops_blender_drops_for_the_same_reason(tmp_path):
    pytest.importorskip("bpy")
    paths = [p for root in (REAL_ASSETS, BROKEN_ASSETS) if root.is_dir() for p in sorted(root.rglob("*"))
             if p.suffix.lower() in ASSET_SUFFIXES]
    if not paths:
        pytest.skip("../shared/assets is not present")
    decided = 0
    for path in paths:
        verdict = prescreen(path)
        if verdict.reason is not None:
            decided += 1
            assert blender_outcome(path, tmp_path) == ("dropped", verdict.reason), (path.name, verdict)
    assert decided >= 3  # the unrigged files among the broken ones


@pytest.mark.blender
def test_extract_stage_records_equal_with_and_without_the_prescreen(built, tmp_path):
    """ingest + extract (the CLI, real workers) twice over the same files: outcomes, messages and rig
    hashes are the same; with the pre-screen the unrigged files say they were decided there."""
    pytest.importorskip("bpy")
    from anymate_data.run.layout import RunDir
    from anymate_data.run.engine import read_stage_records

    assets = tmp_path / "assets"
    assets.mkdir()
    for name in ("static.glb", "static.dae", "skinned_deep.gltf", "mesh_on_joint.dae"):
        (assets / name).write_bytes(built[name].read_bytes())
    off = write(tmp_path, "off.toml", "[extract]\nprescreen = false\n")
    records = {}
    for label, extra in (("on", ()), ("off", ("--config", str(off)))):
        run = RunDir(tmp_path / label)
        cli("ingest", str(run.root), str(assets), "--source", "built")
        cli("extract", str(run.root), *extra)
        records[label] = {r.asset_id: r for r in read_stage_records(run, "extract")}
    assert records["on"].keys() == records["off"].keys() and len(records["on"]) == 4
    prescreened = 0
    for asset_id, on in records["on"].items():
        off_record = records["off"][asset_id]
        assert (on.status, on.reason, on.error, on.output_hash) == (
            off_record.status, off_record.reason, off_record.error, off_record.output_hash)
        assert off_record.details["prescreen"] is False and off_record.details["prescreen_detail"] is None
        if on.details["prescreen"]:
            prescreened += 1
            assert on.status == "dropped" and on.details["prescreen_detail"]
    assert prescreened == 2


@pytest.mark.blender
@pytest.mark.parametrize("file_format", ["glb", "fbx", "dae"])
def test_a_mesh_only_parented_to_a_bone_reaches_blender(tmp_path, file_format):
    """No Armature modifier anywhere, only a cap parented to a bone: Blender extracts it (a rigid part),
    so the pre-screen must leave it."""
    bpy = pytest.importorskip("bpy")
    from test_extract_real import build_column_rig

    build_column_rig(with_modifier=False, with_cap=True)
    path = tmp_path / f"column.{file_format}"
    if file_format == "glb":
        bpy.ops.export_scene.gltf(filepath=str(path), export_format="GLB")
    elif file_format == "fbx":
        bpy.ops.export_scene.fbx(filepath=str(path))
    else:
        bpy.ops.wm.collada_export(filepath=str(path))
    outcome = blender_outcome(path, tmp_path)
    verdict = prescreen(path)
    assert verdict.reason is None or outcome == ("dropped", verdict.reason), (outcome, verdict)
    if file_format != "dae":  # Blender's Collada importer makes no object of a node inside a joint
        assert outcome == ("ok", None) and verdict.reason is None, (outcome, verdict)
