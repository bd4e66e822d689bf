"""fetch: Objaverse-XL candidates -> verified downloads through the `objaverse` package -> records.

Three steps (anymate_data/fetch/ holds each):

1. candidates: the annotation files -> `RUN/stages/fetch/candidates.parquet` (fetch accumulates like
   ingest: a later call with a larger limit or other annotations adds candidates, earlier ones stay);
2. downloads: what the run's own outcomes say is still missing or failed with a retryable reason goes
   through the package's downloader subclasses; each verified object is copied, with a glTF's
   sidecars, into `RUN/sources/<id[:2]>/<id>/` exactly as ingest lays files out;
3. records: the ordinary task machinery turns each candidate and its outcome into one record (ok,
   dropped or failed with a reason), so status, resume and extract treat fetch like ingest.

The asset id is the sha256 the annotations give; an ok record's file has exactly that sha256. The
stage's options come from its constructor or from the `[fetch]` section of the configuration.

Record details (`FetchStage.Details`): the candidate's provenance (`anymate_data.run.provenance.Provenance`:
source, license, file_type, file, fileIdentifier, sha256, repo, commit, path_in_repo, annotations,
also_at), once downloaded the files (`sidecars`, `size_bytes`), and `new_sha256` when the file found
no longer has the annotated sha256.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from pathlib import Path

from anymate_data.config import Config
from anymate_data.errors import UserError
from anymate_data.fetch import outcomes
from anymate_data.fetch.candidates import (
    annotation_files,
    merge_candidates,
    read_annotations,
    read_candidate_table,
    read_candidates,
    read_id_list,
    select_candidates,
    write_candidates,
)
from anymate_data.fetch.download import DownloadPlan, download_candidates
from anymate_data.fetch.options import SUPPORTED_SOURCES, TARGET_FILE_TYPES, FetchSection
from anymate_data.run.engine import Stage, StageResult, Upstream, prepare_stage, run_stage
from anymate_data.run.layout import RunDir
from anymate_data.run.provenance import PROVENANCE_FIELDS, Registration
from anymate_data.run.records import Record
from anymate_data.run.tasks import WorkItem

LOCK_WAIT_S = 10.0


@dataclasses.dataclass(frozen=True)
class FetchDetails(Registration):
    new_sha256: str | None = None  # what the file found hashes to, when not the annotated sha256


def candidates_path(run: RunDir) -> Path:
    return run.stage_dir("fetch") / "candidates.parquet"


class FetchStage(Stage):
    name = "fetch"
    Details = FetchDetails

    def __init__(self, options: FetchSection | None = None):
        self.options = options

    def options_for(self, config: Config) -> FetchSection:
        return self.options or getattr(config, "fetch", None) or FetchSection()

    def work_items(self, run: RunDir, config: Config, upstream: Upstream, decided: None) -> list[WorkItem]:
        # The input hash covers the candidate and its download outcome: a retried download that ends
        # differently redoes the record, everything else is reused.
        items = []
        for candidate in read_candidates(candidates_path(run)):
            path = outcomes.outcome_path(run.root, candidate["asset_id"])
            outcome_text = path.read_text() if path.is_file() else ""
            key = json.dumps(candidate, sort_keys=True) + "\n" + outcome_text
            items.append(WorkItem(candidate["asset_id"], hashlib.sha256(key.encode()).hexdigest(),
                                  {"candidate": candidate}))
        return items

    def process(self, item: WorkItem, run: RunDir, config: Config, resources) -> Record:
        candidate = item.payload["candidate"]
        details = candidate_details(candidate)
        if candidate["dropped"]:
            return Record(item.asset_id, self.name, "dropped", reason=candidate["dropped"],
                          error=drop_message(candidate), details=details)
        outcome = outcomes.read_outcome(run.root, item.asset_id)
        if outcome is None:
            return Record(item.asset_id, self.name, "failed", reason="not_downloaded",
                          error="no download outcome yet; rerun fetch", details=details)
        if outcome["status"] != "ok":
            details = dataclasses.replace(details, new_sha256=outcome.get("new_sha256"))
            return Record(item.asset_id, self.name, "failed", reason=outcome["reason"], error=outcome["message"],
                          details=details)
        main = run.absolute(outcome["output"])
        if not main.is_file() or main.stat().st_size != outcome["size_bytes"]:
            return Record(item.asset_id, self.name, "failed", reason="not_downloaded",
                          error=f"{outcome['output']} is gone from the run; rerun fetch", details=details)
        details = dataclasses.replace(details, file=outcome["file"], sidecars=outcome["sidecars"],
                                      size_bytes=outcome["size_bytes"])
        return Record(item.asset_id, self.name, "ok", output=outcome["output"], output_hash=item.asset_id,
                      details=details)


def candidate_details(candidate: dict) -> FetchDetails:
    """What the record says about where the asset came from (the shards' provenance, looked up by id)."""
    return FetchDetails(**{k: candidate[k] for k in PROVENANCE_FIELDS
                           if k in candidate and candidate[k] is not None})


def drop_message(candidate: dict) -> str:
    return {
        "not_a_target_type": f"file type {candidate['file_type']!r} is not one of {', '.join(TARGET_FILE_TYPES)}",
        "source_not_selected": f"source {candidate['source']!r} is not selected",
        "not_in_annotations": "no annotation row has this id",
        "bad_file_identifier": f"not a GitHub blob URL with a 40-hex commit: {candidate['fileIdentifier']!r}",
        "no_sha256": "the annotations give no sha256 to verify it against",
    }.get(candidate["dropped"], candidate["dropped"])


@dataclasses.dataclass
class FetchResult:
    stage: StageResult
    candidates: int
    downloads: DownloadPlan


#: Turns the configured options into those fetch uses while it downloads (a context manager, so that
#: what it starts, a mirror's server, ends with the downloads).
OptionsResolver = Callable[[RunDir, FetchSection], AbstractContextManager[FetchSection]]


def run_fetch(run: RunDir, config: Config, options: FetchSection | None = None, force: bool = False,
              quiet: bool = False, downloader_bars: bool = False,
              resolve: OptionsResolver | None = None) -> FetchResult:
    """Select candidates, download what is missing, write the records (the `fetch` command).
    ``quiet`` hides our progress bar; the objaverse package's own bars show only with
    ``downloader_bars``. ``resolve`` runs inside the fetch lock: the recipe runner's resolves
    `[fetch] mirror` (anymate_data/recipe.py), which fetch itself does not know how to build."""
    stage = FetchStage(options)
    options = stage.options_for(config)
    check_options(options, resolved=resolve is not None)
    run.root.mkdir(parents=True, exist_ok=True)
    with fetch_lock(run):
        prepare_stage(stage, run, config, force)  # before anything is written: --force starts afresh
        with resolve(run, options) if resolve else contextlib.nullcontext(options) as options:
            candidates = update_candidates(run, options)
            plan = download_candidates(run, candidates, options, downloader_bars=downloader_bars)
        result = run_stage(stage, run, config, force=False, quiet=quiet)
    return FetchResult(result, len(candidates), plan)


def update_candidates(run: RunDir, options: FetchSection) -> list[dict]:
    ids = read_id_list(options.id_list)
    wanted = set(ids) | {i.lower() for i in ids} if ids is not None else None
    scan = read_annotations(annotation_files(options), tuple(options.file_types), wanted)
    selected = select_candidates(scan, options, ids)
    merged = merge_candidates(read_candidate_table(candidates_path(run)), selected, options.order)
    write_candidates(candidates_path(run), merged)
    return merged.to_pylist()


def check_options(options: FetchSection, resolved: bool = False) -> None:
    if options.mirror and not resolved:
        raise UserError("fetch: `[fetch] mirror` is built by the recipe runner and the command line "
                        "(anymate_data.recipe.fetch_sources), not by run_fetch alone")
    unknown = sorted(set(options.sources) - set(SUPPORTED_SOURCES))
    if unknown:
        raise UserError(f"fetch: unsupported source(s) {', '.join(unknown)}; choose from {', '.join(SUPPORTED_SOURCES)}")
    other = sorted(set(options.file_types) - set(TARGET_FILE_TYPES))
    if other:
        raise UserError(f"fetch: file types must be among {', '.join(TARGET_FILE_TYPES)}, got {', '.join(other)}")
    if options.concurrency < 1:
        raise UserError("fetch: concurrency must be at least 1")
    if options.limit is not None and options.limit < 0:
        raise UserError("fetch: --limit must be >= 0")


@contextlib.contextmanager
def fetch_lock(run: RunDir) -> Iterator[None]:
    """One fetch per run at a time. The package's pool processes inherit the lock, so the workers of a
    killed fetch that are still finishing keep a rerun from downloading beside them."""
    with open(run.root / ".fetch.lock", "a") as handle:
        # A moment's patience: the processes of a fetch killed just now may take that long to go.
        deadline = time.monotonic() + LOCK_WAIT_S
        while True:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise UserError(f"another fetch is running on {run.root}; wait for it to end") from None
                time.sleep(0.1)
        yield

