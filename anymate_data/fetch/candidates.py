"""Candidates: which Objaverse-XL objects a run fetches, from the objaverse annotation parquet files.

Annotation files have the package's columns `fileIdentifier, source, license, fileType, sha256,
metadata`: either local paths (`--annotations`), or the package's own per-source files
(`<annotations_base_url>/<source>/<source>.parquet`), downloaded once, atomically, into `cache_dir`
in the package's layout (`<cache_dir>/github/github.parquet`, ...; a folder seeded with such files
needs no network).

A candidate is one distinct sha256 (the same bytes published at several places are one asset; the
other places are kept in `also_at`) of a target file type (fbx, dae, gltf, glb) from a selected source.
Candidates are sorted (by fileIdentifier, or by sha256), then `limit` keeps the first ones, so a larger
limit extends a smaller one. With an id list (sha256s or fileIdentifiers) only the listed objects are
candidates, and a listed id that cannot be fetched still gets a record: dropped `not_a_target_type`,
`source_not_selected`, `not_in_annotations`, `bad_file_identifier` or `no_sha256`.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from anymate_data.errors import UserError
from anymate_data.fetch.limits import DownloadFailed, download_to_file
from anymate_data.fetch.options import SUPPORTED_SOURCES, FetchSection
from anymate_data.run.atomic import atomic_path

REQUIRED_COLUMNS = ("fileIdentifier", "sha256", "fileType")
GITHUB_IDENTIFIER = re.compile(r"^https://github\.com/([A-Za-z0-9_.-]+)/([A-Za-z0-9_.-]+)/blob/([0-9a-f]{40})/(.+)$")
SHA256 = re.compile(r"^[0-9a-f]{64}$")
SOURCE_HOSTS = {"github": "https://github.com/", "sketchfab": "https://sketchfab.com/",
                "smithsonian": "https://3d-api.si.edu/"}
ORDERS = {"file_identifier": ["fileIdentifier", "sha256"], "sha256": ["sha256", "fileIdentifier"]}

CANDIDATE_SCHEMA = pa.schema([
    pa.field("asset_id", pa.string(), nullable=False),
    pa.field("fileIdentifier", pa.string()),
    pa.field("source", pa.string()),
    pa.field("file_type", pa.string()),
    pa.field("license", pa.string()),
    pa.field("sha256", pa.string()),
    pa.field("repo", pa.string()),
    pa.field("commit", pa.string()),
    pa.field("path_in_repo", pa.string()),
    pa.field("also_at", pa.list_(pa.string())),
    pa.field("annotations", pa.string()),
    pa.field("dropped", pa.string()),  # a reason when the candidate is not downloaded at all
])


# --- annotation files ---

def annotation_files(options: FetchSection) -> list[Path]:
    if options.annotations:
        paths = [Path(p).expanduser() for p in options.annotations]
        for path in paths:
            if not path.is_file():
                raise UserError(f"fetch: no such annotations file: {path}")
        return paths
    return [cached_annotation_file(source, options) for source in options.sources]


def cached_annotation_file(source: str, options: FetchSection) -> Path:
    """The package's annotation file of one source, downloaded once (temp file + rename)."""
    relative = f"{source}/{source}.parquet"
    path = Path(options.cache_dir).expanduser() / relative
    if not path.is_file():
        url = options.annotations_base_url.rstrip("/") + "/" + relative
        try:
            with atomic_path(path) as tmp:
                download_to_file(url, str(tmp), options.http_connect_timeout_s, options.http_read_timeout_s,
                                 None, None)
        except DownloadFailed as failure:
            raise UserError(f"fetch: could not download the {source} annotations ({failure}); "
                            f"give local files with --annotations") from None
    return path


def read_annotations(paths: list[Path], file_types: tuple[str, ...], ids: set[str] | None) -> pd.DataFrame:
    """Rows of the target file types (or, with `ids`, the listed rows), with the file they came from."""
    frames = []
    for path in paths:
        dataset = ds.dataset(str(path), format="parquet")
        names = set(dataset.schema.names)
        missing = [c for c in REQUIRED_COLUMNS if c not in names]
        if missing:
            raise UserError(f"fetch: {path} is not an objaverse annotations file (no {', '.join(missing)})")
        columns = [c for c in ("fileIdentifier", "sha256", "fileType", "source", "license") if c in names]
        if ids is not None:
            wanted = ds.field("sha256").isin(list(ids)) | ds.field("fileIdentifier").isin(list(ids))
        else:
            spellings = {v for t in file_types for v in (t, t.upper(), "." + t, "." + t.upper())}
            wanted = ds.field("fileType").isin(sorted(spellings))
        frame = dataset.to_table(columns=columns, filter=wanted).to_pandas()
        for column in ("source", "license"):
            if column not in frame:
                frame[column] = None
        frame["annotations"] = path.name
        frames.append(frame)
    if not frames:
        return pd.DataFrame(columns=[*REQUIRED_COLUMNS, "source", "license", "annotations"])
    return pd.concat(frames, ignore_index=True)


