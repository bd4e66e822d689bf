"""What happened to each asset: the `ls` command's rows, queried from the records with pyarrow.

Without a stage, an asset's row is its final outcome: its record in the last stage (of
`run.engine.STAGE_ORDER`) that has one, so an asset dropped by filter shows filter's record and an
asset that failed in extract shows extract's. `file` and `source` are the asset's provenance: the
fields fetch and ingest record (`file`, `source`; fetch's dropped candidates have only their
`fileIdentifier`, whose last path part is the file name), whatever the record's status.
"""

from __future__ import annotations

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds

from anymate_data.run.engine import STAGE_ORDER, complete_record_files
from anymate_data.run.provenance import registering_stages
from anymate_data.run.layout import RunDir
from anymate_data.run.records import BASE_SCHEMA

LISTED = ("asset_id", "file", "source", "stage", "status", "reason", "error")
_COLUMNS = ["asset_id", "stage", "status", "reason", "error"]


def list_assets(run: RunDir, stage: str | None = None, status: str | None = None,
                reason: str | None = None) -> list[dict]:
    """Rows of `LISTED`, sorted by file name then id. `reason` matches a reason code or its prefix
    before `:` (`internal_error` matches `internal_error:KeyError`)."""
    run.require()
    records = _all_records(run)
    if stage is not None:
        chosen = records.filter(pc.equal(records["stage"], stage))
    else:
        last = records.group_by("asset_id").aggregate([("stage_rank", "max")])
        chosen = records.join(last, keys=["asset_id", "stage_rank"], right_keys=["asset_id", "stage_rank_max"],
                              join_type="inner")
    if status is not None:
        chosen = chosen.filter(pc.equal(chosen["status"], status))
    if reason is not None:
        chosen = chosen.filter(pc.or_(pc.equal(chosen["reason"], reason),
                                      pc.starts_with(chosen["reason"], reason + ":")))
    listed = chosen.select(_COLUMNS).join(_origins(run), keys="asset_id", join_type="left outer")
    listed = listed.sort_by([("file", "ascending"), ("asset_id", "ascending")])
    return listed.select(list(LISTED)).to_pylist()


def _stage_table(run: RunDir, stage: str, columns: dict[str, pc.Expression]) -> pa.Table | None:
    """`columns` of the stage's records, or None before it has complete records."""
    files = [str(f) for f in complete_record_files(run, stage)]
    return ds.dataset(files, format="parquet").to_table(columns=columns) if files else None


def _first_rows(table: pa.Table, keys: list[str]) -> pa.Table:
    """The first row of each group of `keys`, in row order."""
    table = table.append_column("row", pa.array(range(table.num_rows), pa.int64()))
    first = table.group_by(keys, use_threads=False).aggregate([("row", "min")])
    return table.take(first["row_min"]).drop_columns("row")


def _all_records(run: RunDir) -> pa.Table:
    """Every stage's records (one per asset and stage: the first task's) with the stage's rank."""
    tables = [BASE_SCHEMA.empty_table().select(_COLUMNS).append_column("stage_rank", pa.array([], pa.int32()))]
    for rank, stage in enumerate(STAGE_ORDER):
        table = _stage_table(run, stage, {name: ds.field(name) for name in _COLUMNS})
        if table is not None:
            tables.append(table.append_column("stage_rank", pa.array([rank] * table.num_rows, pa.int32())))
    return _first_rows(pa.concat_tables(tables), ["asset_id", "stage_rank"])


def _origins(run: RunDir) -> pa.Table:
    """asset_id, file, source: the provenance the first registering stage with a record of the asset
    gives (its `file`, else the last path part of its `fileIdentifier`)."""
    origin = {"asset_id": ds.field("asset_id"), "file": ds.field("details", "file"),
              "source": ds.field("details", "source"), "fileIdentifier": ds.field("details", "fileIdentifier")}
    tables = [pa.table({name: pa.array([], pa.string()) for name in origin})]
    for stage in registering_stages():
        table = _stage_table(run, stage, origin)
        if table is not None:
            tables.append(table)
    origins = pa.concat_tables(tables, promote_options="permissive")  # the files' asset_id is not null
    file = pc.coalesce(origins["file"], _last_path_part(origins["fileIdentifier"]))
    return _first_rows(pa.table({"asset_id": origins["asset_id"], "file": file, "source": origins["source"]}),
                       ["asset_id"])


def _last_path_part(values: pa.ChunkedArray | pa.Array) -> pa.ChunkedArray | pa.Array:
    return pc.replace_substring_regex(values, pattern=r"^.*/", replacement="")


def format_listing(rows: list[dict]) -> str:
    """A header and one aligned line per asset; an error shows its first line (the record keeps all)."""
    table = [["ID", *(name.upper() for name in LISTED[1:])]]
    for row in rows:
        table.append([row["asset_id"][:12], *(row[name] or "-" for name in LISTED[1:-1]),
                      (row["error"] or "").split("\n", 1)[0]])
    widths = [max(len(cells[i]) for cells in table) for i in range(len(LISTED) - 1)]
    return "\n".join(("  ".join(c.ljust(w) for c, w in zip(cells, widths)) + "  " + cells[-1]).rstrip()
                     for cells in table)
