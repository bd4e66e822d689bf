"""What a glTF file names outside itself, and whether the asset may read it (no bpy here).

Blender's glTF importer opens every buffer and image URI as
`join(dirname(file), normpath(unquote(uri.replace("\\\\", "/"))))` (io_scene_gltf2 `uri_to_path`), so
`../`, `..%2F` and absolute paths are read, a FIFO hangs it and `/dev/zero` eats memory. It treats a URI
as inline data only when it starts with `data:` *and* contains `;base64,`; any other `data:` URI falls
through to the path branch (`data:,../../etc/passwd` normalizes to `../etc/passwd`). The checks here
mirror those rules so that what is checked is exactly what the importer would open.

Like the importer, a file is a GLB container when its first four bytes are `glTF`, whatever its
extension; otherwise its bytes are JSON. A document that cannot be parsed raises
`AssetFailed("import_error")`, the outcome the importer itself would give.
"""

from __future__ import annotations

import json
import os
import re
import stat
import struct
from pathlib import Path
from urllib.parse import unquote

from anymate_data.errors import AssetFailed

GLB_MAGIC = b"glTF"
GLB_HEADER = struct.Struct("<4sII")  # magic, version, total length
GLB_CHUNK_HEADER = struct.Struct("<I4s")  # chunk length, chunk type
GLB_JSON_CHUNK = b"JSON"

# A URI scheme such as `http:` or `file:`; the importer would treat it as a relative path, never fetch it.
URI_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.\-]*:")


def read_gltf_document(path: Path) -> dict:
    """The JSON document of a .gltf file or of a .glb container's JSON chunk.

    Raises AssetFailed("import_error") for a malformed container or JSON (with the lengths checked as
    the importer checks them: total length equals the file size, the first chunk is JSON and whole).
    """
    data = Path(path).read_bytes()
    if data[:4] == GLB_MAGIC:
        data = _glb_json_chunk(data)
    try:
        # The importer decodes strictly as UTF-8 and refuses NaN / Infinity constants.
        document = json.loads(str(data, encoding="utf-8"), parse_constant=_reject_constant)
    except (ValueError, RecursionError) as error:
        raise AssetFailed("import_error", f"bad glTF: json error: {error}") from None
    if not isinstance(document, dict):
        raise AssetFailed("import_error", "bad glTF: the document is not a JSON object")
    return document


def gltf_references(path: Path) -> list[str]:
    """Every URI string the document names (buffers, images, and any extension's `uri`), in order."""
    return uris_in_document(read_gltf_document(path))


def uris_in_document(document: dict) -> list[str]:
    """Every value of a `uri` key anywhere in the document, depth-first, without recursion."""
    uris: list[str] = []
    stack: list = [document]
    while stack:
        node = stack.pop()
        if isinstance(node, dict):
            uri = node.get("uri")
            if isinstance(uri, str):
                uris.append(uri)
            stack.extend(value for value in reversed(node.values()) if isinstance(value, (dict, list)))
        elif isinstance(node, list):
            stack.extend(value for value in reversed(node) if isinstance(value, (dict, list)))
    return uris


def is_inline_data_uri(uri: str) -> bool:
    """True when the importer decodes the URI itself instead of opening a file."""
    return uri.startswith("data:") and ";base64," in uri


def importer_relative_path(uri: str) -> str:
    """The path, relative to the glTF file's folder, that the importer opens for a URI."""
    return os.path.normpath(unquote(uri.replace("\\", "/")))


def check_gltf_references(path: Path, asset_root: Path, document: dict | None = None) -> list[str]:
    """Reject a glTF whose URIs would make the importer read anything but regular files in `asset_root`.

    `document` is the file's parsed JSON when the caller has it already (else it is read here). Returns the sidecar files the document names, as POSIX paths relative to `asset_root`, without
    duplicates, in document order (the ingest stage copies them beside the main file). Raises
    AssetFailed("external_uri_rejected") naming the first offending URI.
    """
    path = Path(path)
    root = os.path.realpath(asset_root)
    folder = os.path.dirname(os.path.abspath(path))
    sidecars: list[str] = []
    if document is None:
        document = read_gltf_document(path)
    for uri in uris_in_document(document):
        if is_inline_data_uri(uri):
            continue
        relative = _checked_relative_path(uri)
        target = os.path.normpath(os.path.join(folder, relative))
        _check_inside_as_regular_file(target, root, uri)
        sidecar = Path(os.path.relpath(target, os.path.abspath(asset_root))).as_posix()
        if sidecar not in sidecars:
            sidecars.append(sidecar)
    return sidecars


def _checked_relative_path(uri: str) -> str:
    decoded = unquote(uri.replace("\\", "/"))
    if "\x00" in decoded or "\\" in decoded:
        # A NUL cannot name a file; a backslash that appears only after decoding (`%5C`) is read
        # differently by different tools: refuse rather than guess.
        raise AssetFailed("external_uri_rejected", f"URI with a NUL or an encoded backslash: {uri!r}")
    if uri.startswith("data:"):
        raise AssetFailed("external_uri_rejected", f"data: URI without ;base64, is read as a path: {uri!r}")
    if URI_SCHEME.match(decoded):
        raise AssetFailed("external_uri_rejected", f"URI with a scheme: {uri!r}")
    if os.path.isabs(decoded):
        raise AssetFailed("external_uri_rejected", f"absolute path: {uri!r}")
    return importer_relative_path(uri)


def _check_inside_as_regular_file(target: str, root: str, uri: str) -> None:
    real = os.path.realpath(target)
    if not (real == root or real.startswith(root.rstrip(os.sep) + os.sep)):
        raise AssetFailed("external_uri_rejected", f"URI resolves outside the asset folder: {uri!r}")
    try:
        mode = os.stat(real).st_mode
    except OSError as error:
        message = f"URI names no readable file: {uri!r} ({error.strerror})"
        raise AssetFailed("external_uri_rejected", message) from None
    if not stat.S_ISREG(mode):
        raise AssetFailed("external_uri_rejected", f"URI names something other than a regular file: {uri!r}")


def _glb_json_chunk(data: bytes) -> bytes:
    if len(data) < GLB_HEADER.size + GLB_CHUNK_HEADER.size:
        raise AssetFailed("import_error", "bad GLB: shorter than its headers")
    _, version, total_length = GLB_HEADER.unpack_from(data, 0)
    if version != 2:
        raise AssetFailed("import_error", f"GLB version must be 2; got {version}")
    if total_length != len(data):
        raise AssetFailed("import_error", "bad GLB: file size doesn't match")
    chunk_length, chunk_type = GLB_CHUNK_HEADER.unpack_from(data, GLB_HEADER.size)
    start = GLB_HEADER.size + GLB_CHUNK_HEADER.size
    if chunk_type != GLB_JSON_CHUNK:
        raise AssetFailed("import_error", "bad GLB: first chunk not JSON")
    if start + chunk_length > len(data):
        raise AssetFailed("import_error", "bad GLB: length of json chunk doesn't match")
    return data[start : start + chunk_length]


def _reject_constant(value: str):
    raise ValueError(f"json contained {value}")
