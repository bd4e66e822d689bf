"""extract: our stage against Blender's importer alone, and against one Blender process per asset.

For each asset set (the real assets of ../shared/assets/real when present, and synthetic assets), the
files are ingested once into a run directory; every method then reads the same registered copies.
Each repeat runs, back to back:

* **ours, 1 worker**: ``run_stage(ExtractStage(), run, config(workers=1), force=True)``: the real stage
  (task planning, the executor, one persistent Blender worker started by the supervisor, checks,
  import, scene -> rig, LBS fidelity check, rig written, records and markers), wall clock;
* **ours, 2 workers**: the same with ``workers=2`` (two Blender workers, each on a CPU of its own);
* **floor**: ``python -m benchmarks.blender_floor FILE...``: one process that imports bpy once and
  does only ``read_factory_settings(use_empty=True)`` + the importer call per file (same importer
  options as ours), wall clock from process start to exit;
* **process per asset** (fewer repeats, it is slow): the same script once per file, a fresh Python +
  bpy every time (the paper's way), summed wall clock;
* **ours on every third file** of the set, 1 and 2 workers: with the full set's times this gives the
  per-asset (marginal) cost, start-up cancelled out: ``(T1(n) - T1(k)) / (T2(n) - T2(k))``.

Each of our runs is split into its start-up (planning, and a first Blender worker starting: the same
whatever the number of assets) and the work after it; the two-worker speedup is that of the work, and
the start-up is reported on its own (and the whole wall clock's ratio too). Ratios are computed per
repeat from these side-by-side runs. Our stage runs twice per repeat and worker count, in the order
1 worker, 2 workers, floor, 2 workers, 1 worker, and each of its times is the mean of its two runs:
a machine whose speed drifts steadily during a repeat then shifts neither the two-worker ratio nor
the floor ratio (the host of a shared machine changes speed within seconds).
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

from benchmarks.common import (REPO, WORK, Sizes, bench_config, extract_sets, figure, ingested_run, ingested_sources,
                               merge_set_figures, ratios, say)

# A run directory with every SUBSET_FRACTION-th file of each set is extracted too (1 and 2 workers).
SUBSET_FRACTION = 3


@contextlib.contextmanager
def worker_ready_times() -> Iterator[list[float]]:
    """The `perf_counter` times at which Blender workers started in this process answered their first
    ping (started by the local executor; Ray's workers start in other processes and are not seen)."""
    from anymate_data.workers.pool import BlenderWorker

    ready: list[float] = []
    start = BlenderWorker.start

    def timed_start(worker):
        started = start(worker)
        ready.append(time.perf_counter())
        return started

    BlenderWorker.start = timed_start
    try:
        yield ready
    finally:
        BlenderWorker.start = start


def _ours(run, workers: int, config=None) -> dict:
    """The extract stage on `run`, timed; `config` (default: `bench_config(workers)`) picks the executor.

    `startup_s` is the stage's start-up (planning, and the first Blender worker starting) when the
    local executor ran it: from the call until a first worker was ready; `work_s` the rest of the wall
    clock. With two workers both start at once, so the second one's lag is in `work_s`.
    """
    from anymate_data.run.engine import run_stage
    from anymate_data.run.engine import read_stage_records
    from anymate_data.stages.extract import ExtractStage

    config = config or bench_config(workers)
    with worker_ready_times() as ready:
        started = time.perf_counter()
        result = run_stage(ExtractStage(), run, config, force=True, quiet=True)
        wall = time.perf_counter() - started
    startup = min(ready) - started if ready else None
    records = read_stage_records(run, "extract")
    expected = len(ingested_sources(run))
    if result.assets != expected or len(records) != expected or not expected:
        raise RuntimeError(f"extract in {run.root} handled {result.assets} of {expected} registered assets")
    return {
        "wall_s": wall,
        "startup_s": startup,
        "work_s": wall - startup if startup is not None else None,
        "assets": result.assets,
        "counts": result.counts,
        "job_s": sum(r.seconds or 0.0 for r in records),  # supervisor's request-to-reply time per asset
        # Inside the worker, per asset: our import (reset + checks + importer), scene -> rig, LBS check.
        **{f"own_{key}": sum(r.timings.get(key, 0.0) for r in records) for key in ("import_s", "extract_s", "fidelity_s")},
    }


def _mean_run(a: dict, b: dict) -> dict:
    """Two runs of the same configuration as one: the mean of each time, the rest of the first."""
    return {**a, **{k: (a[k] + b[k]) / 2 for k in a if k.endswith("_s") and a[k] is not None and b[k] is not None},
            "runs": 2}


def _floor_command(files: list[Path], out: Path) -> list[str]:
    return [sys.executable, "-m", "benchmarks.blender_floor", "--out", str(out), *map(str, files)]


def _floor(files: list[Path]) -> dict:
    missing = [f for f in files if not f.is_file()]
    if missing:
        raise RuntimeError(f"{len(missing)} source files are gone, e.g. {missing[0]}")
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "floor.json"
        started = time.perf_counter()
        subprocess.run(_floor_command(files, out), cwd=REPO, check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wall = time.perf_counter() - started
        result = json.loads(out.read_text())
    return {"wall_s": wall, "loop_s": result["loop_s"], "import_bpy_s": result["import_bpy_s"],
            "errors": sum(1 for o in result["outcomes"] if any(str(x).startswith("error") for x in o))}


def _process_per_asset(files: list[Path]) -> dict:
    total = 0.0
    with tempfile.TemporaryDirectory() as folder:
        for i, path in enumerate(files):
            started = time.perf_counter()
            subprocess.run(_floor_command([path], Path(folder) / f"{i}.json"), cwd=REPO, check=True,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            total += time.perf_counter() - started
    return {"wall_s": total}


def measure_set(name: str, files: list[Path], repeats: int, per_asset_process_repeats: int) -> dict:
    say(f"  extract/{name}: {len(files)} assets, {repeats} repeats")
    run = ingested_run(WORK / f"extract-{name}", files, source=name, config=bench_config(1))
    sources = ingested_sources(run)
    # Extract time at two sizes gives the per-asset (marginal) cost, start-up costs cancelled out.
    subset_files = files[::SUBSET_FRACTION]  # every third file: a sample of the set, not its first part
    subset = len(subset_files)
    small = ingested_run(WORK / f"extract-{name}-subset", subset_files, source=name, config=bench_config(1))
    _floor(sources[:1])  # warm-up: Blender's libraries into the page cache, for every method alike
    w1, w2, floor, per_process, w1_small, w2_small = [], [], [], [], [], []
    for r in range(repeats):
        # 1 worker, 2 workers, the floor, 2 workers, 1 worker: each pair is centred on the floor, so a
        # machine that drifts steadily faster or slower shifts neither ratio.
        first_w1, first_w2 = _ours(run, 1), _ours(run, 2)
        floor.append(_floor(sources))
        w2.append(_mean_run(first_w2, _ours(run, 2)))
        w1.append(_mean_run(first_w1, _ours(run, 1)))
        w1_small.append(_ours(small, 1))
        w2_small.append(_ours(small, 2))
        if r < per_asset_process_repeats:
            per_process.append(_process_per_asset(sources))
        say(f"    repeat {r + 1}: ours 1w {w1[-1]['wall_s']:.1f} s, 2w {w2[-1]['wall_s']:.1f} s, floor "
            f"{floor[-1]['wall_s']:.1f} s" + (f", process/asset {per_process[-1]['wall_s']:.1f} s" if r < per_asset_process_repeats else ""))
    # Leave a 1-worker extraction in place: filter and shard benchmarks read these rigs.
    w1.append(_ours(run, 1))
    n = len(sources)
    pairs = len(per_process)
    figures = {
        "extract_vs_floor": figure(ratios([x["wall_s"] for x in w1[:repeats]], [x["wall_s"] for x in floor]), "ratio",
                                   assets=name),
        "extract_vs_floor_per_asset": figure(ratios([x["job_s"] for x in w1[:repeats]], [x["loop_s"] for x in floor]),
                                             "ratio", assets=name),
        "extract_vs_process_per_asset": figure(ratios([x["wall_s"] for x in w1[:pairs]],
                                                      [x["wall_s"] for x in per_process]), "ratio", assets=name),
        "process_per_asset_vs_floor": figure(ratios([x["wall_s"] for x in per_process],
                                                    [x["loop_s"] for x in floor[:pairs]]), "ratio", assets=name),
        # The stage's work after its start-up (reported below), as the target asks.
        "extract_2_workers_speedup": figure(ratios([x["work_s"] for x in w1[:repeats]], [x["work_s"] for x in w2]),
                                            "ratio", assets=name),
        "extract_2_workers_speedup_with_startup": figure(
            ratios([x["wall_s"] for x in w1[:repeats]], [x["wall_s"] for x in w2]), "ratio", assets=name),
        "extract_startup_seconds_1_worker": figure([x["startup_s"] for x in w1[:repeats]], "s", assets=name),
        "extract_startup_seconds_2_workers": figure([x["startup_s"] for x in w2], "s", assets=name),
        # (T1(n) - T1(k)) / (T2(n) - T2(k)): the speedup on the assets beyond the first k, start-up excluded.
        "extract_2_workers_speedup_marginal": figure(
            ratios([a["wall_s"] - b["wall_s"] for a, b in zip(w1[:repeats], w1_small)],
                   [a["wall_s"] - b["wall_s"] for a, b in zip(w2, w2_small)]), "ratio", assets=name,
            sizes=[subset, n]),
        "extract_own_import_vs_floor_per_asset": figure(
            ratios([x["own_import_s"] for x in w1[:repeats]], [x["loop_s"] for x in floor]), "ratio", assets=name),
        "extract_assets_per_s_1_worker": figure([n / x["wall_s"] for x in w1[:repeats]], "assets/s", assets=name),
        "extract_assets_per_s_2_workers": figure([n / x["wall_s"] for x in w2], "assets/s", assets=name),
        "floor_seconds_per_asset": figure([x["loop_s"] / n for x in floor], "s", assets=name),
        "extract_seconds_per_asset_job": figure([x["job_s"] / n for x in w1[:repeats]], "s", assets=name),
    }
    return {
        "assets": n,
        "outcomes": w1[-1]["counts"],
        "floor_import_errors": floor[-1]["errors"],
        "figures": figures,
        "job_breakdown_s": {k: w1[-1][k] for k in ("job_s", "own_import_s", "own_extract_s", "own_fidelity_s")},
        "raw": {"ours_1_worker": w1, "ours_2_workers": w2, "floor": floor, "process_per_asset": per_process,
                "ours_1_worker_subset": w1_small, "ours_2_workers_subset": w2_small, "subset_assets": subset},
        "run": str(run.root),
    }


def run(sizes: Sizes | None = None) -> dict:
    sizes = sizes or Sizes()
    # 5: the two-worker and floor ratios swing by 10-15% between repeats on a shared 2-core machine.
    repeats = sizes.pick(5, 1)
    per_process_repeats = sizes.pick(2, 1)
    sets = extract_sets(sizes)
    results = {name: measure_set(name, files, repeats, per_process_repeats) for name, files in sets.items()}
    figures, headline = merge_set_figures(results)
    return {"figures": figures, "headline_assets": headline, "sets": results, "real_assets_present": "real" in sets}


if __name__ == "__main__":
    print(json.dumps(run(Sizes(quick="--quick" in sys.argv)), indent=2, default=str))
