"""ingest: register local files and folders (a studio's own library) as source assets of a run.

Each fbx / dae / gltf / glb file becomes an asset whose id is the sha256 of its bytes; a .gltf brings
the sidecar files it names (buffers, images), which must stay inside its own folder. Files are copied
into `RUN/sources/<id[:2]>/<id>/`, so later stages never read outside the run. Ingest accumulates:
assets registered by earlier calls stay registered.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

from anymate_data.config import Config
from anymate_data.errors import AssetFailed, UserError
from anymate_data.hashing import sha256_file
from anymate_data.run.atomic import atomic_dir
from anymate_data.run.layout import RunDir
from anymate_data.run.records import Record
from anymate_data.run.tasks import WorkItem
from anymate_data.stages.base import Stage, read_stage_records

ASSET_EXTENSIONS = (".fbx", ".dae", ".gltf", ".glb")
MAX_FILE_BYTES = 1 << 30


def find_asset_files(paths: list[str]) -> tuple[list[Path], list[tuple[Path, str]]]:
    """Asset files under the given files and folders, and the (path, reason) of those refused.

    Folders are walked without following symlinks; a symlinked file is taken only when it resolves
    inside the folder that was given.
    """
    found: list[Path] = []
    refused: list[tuple[Path, str]] = []
    for given in paths:
        root = Path(given).expanduser()
        if not root.exists():
            raise UserError(f"ingest: no such file or folder: {given}")
        if root.is_file():
            if root.suffix.lower() not in ASSET_EXTENSIONS:
                raise UserError(f"ingest: {given} is not one of {', '.join(ASSET_EXTENSIONS)}")
            found.append(root.resolve())
            continue
        real_root = root.resolve()
        for folder, dirs, files in os.walk(real_root, followlinks=False):
            dirs[:] = sorted(d for d in dirs if not d.startswith("."))
            for name in sorted(files):
                path = Path(folder) / name
                if name.startswith(".") or path.suffix.lower() not in ASSET_EXTENSIONS:
                    continue
                real = path.resolve()
                if path.is_symlink() and not real.is_relative_to(real_root):
                    refused.append((path, "symlink_escape"))
                elif not real.is_file():
                    refused.append((path, "not_a_regular_file"))
                else:
                    found.append(path)
    return found, refused


class IngestStage(Stage):
    name = "ingest"

    def __init__(self, paths: list[str], source: str = "local", license: str = "unknown"):
        self.paths = list(paths)
        self.source = source
        self.license = license

    def work_items(self, run: RunDir, config: Config) -> list[WorkItem]:
        # Earlier registrations are listed again with their old input hash, so they are reused as-is;
        # the same path given again hashes the same, so ingest is idempotent.
        items: dict[str, WorkItem] = {
            r.asset_id: WorkItem(r.asset_id, r.input_hash or "", {}) for r in read_stage_records(run, self.name)
        }
        files, refused = find_asset_files(self.paths)
        for path in files:
            asset_id = sha256_file(path)
            payload = {"path": str(path), "source": self.source, "license": self.license}
            key = f"{asset_id}|{path}|{self.source}|{self.license}"
            items[asset_id] = WorkItem(asset_id, hashlib.sha256(key.encode()).hexdigest(), payload)
        for path, reason in refused:
            # No content to hash: the id names the path, so the refusal still has its record.
            asset_id = hashlib.sha256(f"path:{path}".encode()).hexdigest()
            items.setdefault(asset_id, WorkItem(asset_id, f"refused:{reason}", {"path": str(path), "refused": reason}))
        return list(items.values())

    def failure_details(self, item: WorkItem) -> dict:
        path = item.payload.get("path")
        if not path:
            return {}
        return {"file": Path(path).name, "source": item.payload.get("source"),
                "license": item.payload.get("license"), "provenance": {"local_path": path}}

    def process(self, item: WorkItem, run: RunDir, config: Config, resources) -> Record:
        payload = item.payload
        if not payload:
            raise AssetFailed("source_missing", "registered earlier, but its record is gone")
        if "refused" in payload:
            raise AssetFailed(payload["refused"], f"{payload['path']} points outside the folder given")
        source = Path(payload["path"])
        if source.stat().st_size > MAX_FILE_BYTES:
            raise AssetFailed("too_large", f"{source.stat().st_size} bytes")
        sidecars: list[str] = []
        if source.suffix.lower() in (".gltf", ".glb"):
            from anymate_data.gltf_refs import check_gltf_references

            try:
                sidecars = check_gltf_references(source, source.parent)
            except AssetFailed as failure:
                if failure.reason == "external_uri_rejected":
                    raise  # never copy what the file points at outside its folder
                # A document too broken to list its sidecars is registered alone; extract then records
                # the importer's own error for it.
        destination = run.source_dir(item.asset_id)
        with atomic_dir(destination) as tmp:
            shutil.copyfile(source, tmp / source.name)
            for relative in sidecars:
                target = tmp / relative
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(source.parent / relative, target)
            copied = sha256_file(tmp / source.name)
            if copied != item.asset_id:
                raise AssetFailed("modified", f"{source} changed while it was being registered")
        main = destination / source.name
        return Record(
            item.asset_id, self.name, "ok",
            output=run.relative(main),
            output_hash=item.asset_id,
            details={
                "source": payload["source"],
                "license": payload["license"],
                "file_type": source.suffix.lower().lstrip("."),
                "file": source.name,
                "sidecars": sidecars,
                "size_bytes": main.stat().st_size,
                "provenance": {"local_path": str(source)},
            },
        )
