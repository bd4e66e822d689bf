"""The FBX container check: a few bounded reads before Blender's FBX parser sees the file (no bpy here).

The header and the top-level records are walked so that ASCII FBX, FBX older than 7.1, truncated files
and random payloads end with a clear reason before the parser allocates from garbage counts (a 20 KB
random payload drove it to 4.3 GB). Nested records are left to the parser and the worker's memory cap.
"""

from __future__ import annotations

import dataclasses
import os
import struct
import zlib
from pathlib import Path

import numpy as np

from anymate_data.errors import AssetFailed

FBX_MAGIC = b"Kaydara FBX Binary  \x00\x1a\x00"
FBX_MIN_VERSION = 7100
FBX_RECORD_32 = struct.Struct("<IIIB")  # end offset, property count, property bytes, name length
FBX_RECORD_64 = struct.Struct("<QQQB")  # the same, from FBX 7.5 on
FBX_MAX_TOP_LEVEL_RECORDS = 4096  # real files have about ten


def check_fbx_container(path: Path) -> int:
    """The FBX version, after checking the header and the top-level records' bounds.

    Raises AssetFailed: `ascii_fbx` (text FBX, which Blender cannot read), `unsupported_fbx_version`
    (< 7.1), `import_error` (not FBX, truncated, or a record whose counts do not fit the file). Nested
    records are left to the parser and the worker's memory cap.
    """
    size = os.path.getsize(path)
    with open(path, "rb") as handle:
        head = handle.read(len(FBX_MAGIC) + 4)
        if not head.startswith(FBX_MAGIC):
            sample = head + handle.read(1024)
            if b"FBX" in sample and _looks_like_text(sample):
                raise AssetFailed("ascii_fbx", "ASCII FBX files are not supported by Blender's importer")
            raise AssetFailed("import_error", "not an FBX file (no binary FBX header)")
        if len(head) < len(FBX_MAGIC) + 4:
            raise AssetFailed("import_error", "FBX truncated inside its header")
        (version,) = struct.unpack_from("<I", head, len(FBX_MAGIC))
        if version < FBX_MIN_VERSION:
            raise AssetFailed("unsupported_fbx_version", f"Version {version} unsupported, must be 7100 or later")
        record = FBX_RECORD_64 if version >= 7500 else FBX_RECORD_32
        offset = len(FBX_MAGIC) + 4
        for _ in range(FBX_MAX_TOP_LEVEL_RECORDS):
            handle.seek(offset)
            raw = handle.read(record.size)
            if len(raw) < record.size:
                raise AssetFailed("import_error", f"FBX truncated: no record header at byte {offset}")
            end, n_properties, property_bytes, name_length = record.unpack(raw)
            if end == 0:
                return version  # the empty record that closes the top level
            body_start = offset + record.size + name_length
            if end > size:
                raise AssetFailed(
                    "import_error",
                    f"FBX truncated or corrupted: a record ends at byte {end} of a {size}-byte file",
                )
            if end <= offset or property_bytes > end - body_start or n_properties > property_bytes:
                raise AssetFailed("import_error", f"FBX corrupted: record at byte {offset} does not fit")
            offset = end
        raise AssetFailed("import_error", "FBX corrupted: too many top-level records")


def _looks_like_text(data: bytes) -> bool:
    try:
        data.decode("utf-8")
    except UnicodeDecodeError as error:
        return error.start > len(data) - 4  # only a character cut at the end of the sample
    return True




# ---- what the pre-screen needs (anymate_data.formats.prescreen) -----------------------------------

FBX_BONE_CLASSES = frozenset({b"LimbNode", b"Limb"})  # io_scene_fbx: the only models made bones
FBX_SKIN_CLASSES = frozenset({b"Skin", b"Cluster"})
# Inflating more than this (all arrays together) to check them is left to Blender.
FBX_MAX_INFLATED_BYTES = 512 << 20
FBX_INFLATE_CHUNK = 1 << 16
# Property type -> size of a scalar; arrays: element size.
FBX_SCALARS = {b"Z": 1, b"Y": 2, b"B": 1, b"C": 1, b"I": 4, b"F": 4, b"D": 8, b"L": 8}
FBX_ARRAYS = {b"b": 1, b"c": 1, b"i": 4, b"l": 8, b"f": 4, b"d": 8}
FBX_ARRAY_HEADER = struct.Struct("<III")  # length, encoding, stored bytes


