"""The engine: everything that runs a stage on a run directory.

The pipeline is declared once, in `PIPELINE`: each stage with the stages whose records it consumes.
A stage is a small class (`Stage`): `Details` is the dataclass of what its records say about an asset
(their typed `details` column, anymate_data/run/records.py); `decide` is its decision over every asset
at once, for a stage that needs one (filter: duplicates and splits), made before its work is listed;
`work_items` lists what it has to do from the records of its input stages, which the engine hands it
(`Upstream`), and from that decision; `process` turns one item into one `Record` (writing the asset's
output atomically); `output_options` names the options that shape its outputs; `max_attempts` is its
retry policy. The engine checks those options against the stage's last run
(`prepare_stage`, invalidating what depends on it), plans the stage's tasks (`plan_tasks`), hands the
pending ones to an executor (anymate_data/executors: they only schedule, and call `execute_task`),
and finalizes and summarizes the stage (`run_stage`). `execute_task` runs one task with its journal
and completion marker, so a rerun resumes (anymate_data/run/tasks.py).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import threading
import time
import traceback
from collections import Counter
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from anymate_data import __version__
from anymate_data.config import Config, config_from_dict
from anymate_data.errors import AssetOutcome, UserError
from anymate_data.run.atomic import atomic_write_json
from anymate_data.run.layout import RunDir
from anymate_data.run.records import Record
from anymate_data.run.tasks import Task, TaskStore, WorkItem, make_tasks

#: The pipeline, in run order: each stage and the stages whose records it consumes. `fetch` and
#: `ingest` both register source assets; `measure` computes per asset what `filter` decides on (the
#: `filter` command runs both).
PIPELINE: dict[str, tuple[str, ...]] = {
    "fetch": (),
    "ingest": (),
    "extract": ("fetch", "ingest"),
    "measure": ("extract",),
    "filter": ("measure",),
    "shard": ("filter",),
}
STAGE_ORDER = tuple(PIPELINE)
# A stage outside the pipeline runs on a run directory of its own: synth, inside the folder it builds
# assets into (anymate_data/stages/synth.py), which ingest then registers.
# The command that runs a stage, where it is not the stage's own name.
COMMAND_OF_STAGE = {"measure": "filter"}


def command_of(stage: str) -> str:
    return COMMAND_OF_STAGE.get(stage, stage)


def upstream_of(stage: str) -> set[str]:
    """Stages whose records `stage` depends on, directly or not."""
    found: set[str] = set()
    for name in PIPELINE.get(stage, ()):
        found |= {name} | upstream_of(name)
    return found


def downstream_of(stage: str) -> list[str]:
    """Stages whose inputs depend, directly or not, on `stage`."""
    found: list[str] = []
    for name, inputs in PIPELINE.items():
        if stage in inputs or any(u in found for u in inputs):
            found.append(name)
    return found


class Stage:
    """Base class of a stage. Subclasses set `name` (a key of `PIPELINE`, which says what the stage
    consumes) and `Details`, and implement `work_items` and `process`."""

    name: str = ""
    #: The frozen dataclass of what the stage's records say about an asset: its fields are the record
    #: files' `details` struct (docs/RECORDS.md).
    Details: type
    #: True when `process` mostly waits on worker processes of its own (extract: Blender): the local
    #: executor then runs the stage's tasks on threads of one process that share `open`'s resources,
    #: with no process pool between it and those workers.
    waits_on_workers: bool = False

    def max_attempts(self, config: Config) -> int:
        """Attempts at an asset that a crash of the whole run cut short before it is failed
        (`crashed:run`): the retry policy of the stage."""
        return config.run.max_attempts

    def cost(self, item: WorkItem) -> float:
        """A guess of how long the item takes, in any unit: the costliest tasks start first, so that
        the long ones do not finish alone at the end of a stage."""
        return 0.0

    def output_options(self, config: Config) -> dict[str, Any]:
        """Options that change this stage's outputs; changing them invalidates the stage."""
        return {}

    def decide(self, run: RunDir, config: Config, upstream: Upstream) -> Any:
        """The stage's decision over all of its assets at once, where one asset's outcome depends on
        the others (filter: duplicates, a cluster's split). The engine makes it before the work is
        listed and hands it to `work_items`, so that each item's input hash covers its part of it.
        None for a stage whose `process` decides each asset alone."""
        return None

    def work_items(self, run: RunDir, config: Config, upstream: Upstream, decided: Any) -> list[WorkItem]:
        """What the stage has to do, from the records of its input stages and `decide`'s decision."""
        raise NotImplementedError

    def open(self, run: RunDir, config: Config) -> Any:
        """Per-process resources (e.g. a Blender worker), kept across tasks; closed by `close`."""
        return None

    def close(self, resources: Any) -> None:
        pass

    def prestart(self, resources: Any) -> None:
        """Begin readying `resources` in the background (extract: start a Blender worker) while the
        engine lists the work; called for a `waits_on_workers` stage on the local executor."""

    def process(self, item: WorkItem, run: RunDir, config: Config, resources: Any) -> Record:
        raise NotImplementedError

    def failure_details(self, item: WorkItem) -> Any:
        """The `Details` a dropped or failed record keeps about the asset (e.g. which file it was), or
        None."""
        return None

    def finalize(self, run: RunDir, config: Config, upstream: Upstream) -> None:
        """Runs once after every task is complete (e.g. packing shards from per-asset outputs)."""

    def versions(self, records: list[Record]) -> dict[str, str]:
        """Versions of outside software that made the stage's outputs (e.g. Blender), from its records,
        for stage.json and run.json."""
        return {}


