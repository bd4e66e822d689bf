"""extract: Blender workers turn each registered source file into a rig record (anymate_data/rig.py).

The executor's threads (processes on Ray) share `run.workers` persistent Blender workers
(anymate_data/workers/pool.py), each of which imports bpy once and handles many assets (on the local
executor the first one starts while the engine lists the work); the supervisor enforces the
per-asset timeout and the worker's memory cap and replaces a worker that crashes. The rig is written
by the worker itself, atomically, to `stages/extract/outputs/<id[:2]>/<id>.npz`.

With `extract.prescreen` (default on) the supervisor first asks `anymate_data.formats.prescreen`
whether the file certainly holds no skin; when it says so, and the pre-import checks that Blender's
path runs first (anymate_data.formats.prepare) pass, the asset ends `dropped` with the reason and
message Blender's path gives, `prescreen` true and the pre-screen's own words in `prescreen_detail`,
and no worker sees it. The option is not one of the output options: it changes no outcome and no rig,
only how fast an unrigged file ends.

Record details (`ExtractStage.Details`), from the worker's summary:

| field | type | meaning |
|---|---|---|
| blender_version | str | the Blender that imported the file |
| counts | `Counts` | vertices, faces, bones (after pruning), bones_before_pruning, actions, keyframes, meshes_merged, loose_parts_dropped, unweighted_vertices, poses_left_out_for_shape_keys, armatures |
| fidelity | `Fidelity` | the LBS check: checked, max and p99 (of the bbox diagonal), the checked frames (action, frame, max, p99), why not checked |
| lbs_mismatch | bool | the LBS check's max error is above `extract.fidelity_tolerance` (filter drops the asset) |
| warnings | list[str] | what the import noticed and the rig keeps (e.g. `weights_not_normalized`, `shape_key_motion`) |
| prescreen, prescreen_detail | bool, str | the pre-screen dropped the file, and why |
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

from anymate_data.config import Config
from anymate_data.run.layout import RunDir
from anymate_data.rig import RIG_FORMAT_VERSION
from anymate_data.run.records import MAX_ERROR_CHARS, Record, details_from_dict
from anymate_data.run.tasks import WorkItem
from anymate_data.run.engine import Stage, Upstream

@dataclasses.dataclass(frozen=True)
class Counts:
    vertices: int
    faces: int
    bones: int
    bones_before_pruning: int
    actions: int
    keyframes: int
    meshes_merged: int
    loose_parts_dropped: int
    unweighted_vertices: int
    poses_left_out_for_shape_keys: int
    armatures: int


@dataclasses.dataclass(frozen=True)
class CheckedFrame:
    action: str
    frame: float
    max: float
    p99: float


@dataclasses.dataclass(frozen=True)
class Fidelity:
    checked: bool
    frames: list[CheckedFrame]
    max: float | None
    p99: float | None
    reason: str | None = None  # why it was not checked


@dataclasses.dataclass(frozen=True)
class ExtractDetails:
    blender_version: str | None = None
    counts: Counts | None = None
    fidelity: Fidelity | None = None
    lbs_mismatch: bool = False
    warnings: list[str] = dataclasses.field(default_factory=list)
    prescreen: bool = False
    prescreen_detail: str | None = None


# Result keys of the worker's extract handler that go into the record's details.
DETAIL_KEYS = ("blender_version", "counts", "fidelity", "lbs_mismatch", "warnings")


def worker_config(config: Config):
    from anymate_data.workers.pool import WorkerConfig

    return WorkerConfig(
        timeout_s=config.extract.timeout_s,
        memory_limit_mb=config.extract.memory_limit_mb,
        recycle_after=config.extract.recycle_after,
        # Each Blender worker on a CPU of its own, whichever supervisor started it (the local
        # executor's threads or a Ray worker process): the claims are the machine's.
        pin_cpus=True,
        preload=("extract",),
    )


class ExtractStage(Stage):
    name = "extract"
    Details = ExtractDetails
    waits_on_workers = True  # the work is in Blender processes; threads here only supervise them

    def output_options(self, config: Config) -> dict:
        return {"fidelity_tolerance": config.extract.fidelity_tolerance,
                "fidelity_frames": config.extract.fidelity_frames,
                "max_keyframes_per_action": config.extract.max_keyframes_per_action,
                "rig_format_version": RIG_FORMAT_VERSION}

    def work_items(self, run: RunDir, config: Config, upstream: Upstream, decided: None) -> list[WorkItem]:
        items = []
        for record in upstream.ok():
            payload = {"source": record.output, "size_bytes": _size(run.absolute(record.output))}
            items.append(WorkItem(record.asset_id, record.output_hash or record.asset_id, payload))
        return items

    def cost(self, item: WorkItem) -> float:
        return float(item.payload.get("size_bytes", 0))  # import time grows with the file

    def versions(self, records: list[Record]) -> dict[str, str]:
        # From the records, so that no worker is started for it.
        found = {(r.details or {}).get("blender_version") for r in records} - {None}
        return {"blender": ", ".join(sorted(found))} if found else {}

    def open(self, run: RunDir, config: Config):
        from anymate_data.workers.pool import WorkerPool

        # One Blender worker per executor process on Ray; `run.workers` for the local executor, whose
        # threads (more than workers) share them.
        return WorkerPool(config.run.workers, worker_config(config))

    def close(self, pool) -> None:
        pool.close()

    def prestart(self, pool) -> None:
        pool.prestart()

    def process(self, item: WorkItem, run: RunDir, config: Config, pool) -> Record:
        source = run.absolute(item.payload["source"])
        out = run.output_path(self.name, item.asset_id, ".npz")
        log = run.log_path(self.name, item.asset_id)
        log.parent.mkdir(parents=True, exist_ok=True)
        log.unlink(missing_ok=True)
        if config.extract.prescreen:
            record = self.prescreened(item, run, source, out)
            if record is not None:
                return record
        params = {
            "path": str(source),
            "asset_root": str(Path(source).parent),
            "out": str(out),
            "fidelity_tolerance": config.extract.fidelity_tolerance,
            "fidelity_frames": config.extract.fidelity_frames,
            "max_keyframes_per_action": config.extract.max_keyframes_per_action,
        }
        job = pool.run("extract", params, str(log))
        details = details_from_dict(ExtractDetails, {k: job.result[k] for k in DETAIL_KEYS if k in (job.result or {})})
        ok = job.status == "ok"
        if job.error and len(job.error) > MAX_ERROR_CHARS:
            with open(log, "a", encoding="utf-8") as handle:  # the record keeps a cut; the log the whole
                handle.write(f"\n{job.reason}: {job.error}\n")
        if not ok:
            out.unlink(missing_ok=True)
        return Record(
            item.asset_id, self.name, job.status,
            reason=job.reason, error=job.error,
            output=run.relative(out) if ok else None,
            output_hash=(job.result or {}).get("output_sha256") if ok else None,
            seconds=job.seconds,
            details=details,
            timings=(job.result or {}).get("timings", {}),
            log=job.log_tail or None,
        )

    def prescreened(self, item: WorkItem, run: RunDir, source: Path, out: Path) -> Record | None:
        """The record of a file the pre-screen drops, or None to let Blender decide."""
        from anymate_data.errors import AssetOutcome
        from anymate_data.formats.prepare import prepare_import
        from anymate_data.formats.prescreen import prescreen

        started = time.perf_counter()
        verdict = prescreen(source, Path(source).parent)
        if verdict.reason is None:
            return None
        # Blender's path refuses some files before it imports them; those keep that path's outcome.
        with tempfile.TemporaryDirectory(prefix="anymate-prescreen-") as private:
            try:
                prepare_import(source, Path(source).parent, Path(private))
            except AssetOutcome:
                return None
        out.unlink(missing_ok=True)
        seconds = time.perf_counter() - started
        return Record(
            item.asset_id, self.name, "dropped",
            reason=verdict.reason, error=verdict.message,
            seconds=seconds,
            details=ExtractDetails(prescreen=True, prescreen_detail=verdict.detail),
            timings={"prescreen_s": seconds},
        )


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:  # gone since it was registered: the worker says so in the record
        return 0
