"""extract with the Ray executor: 1 Ray worker against 2, and Ray against the local executor.

The asset sets of the extract benchmark (the real assets of ../shared/assets/real when present, and
synthetic assets), each ingested once into a run directory of its own. Each repeat runs, back to back:

* **local, 1 worker**: ``run_stage(ExtractStage(), run, config(workers=1), force=True)``, as in
  bench_extract (the baseline of ``extract_ray_vs_local_1_worker``);
* **Ray, 1 worker** and **Ray, 2 workers**: a fresh local Ray cluster each, started the way the
  executor starts one when no address is given (``executors.ray.connect``: ``ray.init(num_cpus=workers)``),
  timed on its own; then the same ``run_stage`` with ``executor = "ray"`` (**cold**: the Ray worker
  processes and their Blender workers start inside it), then twice more on the same cluster (**warm**,
  the mean of the two: Ray keeps its worker processes and each keeps its Blender worker, so this is
  the steady state);
  then ``ray.shutdown()``, and a wait until the Blender workers of that cluster have exited. The
  two-worker speedup is the warm runs' (start-up excluded); cold - warm is the start-up, reported on
  its own, and the cold runs' ratio too;
* in full mode, **Ray on every third file** of the set, 1 and 2 workers, cold, a fresh cluster each:
  with the full set's times this gives the marginal speedup ``(T1(n) - T1(k)) / (T2(n) - T2(k))``, as
  bench_extract computes it.

Ratios are computed per repeat from these side-by-side runs.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from benchmarks.bench_extract import SUBSET_FRACTION, _mean_run, _ours
from benchmarks.common import (
    BLENDER_WORKER_MODULE,
    WORK,
    Sizes,
    bench_config,
    extract_sets,
    figure,
    ingested_run,
    ingested_sources,
    merge_set_figures,
    ratios,
    say,
    tree_processes,
)

# How long to wait after ray.shutdown() for the Blender workers of the cluster to exit.
LEFTOVER_WAIT_S = 30.0


def _blender_workers() -> set[int]:
    """Pids of the Blender workers in this process's tree (under the Ray workers of a local cluster)."""
    found = set()
    for stat in tree_processes(os.getpid()):
        try:
            if BLENDER_WORKER_MODULE.encode() in Path(f"/proc/{stat.pid}/cmdline").read_bytes():
                found.add(stat.pid)
        except OSError:
            continue
    return found


def _alive(pids: set[int]) -> set[int]:
    return {pid for pid in pids if Path(f"/proc/{pid}").exists()}


def _on_cluster(run, workers: int, warm: bool) -> dict:
    """A fresh local Ray cluster with `workers` CPUs, the extract stage on it cold (and warm), shutdown."""
    import ray

    from anymate_data.executors.ray import connect

    if ray.is_initialized():
        ray.shutdown()
    config = bench_config(workers, run={"executor": "ray", "ray_address": None})
    started = time.perf_counter()
    connect(config)
    out = {"cluster_start_s": time.perf_counter() - started}
    blender = set()
    try:
        out["cold"] = _ours(run, workers, config=config)
        blender = _blender_workers()
        out["blender_workers_cold"] = len(blender)
        if warm:
            # Twice, as one: the mean of two back-to-back runs is steadier on a machine whose speed
            # changes within seconds.
            out["warm"] = _mean_run(_ours(run, workers, config=config), _ours(run, workers, config=config))
            after = _blender_workers()
            out["blender_workers_warm"] = len(after)
            out["blender_workers_reused"] = len(after & blender)  # the warm run's workers kept from the cold one
            blender |= after
    finally:
        started = time.perf_counter()
        ray.shutdown()
        out["shutdown_s"] = time.perf_counter() - started
        started = time.perf_counter()
        while _alive(blender) and time.perf_counter() - started < LEFTOVER_WAIT_S:
            time.sleep(0.1)
        out["blender_workers_exit_wait_s"] = time.perf_counter() - started
        out["blender_workers_left"] = len(_alive(blender))
    return out


