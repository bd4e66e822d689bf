"""ingest: register local files and folders (a studio's own library) as source assets of a run.

Each fbx / dae / gltf / glb file becomes an asset whose id is the sha256 of its bytes; a .gltf brings
the sidecar files it names (buffers, images) as the reference policy allows (docs/SECURITY.md): a
buffer it may not read refuses the asset, an image it may not read stays behind. Files are copied
into `RUN/sources/<id[:2]>/<id>/`, so later stages never read outside the run. Ingest accumulates:
assets registered by earlier calls stay registered.

Record details (`IngestStage.Details`): the provenance fields ingest knows (`source`, `license`,
`file_type`, `file`, `local_path`: anymate_data/run/provenance.py), the files copied (`sidecars`,
`size_bytes`) and the references a glTF may not read that were left behind (`stripped_references`).
A refused path's record keeps `file`, `source`, `license` and `local_path`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
import stat
from pathlib import Path

from anymate_data.config import Config
from anymate_data.errors import AssetFailed, UserError
from anymate_data.fetch.options import MAX_FILE_BYTES
from anymate_data.formats.references import file_kind, shown
from anymate_data.formats.sidecars import TOO_LARGE, asset_files
from anymate_data.hashing import sha256_file
from anymate_data.run.atomic import atomic_dir
from anymate_data.run.layout import RunDir
from anymate_data.run.provenance import Registration
from anymate_data.run.records import Record
from anymate_data.run.tasks import WorkItem
from anymate_data.run.engine import Stage, Upstream, read_stage_records

ASSET_EXTENSIONS = (".fbx", ".dae", ".gltf", ".glb")

SYMLINK_REJECTED = "symlink_rejected"
NOT_A_REGULAR_FILE = "not_a_regular_file"
MAX_LISTED = 20  # stripped references named in a record's details


@dataclasses.dataclass(frozen=True)
class IngestDetails(Registration):
    stripped_references: list[str] = dataclasses.field(default_factory=list)  # at most MAX_LISTED


@dataclasses.dataclass(frozen=True)
class Refusal:
    """A path ingest will not read, and why (it still gets a record)."""

    path: Path
    reason: str
    message: str


def find_asset_files(paths: list[str]) -> tuple[list[Path], list[Refusal]]:
    """Asset files under the given files and folders, and the paths refused.

    A symlink is never followed, whether it is given or found in a folder, and whatever it points at;
    anything that is not a regular file (a FIFO, socket or device) is refused without being opened.
    Both get a record. Folders are walked in sorted order, hidden entries left out.
    """
    found: list[Path] = []
    refused: list[Refusal] = []
    for given in paths:
        root = Path(os.path.abspath(Path(given).expanduser()))
        try:
            mode = os.lstat(root).st_mode
        except FileNotFoundError:
            raise UserError(f"ingest: no such file or folder: {given}") from None
        if stat.S_ISDIR(mode):
            found_here, refused_here = _walk_folder(root)
            found += found_here
            refused += refused_here
        elif stat.S_ISREG(mode):
            if root.suffix.lower() not in ASSET_EXTENSIONS:
                raise UserError(f"ingest: {given} is not one of {', '.join(ASSET_EXTENSIONS)}")
            found.append(root)
        else:
            refused.append(_refusal(root, mode))
    return found, refused


def _walk_folder(root: Path) -> tuple[list[Path], list[Refusal]]:
    found, refused = [], []
    for folder, dirs, files in os.walk(root, followlinks=False):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for name in sorted(files):
            path = Path(folder) / name
            if name.startswith(".") or path.suffix.lower() not in ASSET_EXTENSIONS:
                continue
            mode = os.lstat(path).st_mode
            if stat.S_ISREG(mode):
                found.append(path)
            else:
                refused.append(_refusal(path, mode))
    return found, refused


def _refusal(path: Path, mode: int) -> Refusal:
    if stat.S_ISLNK(mode):
        return Refusal(path, SYMLINK_REJECTED,
                       f"{path} is a symlink (to {os.readlink(path)!r}); ingest never follows symlinks")
    return Refusal(path, NOT_A_REGULAR_FILE, f"{path} is a {file_kind(mode)}, not a regular file")


class IngestStage(Stage):
    name = "ingest"
    Details = IngestDetails

    def __init__(self, paths: list[str], source: str = "local", license: str = "unknown"):
        self.paths = list(paths)
        self.source = source
        self.license = license

    def work_items(self, run: RunDir, config: Config, upstream: Upstream, decided: None) -> list[WorkItem]:
        # Earlier registrations are listed again with their old input hash, so they are reused as-is;
        # the same path given again hashes the same, so ingest is idempotent.
        items: dict[str, WorkItem] = {
            r.asset_id: WorkItem(r.asset_id, r.input_hash or "", {}) for r in read_stage_records(run, self.name)
        }
        files, refused = find_asset_files(self.paths)
        for path in files:
            size = os.lstat(path).st_size
            if size > MAX_FILE_BYTES:  # refused from its size alone, before it is read to be hashed
                refused.append(Refusal(path, TOO_LARGE, f"{size} bytes (limit {MAX_FILE_BYTES})"))
                continue
            asset_id = sha256_file(path)
            payload = {"path": str(path), "source": self.source, "license": self.license}
            key = f"{asset_id}|{path}|{self.source}|{self.license}"
            items[asset_id] = WorkItem(asset_id, hashlib.sha256(key.encode()).hexdigest(), payload)
        for refusal in refused:
            # No content to hash: the id names the path, so the refusal still has its record.
            asset_id = hashlib.sha256(f"path:{refusal.path}".encode()).hexdigest()
            payload = {"path": str(refusal.path), "refused": refusal.reason, "message": refusal.message,
                       "source": self.source, "license": self.license}
            items.setdefault(asset_id, WorkItem(asset_id, f"refused:{refusal.reason}", payload))
        return list(items.values())

    def failure_details(self, item: WorkItem) -> IngestDetails | None:
        path = item.payload.get("path")
        if not path:
            return None
        return IngestDetails(file=Path(path).name, source=item.payload.get("source"),
                             license=item.payload.get("license"), local_path=path)

    def process(self, item: WorkItem, run: RunDir, config: Config, resources) -> Record:
        payload = item.payload
        if not payload:
            raise AssetFailed("source_missing", "registered earlier, but its record is gone")
        if "refused" in payload:
            raise AssetFailed(payload["refused"], payload.get("message") or payload["path"])
        source = Path(payload["path"])
        files = asset_files(source, MAX_FILE_BYTES)  # refuses before a byte is copied
        sidecars = files.sidecars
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
            details=IngestDetails(
                source=payload["source"],
                license=payload["license"],
                file_type=source.suffix.lower().lstrip("."),
                file=source.name,
                local_path=str(source),
                sidecars=list(sidecars),
                size_bytes=main.stat().st_size,
                stripped_references=[shown(uri) for uri in files.stripped[:MAX_LISTED]],
            ),
        )