@dataclasses.dataclass
class FbxRigFacts:
    """What decides whether Blender's FBX importer can build a skin: `unknown` says why the reader
    cannot tell (None when it can); `bones` whether a LimbNode / Limb model is there."""

    bones: bool = False
    unknown: str | None = None


class FbxUnreadable(Exception):
    """The bytes are not what Blender's FBX parser would read whole."""


def read_fbx_rig_facts(data: bytes) -> FbxRigFacts:
    """Parse a binary FBX as Blender's parser does (every record, property and array, compressed arrays
    inflated to their declared size), then read its models, deformers and parent links.

    io_scene_fbx's parse_fbx (Blender 4.5) reads a record's properties one by one, inflates an array of
    encoding 1 and takes any other encoding as raw bytes, which must be exactly the array's length; it
    requires each record to end where its header says, after its children and an empty closing record,
    and ignores the header's property byte length. The walk here checks all of that, and more strictly:
    an encoding other than 0 and 1, or properties that do not end exactly at the property byte length,
    make the file unreadable (so the tree found from the headers alone is the parser's tree)."""
    if not data.startswith(FBX_MAGIC):
        return FbxRigFacts(unknown="not a binary FBX")
    try:
        records, objects, links = _fbx_objects_and_links(data)
        facts = _fbx_rig_facts(objects, links)
        if facts.unknown is None:  # only a file about to be decided pays for inflating its arrays
            _inflate_arrays(data, records.compressed)
    except (FbxUnreadable, struct.error, zlib.error, IndexError) as error:
        return FbxRigFacts(unknown=f"unreadable: {error}")
    return facts


def _fbx_rig_facts(objects: list[tuple[bytes, int, bytes]], links: list[tuple[int, int]]) -> FbxRigFacts:
    """objects: (record name, id, class) of every Objects child; links: (child, parent) `OO` links."""
    models = {}
    for name, uid, cls in objects:
        if name == b"Deformer" and cls in FBX_SKIN_CLASSES:
            return FbxRigFacts(unknown=f"a {cls.decode()} deformer")
        if uid in models or uid == 0:
            return FbxRigFacts(unknown="an object id used twice")
        if name == b"Model":
            models[uid] = cls
    if not models:
        return FbxRigFacts(unknown="no model (the importer makes no object)")
    parents: dict[int, int] = {}
    for child, parent in links:
        if child in models and (parent in models or parent == 0):
            if child in parents:
                return FbxRigFacts(unknown="a model with two parents")
            parents[child] = parent
    bones = {uid for uid, cls in models.items() if cls in FBX_BONE_CLASSES}
    for uid in models:
        chain, node = set(), uid
        while node != 0:
            if node in chain or node not in parents:
                return FbxRigFacts(unknown="a model the scene root does not reach")
            chain.add(node)
            node = parents[node]
        if uid not in bones and chain.intersection(bones):
            return FbxRigFacts(unknown="a model below a bone (it would hang from the bone)")
    return FbxRigFacts(bones=bool(bones))


def _fbx_objects_and_links(data: bytes) -> tuple[_FbxRecords, list[tuple[bytes, int, bytes]], list[tuple[int, int]]]:
    """(records, objects as (name, id, class), `OO` links as (child, parent)) of a file Blender's parser
    reads whole. Where its importer would read these otherwise than we do (it takes only the first
    Objects and Connections, asserts id-name-class types `LSS` on every object, takes a link from any
    Connections child whose first property, string or raw, is `OO`), the file is FbxUnreadable."""
    records = _walk_fbx(data)
    top = np.flatnonzero(records.depth == 0).tolist()
    top_names = [records.name(index) for index in top]
    if top_names.count(b"Objects") > 1 or top_names.count(b"Connections") > 1:
        raise FbxUnreadable("two Objects or Connections records (the importer reads only the first)")
    objects, links = [], []
    if b"Objects" in top_names:
        children = records.children(top[top_names.index(b"Objects")])
        if ((records.count[children] < 3).any()
                or (records.codes(children).T != np.frombuffer(b"LSS", np.uint8)).any()):
            raise FbxUnreadable("an object whose id, name and class are not of types L, S, S")
        objects = list(zip(records.names(children), records.int64(0, children).tolist(),
                           records.strings(2, children)))
    if b"Connections" in top_names:
        children = records.children(top[top_names.index(b"Connections")])
        if (records.name_length[children] != 1).any() or (records.buffer[records.name_at[children]] != ord("C")).any():
            raise FbxUnreadable("a Connections child that is not a C record")
        codes = records.codes(children)  # (read where there are enough properties only)
        if (records.count[children] < 1).any() or (codes[0] != ord("S")).any():
            raise FbxUnreadable("a connection whose type is not a string")
        # The importer ignores a link whose child and parent are not both 64-bit ids; so does the walk.
        linked = children[(records.count[children] >= 3) & (codes[1] == ord("L")) & (codes[2] == ord("L"))]
        oo = linked[[kind == b"OO" for kind in records.strings(0, linked)]]
        links = list(zip(records.int64(1, oo).tolist(), records.int64(2, oo).tolist()))
    return records, objects, links