def measure_set(name: str, files: list[Path], repeats: int, marginal: bool) -> dict:
    say(f"  ray/{name}: {len(files)} assets, {repeats} repeats")
    run = ingested_run(WORK / f"extract-ray-{name}", files, source=name, config=bench_config(1))
    n = len(ingested_sources(run))
    subset_files = files[::SUBSET_FRACTION]
    small = (
        ingested_run(WORK / f"extract-ray-{name}-subset", subset_files, source=name, config=bench_config(1))
        if marginal
        else None
    )
    subset = len(ingested_sources(small)) if small else 0
    local, r1, r2, r1_small, r2_small = [], [], [], [], []
    for r in range(repeats):
        local.append(_ours(run, 1))
        r1.append(_on_cluster(run, 1, warm=True))
        r2.append(_on_cluster(run, 2, warm=True))
        if small:
            r1_small.append(_on_cluster(small, 1, warm=False))
            r2_small.append(_on_cluster(small, 2, warm=False))
        say(
            f"    repeat {r + 1}: local 1w {local[-1]['wall_s']:.1f} s; ray 1w cluster {r1[-1]['cluster_start_s']:.1f} s"
            f" + cold {r1[-1]['cold']['wall_s']:.1f} s, warm {r1[-1]['warm']['wall_s']:.1f} s; ray 2w cluster "
            f"{r2[-1]['cluster_start_s']:.1f} s + cold {r2[-1]['cold']['wall_s']:.1f} s, warm "
            f"{r2[-1]['warm']['wall_s']:.1f} s"
        )
    t1, t2 = [x["cold"]["wall_s"] for x in r1], [x["cold"]["wall_s"] for x in r2]
    t1w, t2w = [x["warm"]["wall_s"] for x in r1], [x["warm"]["wall_s"] for x in r2]
    figures = {
        # The warm runs: the Ray workers and their Blender workers already started (the start-up,
        # cold - warm, is reported below), as the target asks.
        "extract_ray_2_workers_speedup": figure(ratios(t1w, t2w), "ratio", assets=name),
        "extract_ray_2_workers_speedup_with_startup": figure(ratios(t1, t2), "ratio", assets=name),
        "extract_ray_assets_per_s_1_worker": figure([n / t for t in t1], "assets/s", assets=name),
        "extract_ray_assets_per_s_2_workers": figure([n / t for t in t2], "assets/s", assets=name),
        "extract_ray_assets_per_s_1_worker_warm": figure([n / t for t in t1w], "assets/s", assets=name),
        "extract_ray_assets_per_s_2_workers_warm": figure([n / t for t in t2w], "assets/s", assets=name),
        "extract_ray_vs_local_1_worker": figure(ratios(t1, [x["wall_s"] for x in local]), "ratio", assets=name),
        "extract_ray_vs_local_1_worker_warm": figure(ratios(t1w, [x["wall_s"] for x in local]), "ratio", assets=name),
        # What `anymate-data extract --executor ray --workers 1` costs against the local executor.
        "extract_ray_vs_local_1_worker_with_cluster_start": figure(
            ratios([x["cluster_start_s"] + t for x, t in zip(r1, t1)], [x["wall_s"] for x in local]),
            "ratio",
            assets=name,
        ),
        "extract_ray_cluster_start_seconds_1_worker": figure([x["cluster_start_s"] for x in r1], "s", assets=name),
        "extract_ray_cluster_start_seconds_2_workers": figure([x["cluster_start_s"] for x in r2], "s", assets=name),
        # Cold minus warm: starting the Ray worker process and its Blender worker, inside the stage.
        "extract_ray_worker_startup_seconds_1_worker": figure([a - b for a, b in zip(t1, t1w)], "s", assets=name),
        "extract_ray_worker_startup_seconds_2_workers": figure([a - b for a, b in zip(t2, t2w)], "s", assets=name),
    }
    if small:
        figures["extract_ray_2_workers_speedup_marginal"] = figure(
            ratios(
                [a - b["cold"]["wall_s"] for a, b in zip(t1, r1_small)],
                [a - b["cold"]["wall_s"] for a, b in zip(t2, r2_small)],
            ),
            "ratio",
            assets=name,
            sizes=[subset, n],
        )
    return {
        "assets": n,
        "outcomes": r1[-1]["warm"]["counts"],
        "figures": figures,
        "raw": {
            "local_1_worker": local,
            "ray_1_worker": r1,
            "ray_2_workers": r2,
            "ray_1_worker_subset": r1_small,
            "ray_2_workers_subset": r2_small,
            "subset_assets": subset,
        },
        "run": str(run.root),
    }


def run(sizes: Sizes | None = None) -> dict:
    try:
        import ray
    except ImportError as exc:  # the `ray` extra (make setup installs it)
        return {"skipped": f"ray not importable: {exc}", "figures": {}}

    sizes = sizes or Sizes()
    repeats = sizes.pick(3, 1)  # every repeat starts 4 clusters per set: ~7 min in all
    sets = extract_sets(sizes)
    # A RAY_ADDRESS in the environment would make ray.init join that cluster: this benchmark starts its own.
    ray_address = os.environ.pop("RAY_ADDRESS", None)
    try:
        results = {name: measure_set(name, files, repeats, marginal=not sizes.quick) for name, files in sets.items()}
    finally:
        if ray.is_initialized():
            ray.shutdown()
        if ray_address is not None:
            os.environ["RAY_ADDRESS"] = ray_address
    figures, headline = merge_set_figures(results)
    return {
        "figures": figures,
        "headline_assets": headline,
        "sets": results,
        "ray_version": ray.__version__,
        "real_assets_present": "real" in sets,
    }


if __name__ == "__main__":
    print(json.dumps(run(Sizes(quick="--quick" in sys.argv)), indent=2, default=str))
