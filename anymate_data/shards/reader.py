"""Reading shards: numpy arrays per sample, streamed one row group at a time (docs/API.md).

    for sample in iter_samples("runs/demo", split="train"):   # a run directory or its shards/
        sample["points"]         # (N, 3) float32
        sample["weights"]        # (N, B) float32 dense (from the sparse columns)
        sample["connectivity"]   # (J,) int32
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from anymate_data.errors import UserError
from anymate_data.shards.schema import TABLES, check_schema_version, check_split, vector_width


def resolve_shards_dir(path: Path, command: str = "this") -> Path:
    """The shards directory of `path`: a shards directory (index.json or samples/) or a run directory
    (its shards/). A user error for anything else, saying what `command` takes."""
    path = Path(path)
    if path.is_file():
        raise UserError(f"{path} is a file; {command} takes a run directory or its shards directory (the folder "
                        "with index.json)")
    if (path / "index.json").is_file() or (path / "samples").is_dir():
        return path
    if (path / "shards").is_dir():
        return resolve_shards_dir(path / "shards", command)
    if (path / "run.json").is_file():
        raise UserError(f"{path} has no shards; run `anymate-data shard {path}` first")
    raise UserError(f"{path} is not a shards directory (no index.json, no samples/)")


def read_index(shards_dir: Path) -> dict | None:
    """index.json of a shards directory (None when there is none), refused when it is of another
    schema version."""
    path = Path(shards_dir) / "index.json"
    if not path.is_file():
        return None
    try:
        index = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise UserError(f"{path} is not valid JSON: {exc}") from exc
    check_schema_version(index.get("schema_version"), path)
    return index


def shard_files(shards_dir: Path, table: str = "samples", split: str | None = None) -> list[Path]:
    """Shard files of a table, from index.json when present (else by name), in index order."""
    check_split(split)
    shards_dir = resolve_shards_dir(shards_dir)
    index = read_index(shards_dir)
    if index is not None:
        return [shards_dir / e["path"] for e in index["shards"]
                if e["table"] == table and (split is None or e["split"] == split)]
    pattern = f"{split}-*.parquet" if split else "*.parquet"
    return sorted((shards_dir / table).glob(pattern))


_NUMPY_TYPES = {pa.int8(): np.int8, pa.int16(): np.int16, pa.int32(): np.int32, pa.int64(): np.int64,
                pa.uint8(): np.uint8, pa.uint16(): np.uint16, pa.uint32(): np.uint32, pa.uint64(): np.uint64,
                pa.float16(): np.float16, pa.float32(): np.float32, pa.float64(): np.float64}


def to_numpy(array: pa.Array) -> np.ndarray:
    """A numeric Arrow array as numpy, a view of its buffer when it has no nulls. pyarrow's own
    `to_numpy` imports pandas, which costs each process that reads shards half a second."""
    dtype = _NUMPY_TYPES.get(array.type)
    if dtype is None or array.null_count:
        return array.to_numpy(zero_copy_only=False)
    return np.frombuffer(array.buffers()[1], dtype=dtype, count=len(array), offset=array.offset * np.dtype(dtype).itemsize)


def list_values(column: pa.Array) -> tuple[np.ndarray, np.ndarray]:
    """A list column as (values, offsets): row r is values[offsets[r]:offsets[r + 1]]; values are
    (n, width) for a column of fixed-size vectors, (n,) otherwise. No copy where Arrow allows."""
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks()
    values = column.values
    if pa.types.is_fixed_size_list(values.type):
        width = values.type.list_size
        return to_numpy(values.flatten()).reshape(-1, width), to_numpy(column.offsets)
    return to_numpy(values), to_numpy(column.offsets)


def dense_weights(row: dict) -> np.ndarray:
    """(N, B) float32 weights of a sample row (or (V, B) of a mesh row) from its CSR columns."""
    indptr = np.asarray(row["weight_indptr"], dtype=np.int64)
    n_rows = indptr.shape[0] - 1
    dense = np.zeros((n_rows, int(row["num_bones"])), dtype=np.float32)
    rows = np.repeat(np.arange(n_rows), np.diff(indptr))
    dense[rows, np.asarray(row["weight_bones"], dtype=np.int64)] = np.asarray(row["weight_values"], np.float32)
    return dense


# Each vector column's width, for rows that come as Python lists (pyarrow's to_pylist, datasets).
WIDTHS = {f.name: vector_width(f.type) for schema in TABLES.values() for f in schema if vector_width(f.type)}


def to_arrays(row: dict, dense: bool = True) -> dict:
    """A row as Python values (pyarrow's `to_pylist`, a `datasets` row) with its lists as numpy arrays:
    vectors (n, width), the rest (n,); `weights` added (dense) unless `dense=False`."""
    out = {}
    for key, value in row.items():
        if isinstance(value, (list, np.ndarray)) and key != "bone_names":
            array = np.asarray(value)
            out[key] = array.reshape(-1, WIDTHS[key]) if key in WIDTHS else array
        else:
            out[key] = value
    if dense and "weight_indptr" in row:
        out["weights"] = dense_weights(row)
    return out


def table_rows(table: pa.Table) -> Iterator[dict]:
    """The rows of a shard table as dicts of numpy arrays (vectors (n, width)) and Python scalars,
    decoded column by column; each array is a copy, so a kept row holds no Arrow buffer."""
    scalars, lists = {}, {}
    for name in table.column_names:
        column = table.column(name).combine_chunks()
        if pa.types.is_list(column.type) and not pa.types.is_string(column.type.value_type):
            # as int8: booleans are bit-packed, so `to_numpy` would take pyarrow's path after all
            nulls = to_numpy(column.is_null().cast(pa.int8())).astype(bool) if column.null_count else None
            lists[name] = (*list_values(column), nulls)
        elif pa.types.is_fixed_size_list(column.type):  # one vector per row (a mesh's center)
            scalars[name] = list(to_numpy(column.flatten()).reshape(len(column), -1))
        else:
            scalars[name] = column.to_pylist()
    for r in range(table.num_rows):
        row = {name: values[r] for name, values in scalars.items()}
        for name, (values, offsets, nulls) in lists.items():
            row[name] = None if nulls is not None and nulls[r] else values[offsets[r]:offsets[r + 1]].copy()
        yield {name: row[name] for name in table.column_names}


def iter_rows(files: list[Path], columns: list[str] | None = None) -> Iterator[dict]:
    """Rows as dicts (`table_rows`), one row group in memory at a time."""
    for path in files:
        parquet = pq.ParquetFile(path)
        for group in range(parquet.num_row_groups):
            yield from table_rows(parquet.read_row_group(group, columns=columns))


def samples_by_id(files: list[Path], sample_ids: list[str]) -> dict[str, dict]:
    """Sample id -> the sample (numpy arrays, dense weights) for those of ``sample_ids`` in ``files``;
    only the matching rows are turned into Python objects."""
    found = {}
    for path in files:
        for row in pq.read_table(path, filters=[("sample_id", "in", list(sample_ids))]).to_pylist():
            found[row["sample_id"]] = to_arrays(row)
    return found


def iter_samples(shards_dir: Path, split: str | None = None, dense: bool = True) -> Iterator[dict]:
    """Every sample row (of one split, or all) of a run directory or shards directory, in shard order;
    with `dense`, its (N, B) `weights` too."""
    for row in iter_rows(shard_files(shards_dir, "samples", split)):
        if dense:
            row["weights"] = dense_weights(row)
        yield row


def iter_meshes(shards_dir: Path, split: str | None = None, dense: bool = True) -> Iterator[dict]:
    """Every mesh row (one per asset); with `dense`, its (V, B) `weights` too."""
    for row in iter_rows(shard_files(shards_dir, "meshes", split)):
        if dense:
            row["weights"] = dense_weights(row)
        yield row
