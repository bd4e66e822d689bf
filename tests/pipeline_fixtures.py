"""A run directory whose extract stage holds rigs built in code, written through the real task store.

Lets measure / filter / shard / validate be tested end to end without Blender.
"""

from __future__ import annotations

import numpy as np

from anymate_data.config import Config
from anymate_data.rig import write_rig
from anymate_data.run.layout import RunDir
from anymate_data.run.records import Record
from anymate_data.run.tasks import TaskStore, make_tasks, WorkItem
from anymate_data.run.atomic import atomic_write_json
from anymate_data.run.engine import read_stage_records, run_stage  # noqa: F401  (re-exported for tests)
from anymate_data.stages.extract import ExtractDetails
from anymate_data.stages.ingest import IngestDetails
from rigs import chain_rig


def asset_id(name: str) -> str:
    import hashlib

    return hashlib.sha256(name.encode()).hexdigest()


def write_extracted(run: RunDir, rigs: dict[str, object], source: str = "synth", config: Config | None = None,
                    lbs_mismatch: tuple[str, ...] = ()) -> dict:
    """Write each rig as extract's output and its ok record, after an ok ingest record that says where the
    asset came from (provenance is written once, by the registering stage); returns {name: asset id}.
    The rigs named in `lbs_mismatch` failed extract's fidelity check."""
    config = config or Config()
    ids = {name: asset_id(name) for name in rigs}
    registered = {ids[name]: Record(ids[name], "ingest", "ok", input_hash=ids[name],
                                    details=IngestDetails(source=source, license="CC0-1.0", file=name))
                  for name in rigs}
    records = {}
    for name, rig in rigs.items():
        out = run.output_path("extract", ids[name], ".npz")
        data = write_rig(out, rig)
        import hashlib

        records[ids[name]] = Record(ids[name], "extract", "ok", input_hash=ids[name], output=run.relative(out),
                                    output_hash=hashlib.sha256(data).hexdigest(),
                                    details=ExtractDetails(lbs_mismatch=name in lbs_mismatch))
    items = [WorkItem(i, i) for i in records]
    for stage, written, details in (("ingest", registered, IngestDetails), ("extract", records, ExtractDetails)):
        for task in make_tasks(stage, items, config.run.task_buckets):
            TaskStore(run.task_dir(stage, task.name)).finish(task, [written[i.asset_id] for i in task.items], details)
    atomic_write_json(run.run_json, {"config": config.to_dict()})
    return ids


def sharded_chains(root, bones: range, config: Config) -> RunDir:
    """A run of clean chain rigs with these bone counts, through measure, filter and shard."""
    from anymate_data.stages.filter import FilterStage
    from anymate_data.stages.measure import MeasureStage
    from anymate_data.stages.shard import ShardStage

    run = RunDir(root)
    write_extracted(run, {f"a{n}": chain_rig(n_bones=n, seed=n) for n in bones}, config=config)
    for stage in (MeasureStage(), FilterStage(), ShardStage()):
        run_stage(stage, run, config, quiet=True)
    return run


def planted_rigs() -> dict[str, object]:
    """Clean chains of 9..20 bones plus one rig per planted case, with the reason filter must give."""
    rigs = {f"clean_{n:02d}": chain_rig(n_bones=n, seed=n) for n in range(9, 21)}
    rigs["too_few_bones"] = chain_rig(n_bones=5)
    rigs["too_many_bones"] = chain_rig(n_bones=70, n_rings=80)
    outside = chain_rig(n_bones=12, seed=3)
    outside.vertices = outside.vertices * np.float32([1, 1, 0.2])  # mesh covers a fifth of the skeleton
    rigs["skeleton_outside"] = outside
    unweighted = chain_rig(n_bones=12, seed=4)
    keep = np.arange(unweighted.n_vertices) % 3 != 0  # a third of the vertices lose their weights
    dense = unweighted.dense_weights() * keep[:, None]
    rows, cols = np.nonzero(dense)
    unweighted.weight_indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=unweighted.n_vertices))])
    unweighted.weight_bones, unweighted.weight_values = cols.astype(np.int32), dense[rows, cols]
    rigs["unweighted_vertices"] = unweighted
    rigs["duplicate_skeleton"] = chain_rig(n_bones=15, seed=15, n_rings=40, ring_vertices=16)  # clean_15's skeleton
    return rigs