# A record with more properties than this is left to Blender (real ones have a handful): the walk takes
# one vectorized step per property position.
FBX_MAX_PROPERTIES = 256
# Per property type code: the bytes between the code and the value (S / R: a 4-byte length; arrays:
# length, encoding, stored bytes; scalars: none; -1: no such type), a scalar's size, an array's element.
_LENGTH_BYTES = np.full(256, -1, np.int64)
_SCALAR_BYTES = np.zeros(256, np.int64)
_ELEMENT_BYTES = np.zeros(256, np.int64)
for _code, _size in FBX_SCALARS.items():
    _LENGTH_BYTES[_code[0]], _SCALAR_BYTES[_code[0]] = 0, _size
for _code in (b"S", b"R"):
    _LENGTH_BYTES[_code[0]] = 4
for _code, _size in FBX_ARRAYS.items():
    _LENGTH_BYTES[_code[0]], _ELEMENT_BYTES[_code[0]] = FBX_ARRAY_HEADER.size, _size
KEPT_PROPERTIES = 3  # the values read afterwards: an object's id, name and class; a link's type, child, parent


@dataclasses.dataclass
class _FbxRecords:
    """Every record of a binary FBX that parses whole, in file order: arrays with one entry per record
    (where the first KEPT_PROPERTIES properties start: one row per property position, 0 where there is
    none, so a value is read only where `count` says the property is there)."""

    data: bytes
    depth: np.ndarray  # (n,) int64: 0 for top-level records
    name_at: np.ndarray  # (n,) int64
    name_length: np.ndarray  # (n,) int64
    count: np.ndarray  # (n,) int64: number of properties
    property_at: np.ndarray  # (KEPT_PROPERTIES, n) int64: the offset of each property's type code
    compressed: list[tuple[int, int, int]]  # (offset, stored bytes, inflated size) of each compressed array

    def name(self, index: int) -> bytes:
        start = int(self.name_at[index])
        return self.data[start:start + int(self.name_length[index])]

    def names(self, indices: np.ndarray) -> list[bytes]:
        data = self.data
        return [data[start:start + length]
                for start, length in zip(self.name_at[indices].tolist(), self.name_length[indices].tolist())]

    def children(self, index: int) -> np.ndarray:
        """(k,) int64: the records right below the top-level record `index`."""
        later_top = np.flatnonzero(self.depth[index + 1:] == 0)
        stop = index + 1 + (later_top[0] if later_top.size else self.depth.size - index - 1)
        return index + 1 + np.flatnonzero(self.depth[index + 1:stop] == 1)

    def codes(self, indices: np.ndarray) -> np.ndarray:
        """(KEPT_PROPERTIES, k) uint8: the type codes of the records' first properties."""
        return self.buffer[self.property_at[:, indices]]

    def strings(self, position: int, indices: np.ndarray) -> list[bytes]:
        """The values of the string properties at `position` (0 to KEPT_PROPERTIES - 1) of the records."""
        data, at = self.data, self.property_at[position, indices] + 5
        sizes = _gather(self.buffer, at - 4, 4).view("<u4")[:, 0]
        return [data[start:start + size] for start, size in zip(at.tolist(), sizes.tolist())]

    def int64(self, position: int, indices: np.ndarray) -> np.ndarray:
        """(k,) int64: the values of the `L` properties at `position` of the records."""
        return _gather(self.buffer, self.property_at[position, indices] + 1, 8).view("<i8")[:, 0]

    @property
    def buffer(self) -> np.ndarray:
        return np.frombuffer(self.data, np.uint8)


