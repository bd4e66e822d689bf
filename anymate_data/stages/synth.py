"""synth: plan assets (pure, by seed), build and export each in a Blender worker, as a stage on the engine.

The `synth` command and a recipe's `[sources.synth]` write assets into a folder, not into a run: the
folder is then registered like any other (`ingest`, which gives each asset its id and provenance), so a
synthesized asset's id is the sha256 of its file, as everywhere. The engine runs this stage on a run
directory of the folder's own, `OUT/.run/` (hidden, so ingest never reads it): one work item per
planned asset, its id the spec's name, its input hash the spec's hash; the engine's tasks, journal,
completion markers, retries after a crash and executors are those of every stage. `finalize` writes
`OUT/synth_manifest.json` from the records: every asset with its spec's hash (the spec itself is
`plan_assets` of the same arguments), the files written and the counts a correct extractor must find.

Record details (`SynthStage.Details`): `files`, the files written (the main file first), and `expected`,
what a correct extractor finds in them (`Expected`, from anymate_data/synth/expected.py): `format`,
`plant`, `vertices`, `triangles`, `bones`, `deform_bones`, `unweighted_vertices`, `max_influences`,
`actions`, `action_names`, `keyframes_per_action`.

A rerun or a larger `--count` builds only what is missing. A build that failed is tried again by the
next call, and so is one whose files are gone: either gets a fresh input hash (a spec is ours to build,
so its failure is not an asset's final outcome). A seed gives the same bytes in every build: the
exporters' dates are fixed (blender/synth.py) and so is the workers' str hash, which the FBX exporter's
object ids and order follow.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import time
from pathlib import Path

from anymate_data.config import Config
from anymate_data.hashing import sha256_file
from anymate_data.run.atomic import atomic_write_json
from anymate_data.run.engine import Stage, Upstream, read_stage_records, run_stage
from anymate_data.run.layout import RunDir
from anymate_data.run.records import Record, details_from_dict
from anymate_data.run.tasks import WorkItem
from anymate_data.synth.expected import Expected

MANIFEST = "synth_manifest.json"
#: The engine's run directory inside the output folder.
ENGINE_DIR = ".run"
SYNTH_TIMEOUT_S = 300.0


@dataclasses.dataclass(frozen=True)
class SynthDetails:
    files: list[str] = dataclasses.field(default_factory=list)
    expected: Expected | None = None


def spec_hash(spec: dict) -> str:
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()


class SynthStage(Stage):
    name = "synth"
    Details = SynthDetails
    waits_on_workers = True  # the work is in Blender processes; threads here only supervise them

    def __init__(self, out: Path, count: int, seed: int, formats: tuple[str, ...], plants: dict[str, int]):
        self.out = Path(out).absolute()  # the Blender workers run in directories of their own
        self.count, self.seed, self.formats, self.plants = count, seed, tuple(formats), dict(plants)

    @functools.cached_property
    def specs(self) -> list[dict]:
        from anymate_data.synth.plan import plan_assets

        return [s.to_dict() for s in plan_assets(self.count, self.seed, formats=self.formats,
                                                 plants=self.plants or None)]

    def work_items(self, run: RunDir, config: Config, upstream: Upstream, decided: None) -> list[WorkItem]:
        previous = {r.asset_id: r for r in read_stage_records(run, self.name)}
        return [WorkItem(spec["name"], self.input_hash(spec, previous.get(spec["name"])), {"spec": spec})
                for spec in self.specs]

    def input_hash(self, spec: dict, record: Record | None) -> str:
        """The spec's hash; with a generation added when the build of the same spec is to be redone."""
        base = spec_hash(spec)
        if record is None or (record.input_hash or "").partition(":")[0] != base:
            return base
        if record.status == "ok" and all((self.out / f).is_file() for f in record.details.get("files", [])):
            return record.input_hash
        return f"{base}:{int(record.input_hash.partition(':')[2] or 0) + 1}"

    def open(self, run: RunDir, config: Config):
        from anymate_data.workers.pool import WorkerConfig, WorkerPool

        # A fixed str hash: the FBX exporter orders and names objects by hash() (blender/synth.py).
        return WorkerPool(config.run.workers, WorkerConfig(timeout_s=SYNTH_TIMEOUT_S, hash_seed=0))

    def close(self, pool) -> None:
        pool.close()

    def prestart(self, pool) -> None:
        pool.prestart()

    def process(self, item: WorkItem, run: RunDir, config: Config, pool) -> Record:
        log = run.log_path(self.name, item.asset_id)
        log.parent.mkdir(parents=True, exist_ok=True)
        job = pool.run("synth", {"spec": item.payload["spec"], "out_dir": str(self.out)}, str(log))
        if job.status != "ok":
            return Record(item.asset_id, self.name, job.status, reason=job.reason, error=job.error,
                          seconds=job.seconds, log=job.log_tail or None)
        files = job.result["files"]
        return Record(item.asset_id, self.name, "ok", output_hash=sha256_file(self.out / files[0]),
                      seconds=job.seconds,
                      details=details_from_dict(SynthDetails, {"files": files, "expected": job.result.get("expected")}))

    def finalize(self, run: RunDir, config: Config, upstream: Upstream) -> None:
        records = {r.asset_id: r for r in read_stage_records(run, self.name)}
        assets, failed = [], {}
        for spec in self.specs:
            record = records[spec["name"]]
            if record.status == "ok":
                assets.append({"name": spec["name"], "spec_hash": spec_hash(spec), "files": record.details["files"],
                               "expected": record.details["expected"], "plant": spec.get("plant"),
                               "duplicate_of": spec.get("duplicate_of"), "topology": spec.get("topology")})
            else:
                failed[spec["name"]] = f"{record.reason}: {record.error}"
        atomic_write_json(self.out / MANIFEST, {"count": self.count, "seed": self.seed, "formats": list(self.formats),
                                                "plants": self.plants, "assets": assets, "failed": failed})


def make_assets(out: Path, count: int, seed: int, formats: tuple[str, ...], plants: dict[str, int],
                config: Config | None = None, quiet: bool = False) -> dict:
    """Build the planned assets into `out` on the engine (``config``'s `[run]`: workers, executor,
    task buckets, retries); what the `synth` command prints."""
    stage = SynthStage(out, count, seed, formats, plants)
    stage.out.mkdir(parents=True, exist_ok=True)
    run = RunDir(stage.out / ENGINE_DIR)
    started = time.time()
    run_stage(stage, run, config or Config(), quiet=quiet)
    manifest = json.loads((stage.out / MANIFEST).read_text())
    built = sum(1 for r in read_stage_records(run, stage.name)
                if r.status == "ok" and (r.started_at or 0) >= started)
    return {"written": len(manifest["assets"]), "built": built, "failed": len(manifest["failed"]),
            "manifest": str(stage.out / MANIFEST), "errors": manifest["failed"]}
