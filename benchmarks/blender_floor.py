"""The baselines of the extract benchmark: Blender's importers and nothing else.

    python -m benchmarks.blender_floor --out RESULT.json FILE [FILE ...]

imports bpy once, then for each file: ``bpy.ops.wm.read_factory_settings(use_empty=True)`` and the
format's importer, timed per file. Nothing else: no file checks, no output capture, no scene reading,
no rig, no LBS check, no supervisor. Run with many files it is the *floor* (the importer's own cost in
one persistent process); run once per file it is the *process-per-asset* baseline (the paper's way: a
fresh Blender for every asset).

The importer options are those of anymate_data/blender/importers.py (copied here, not imported, so that
the floor runs none of our code): the ratio then measures what our extraction adds around the same
import, not a difference of importer options.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def import_file(bpy, path: Path) -> set:
    suffix = path.suffix.lower()
    if suffix == ".fbx":
        return bpy.ops.import_scene.fbx(filepath=str(path), use_image_search=False, ignore_leaf_bones=False,
                                        use_custom_props=False, use_custom_normals=False, colors_type="NONE",
                                        use_anim=True)
    if suffix in (".glb", ".gltf"):
        return bpy.ops.import_scene.gltf(filepath=str(path), import_pack_images=False, disable_bone_shape=True,
                                         guess_original_bind_pose=True, merge_vertices=False,
                                         import_select_created_objects=False)
    if suffix == ".dae":
        return bpy.ops.wm.collada_import(filepath=str(path), import_units=False, custom_normals=False,
                                         fix_orientation=False, find_chains=False, auto_connect=False,
                                         keep_bind_info=False)
    raise ValueError(f"not an asset file: {path}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("files", nargs="+", type=Path)
    args = parser.parse_args(argv)

    started = time.perf_counter()
    import bpy

    import_bpy_s = time.perf_counter() - started
    per_asset, outcomes = [], []
    loop_started = time.perf_counter()
    for path in args.files:
        t0 = time.perf_counter()
        bpy.ops.wm.read_factory_settings(use_empty=True)
        try:
            outcome = sorted(import_file(bpy, path))
        except RuntimeError as error:  # the floor only times; a failed import is still an import
            outcome = [f"error: {str(error).splitlines()[0][:200]}"]
        per_asset.append(time.perf_counter() - t0)
        outcomes.append(outcome)
    result = {"import_bpy_s": import_bpy_s, "loop_s": time.perf_counter() - loop_started,
              "per_asset_s": per_asset, "outcomes": outcomes, "blender": bpy.app.version_string}
    args.out.write_text(json.dumps(result))


if __name__ == "__main__":
    main()
