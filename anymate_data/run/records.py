"""Per-asset stage records: one per asset per stage, stored as Parquet.

| column      | type    | meaning |
|-------------|---------|---------|
| asset_id    | string  | sha256 of the asset's main file |
| stage       | string  | the stage that wrote the record |
| status      | string  | `ok`, `dropped` or `failed` |
| reason      | string  | reason code for dropped / failed (e.g. `too_few_bones`, `timeout`); null when ok |
| error       | string  | human-readable message, at most MAX_ERROR_CHARS (the whole text is in the asset's log); null when ok |
| input_hash  | string  | hash of what the stage consumed for this asset (resume key) |
| output_hash | string  | sha256 of the stage's own per-asset output; null when it writes none |
| output      | string  | the stage's own per-asset output, relative to the run directory; null when it writes none |
| started_at  | float64 | unix time the asset started |
| seconds     | float64 | wall time spent on the asset |
| attempt     | int32   | 1 for the first try; more after a crash of the whole run |
| details     | struct  | what the stage says about the asset: its `Details` dataclass as a struct (docs/RECORDS.md); null when it has nothing to say |
| timings     | string  | JSON object: seconds per step of the asset (e.g. import_s, extract_s) |
| log         | string  | tail of what the Blender worker printed (extract); null elsewhere |

Each stage declares its `Details`, a frozen dataclass of int / float / str / bool fields, `X | None`,
`list[X]` and nested dataclasses; `details_type` maps it to the Arrow struct of the stage's record
files, so a query reads a value by column (`pc.struct_field(table["details"], "bones")`). In Python a
record's `details` is a plain dict of those fields (every field present once read back), checked
against the dataclass when the record is written.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import types
import typing
from pathlib import Path
from typing import Any, Iterable

import pyarrow as pa
import pyarrow.parquet as pq

from anymate_data.errors import UserError
from anymate_data.run.atomic import atomic_path

STATUSES = ("ok", "dropped", "failed")
# A message can quote what a file says (a 20 MB URI): records keep this much of it.
MAX_ERROR_CHARS = 4000

#: The columns every stage's records share; `record_schema` adds the stage's `details` after `attempt`.
BASE_SCHEMA = pa.schema(
    [
        pa.field("asset_id", pa.string(), nullable=False),
        pa.field("stage", pa.string(), nullable=False),
        pa.field("status", pa.string(), nullable=False),
        pa.field("reason", pa.string()),
        pa.field("error", pa.string()),
        pa.field("input_hash", pa.string()),
        pa.field("output_hash", pa.string()),
        pa.field("output", pa.string()),
        pa.field("started_at", pa.float64()),
        pa.field("seconds", pa.float64()),
        pa.field("attempt", pa.int32()),
        pa.field("timings", pa.string()),
        pa.field("log", pa.string()),
    ]
)

# Columns that describe how a run went rather than what it produced: they differ between an
# interrupted-and-resumed run and an uninterrupted one.
TIMING_COLUMNS = ("started_at", "seconds", "attempt", "timings", "log")

_SCALARS = {int: pa.int64(), float: pa.float64(), str: pa.string(), bool: pa.bool_()}


def _optional_of(hint) -> Any:
    """X for `X | None`, else the hint itself."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        (inner,) = [a for a in typing.get_args(hint) if a is not type(None)]
        return inner
    return hint


def arrow_type(hint) -> pa.DataType:
    """The Arrow type of a `Details` field's annotation (every Arrow field is nullable)."""
    hint = _optional_of(hint)
    if typing.get_origin(hint) is list:
        return pa.list_(arrow_type(typing.get_args(hint)[0]))
    if dataclasses.is_dataclass(hint):
        return details_type(hint)
    if hint in _SCALARS:
        return _SCALARS[hint]
    raise TypeError(f"a Details field cannot be {hint!r}")


@functools.cache
def field_hints(cls: type) -> dict[str, Any]:
    """The resolved field types of dataclass `cls` (resolving them is slow, and every record needs them)."""
    return typing.get_type_hints(cls)


def details_type(cls: type) -> pa.StructType:
    """The Arrow struct of a `Details` dataclass, field by field."""
    hints = field_hints(cls)
    return pa.struct([pa.field(f.name, arrow_type(hints[f.name])) for f in dataclasses.fields(cls)])


@functools.cache
def record_schema(details: type) -> pa.Schema:
    """The schema of a stage's record files: the shared columns and the stage's `details` struct."""
    return BASE_SCHEMA.insert(BASE_SCHEMA.get_field_index("attempt") + 1, pa.field("details", details_type(details)))


