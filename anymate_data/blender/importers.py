"""Import one untrusted asset into an empty Blender scene, with importer options chosen on purpose.

`import_asset` always starts from factory settings (empty scene, script auto-execution off), so a failed
import can leave nothing behind for the next asset. Before an importer runs, the file is checked for the
ways it could make Blender read outside the asset's folder or never return:

* glTF / GLB: every buffer and image URI must be inline base64 data or a regular file inside
  `asset_root` (`anymate_data.gltf_refs`); otherwise `external_uri_rejected`.
* FBX: the header and the top-level records are walked (a few reads) so that ASCII FBX, FBX older than
  7.1, truncated files and random payloads end with a clear reason before the parser allocates from
  garbage counts (a 20 KB random payload drove it to 4.3 GB). Texture paths are never opened: the
  importer's image loader is swapped for a placeholder maker while the FBX importer runs (a path naming
  a FIFO would hang it; `use_image_search` is off as well).
* Collada: image `<init_from>` paths are opened by the C++ importer, relative to the working directory,
  and a FIFO hangs it (seen here). A file that names any is imported from a private copy whose
  `<init_from>` contents are blanked; textures play no part in a rig.

Importer options (the reasons):

* FBX `ignore_leaf_bones=False`: the option drops *every* bone that is the only child of its parent and
  has no children, weighted or not (import_fbx.py `mark_leaf_bones`), which would lose real weights in
  non-Blender files. Blender-made `*_end` bones carry no vertex group, so extraction prunes them as
  unweighted bones anyway. Bone counts before pruning then equal what Blender reports by default.
* FBX `use_custom_props=False`, `colors_type='NONE'`, `use_custom_normals=False`; glTF and Collada
  custom normals off: none of it reaches a rig, and parsing less untrusted data is cheaper and safer.
* glTF `import_pack_images=False` (never copy image bytes into the session), `disable_bone_shape=True`
  (no 42-vertex Icosphere in `glTF_not_exported`), `guess_original_bind_pose=True` (default: the skin's
  inverse bind matrices define the rest pose), `merge_vertices=False` (vertex order as the file's).
* Collada: defaults (`fix_orientation`, `find_chains`, `auto_connect` off) so joint frames are the
  file's own; `import_units=False` keeps Blender's units, like the other importers.

Importer messages (stdout / stderr, C and Python) are captured while the importer runs and passed on
to the original streams afterwards; lines with `ERROR` come back in `ImportedAsset.error_lines`
(a corrupted Draco primitive is reported only there).
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import os
import re
import shutil
import stat
import struct
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import bpy

from anymate_data.blender.worker import reset_blender
from anymate_data.errors import AssetFailed
from anymate_data.gltf_refs import check_gltf_references, read_gltf_document

FORMATS = {".fbx": "fbx", ".glb": "gltf", ".gltf": "gltf", ".dae": "collada"}

FBX_MAGIC = b"Kaydara FBX Binary  \x00\x1a\x00"
FBX_MIN_VERSION = 7100
FBX_RECORD_32 = struct.Struct("<IIIB")  # end offset, property count, property bytes, name length
FBX_RECORD_64 = struct.Struct("<QQQB")  # the same, from FBX 7.5 on
FBX_MAX_TOP_LEVEL_RECORDS = 4096  # real files have about ten

COLLADA_INIT_FROM = re.compile(rb"<((?:\w+:)?init_from)\b[^>]*?(?:/>|>(.*?)</\1\s*>)", re.DOTALL)

MAX_ERROR_LINES = 20


@dataclasses.dataclass
class ImportedAsset:
    """What an import left in the scene besides the objects themselves."""

    path: Path
    format: str  # "fbx" | "gltf" | "collada"
    import_s: float  # factory reset + checks + importer
    error_lines: list[str]  # importer output lines that say ERROR (at most MAX_ERROR_LINES)
    gltf_document: dict | None  # the parsed glTF JSON (declared counts, original names)
    sidecars: list[str]  # files a .gltf names, relative to asset_root


def reset_scene() -> None:
    """Factory settings with an empty scene; script auto-execution stays off."""
    reset_blender(bpy)


def import_asset(path: Path, asset_root: Path) -> ImportedAsset:
    """Reset Blender, check the file, import it. Raises AssetFailed with a specific reason."""
    started = time.perf_counter()
    path = Path(path)
    reset_scene()
    file_format = FORMATS.get(path.suffix.lower())
    if file_format is None:
        raise AssetFailed("unsupported_format", f"not one of {sorted(FORMATS)}: {path.name}")
    _check_main_file(path, Path(asset_root))

    document, sidecars = None, []
    if file_format == "gltf":
        document = read_gltf_document(path)
        sidecars = check_gltf_references(path, Path(asset_root), document)
    elif file_format == "fbx":
        check_fbx_container(path)

    private_copy = None
    with captured_output() as output:
        if file_format == "fbx":
            _run_importer(_import_fbx, path)
        elif file_format == "gltf":
            _run_importer(_import_gltf, path)
        else:
            private_copy = _import_collada(path)
    text = output.text.replace(private_copy, str(path)) if private_copy else output.text
    error_lines = [line for line in text.splitlines() if "ERROR" in line][:MAX_ERROR_LINES]
    return ImportedAsset(
        path=path,
        format=file_format,
        import_s=time.perf_counter() - started,
        error_lines=error_lines,
        gltf_document=document,
        sidecars=sidecars,
    )


def _check_main_file(path: Path, asset_root: Path) -> None:
    real, root = os.path.realpath(path), os.path.realpath(asset_root)
    if not (real == root or real.startswith(root.rstrip(os.sep) + os.sep)):
        raise AssetFailed("external_uri_rejected", f"the asset file lies outside its folder: {path}")
    try:
        mode = os.stat(real).st_mode
    except OSError as error:
        raise AssetFailed("import_error", f"cannot read {path.name}: {error.strerror}") from None
    if not stat.S_ISREG(mode):
        raise AssetFailed("import_error", f"not a regular file: {path.name}")


# ---- importers -------------------------------------------------------------------------------------


def _run_importer(importer, path: Path) -> None:
    try:
        result = importer(path)
    except RuntimeError as error:
        message = str(error).strip()
        raise AssetFailed(_reason_for_importer_error(message), _short(message)) from None
    if "FINISHED" not in result:
        raise AssetFailed("import_error", f"importer returned {sorted(result)}")


def _import_fbx(path: Path):
    with fbx_texture_files_ignored():
        return bpy.ops.import_scene.fbx(
            filepath=str(path),
            use_image_search=False,
            ignore_leaf_bones=False,
            use_custom_props=False,
            use_custom_normals=False,
            colors_type="NONE",
            use_anim=True,
        )


def _import_gltf(path: Path):
    return bpy.ops.import_scene.gltf(
        filepath=str(path),
        import_pack_images=False,
        disable_bone_shape=True,
        guess_original_bind_pose=True,
        merge_vertices=False,
        import_select_created_objects=False,
    )


def _import_collada_file(path: Path):
    return bpy.ops.wm.collada_import(
        filepath=str(path),
        import_units=False,
        custom_normals=False,
        fix_orientation=False,
        find_chains=False,
        auto_connect=False,
        keep_bind_info=False,
    )


def _import_collada(path: Path) -> str | None:
    """Import a .dae, from a private copy with blanked `<init_from>` when it names any image.

    Returns the private copy's path (to be named as the original in messages), or None.
    """
    data = path.read_bytes()
    if not any(match.group(2) and match.group(2).strip() for match in COLLADA_INIT_FROM.finditer(data)):
        _run_importer(_import_collada_file, path)
        return None
    blanked = COLLADA_INIT_FROM.sub(lambda match: b"<%s></%s>" % (match.group(1), match.group(1)), data)
    private = Path(tempfile.mkdtemp(prefix="anymate-dae-"))
    copy = private / path.name
    try:
        copy.write_bytes(blanked)
        _run_importer(_import_collada_file, copy)
    except AssetFailed as failure:
        raise AssetFailed(failure.reason, failure.message.replace(str(copy), str(path))) from None
    finally:
        shutil.rmtree(private, ignore_errors=True)
    return str(copy)


def _reason_for_importer_error(message: str) -> str:
    if "ASCII FBX files are not supported" in message:
        return "ascii_fbx"
    if "unsupported, must be" in message and "Version" in message:
        return "unsupported_fbx_version"
    return "import_error"


EXCEPTION_LINE = re.compile(r"^\s*[A-Za-z_][\w.]*(Error|Exception|Exit)\b")


def _short(message: str, limit: int = 1000) -> str:
    """An importer's message without its traceback: the first line and the exception line, if any."""
    lines = [line.strip() for line in message.splitlines() if line.strip()]
    if not lines:
        return "the importer gave no message"
    first = lines[0].replace("Traceback (most recent call last):", "").strip()
    exceptions = [line for line in lines[1:] if EXCEPTION_LINE.match(line)]
    kept = [first] + exceptions[-1:]
    return " / ".join(kept)[:limit]