@dataclasses.dataclass
class TaskSummary:
    task: str
    counts: dict[str, int]
    reused: int
    #: The task's records as written (`write_records`): the stage's end need not read them back.
    records: list[Record] = dataclasses.field(default_factory=list)


# Per-process resources of the stages, opened on first use (one Blender worker per pool process).
_OPEN_RESOURCES: dict[tuple, Any] = {}


_RESOURCES_LOCK = threading.Lock()  # the threads of one process share the stage's resources


def _resources_for(stage: Stage, run: RunDir, config: Config, config_key: str | None = None) -> Any:
    key = (stage.name, str(run.root), config_key or _config_key(config.to_dict()))
    with _RESOURCES_LOCK:
        if key not in _OPEN_RESOURCES:
            _OPEN_RESOURCES[key] = (stage, stage.open(run, config))
        return _OPEN_RESOURCES[key][1]


def close_open_resources() -> None:
    with _RESOURCES_LOCK:
        while _OPEN_RESOURCES:
            _, (stage, resources) = _OPEN_RESOURCES.popitem()
            stage.close(resources)


def _config_key(config_dict: dict) -> str:
    return json.dumps(config_dict, sort_keys=True, default=str)


_TASK_CONFIGS: dict[str, Config] = {}  # by `_config_key`: every task of a stage carries the same dict


def _config_of(config_dict: dict, config_key: str) -> Config:
    """The task's (frozen) config, built once per process and config."""
    config = _TASK_CONFIGS.get(config_key)
    if config is None:
        if len(_TASK_CONFIGS) >= 8:
            _TASK_CONFIGS.clear()
        config = _TASK_CONFIGS[config_key] = config_from_dict(config_dict)
    return config


def execute_task(stage: Stage, run_root: str, config_dict: dict, task: Task) -> TaskSummary:
    """Run one task to completion, reusing whatever an earlier attempt finished."""
    run = RunDir(Path(run_root))
    config_key = _config_key(config_dict)
    config = _config_of(config_dict, config_key)
    store = TaskStore(run.task_dir(stage.name, task.name))
    reusable = store.reusable_records()
    records: list[Record] = []
    reused = 0
    resources = None
    for item in task.items:
        previous = reusable.get((item.asset_id, item.input_hash))
        if previous is not None:
            records.append(previous)
            reused += 1
            continue
        attempt = store.begin_attempt(item.asset_id)
        if attempt > stage.max_attempts(config):
            record = Record(
                item.asset_id, stage.name, "failed", reason="crashed:run",
                error=f"the run died {attempt - 1} times while this asset was in progress",
                input_hash=item.input_hash, attempt=attempt,
            )
        else:
            if resources is None:
                resources = _resources_for(stage, run, config, config_key)
            record = process_one(stage, item, run, config, resources)
            record.attempt = attempt
        store.journal(record)
        records.append(record)
    written = store.finish(task, records, stage.Details)
    return TaskSummary(task.name, dict(Counter(r.status for r in records)), reused, written)


