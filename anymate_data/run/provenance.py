"""Where each asset came from, written once: by the stages that register assets (those of `PIPELINE`
without inputs: fetch and ingest), in their records, whose `Details` extend `Provenance` (so the
fields are the same columns in both stages' record files). Every later reader looks it up here by
asset id (filter's `small` subset, the shards' provenance columns, the report, `ls`); no stage
relays it.
"""

from __future__ import annotations

import dataclasses

from anymate_data.run.engine import PIPELINE, first_per_asset
from anymate_data.run.layout import RunDir


@dataclasses.dataclass(frozen=True)
class Provenance:
    """What a registering stage records about an asset's origin.

    fetch gives `fileIdentifier`, `sha256`, `repo`, `commit`, `path_in_repo`, `annotations` and
    `also_at` (the Objaverse-XL annotations' fields: docs/FETCH.md); ingest gives `local_path`.
    """

    source: str | None = None
    license: str | None = None
    file_type: str | None = None
    file: str | None = None  # the main file's name
    fileIdentifier: str | None = None
    sha256: str | None = None
    repo: str | None = None
    commit: str | None = None
    path_in_repo: str | None = None
    annotations: str | None = None  # the annotations file the candidate came from
    also_at: list[str] = dataclasses.field(default_factory=list)  # other fileIdentifiers of the same file
    local_path: str | None = None  # the path ingest copied the file from


@dataclasses.dataclass(frozen=True)
class Registration(Provenance):
    """A registering stage's `Details`: the provenance and the registered files."""

    sidecars: list[str] = dataclasses.field(default_factory=list)  # relative to the main file's folder
    size_bytes: int | None = None  # of the main file


PROVENANCE_FIELDS = tuple(f.name for f in dataclasses.fields(Provenance))


def registering_stages() -> tuple[str, ...]:
    return tuple(name for name, inputs in PIPELINE.items() if not inputs)


def provenance_by_asset(run: RunDir) -> dict[str, Provenance]:
    """{asset id: its provenance} for every asset a registering stage registered (ok), the first
    registering stage's when several did."""
    return {record.asset_id: Provenance(**{k: record.details[k] for k in PROVENANCE_FIELDS})
            for record in first_per_asset(run, registering_stages(), ok_only=True)}