def read_id_list(path: str | None) -> list[str] | None:
    if not path:
        return None
    try:
        lines = Path(path).expanduser().read_text().splitlines()
    except OSError as error:
        raise UserError(f"fetch: cannot read the id list {path}: {error.strerror}") from None
    return [line.strip() for line in lines if line.strip() and not line.lstrip().startswith("#")]


# --- selection ---

def source_of(row: dict) -> str:
    if row.get("source"):
        return str(row["source"]).lower()
    for source, host in SOURCE_HOSTS.items():
        if str(row["fileIdentifier"]).startswith(host):
            return source
    return "unknown"


def make_candidate(row: dict, options: FetchSection) -> dict:
    file_identifier = str(row["fileIdentifier"])
    sha256 = str(row["sha256"] or "").lower()
    file_type = str(row["fileType"] or "").lower().lstrip(".")
    source = source_of(row)
    candidate = {
        "asset_id": sha256, "fileIdentifier": file_identifier, "source": source, "file_type": file_type,
        "license": None if pd.isna(row.get("license")) else str(row["license"]), "sha256": sha256,
        "repo": None, "commit": None, "path_in_repo": None, "also_at": [],
        "annotations": row.get("annotations"), "dropped": None,
    }
    if not SHA256.match(sha256):
        candidate.update(asset_id=identifier_id(file_identifier), sha256=None)
    if source not in options.sources or source not in SUPPORTED_SOURCES:
        candidate["dropped"] = "source_not_selected"
    elif candidate["sha256"] is None:
        candidate["dropped"] = "no_sha256"
    elif file_type not in options.file_types:
        candidate["dropped"] = "not_a_target_type"
    elif source == "github":
        match = GITHUB_IDENTIFIER.match(file_identifier)
        if match is None or {match[1], match[2]} & {".", ".."}:
            candidate["dropped"] = "bad_file_identifier"
        else:
            candidate.update(repo=f"{match[1]}/{match[2]}", commit=match[3], path_in_repo=match[4])
    return candidate


def identifier_id(file_identifier: str) -> str:
    """The id of a record that has no trustworthy sha256 to be named by."""
    return hashlib.sha256(f"fileIdentifier:{file_identifier}".encode()).hexdigest()


def select_candidates(frame: pd.DataFrame, options: FetchSection, ids: list[str] | None) -> list[dict]:
    """Candidates in a deterministic order, one per distinct sha256, at most `options.limit`."""
    if options.order not in ORDERS:
        raise UserError(f"fetch: order must be one of {', '.join(ORDERS)}, got {options.order!r}")
    by_id: dict[str, dict] = {}
    rows = frame.sort_values(ORDERS[options.order], kind="stable").to_dict("records")
    found_ids: set[str] = set()
    for row in rows:
        found_ids.update((str(row["sha256"] or "").lower(), str(row["fileIdentifier"])))
        candidate = make_candidate(row, options)
        if ids is None and candidate["dropped"] == "source_not_selected":
            continue  # only an id list asks for a record of what another source publishes
        first = by_id.get(candidate["asset_id"])
        if first is None:
            by_id[candidate["asset_id"]] = candidate
        elif len(first["also_at"]) < 20:
            first["also_at"].append(candidate["fileIdentifier"])
    for listed in ids or []:
        if listed.lower() not in found_ids and listed not in found_ids:
            asset_id = listed.lower() if SHA256.match(listed.lower()) else identifier_id(listed)
            by_id.setdefault(asset_id, {
                **{f.name: None for f in CANDIDATE_SCHEMA}, "asset_id": asset_id, "also_at": [],
                "fileIdentifier": None if asset_id == listed.lower() else listed,
                "sha256": asset_id if asset_id == listed.lower() else None, "dropped": "not_in_annotations",
            })
    candidates = sort_candidates(list(by_id.values()), options.order)
    return candidates[: options.limit] if options.limit else candidates


def sort_candidates(candidates: list[dict], order: str) -> list[dict]:
    keys = ORDERS.get(order, ORDERS["file_identifier"])
    return sorted(candidates, key=lambda c: tuple(c.get(k) or "" for k in keys) + (c["asset_id"],))


def merge_candidates(previous: list[dict], new: list[dict], order: str) -> list[dict]:
    """Earlier candidates stay (as first selected); new ones are added."""
    merged = {c["asset_id"]: c for c in new}
    merged.update({c["asset_id"]: c for c in previous})
    return sort_candidates(list(merged.values()), order)


def write_candidates(path: Path, candidates: list[dict]) -> None:
    table = pa.Table.from_pylist([{f.name: c.get(f.name) for f in CANDIDATE_SCHEMA} for c in candidates],
                                 schema=CANDIDATE_SCHEMA)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")


def read_candidates(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    return pq.read_table(path, schema=CANDIDATE_SCHEMA).to_pylist()