def _convert(hint, value):
    hint = _optional_of(hint)
    if value is None:
        return None
    if typing.get_origin(hint) is list:
        return [_convert(typing.get_args(hint)[0], v) for v in value]
    if dataclasses.is_dataclass(hint):
        return value if isinstance(value, hint) else details_from_dict(hint, value)
    return value


def details_from_dict(cls: type, data: dict) -> Any:
    """`data` as the dataclass `cls` (nested ones too): a key `cls` has no field for is an error."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise TypeError(f"{cls.__name__} has no field {', '.join(unknown)}")
    hints = field_hints(cls)
    return cls(**{k: _convert(hints[k], v) for k, v in data.items()})


def plain(value: Any) -> Any:
    """Dataclasses (nested ones too) as dicts of their fields. Unlike `dataclasses.asdict` it does not
    deep-copy the leaves, which is most of the cost of writing a record."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return type(value)(plain(v) for v in value)
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    return value


def details_dict(details: Any) -> dict | None:
    """A record's details as the plain dict it keeps: a `Details` dataclass becomes its fields."""
    if details is None or isinstance(details, dict):
        return details
    return plain(details)


@dataclasses.dataclass
class Record:
    asset_id: str
    stage: str
    status: str
    reason: str | None = None
    error: str | None = None
    input_hash: str | None = None
    output_hash: str | None = None
    output: str | None = None
    started_at: float | None = None
    seconds: float | None = None
    attempt: int = 1
    #: The stage's `Details` (given as the dataclass or a dict of its fields; kept as the dict).
    details: dict[str, Any] | None = None
    timings: dict[str, float] = dataclasses.field(default_factory=dict)
    log: str | None = None

    def __post_init__(self):
        if self.status not in STATUSES:
            raise ValueError(f"record status must be one of {STATUSES}, got {self.status!r}")
        if self.error is not None and len(self.error) > MAX_ERROR_CHARS:
            self.error = cut_message(self.error)
        self.details = details_dict(self.details)

    def to_row(self, details: type | None = None) -> dict[str, Any]:
        """The record's row; with the stage's `Details` class, its details checked and completed by it."""
        row = plain(self)
        if details is not None and self.details is not None:
            row["details"] = plain(details_from_dict(details, self.details))
        row["timings"] = json.dumps(self.timings, sort_keys=True)
        return row

    @classmethod
    def from_row(cls, row: dict[str, Any]) -> "Record":
        row = dict(row)
        row["timings"] = json.loads(row.get("timings") or "{}")
        return cls(**{k: row.get(k) for k in (f.name for f in dataclasses.fields(cls))})

    def to_json(self) -> str:
        return json.dumps(self.to_row(), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "Record":
        return cls.from_row(json.loads(text))


def cut_message(text: str, limit: int = MAX_ERROR_CHARS) -> str:
    """`text` cut to about `limit` characters, saying how long it was."""
    if len(text) <= limit:
        return text
    note = f" ... [cut: {len(text)} characters in all]"
    return text[: limit - len(note)] + note


# A records file of at most this many rows (a task of a few assets) is written without compression
# or dictionaries: on a row or two of ~45 columns their set-up costs more CPU than the bytes they
# save, in the supervisor that writes the file and in whoever reads it.
PLAIN_ENCODING_MAX_ROWS = 16


def write_records(path: Path, records: Iterable[Record], details: type) -> list[Record]:
    """Write records sorted by asset id (deterministic files), atomically and flushed to disk.

    Returns the records as written: sorted, details checked and completed by `details`, equal to
    what `read_records` gives back (the file's column types aside: an int in a float column)."""
    rows = [r.to_row(details) for r in sorted(records, key=lambda r: r.asset_id)]
    table = pa.Table.from_pylist(rows, schema=record_schema(details))
    plain_encoding = table.num_rows <= PLAIN_ENCODING_MAX_ROWS
    with atomic_path(Path(path)) as tmp:
        pq.write_table(table, tmp, compression="none" if plain_encoding else "zstd",
                       use_dictionary=not plain_encoding)
    return [Record.from_row(row) for row in rows]


def read_records(path: Path) -> list[Record]:
    """The records of one file, in the schema it was written with."""
    with pq.ParquetFile(Path(path)) as records_file:  # one file: no dataset discovery
        table = records_file.read()
    if not pa.types.is_struct(table.schema.field("details").type):  # a JSON string: the untyped layout
        raise UserError(f"{path} holds records of an earlier anymate-data (details as JSON text); "
                        "redo the stage that wrote them with --force")
    return [Record.from_row(row) for row in table.to_pylist()]
