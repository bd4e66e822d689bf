"""The pre-screen's vectorized FBX walk (anymate_data.formats.fbx) against the recursive walker it
replaced (tests/fbx_reference.py): the same objects, links and facts on every FBX it accepts, and
"unknown", never a verdict, on files broken or written in ways the parser or the importer would read
otherwise (the new walk may refuse more than the old one, never less).

Files: binary FBX built here (32- and 64-bit record headers), every FBX under ../shared/assets, and
FBX exported by Blender (synth's rig kinds, a mesh parented to a bone); each also hand-corrupted.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED_ASSETS
from fbx_reference import _fbx_objects_and_links as reference_objects_and_links
from fbx_reference import reference_rig_facts

from anymate_data.formats import fbx
from anymate_data.formats.fbx import FBX_MAGIC, FBX_MAX_PROPERTIES, read_fbx_rig_facts
from anymate_data.formats.prescreen import prescreen

# ---- binary FBX built in code ----------------------------------------------------------------------


def L(value: int) -> bytes:  # the FBX type codes
    return b"L" + struct.pack("<q", value)


def I(value: int) -> bytes:  # noqa: E743
    return b"I" + struct.pack("<i", value)


def S(text: bytes) -> bytes:
    return b"S" + struct.pack("<I", len(text)) + text


def R(raw: bytes) -> bytes:
    return b"R" + struct.pack("<I", len(raw)) + raw


def array(code: bytes, values: np.ndarray, encoding: int = 0) -> bytes:
    raw = values.tobytes()
    stored = zlib.compress(raw) if encoding == 1 else raw
    return code + struct.pack("<III", len(values), encoding, len(stored)) + stored


def encode(records: list, version: int = 7400) -> bytes:
    """A binary FBX of top-level `records`: (name, [properties], [children] or None) each."""
    header = fbx.FBX_RECORD_64 if version >= 7500 else fbx.FBX_RECORD_32

    def record(position: int, name: bytes, properties: list[bytes], children: list | None) -> bytes:
        props = b"".join(properties)
        inner_at = position + header.size + len(name) + len(props)
        inner = b""
        if children is not None:
            for child in children:
                inner += record(inner_at + len(inner), *child)
            inner += bytes(header.size)
        return header.pack(inner_at + len(inner), len(properties), len(props), len(name)) + name + props + inner

    out = FBX_MAGIC + struct.pack("<I", version)
    for top in records:
        out += record(len(out), *top)
    return out + bytes(header.size) + b"\xfa\xbc\xab\x09\xd0\xc8\xd4\x66" + bytes(16)  # a footer of sorts


def scene(bone: bool = True, encoding: int = 1, objects_extra: tuple = (), links_extra: tuple = ()) -> list:
    """A triangle mesh model (and a LimbNode bone beside it, both under the scene root)."""
    vertices = np.array([0, 0, 0, 1, 0, 0, 0, 1, 0], np.float64)
    geometry = (b"Geometry", [L(100), S(b"tri\x00\x01Geometry"), S(b"Mesh")], [
        (b"Vertices", [array(b"d", vertices, encoding)], None),
        (b"PolygonVertexIndex", [array(b"i", np.array([0, 1, -3], np.int32), 0)], None),
        (b"Properties70", [], [(b"P", [S(b"Color"), S(b"ColorRGB"), S(b"Color"), S(b""), I(1)], None)]),
    ])
    objects = [geometry, (b"Model", [L(200), S(b"tri\x00\x01Model"), S(b"Mesh")], [(b"Version", [I(232)], None)])]
    links = [(b"C", [S(b"OO"), L(100), L(200)], None), (b"C", [S(b"OO"), L(200), L(0)], None)]
    if bone:
        objects.append((b"Model", [L(300), S(b"bone\x00\x01Model"), S(b"LimbNode")], []))
        links.append((b"C", [S(b"OO"), L(300), L(0)], None))
    return [
        (b"FBXHeaderExtension", [], [(b"FBXHeaderVersion", [I(1003)], None)]),
        (b"Objects", [], [*objects, *objects_extra]),
        (b"Connections", [], [*links, *links_extra]),
    ]


@pytest.fixture(params=[7400, 7500], ids=["32-bit", "64-bit"])
def version(request) -> int:
    return request.param


def test_built_files_are_decided_as_before(version, tmp_path):
    for bone, reason in ((True, "no_skinned_mesh"), (False, "no_armature")):
        for encoding in (0, 1):
            data = encode(scene(bone, encoding), version)
            assert_same_as_reference(data)
            assert read_fbx_rig_facts(data) == fbx.FbxRigFacts(bones=bone)
            path = tmp_path / f"built_{bone}_{encoding}.fbx"
            path.write_bytes(data)
            assert prescreen(path).reason == reason


def test_a_record_with_many_properties(version):
    many = (b"Extra", [L(900), S(b"x"), S(b"y"), *[I(i) for i in range(FBX_MAX_PROPERTIES - 3)]], None)
    data = encode(scene(objects_extra=(many,)), version)
    assert_same_as_reference(data)
    assert read_fbx_rig_facts(data).unknown is None
    too_many = (b"Extra", [L(900), S(b"x"), S(b"y"), *[I(i) for i in range(FBX_MAX_PROPERTIES)]], None)
    assert read_fbx_rig_facts(encode(scene(objects_extra=(too_many,)), version)).unknown


def test_what_the_importer_reads_otherwise_is_unknown(version):
    """Files the old walker decided (or could have), which the importer reads differently: it takes only
    the first Objects / Connections, asserts `LSS` on every object, and takes an `OO` link from any
    Connections child, with its type string or raw."""
    records = scene()
    cases = {
        "second Objects": [*records, (b"Objects", [], [])],
        "second Connections": [*records, (b"Connections", [], [])],
        "raw class": scene(objects_extra=((b"Model", [L(400), S(b"m"), R(b"LimbNode")], None),)),
        "raw Skin class": scene(objects_extra=((b"Deformer", [L(400), S(b"d"), R(b"Skin")], None),)),
        "object with two properties": scene(objects_extra=((b"Pose", [L(400), S(b"p")], None),)),
        "object id not L": scene(objects_extra=((b"Pose", [I(400), S(b"p"), S(b"x")], None),)),
        "raw link type": scene(links_extra=((b"C", [R(b"OO"), L(300), L(200)], None),)),
        "link not named C": scene(links_extra=((b"X", [S(b"OO"), L(300), L(200)], None),)),
        "link without properties": scene(links_extra=((b"C", [], None),)),
    }
    for name, case in cases.items():
        facts = read_fbx_rig_facts(encode(case, version))
        assert facts.unknown and facts.unknown.startswith("unreadable"), (name, facts)


def test_links_the_importer_ignores_are_ignored(version):
    """An `OO` link whose child and parent are not both L, or an `OP` link: no parent, as before."""
    links = ((b"C", [S(b"OO"), I(300), L(200)], None), (b"C", [S(b"OP"), L(300), L(200), S(b"p")], None),
             (b"C", [S(b"OO")], None))
    assert_same_as_reference(encode(scene(links_extra=links), version))


def test_built_files_corrupted_are_unknown(version):
    for bone in (True, False):
        for encoding in (0, 1):
            assert_corruptions_unknown(encode(scene(bone, encoding), version))


# ---- real and exported files -----------------------------------------------------------------------


def shared_fbx() -> list[Path]:
    return sorted(p for p in SHARED_ASSETS.rglob("*") if p.suffix.lower() == ".fbx") if SHARED_ASSETS.is_dir() else []


@pytest.mark.parametrize("path", shared_fbx(), ids=lambda p: p.name)
def test_shared_fbx_agree_with_the_reference_and_corrupted_are_unknown(path):
    data = path.read_bytes()
    assert_same_as_reference(data)
    if _walks(data):
        assert_corruptions_unknown(data)


@pytest.mark.blender
def test_blender_exported_fbx_agree_with_the_reference_and_corrupted_are_unknown(tmp_path):
    bpy = pytest.importorskip("bpy")
    from test_extract_real import build_column_rig

    from anymate_data.blender.synth import RIG_KINDS, synth_asset
    from anymate_data.synth import plan_assets

    spec = next(s for s in plan_assets(10, seed=7) if s.format == "fbx")
    files = []
    for rig in RIG_KINDS:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        result = synth_asset({"spec": dict(spec.to_dict(), name=rig), "out_dir": str(tmp_path / rig), "rig": rig})
        files.append(tmp_path / rig / result["files"][0])
    build_column_rig(with_modifier=False, with_cap=True)
    files.append(tmp_path / "column.fbx")
    bpy.ops.export_scene.fbx(filepath=str(files[-1]))
    decided = 0
    for path in files:
        data = path.read_bytes()
        assert_same_as_reference(data)
        decided += read_fbx_rig_facts(data).unknown is None
        assert_corruptions_unknown(data)
    assert decided == 2  # static and unbound


# ---- helpers ---------------------------------------------------------------------------------------


def assert_same_as_reference(data: bytes) -> None:
    """Where the new walk reads a file, the old one read the same objects and links (the old one kept
    links of other types too, their ends None, and never used them); where the new one decides, the old
    one decided alike."""
    new, old = read_fbx_rig_facts(data), reference_rig_facts(data)
    if new.unknown is None:
        assert new == old, (new, old)
    if _walks(data):
        _, objects, links = fbx._fbx_objects_and_links(data)
        _, old_objects, old_links = reference_objects_and_links(data)
        assert objects == old_objects
        assert links == [(child, parent) for child, parent in old_links if None not in (child, parent)]


def _walks(data: bytes) -> bool:
    try:
        fbx._fbx_objects_and_links(data)
    except (fbx.FbxUnreadable, struct.error, IndexError):
        return False
    return True


def corruptions(data: bytes):
    """(what, bytes) variants of a file the walk reads, each one that Blender's parser or our stricter
    walk refuses: the file cut short, a record's end one byte short, a property of unknown type, an
    array's stored size off by one, an array of encoding 2, a header's property byte length off by one."""
    (version,) = struct.unpack_from("<I", data, len(FBX_MAGIC))
    header = fbx.FBX_RECORD_64 if version >= 7500 else fbx.FBX_RECORD_32
    width = header.size // 3  # the bytes of each of the three numbers

    def number(record: int, field: int) -> int:  # a header's end (0), property count (1), property bytes (2)
        at = int(start[record]) + field * width
        return int.from_bytes(data[at:at + width], "little")

    def with_number(record: int, field: int, value: int) -> bytes:
        return patch(data, int(start[record]) + field * width, value.to_bytes(width, "little"))

    records = fbx._walk_fbx(data)
    start = records.name_at - header.size
    properties_at = (records.name_at + records.name_length).tolist()
    yield "cut", data[:len(FBX_MAGIC) + 4 + header.size]
    yield "cut", data[:(int(start[0]) + number(0, 0)) // 2]
    yield "cut", data[:int(start[-1]) + 3]
    leaves = [i for i in range(records.count.size)  # one property, no children
              if records.count[i] == 1 and number(i, 0) == properties_at[i] + number(i, 2)]
    chosen = sorted({*leaves[:: max(1, len(leaves) // 5)], *np.linspace(0, records.count.size - 1, 6).astype(int)})
    for index in chosen:
        yield f"end-1 of record {index}", with_number(index, 0, number(index, 0) - 1)
        for delta in (1, -1):
            if number(index, 2) + delta >= 0:
                yield f"property bytes {delta:+} of record {index}", with_number(index, 2, number(index, 2) + delta)
        if records.count[index]:
            yield f"type of record {index}", patch(data, properties_at[index], b"X")
    arrays = {}  # a few one-array records of each encoding
    for index in leaves:
        if bytes([data[properties_at[index]]]) in fbx.FBX_ARRAYS:
            encoding = struct.unpack_from("<I", data, properties_at[index] + 5)[0]
            if len(arrays.setdefault(encoding, [])) < 3:
                arrays[encoding].append(index)
    for index in sorted(sum(arrays.values(), [])):
        at = properties_at[index] + 1  # length, encoding, stored
        _, encoding, stored = struct.unpack_from("<III", data, at)
        for what, offset, value in (("stored+1", 8, stored + 1), ("stored-1", 8, stored - 1), ("encoding 2", 4, 2)):
            yield f"{what} of array {index} (encoding {encoding})", patch(data, at + offset, struct.pack("<I", value))


def patch(data: bytes, at: int, new: bytes) -> bytes:
    return data[:at] + new + data[at + len(new):]


def assert_corruptions_unknown(data: bytes) -> None:
    count = 0
    for what, variant in corruptions(data):
        count += 1
        facts = read_fbx_rig_facts(variant)
        assert facts.unknown and facts.unknown.startswith("unreadable"), (what, facts)
    assert count >= 10