def _walk_fbx(data: bytes) -> _FbxRecords:
    """Every record, property and array of the file, checked as Blender's parser reads them and more
    strictly (FbxUnreadable): first the record tree from the headers alone, then the properties of all
    records at once, which must end exactly where each header's property byte length says; else the
    tree found from the headers might not be the one the parser reads."""
    (version,) = struct.unpack_from("<I", data, len(FBX_MAGIC))
    if version < FBX_MIN_VERSION:
        raise FbxUnreadable(f"version {version}")
    header = FBX_RECORD_64 if version >= 7500 else FBX_RECORD_32
    offsets, opens, closes = _record_offsets(data, header)
    start = np.array(offsets, np.int64)
    steps = np.bincount(opens, minlength=start.size + 1) - np.bincount(closes, minlength=start.size + 1)
    depth = np.cumsum(steps)[:-1]
    if np.count_nonzero(depth == 0) >= FBX_MAX_TOP_LEVEL_RECORDS:
        raise FbxUnreadable("too many top-level records")
    buffer = np.frombuffer(data, np.uint8)
    field = "<u8" if header is FBX_RECORD_64 else "<u4"
    layout = np.dtype([("end", field), ("count", field), ("bytes", field), ("name", "u1")])
    fields = _gather(buffer, start, header.size).view(layout)[:, 0]
    if (fields["count"] > fields["bytes"]).any():  # each property takes at least two bytes
        raise FbxUnreadable("a record with more properties than property bytes")
    count = fields["count"].astype(np.int64)
    if count.size and count.max() > FBX_MAX_PROPERTIES:
        raise FbxUnreadable("a record with more properties than the pre-screen walks")
    name_at = start + header.size
    name_length = fields["name"].astype(np.int64)
    properties_at = name_at + name_length
    property_at, compressed = _read_properties(
        buffer, properties_at, properties_at + fields["bytes"].astype(np.int64), count)
    return _FbxRecords(data, depth, name_at, name_length, count, property_at, compressed)


def _record_offsets(data: bytes, header: struct.Struct) -> tuple[list[int], list[int], list[int]]:
    """The offset of every record, in file order, following the headers alone: a record's children lie
    between its properties (their byte length from the header) and an empty closing record, and must
    fill that span exactly, as the parser requires. The properties are checked afterwards. Also the
    indices at which a child list opens and closes (the records from there on are one level deeper, or
    one less): a plain loop, so it only appends an offset per record."""
    unpack, size = header.unpack_from, header.size
    sentinel = bytes(size)
    offsets, opens, closes = [], [], []
    append = offsets.append
    outer_limits = []  # the limit of each enclosing child list, innermost last
    position, limit = len(FBX_MAGIC) + 4, len(data)
    while True:
        # A header that crosses `limit` is refused below (its body passes `limit`, or it is an empty
        # record inside a list); one that crosses the end of the data raises struct.error.
        end, _, property_bytes, name_length = unpack(data, position)
        body = position + size + name_length + property_bytes
        if body != end or end > limit:  # not a plain record without children (most are)
            if end == 0:
                if outer_limits:
                    raise FbxUnreadable(f"an empty record inside a list, at byte {position}")
                return offsets, opens, closes  # the empty record that closes the top level
            if end > limit or body > end:
                raise FbxUnreadable(f"a record at byte {position} does not fit")
            if body < end - size:  # children: records up to the empty one that closes the list
                append(position)
                opens.append(len(offsets))
                outer_limits.append(limit)
                position, limit = body, end - size
                continue
            if data[body:end] != sentinel:  # no children, but the record that would close them
                raise FbxUnreadable(f"a record list at byte {position} does not end as it should")
        append(position)
        position = end
        while position == limit and outer_limits:  # the last child of a list: its closing record
            if data[limit:limit + size] != sentinel:
                raise FbxUnreadable(f"a record list ending at byte {limit} does not end as it should")
            closes.append(len(offsets))
            position, limit = limit + size, outer_limits.pop()


