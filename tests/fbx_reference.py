"""The FBX walker the pre-screen used before the vectorized one (anymate_data.formats.fbx), kept as the
oracle its replacement is compared with (tests/test_prescreen_fbx_walk.py): a recursive reader that
parses every record, property and array one at a time, as io_scene_fbx's parse_fbx does."""

from __future__ import annotations

import struct
import zlib

from anymate_data.formats.fbx import (
    FBX_ARRAY_HEADER,
    FBX_ARRAYS,
    FBX_MAGIC,
    FBX_MAX_INFLATED_BYTES,
    FBX_MAX_TOP_LEVEL_RECORDS,
    FBX_MIN_VERSION,
    FBX_RECORD_32,
    FBX_RECORD_64,
    FBX_SCALARS,
    FbxRigFacts,
    FbxUnreadable,
    _fbx_rig_facts,
    _inflate_arrays,
)


def reference_rig_facts(data: bytes) -> FbxRigFacts:
    """read_fbx_rig_facts as it was before the vectorized walker."""
    if not data.startswith(FBX_MAGIC):
        return FbxRigFacts(unknown="not a binary FBX")
    try:
        reader, objects, links = _fbx_objects_and_links(data)
        facts = _fbx_rig_facts(objects, links)
        if facts.unknown is None:
            reader.inflate_arrays()
    except (FbxUnreadable, struct.error, zlib.error, IndexError) as error:
        return FbxRigFacts(unknown=f"unreadable: {error}")
    return facts


def _fbx_objects_and_links(data: bytes) -> tuple[_FbxReader, list[tuple[bytes, int, bytes]], list[tuple[int, int]]]:
    (version,) = struct.unpack_from("<I", data, len(FBX_MAGIC))
    if version < FBX_MIN_VERSION:
        raise FbxUnreadable(f"version {version}")
    header = FBX_RECORD_64 if version >= 7500 else FBX_RECORD_32
    reader = _FbxReader(data, header)
    objects, links = [], []
    offset = len(FBX_MAGIC) + 4
    for _ in range(FBX_MAX_TOP_LEVEL_RECORDS):
        record = reader.record(offset)
        if record is None:
            return reader, objects, links
        name, properties, children, offset = record
        if name == b"Objects":
            for child, child_properties, _ in children:
                if len(child_properties) >= 3 and isinstance(child_properties[0], int):
                    objects.append((child, child_properties[0], child_properties[2]))
                elif child in (b"Model", b"Deformer"):
                    raise FbxUnreadable(f"a {child.decode()} without id and class")
        elif name == b"Connections":
            for child, child_properties, _ in children:
                if child == b"C" and child_properties[:1] == [b"OO"] and len(child_properties) >= 3:
                    links.append((child_properties[1], child_properties[2]))
    raise FbxUnreadable("too many top-level records")


class _FbxReader:
    """Records as io_scene_fbx's parse_fbx reads them, with every bound checked (FbxUnreadable)."""

    def __init__(self, data: bytes, header: struct.Struct):
        self.data, self.header = memoryview(data), header
        self.sentinel = b"\x00" * header.size
        self.compressed: list[tuple[int, int, int]] = []  # (offset, stored bytes, inflated size) of each array
        self.inflated = 0

    def record(self, offset: int, limit: int | None = None):
        """(name, properties, children as (name, properties, None), end) of the record at `offset`, or
        None for the empty record that closes a list. Grandchildren are checked, not kept."""
        data = self.data
        limit = len(data) if limit is None else limit
        if offset + self.header.size > limit:
            raise FbxUnreadable(f"no record header at byte {offset}")
        end, n_properties, _, name_length = self.header.unpack_from(data, offset)
        if end == 0:
            return None
        position = offset + self.header.size
        name = bytes(data[position:position + name_length])
        position += name_length
        if end > limit or position > end:
            raise FbxUnreadable(f"a record at byte {offset} does not fit")
        properties = []
        for _ in range(n_properties):
            value, position = self.property(position, end)
            properties.append(value)
        children = []
        if position < end:
            stop = end - self.header.size
            while position < stop:
                child = self.record(position, stop)
                if child is None:
                    raise FbxUnreadable(f"an empty record inside the list at byte {offset}")
                children.append((child[0], child[1], None))
                position = child[3]
            if data[position:position + self.header.size] != self.sentinel or position + self.header.size != end:
                raise FbxUnreadable(f"a record list at byte {offset} does not end as it should")
        return name, properties, children, end

    def property(self, position: int, end: int):
        data = self.data
        if position >= end:
            raise FbxUnreadable("a property past its record")
        code = bytes(data[position:position + 1])
        position += 1
        value, stored = None, None
        if code in FBX_SCALARS:
            size = FBX_SCALARS[code]
            if code == b"L":
                (value,) = struct.unpack_from("<q", data, position)
        elif code in (b"S", b"R"):
            (size,) = struct.unpack_from("<I", data, position)
            position += 4
        elif code in FBX_ARRAYS:
            length, encoding, size = FBX_ARRAY_HEADER.unpack_from(data, position)
            position += FBX_ARRAY_HEADER.size
            stored = (length * FBX_ARRAYS[code], encoding == 1)
        else:
            raise FbxUnreadable(f"a property of unknown type {code!r}")
        if position + size > end:
            raise FbxUnreadable("a property past its record")
        if code == b"S":
            value = bytes(data[position:position + size])
        elif stored is not None:
            self.check_array(position, size, *stored)
        return value, position + size

    def check_array(self, position: int, size: int, expected: int, compressed: bool) -> None:
        """An uncompressed array's bytes must be exactly its length; a compressed one is kept for
        `inflate_arrays`."""
        if compressed:
            self.inflated += expected
            if self.inflated > FBX_MAX_INFLATED_BYTES:
                raise FbxUnreadable("more compressed array data than the pre-screen inflates")
            self.compressed.append((position, size, expected))
        elif size != expected:
            raise FbxUnreadable("an array whose size is not its length")

    def inflate_arrays(self) -> None:
        """Every compressed array inflates to exactly its declared size (the inflation itself did not
        change: it is the package's)."""
        _inflate_arrays(self.data.obj, self.compressed)
