"""Import one untrusted asset into an empty Blender scene, with importer options chosen on purpose.

`import_asset` always starts from an empty scene (anymate_data.blender.worker.reset_blender; script
auto-execution off), so a failed import can leave nothing behind for the next asset. Before an importer runs, the file goes through
`anymate_data.formats.prepare` (the reference policy and each format's own checks, bpy-free), and the
importer reads what that gives: the asset's file, or a private copy with texture references stripped.
One more door is closed here, inside Blender: the FBX importer opens texture paths through
`bpy_extras.image_utils.load_image`, which is swapped for a placeholder maker while it runs (a path
naming a FIFO would hang it; `use_image_search` is off as well), so FBX media file names are never
opened.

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
import importlib
import os
import re
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import bpy

from anymate_data.blender.default_pose import DefaultPose, default_poses_captured, scene_default_poses
from anymate_data.blender.worker import reset_blender
from anymate_data.errors import AssetFailed
from anymate_data.formats.collada import first_parser_error
from anymate_data.formats.prepare import prepare_import

MAX_ERROR_LINES = 20
MAX_ERROR_LINE_CHARS = 500


@dataclasses.dataclass
class ImportedAsset:
    """What an import left in the scene besides the objects themselves."""

    path: Path
    format: str  # "fbx" | "gltf" | "collada"
    import_s: float  # reset + checks + importer
    error_lines: list[str]  # importer output lines that say ERROR (at most MAX_ERROR_LINES)
    gltf_document: dict | None  # the parsed glTF JSON (declared counts, original names)
    sidecars: list[str]  # files a .gltf names, relative to asset_root
    stripped: list[str]  # texture references the importer did not see (the reference policy)
    default_poses: dict[str, DefaultPose]  # by armature object name: the file's pose of un-keyed channels


# Blender's own importer modules that the import operators load on their first call (Collada's is C++).
IMPORTER_MODULES = ("io_scene_fbx.import_fbx", "io_scene_gltf2.blender.imp.blender_gltf")


def warm_up_importers() -> None:
    """Pay once, before any asset, what a process's first import pays: Blender's first factory reset
    (preferences and add-ons) and the importers' own modules (Blender's bundled code, nothing of an
    asset). One that cannot be imported is left for its first asset to report."""
    reset_scene()
    for name in IMPORTER_MODULES:
        with contextlib.suppress(ImportError):
            importlib.import_module(name)


def reset_scene() -> None:
    """An empty scene of Blender's built-in startup file; script auto-execution stays off."""
    reset_blender(bpy)


def import_asset(path: Path, asset_root: Path) -> ImportedAsset:
    """Reset Blender, check the file, import it. Raises AssetFailed with a specific reason."""
    started = time.perf_counter()
    path = Path(path)
    reset_scene()
    with tempfile.TemporaryDirectory(prefix="anymate-import-") as private:
        prepared = prepare_import(path, Path(asset_root), Path(private))
        failure = None
        with captured_output() as output, default_poses_captured(prepared.format) as default_poses:
            try:
                _run_importer(IMPORTERS[prepared.format], prepared.import_path)
            except AssetFailed as raised:
                failure = raised
    # Messages name the asset's file, never the private copy.
    text = output.text.replace(str(prepared.import_path), str(path))
    if failure is not None:
        message = failure.message.replace(str(prepared.import_path), str(path))
        if prepared.format == "collada":
            # The Collada importer's exception only says "see the console": the cause is in its output.
            cause = first_parser_error(text)
            message = f"{message} / {cause}" if cause else message
        raise AssetFailed(failure.reason, message) from None
    error_lines = [line[:MAX_ERROR_LINE_CHARS] for line in text.splitlines() if "ERROR" in line][:MAX_ERROR_LINES]
    return ImportedAsset(
        path=path,
        format=prepared.format,
        import_s=time.perf_counter() - started,
        error_lines=error_lines,
        gltf_document=prepared.gltf_document,
        sidecars=prepared.sidecars,
        stripped=prepared.stripped,
        # Without an animation step to capture it at, the pose after import is the file's default pose.
        default_poses=default_poses or scene_default_poses(bpy.context.scene),
    )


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


IMPORTERS = {"fbx": _import_fbx, "gltf": _import_gltf, "collada": _import_collada_file}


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