@contextlib.contextmanager
def fbx_texture_files_ignored() -> Iterator[None]:
    """While the FBX importer runs, texture paths give placeholder images and no file is opened.

    The FBX importer calls `bpy_extras.image_utils.load_image(path, dirname, place_holder=True, ...)`
    through the module attribute, so swapping that attribute is enough; it is restored afterwards.
    Embedded texture bytes (from the FBX file itself) are still packed by the importer.
    """
    from bpy_extras import image_utils

    original = image_utils.load_image

    def placeholder(imagepath, *args, **kwargs):
        name = os.path.basename(str(imagepath).replace("\\", "/")) or "texture"
        return bpy.data.images.new(name[:63], 1, 1)

    image_utils.load_image = placeholder
    try:
        yield
    finally:
        image_utils.load_image = original


# ---- FBX container check ----------------------------------------------------------------------------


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


# ---- captured importer output --------------------------------------------------------------------


class CapturedOutput:
    text: str = ""


@contextlib.contextmanager
def captured_output() -> Iterator[CapturedOutput]:
    """Capture fds 1 and 2 (C printf and Python alike); pass the text on to them afterwards."""
    captured = CapturedOutput()
    libc = ctypes.CDLL(None)
    _flush_all(libc)
    saved = os.dup(1), os.dup(2)
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 1)
        os.dup2(sink.fileno(), 2)
        try:
            yield captured
        finally:
            _flush_all(libc)
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
            sink.seek(0)
            data = sink.read()
            captured.text = data.decode("utf-8", errors="replace")
            view = memoryview(data)
            while view:
                view = view[os.write(1, view) :]


def _flush_all(libc) -> None:
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    libc.fflush(None)
