"""Deterministic tasks and their on-disk progress.

A stage's work items are grouped into tasks by a hash of the asset id modulo a fixed bucket count, so
adding assets to a run leaves every old asset in the task it was in. A task is complete when its
`done.json` names the digest of exactly the items it was asked to do; a rerun skips complete tasks.

Inside a task in progress, each finished asset's record goes to `journal/<id>.json` at once, so a
crash (even SIGKILL) loses at most the assets in flight; the rerun reuses journal entries and the
records of an earlier completion whose (asset id, input hash) still match. Journal entries and
attempt counts are written whole but not flushed to disk (`replace_text`): a crash of the machine
may lose the newest or leave them empty, which only means those assets are done again, so an entry
that cannot be read counts as absent. The task's records are flushed to disk before `done.json` is
written; `done.json` itself is not flushed: whenever it exists the records are already on disk, and
one a machine crash left empty or cut counts as not matching any digest (the task runs again,
reusing those records).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from pathlib import Path
from typing import Any, Iterable

from anymate_data.run.atomic import remove_stale_temporaries, replace_text
from anymate_data.run.records import Record, read_records, write_records

RETRYABLE_PREFIX = "internal_error"


@dataclasses.dataclass(frozen=True)
class WorkItem:
    """One asset for one stage: what it consumes (`input_hash`) and where to find it (`payload`)."""

    asset_id: str
    input_hash: str
    payload: dict[str, Any] = dataclasses.field(default_factory=dict, hash=False, compare=False)


@dataclasses.dataclass(frozen=True)
class Task:
    stage: str
    name: str
    items: tuple[WorkItem, ...]

    @property
    def digest(self) -> str:
        """Identifies exactly the inputs of this task."""
        h = hashlib.sha256()
        for item in sorted(self.items, key=lambda i: i.asset_id):
            h.update(f"{item.asset_id}:{item.input_hash}\n".encode())
        return h.hexdigest()


def _journal_entry(path: Path) -> Record | None:
    """The record a journal file holds, or None for one a machine crash left empty or cut."""
    try:
        return Record.from_json(path.read_text())
    except (ValueError, TypeError, KeyError):
        return None


def bucket_of(asset_id: str, buckets: int) -> int:
    return int(hashlib.sha256(asset_id.encode()).hexdigest()[:12], 16) % buckets


def make_tasks(stage: str, items: Iterable[WorkItem], buckets: int) -> list[Task]:
    """Group items by bucket; tasks sorted by name, items by asset id (deterministic)."""
    grouped: dict[int, list[WorkItem]] = {}
    for item in items:
        grouped.setdefault(bucket_of(item.asset_id, buckets), []).append(item)
    return [
        Task(stage, f"b{bucket:05d}", tuple(sorted(group, key=lambda i: i.asset_id)))
        for bucket, group in sorted(grouped.items())
    ]


class TaskStore:
    """The on-disk state of one task: journal, records, completion marker."""

    def __init__(self, task_dir: Path):
        self.dir = Path(task_dir)

    @property
    def records_path(self) -> Path:
        return self.dir / "records.parquet"

    @property
    def done_path(self) -> Path:
        return self.dir / "done.json"

    @property
    def journal_dir(self) -> Path:
        return self.dir / "journal"

    def is_complete(self, digest: str | None = None) -> bool:
        if not self.done_path.is_file() or not self.records_path.is_file():
            return False
        if digest is None:
            return True
        try:
            return json.loads(self.done_path.read_text()).get("digest") == digest
        except (ValueError, AttributeError):  # empty or cut by a machine crash: see the module's note
            return False

    def reusable_records(self) -> dict[tuple[str, str | None], Record]:
        """Records already produced by this task, keyed by (asset id, input hash).

        An `internal_error` (a bug of ours, not the asset's fault) is not reused: a rerun retries it.
        """
        found: list[Record] = []
        if self.records_path.is_file():
            found.extend(read_records(self.records_path))
        if self.journal_dir.is_dir():
            found.extend(filter(None, map(_journal_entry, sorted(self.journal_dir.glob("*.json")))))
        return {
            (r.asset_id, r.input_hash): r for r in found if not (r.reason or "").startswith(RETRYABLE_PREFIX)
        }

    def journal(self, record: Record) -> None:
        replace_text(self.journal_dir / f"{record.asset_id}.json", record.to_json())

    def begin_attempt(self, asset_id: str) -> int:
        """Count an attempt before the work starts, so a crash of the whole run is remembered (a count
        a machine crash left empty counts as one attempt)."""
        path = self.journal_dir / f"{asset_id}.attempts"
        try:
            text = path.read_text()
        except FileNotFoundError:
            attempts = 1
        else:
            attempts = (int(text) if text.strip().isdigit() else 1) + 1
        replace_text(path, str(attempts))
        return attempts

    def finish(self, task: Task, records: list[Record], details: type) -> list[Record]:
        """Records first (`details`: the stage's `Details` class), flushed, then the completion marker,
        then the journal goes. Returns the records as written (see `write_records`)."""
        written = write_records(self.records_path, records, details)
        remove_stale_temporaries(self.done_path)  # the task's folder stays: sweep what a killed writer left
        replace_text(self.done_path, json.dumps({"digest": task.digest, "records": len(records)}))
        shutil.rmtree(self.journal_dir, ignore_errors=True)
        return written