def _read_properties(buffer: np.ndarray, start: np.ndarray, stop: np.ndarray, count: np.ndarray):
    """Parse the properties of all records together, step k reading the k-th property of every record
    that has one. start, stop, count: (n,) int64 per record: where its properties begin, where the header
    says they end, how many there are. Returns where the first KEPT_PROPERTIES properties of each record
    start, (KEPT_PROPERTIES, n) int64, and the compressed arrays. FbxUnreadable: a type code the parser does not know, a property past `stop`, an
    uncompressed array whose bytes are not its length, an encoding other than 0 (raw) and 1 (zlib: the
    parser reads any other as raw; we do not guess), more compressed data than we inflate, or properties
    that end short of `stop`."""
    # Step k works on a prefix: the records with more than k properties (a radix sort: the counts fit
    # in 16 bits, FBX_MAX_PROPERTIES).
    order = np.argsort(-count.astype(np.int16), kind="stable")
    counts, cursor, limit = count[order], start[order], stop[order]
    property_at = np.zeros((KEPT_PROPERTIES, count.size), np.int64)
    compressed, inflated = [], 0
    # The 4-byte little-endian number at every byte offset (a view, no copy): a string's length, an
    # array's stored size.
    uint32_at = np.ndarray((buffer.size - 3,), "<u4", buffer, 0, (1,))
    for step in range(int(counts[0]) if counts.size else 0):
        active = int(np.count_nonzero(counts > step))
        at, end = cursor[:active], limit[:active]
        if (at >= end).any():
            raise FbxUnreadable("a property past its record")
        code = buffer[at]
        length_bytes = _LENGTH_BYTES[code]
        if (length_bytes < 0).any():
            raise FbxUnreadable(f"a property of unknown type {bytes(code[length_bytes < 0][:1])!r}")
        value_at = at + 1 + length_bytes
        if (value_at > end).any():
            raise FbxUnreadable("a property past its record")
        value_size = _SCALAR_BYTES[code]
        sized = np.flatnonzero(length_bytes)  # strings and arrays: the size is the last 4 length bytes
        value_size[sized] = uint32_at[value_at[sized] - 4]
        arrays = sized[length_bytes[sized] == FBX_ARRAY_HEADER.size]
        if arrays.size:
            length, encoding = uint32_at[at[arrays] + 1].astype(np.int64), uint32_at[at[arrays] + 5]
            stored, expected = value_size[arrays], length * _ELEMENT_BYTES[code[arrays]]
            if ((encoding == 0) & (stored != expected)).any():
                raise FbxUnreadable("an array whose size is not its length")
            if (encoding > 1).any():
                raise FbxUnreadable("an array of unknown encoding")
            zipped = encoding == 1
            inflated += int(expected[zipped].sum())
            if inflated > FBX_MAX_INFLATED_BYTES:
                raise FbxUnreadable("more compressed array data than the pre-screen inflates")
            compressed += zip(value_at[arrays][zipped].tolist(), stored[zipped].tolist(), expected[zipped].tolist())
        if step < KEPT_PROPERTIES:
            property_at[step, order[:active]] = at
        # A property that overruns its record leaves the next one past `end` (refused above) or the
        # last one ending elsewhere than `stop` (refused below).
        cursor[:active] = value_at + value_size
    if (cursor != limit).any():
        raise FbxUnreadable("a record whose properties do not end where its header says")
    return property_at, compressed


def _gather(buffer: np.ndarray, positions: np.ndarray, width: int) -> np.ndarray:
    """(k, width) uint8: the `width` bytes at each position (all within the buffer), for viewing as a type
    (rows of a sliding window: one copy of `width` bytes per position)."""
    return np.lib.stride_tricks.sliding_window_view(buffer, width)[positions]


def _inflate_arrays(data: bytes, compressed: list[tuple[int, int, int]]) -> None:
    """Every compressed array inflates to exactly its declared size, as the parser requires (in pieces:
    neither the input's tail nor the output is held whole)."""
    view = memoryview(data)
    for start, stored_bytes, expected in compressed:
        stored = view[start:start + stored_bytes]
        inflater, produced = zlib.decompressobj(), 0
        for chunk in range(0, len(stored), FBX_INFLATE_CHUNK):
            pending = stored[chunk:chunk + FBX_INFLATE_CHUNK]
            while pending and not inflater.eof and produced <= expected:
                produced += len(inflater.decompress(pending, FBX_INFLATE_CHUNK))
                pending = inflater.unconsumed_tail
            if inflater.eof or produced > expected:
                break
        if not inflater.eof or produced != expected:
            raise FbxUnreadable("a compressed array that does not inflate to its length")