def process_one(stage: Stage, item: WorkItem, run: RunDir, config: Config, resources: Any) -> Record:
    """One asset, one record, whatever happens inside the stage."""
    started = time.time()
    try:
        record = stage.process(item, run, config, resources)
    except AssetOutcome as outcome:
        record = Record(item.asset_id, stage.name, outcome.status, reason=outcome.reason,
                        error=outcome.message or None, input_hash=item.input_hash,
                        details=stage.failure_details(item))
    except Exception as exc:  # a bug of ours on one asset must not stop the run
        record = Record(item.asset_id, stage.name, "failed", reason=f"internal_error:{type(exc).__name__}",
                        error=f"{exc}\n{traceback.format_exc(limit=5)}", input_hash=item.input_hash,
                        details=stage.failure_details(item))
    record.input_hash = item.input_hash
    record.started_at = started
    if record.seconds is None:
        record.seconds = time.time() - started
    return record


def options_digest(options: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(options, sort_keys=True, default=str).encode()).hexdigest()[:16]


def require_upstream(run: RunDir, stage: str) -> None:
    """A stage before the stages it reads from is a user error naming the command to run first."""
    upstream = PIPELINE.get(stage, ())
    if not upstream or any(stage_has_run(run, name) for name in upstream):
        return
    # ingest also needs the files it registers
    first = " or ".join(f"`anymate-data {command_of(u)} {run.root}{' PATH...' if u == 'ingest' else ''}`"
                        for u in upstream)
    raise UserError(f"{command_of(stage)}: {run.root} has no {' or '.join(upstream)} records; run {first} first")


def stage_has_run(run: RunDir, stage: str) -> bool:
    """The stage started on this run (its stage.json is written first) or holds complete records."""
    return run.stage_json(stage).is_file() or any(run.tasks_dir(stage).glob("*/done.json"))


def stage_options(run: RunDir, stage: str) -> dict[str, Any]:
    """The options that shaped the stage's outputs (its stage.json); empty when it has not run."""
    path = run.stage_json(stage)
    return json.loads(path.read_text()).get("options", {}) if path.is_file() else {}


def prepare_stage(stage: Stage, run: RunDir, config: Config, force: bool) -> None:
    """Check the stage's options against its last run; --force redoes it (and what depends on it)."""
    options = stage.output_options(config)
    stage_json = run.stage_json(stage.name)
    if stage_json.is_file():
        previous = stage_options(run, stage.name)
        changed = sorted(k for k in set(options) | set(previous) if options.get(k) != previous.get(k))
        if changed and not force:
            later = downstream_of(stage.name)
            raise UserError(
                f"{stage.name} already ran with other options ({', '.join(changed)}); rerun with --force "
                f"to redo {stage.name}" + (f" and invalidate {', '.join(later)}" if later else "")
            )
        if changed or force:
            invalidate(run, [stage.name] + (downstream_of(stage.name) if changed else []))
    atomic_write_json(stage_json, {"stage": stage.name, "options": options, "digest": options_digest(options)})


def record_versions(stage: Stage, run: RunDir, records: list[Record]) -> None:
    """stage.json and run.json name the software that made the stage's outputs."""
    versions = stage.versions(records)
    meta = json.loads(run.stage_json(stage.name).read_text())
    meta["versions"] = {"anymate_data": __version__, **versions}
    atomic_write_json(run.stage_json(stage.name), meta)
    if versions:
        run.record_versions(versions)


def invalidate(run: RunDir, stages: list[str]) -> None:
    for name in stages:
        if run.stage_dir(name).exists():
            shutil.rmtree(run.stage_dir(name))


def plan_tasks(stage: Stage, run: RunDir, config: Config) -> tuple[list[Task], list[Task]]:
    """All tasks of the stage, and those not complete yet."""
    upstream = Upstream(run, stage.name)
    items = stage.work_items(run, config, upstream, stage.decide(run, config, upstream))
    tasks = make_tasks(stage.name, items, config.run.task_buckets)
    pending = [t for t in tasks if not TaskStore(run.task_dir(stage.name, t.name)).is_complete(t.digest)]
    pending.sort(key=lambda t: -sum(stage.cost(item) for item in t.items))  # stable: ties keep their order
    return tasks, pending


def complete_task_stores(run: RunDir, stage: str) -> list[TaskStore]:
    """The stores of the stage's complete tasks, in task order."""
    tasks_dir = run.tasks_dir(stage)
    if not tasks_dir.is_dir():
        return []
    stores = (TaskStore(p) for p in sorted(tasks_dir.iterdir()) if not p.name.startswith("."))
    return [store for store in stores if store.is_complete()]


