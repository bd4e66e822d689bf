"""fetch: candidate selection at Objaverse-XL's scale (its GitHub annotations alone are ~10M rows).

A generated annotation file in the objaverse format (``fileIdentifier, source, license, fileType,
sha256, metadata``; 25 % target types in mixed spellings, sha256s repeated across places, github /
sketchfab / smithsonian / thingiverse rows, a few bad identifiers and missing sha256s), written in
chunks and cached in ``benchmarks/.cache/annotations/``. Each measurement runs in a child process:
``read_annotations`` -> ``select_candidates`` -> ``write_candidates``, timed inside the child (no
interpreter start), its peak RSS from ``wait4`` (``ru_maxrss``: the interpreter and pyarrow included).

The naive way is the row loop fetch used before (pandas ``to_dict("records")``, a regex per row, a sort
of dicts, ``Table.from_pylist``), copied below as ``row_loop_*``; it runs at 1M rows, beside ours, and
both candidate files must be equal.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import CACHE, REPO, WORK, Sizes, figure, ratios, say

SEED = 0
CHUNK_ROWS = 500_000
TARGET_SHARE = 0.25
DISTINCT_SHA256_SHARE = 0.15  # ~2 target rows per distinct sha256 of a target row


# ---- the generated annotation file ----------------------------------------------------------------


def annotation_file(rows: int, seed: int = SEED) -> Path:
    """The generated annotation file of `rows` rows (built once, then cached)."""
    path = CACHE / "annotations" / f"objaverse-like-{rows}-seed{seed}.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # another invocation may be writing it
        if not path.is_file():
            say(f"  fetch: generating {rows} annotation rows into {path} (cached afterwards)")
            write_annotations(path, rows, seed)
    return path


def hex_texts(values, salt: int):
    """64-hex-digit strings, one per uint64 value, as a pyarrow string array (no Python objects)."""
    import numpy as np
    import pyarrow as pa

    words = np.empty((len(values), 4), dtype=np.uint64)
    for k in range(4):
        words[:, k] = mix(values * np.uint64(4) + np.uint64(k) + np.uint64(salt))
    digits = np.frombuffer(b"0123456789abcdef", dtype=np.uint8)
    raw = words.view(np.uint8)
    text = np.stack([digits[raw >> 4], digits[raw & 15]], axis=-1).reshape(len(values), 64)
    offsets = np.arange(0, 64 * len(values) + 1, 64, dtype=np.int32)
    return pa.StringArray.from_buffers(len(values), pa.py_buffer(offsets), pa.py_buffer(text.tobytes()))


def mix(x):
    """splitmix64: a well-spread uint64 per input."""
    import numpy as np

    with np.errstate(over="ignore"):
        x = x + np.uint64(0x9E3779B97F4A7C15)
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return x ^ (x >> np.uint64(31))


def annotation_chunk(start: int, count: int, total: int, rng):
    import numpy as np
    import pyarrow as pa
    import pyarrow.compute as pc

    index = np.arange(start, start + count, dtype=np.uint64)
    number = pc.cast(pa.array(index), pa.string())
    source = rng.choice(np.array(["github", "sketchfab", "smithsonian", "thingiverse"]), count, p=[0.85, 0.07, 0.03, 0.05])
    target = rng.random(count) < TARGET_SHARE
    file_type = np.where(target, rng.choice(np.array(["fbx", "glb", "gltf", "dae", "FBX", "GLB", ".fbx"]), count),
                         rng.choice(np.array(["obj", "stl", "blend", "ply", "usdz", "3ds"]), count))
    repo = rng.integers(0, max(total // 40, 1), count).astype(np.uint64)  # ~40 objects per repository
    commit = pc.utf8_slice_codeunits(hex_texts(repo, salt=1), 0, 40)
    commit = pc.if_else(pa.array(rng.random(count) < 0.005), "main", commit)  # a few bad identifiers
    github = pc.binary_join_element_wise("https://github.com/owner", pc.cast(pa.array(repo // np.uint64(7)), pa.string()),
                                         "/repo", pc.cast(pa.array(repo), pa.string()), "/blob/", commit,
                                         "/assets/model", number, ".", pa.array(file_type), "")
    fid = pc.if_else(pa.array(source == "github"), github,
                     pc.if_else(pa.array(source == "sketchfab"), pc.binary_join_element_wise(
                         "https://sketchfab.com/3d-models/", hex_texts(index, salt=2), ""),
                                pc.if_else(pa.array(source == "smithsonian"), pc.binary_join_element_wise(
                                    "https://3d-api.si.edu/content/document/3d_package:", number, "/model.glb", ""),
                                           pc.binary_join_element_wise("https://www.thingiverse.com/thing:", number,
                                                                       "/model.stl", ""))))
    distinct = max(int(total * DISTINCT_SHA256_SHARE), 1)
    sha256 = hex_texts(rng.integers(0, distinct, count).astype(np.uint64), salt=3)
    sha256 = pc.if_else(pa.array(rng.random(count) < 0.005), pa.scalar(None, pa.string()), sha256)
    license_ = rng.choice(np.array(["CC0-1.0", "CC-BY-4.0", "MIT", "Apache-2.0", "GPL-3.0", ""]), count)
    metadata = pc.binary_join_element_wise('{"size": ', number, "}", "")
    return pa.table({"fileIdentifier": fid, "source": pa.array(source), "license": pa.array(license_),
                     "fileType": pa.array(file_type), "sha256": sha256, "metadata": metadata})


def write_annotations(path: Path, rows: int, seed: int) -> None:
    import numpy as np
    import pyarrow.parquet as pq

    from anymate_data.testing.mirror import ANNOTATION_SCHEMA
    from anymate_data.run.atomic import atomic_path

    rng = np.random.default_rng(seed)
    with atomic_path(path) as tmp, pq.ParquetWriter(tmp, ANNOTATION_SCHEMA, compression="zstd") as writer:
        for start in range(0, rows, CHUNK_ROWS):
            writer.write_table(annotation_chunk(start, min(CHUNK_ROWS, rows - start), rows, rng).cast(ANNOTATION_SCHEMA))


# ---- the naive way: the row loop fetch used before, copied ----------------------------------------

ROW_LOOP_GITHUB = re.compile(r"^https://github\.com/([A-Za-z0-9_.-]+)/([A-Za-z0-9_.-]+)/blob/([0-9a-f]{40})/(.+)$")
ROW_LOOP_SHA256 = re.compile(r"^[0-9a-f]{64}$")
ROW_LOOP_HOSTS = {"github": "https://github.com/", "sketchfab": "https://sketchfab.com/",
                  "smithsonian": "https://3d-api.si.edu/"}
ROW_LOOP_ORDERS = {"file_identifier": ["fileIdentifier", "sha256"], "sha256": ["sha256", "fileIdentifier"]}


def row_loop_read_annotations(paths, file_types, ids):
    import pandas as pd
    import pyarrow.dataset as ds

    frames = []
    for path in paths:
        dataset = ds.dataset(str(path), format="parquet")
        names = set(dataset.schema.names)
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
        frame["annotations"] = Path(path).name
        frames.append(frame)
    return pd.concat(frames, ignore_index=True)


def row_loop_source(row: dict) -> str:
    if row.get("source"):
        return str(row["source"]).lower()
    for source, host in ROW_LOOP_HOSTS.items():
        if str(row["fileIdentifier"]).startswith(host):
            return source
    return "unknown"


def row_loop_identifier_id(file_identifier: str) -> str:
    return hashlib.sha256(f"fileIdentifier:{file_identifier}".encode()).hexdigest()


def row_loop_candidate(row: dict, options) -> dict:
    import pandas as pd

    from anymate_data.fetch.options import SUPPORTED_SOURCES

    file_identifier = str(row["fileIdentifier"])
    sha256 = str(row["sha256"] or "").lower()
    file_type = str(row["fileType"] or "").lower().lstrip(".")
    source = row_loop_source(row)
    candidate = {
        "asset_id": sha256, "fileIdentifier": file_identifier, "source": source, "file_type": file_type,
        "license": None if pd.isna(row.get("license")) else str(row["license"]), "sha256": sha256,
        "repo": None, "commit": None, "path_in_repo": None, "also_at": [],
        "annotations": row.get("annotations"), "dropped": None,
    }
    if not ROW_LOOP_SHA256.match(sha256):
        candidate.update(asset_id=row_loop_identifier_id(file_identifier), sha256=None)
    if source not in options.sources or source not in SUPPORTED_SOURCES:
        candidate["dropped"] = "source_not_selected"
    elif candidate["sha256"] is None:
        candidate["dropped"] = "no_sha256"
    elif file_type not in options.file_types:
        candidate["dropped"] = "not_a_target_type"
    elif source == "github":
        match = ROW_LOOP_GITHUB.match(file_identifier)
        if match is None or {match[1], match[2]} & {".", ".."}:
            candidate["dropped"] = "bad_file_identifier"
        else:
            candidate.update(repo=f"{match[1]}/{match[2]}", commit=match[3], path_in_repo=match[4])
    return candidate


def row_loop_select(frame, options, ids) -> list[dict]:
    from anymate_data.fetch.candidates import CANDIDATE_SCHEMA

    by_id: dict[str, dict] = {}
    rows = frame.sort_values(ROW_LOOP_ORDERS[options.order], kind="stable").to_dict("records")
    found_ids: set[str] = set()
    for row in rows:
        found_ids.update((str(row["sha256"] or "").lower(), str(row["fileIdentifier"])))
        candidate = row_loop_candidate(row, options)
        if ids is None and candidate["dropped"] == "source_not_selected":
            continue
        first = by_id.get(candidate["asset_id"])
        if first is None:
            by_id[candidate["asset_id"]] = candidate
        elif len(first["also_at"]) < 20:
            first["also_at"].append(candidate["fileIdentifier"])
    for listed in ids or []:
        if listed.lower() not in found_ids and listed not in found_ids:
            asset_id = listed.lower() if ROW_LOOP_SHA256.match(listed.lower()) else row_loop_identifier_id(listed)
            by_id.setdefault(asset_id, {
                **{f.name: None for f in CANDIDATE_SCHEMA}, "asset_id": asset_id, "also_at": [],
                "fileIdentifier": None if asset_id == listed.lower() else listed,
                "sha256": asset_id if asset_id == listed.lower() else None, "dropped": "not_in_annotations",
            })
    keys = ROW_LOOP_ORDERS[options.order]
    candidates = sorted(by_id.values(), key=lambda c: tuple(c.get(k) or "" for k in keys) + (c["asset_id"],))
    return candidates[: options.limit] if options.limit else candidates


def row_loop_write(path: Path, candidates: list[dict]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from anymate_data.fetch.candidates import CANDIDATE_SCHEMA

    table = pa.Table.from_pylist([{f.name: c.get(f.name) for f in CANDIDATE_SCHEMA} for c in candidates],
                                 schema=CANDIDATE_SCHEMA)
    pq.write_table(table, path, compression="zstd")


# ---- one measurement, in a child process ----------------------------------------------------------


def child(method: str, annotations: str, out: str) -> dict:
    """Select and write the candidates of one annotation file, the way `method` says; seconds inside."""
    from anymate_data.fetch.candidates import read_annotations, select_candidates, write_candidates
    from anymate_data.fetch.options import FetchSection

    options = FetchSection(annotations=(annotations,))
    started = time.perf_counter()
    if method == "ours":
        candidates = select_candidates(read_annotations([Path(annotations)], options.file_types, None), options, None)
        selected = time.perf_counter()
        write_candidates(Path(out), candidates)
        count = candidates.num_rows
    else:
        candidates = row_loop_select(row_loop_read_annotations([annotations], options.file_types, None), options, None)
        selected = time.perf_counter()
        row_loop_write(Path(out), candidates)
        count = len(candidates)
    done = time.perf_counter()
    return {"seconds": done - started, "select_seconds": selected - started, "write_seconds": done - selected,
            "candidates": count}


_CHILD = "import json, sys; from benchmarks.bench_fetch import child; print(json.dumps(child(*sys.argv[1:])))"


def measured(method: str, annotations: Path, out: Path) -> dict:
    """`child` in a fresh process; adds its peak RSS (MB)."""
    with tempfile.TemporaryFile() as stderr:
        process = subprocess.Popen([sys.executable, "-c", _CHILD, method, str(annotations), str(out)], cwd=REPO,
                                   stdout=subprocess.PIPE, stderr=stderr)
        stdout = process.stdout.read()
        _, status, usage = os.wait4(process.pid, 0)
        if os.waitstatus_to_exitcode(status) != 0:
            stderr.seek(0)
            raise RuntimeError(f"fetch selection ({method}) failed: {stderr.read().decode(errors='replace')[-2000:]}")
    result = json.loads(stdout.decode().strip().splitlines()[-1])
    result["peak_rss_mb"] = usage.ru_maxrss / 1024
    return result


def same_candidates(a: Path, b: Path) -> bool:
    import pyarrow.parquet as pq

    return pq.read_table(a).equals(pq.read_table(b))


def run(sizes: Sizes | None = None) -> dict:
    sizes = sizes or Sizes()
    large, small = sizes.pick(10_000_000, 1_000_000), sizes.pick(1_000_000, 200_000)
    repeats = sizes.pick(2, 1)
    label = {10_000_000: "10m", 1_000_000: "1m", 200_000: "200k"}
    work = WORK / "fetch"
    work.mkdir(parents=True, exist_ok=True)
    big, little = annotation_file(large), annotation_file(small)

    at_scale = [measured("ours", big, work / "large.parquet") for _ in range(repeats)]
    say(f"  fetch: {large} rows -> {at_scale[-1]['candidates']} candidates in {at_scale[-1]['seconds']:.1f} s, "
        f"peak {at_scale[-1]['peak_rss_mb']:.0f} MB")
    ours, naive = [], []
    for _ in range(repeats):  # side by side
        ours.append(measured("ours", little, work / "ours.parquet"))
        naive.append(measured("row_loop", little, work / "row_loop.parquet"))
    agree = same_candidates(work / "ours.parquet", work / "row_loop.parquet")
    say(f"  fetch: {small} rows, ours {ours[-1]['seconds']:.1f} s, row loop {naive[-1]['seconds']:.1f} s, "
        f"same candidates: {agree}")
    big_name, small_name = label[large], label[small]
    return {
        "figures": {
            f"fetch_select_seconds_{big_name}_rows": figure([r["seconds"] for r in at_scale], "s", rows=large),
            f"fetch_select_peak_rss_mb_{big_name}_rows": figure([r["peak_rss_mb"] for r in at_scale], "MB", rows=large,
                                                                memory="ru_maxrss of the child process"),
            f"fetch_select_seconds_{small_name}_rows": figure([r["seconds"] for r in ours], "s", rows=small),
            f"fetch_select_row_loop_seconds_{small_name}_rows": figure([r["seconds"] for r in naive], "s", rows=small),
            f"fetch_select_row_loop_peak_rss_mb_{small_name}_rows": figure([r["peak_rss_mb"] for r in naive], "MB",
                                                                           rows=small),
            f"fetch_select_vs_row_loop_{small_name}_rows": figure(
                ratios([r["seconds"] for r in naive], [r["seconds"] for r in ours]), "x", rows=small),
        },
        "at_scale": at_scale, "ours": ours, "row_loop": naive, "row_loop_same_candidates": agree,
        "annotation_files": {str(big): large, str(little): small},
    }


if __name__ == "__main__":
    print(json.dumps(run(Sizes(quick="--quick" in sys.argv)), indent=2, default=str))