def complete_record_files(run: RunDir, stage: str) -> list[Path]:
    """The records files of the stage's complete tasks, in task order."""
    return [store.records_path for store in complete_task_stores(run, stage)]


def read_stage_records(run: RunDir, stage: str, known: Mapping[str, list[Record]] | None = None) -> list[Record]:
    """Records of the stage's complete tasks, one per asset (the first task's), sorted by asset id.

    `known`: {task name: its records as written} for tasks whose records are in memory
    (those an executor just ran: `TaskSummary.records`); their files are not read again.
    """
    from anymate_data.run.records import read_records

    known = known or {}
    by_id: dict[str, Record] = {}
    for store in complete_task_stores(run, stage):
        records = known.get(store.dir.name)
        for record in read_records(store.records_path) if records is None else records:
            by_id.setdefault(record.asset_id, record)
    return [by_id[k] for k in sorted(by_id)]


class Upstream:
    """The records of a stage's input stages (`PIPELINE`), as the engine hands them to the stage; and,
    by name, those of any stage it depends on through them (`of`: shard reads the rig's path from
    extract's record, since each stage's `output` is its own)."""

    def __init__(self, run: RunDir, stage: str):
        self.run = run
        self.stage = stage
        self.stages = PIPELINE.get(stage, ())

    def records(self) -> list[Record]:
        """Every record of the input stages, one per asset (the first input stage's when several have
        one), sorted by asset id."""
        return first_per_asset(self.run, self.stages)

    def ok(self) -> list[Record]:
        """The ok records of the input stages, one per asset, sorted by asset id."""
        return first_per_asset(self.run, self.stages, ok_only=True)

    def of(self, stage: str) -> dict[str, Record]:
        """{asset id: its ok record} of `stage`, one the stage depends on (directly or not)."""
        if stage not in upstream_of(self.stage):
            raise ValueError(f"{self.stage} does not depend on {stage}")
        return {r.asset_id: r for r in first_per_asset(self.run, (stage,), ok_only=True)}


def first_per_asset(run: RunDir, stages: tuple[str, ...], ok_only: bool = False) -> list[Record]:
    """One record per asset from `stages` (the first stage's that has one; ok records only with
    `ok_only`), sorted by asset id."""
    found: dict[str, Record] = {}
    for name in stages:
        for record in read_stage_records(run, name):
            if not ok_only or record.status == "ok":
                found.setdefault(record.asset_id, record)
    return [found[k] for k in sorted(found)]


@dataclasses.dataclass
class StageResult:
    stage: str
    tasks: int
    tasks_run: int
    assets: int
    counts: dict[str, int]
    reasons: dict[str, int]

    def line(self) -> str:
        counts = ", ".join(f"{self.counts.get(k, 0)} {k}" for k in ("ok", "dropped", "failed"))
        skipped = self.tasks - self.tasks_run
        resumed = f" ({skipped} of {self.tasks} tasks already complete)" if skipped else ""
        return f"{self.stage}: {self.assets} assets: {counts}{resumed}"


def run_stage(stage: Stage, run: RunDir, config: Config, force: bool = False, quiet: bool = False) -> StageResult:
    """Check the stage's options, plan its tasks, have the configured executor run the pending ones,
    finalize, and summarize the stage's records."""
    require_upstream(run, stage.name)
    prepare_stage(stage, run, config, force)
    if stage.waits_on_workers and config.run.executor != "ray":  # on Ray they start in its workers
        stage.prestart(_resources_for(stage, run, config))
    try:
        tasks, pending = plan_tasks(stage, run, config)
    except BaseException:
        close_open_resources()
        raise
    if config.run.executor == "ray":
        from anymate_data.executors.ray import run_tasks_ray

        summaries = run_tasks_ray(stage, run, config, pending, quiet=quiet)
    else:
        from anymate_data.executors.local import run_tasks_local

        summaries = run_tasks_local(stage, run, config, pending, quiet=quiet)
    stage.finalize(run, config, Upstream(run, stage.name))
    records = read_stage_records(run, stage.name, known={s.task: s.records for s in summaries})
    record_versions(stage, run, records)
    wanted = {item.asset_id for task in tasks for item in task.items}
    records = [r for r in records if r.asset_id in wanted]
    return StageResult(
        stage=stage.name,
        tasks=len(tasks),
        tasks_run=len(pending),
        assets=len(records),
        counts=dict(Counter(r.status for r in records)),
        reasons=dict(Counter(r.reason for r in records if r.reason)),
    )
