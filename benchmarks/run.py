"""`make bench`: every benchmark, side by side with its naive baseline, into JSON and a Markdown summary.

    python -m benchmarks.run [--quick] [--only NAME ...] [--keep-work]

Benchmarks, in this order: fetch, extract, prescreen, filter, shard, pipeline, loader, ray (``benchmarks/bench_*.py``;
loader runs when ``benchmarks/bench_loader.py`` exists). A full run of all of them writes
``benchmarks/results/latest.json`` and ``latest.md``; ``--quick`` (small sizes, ~3 minutes, for
development) writes ``quick.json`` / ``quick.md``; ``--only`` writes ``partial.json`` / ``partial.md``,
so a partial or quick run never replaces the full results.

latest.json: one object; each figure key (``extract_vs_floor``, ``shard_vs_python_loop``, ...) holds
``{"median", "min", "max", "runs", "unit", "target", "met", ...}``; also ``machine``, ``versions``,
``date``, ``mode``, ``wall_seconds``, ``errors`` and ``details`` (what each benchmark measured, raw).
The exit code is 1 when a benchmark raised (its error is in ``errors``), 0 otherwise: a missed target
is a finding, not a failure.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

from benchmarks.common import BENCH, REPO, WORK, Sizes, TreeMemory, clean_work, figure, machine, say, versions

RESULTS = BENCH / "results"
BENCHMARKS = ("fetch", "extract", "prescreen", "filter", "shard", "pipeline", "loader", "ray")

# (comparison, threshold, the target as docs/TARGETS.md states it). Figures without an entry have no target.
TARGETS = {
    "fetch_select_seconds_10m_rows": ("<=", 20.0, "<= 20 s (candidates of 10M annotation rows, selected and written)"),
    "fetch_select_peak_rss_mb_10m_rows": ("<=", 1536.0, "<= 1.5 GB peak (the same, one process)"),
    "extract_vs_floor": ("<=", 1.25, "<= 1.25 (extraction costs at most 1.25x factory reset + import)"),
    "extract_vs_process_per_asset": ("<", 1.0, "< 1 (Blender started once per worker, not once per asset)"),
    "extract_prescreen_vs_import": ("<=", 0.05, "<= 0.05 (the pre-screen costs at most 5% of an import)"),
    "extract_2_workers_speedup": (">=", 1.7, ">= 1.7 (two workers on a 2-core machine, start-up apart)"),
    "extract_ray_2_workers_speedup": (">=", 1.7, ">= 1.7 (two workers on a 2-core machine, start-up apart)"),
    "shard_vs_python_loop": (">=", 30.0, ">= 30x faster than a per-point Python loop"),
    "shard_vs_extract_per_asset": ("<", 1.0, "< 1 (shard never the bottleneck next to extraction)"),
    "pipeline_time_ratio_10x": ("<=", 11.0, "~10 = linear (met: <= 11)"),
    "pipeline_peak_memory_ratio_10x": ("<=", 1.1, "<= 1.1 (10x assets raise peak memory by <= 10%)"),
    "loader_batch_vs_step": ("<", 1.0, "< 1 (a batch of 16 is ready faster than the model consumes it)"),
}
# Shown first in the summary, in this order (then every other figure, alphabetically).
HEADLINE = ("fetch_select_seconds_10m_rows", "fetch_select_peak_rss_mb_10m_rows", "fetch_select_vs_row_loop_1m_rows",
            "extract_vs_floor", "extract_vs_floor_per_asset", "extract_vs_process_per_asset",
            "extract_2_workers_speedup", "extract_2_workers_speedup_with_startup", "extract_startup_seconds_1_worker",
            "extract_startup_seconds_2_workers", "extract_2_workers_speedup_marginal", "extract_assets_per_s_1_worker", "extract_assets_per_s_2_workers",
            "filter_inside_seconds_per_asset", "filter_dedupe_seconds_at_scale", "shard_vs_python_loop",
            "sampling_vs_python_loop", "shard_vs_extract_per_asset", "shard_write_mb_per_s",
            "pipeline_time_ratio_10x", "pipeline_peak_memory_ratio_10x", "pipeline_largest_process_memory_ratio_10x",
            "loader_samples_per_s_workers_0", "model_step_seconds", "loader_batch_vs_step",
            "extract_ray_2_workers_speedup", "extract_ray_2_workers_speedup_with_startup",
            "extract_ray_worker_startup_seconds_1_worker", "extract_ray_worker_startup_seconds_2_workers",
            "extract_ray_2_workers_speedup_marginal", "extract_ray_vs_local_1_worker",
            "extract_ray_assets_per_s_1_worker", "extract_ray_assets_per_s_2_workers")


_LOADER_CHILD = "import json, sys; from benchmarks.bench_loader import run; print(json.dumps(run(**json.loads(sys.argv[1]))))"


def run_loader(sizes: Sizes) -> dict:
    """bench_loader.run() (written separately), repeated, each time in a child process whose whole tree's
    memory is polled (the loader's worker processes included); its numbers become figures."""
    try:
        loader = importlib.import_module("benchmarks.bench_loader")
    except ImportError as exc:
        return {"skipped": f"benchmarks/bench_loader.py not importable: {exc}", "figures": {}}
    parameters = inspect.signature(loader.run).parameters
    small = {"num_assets": 16, "loader_batches": 5, "model_steps": 2}
    kwargs = {k: v for k, v in small.items() if k in parameters} if sizes.quick else {}
    outputs, tree_peak_mb, largest_mb = [], [], []
    for _ in range(sizes.pick(3, 1)):
        with tempfile.TemporaryFile() as stderr:
            child = subprocess.Popen([sys.executable, "-c", _LOADER_CHILD, json.dumps(kwargs)], cwd=REPO,
                                     stdout=subprocess.PIPE, stderr=stderr)
            memory = TreeMemory(child.pid)
            stdout = child.stdout.read()
            _, status, usage = os.wait4(child.pid, 0)
            child.returncode = os.waitstatus_to_exitcode(status)
            memory.stop()
            if child.returncode != 0:
                stderr.seek(0)
                tail = stderr.read().decode(errors="replace")[-2000:]
                raise RuntimeError(f"bench_loader.run failed (exit {child.returncode}): {tail}")
        outputs.append(json.loads(stdout.decode().strip().splitlines()[-1]))
        tree_peak_mb.append(memory.peak / 2**20)
        largest_mb.append(usage.ru_maxrss / 1024)
    values: dict[str, list[float]] = {}
    for output in outputs:
        for key, value in _numbers(output):
            values.setdefault(key, []).append(value)
    figures = {key: figure(v, _unit(key)) for key, v in values.items()}
    figures["loader_benchmark_tree_peak_mb"] = figure(tree_peak_mb, "MB", memory="process tree, summed PSS")
    figures["loader_benchmark_largest_process_mb"] = figure(largest_mb, "MB", memory="ru_maxrss")
    return {"figures": figures, "raw": outputs, "kwargs": kwargs}


def _numbers(output: dict, prefix: str = ""):
    """(key, number) of a bench_loader result: top-level numbers and one level of nested numbers."""
    for key, value in output.items():
        if key in ("setup", "machine") or "parameters" in key:  # descriptions, not measurements
            continue
        name = f"{prefix}{key}"
        if isinstance(value, bool):
            continue
        if isinstance(value, (int, float)):
            yield (name if name.startswith("loader") or name.startswith("model") else f"loader_{name}"), float(value)
        elif isinstance(value, dict) and not prefix:
            yield from _numbers(value, prefix=f"{name}_")


def _unit(key: str) -> str:
    if "_vs_" in key:
        return "ratio"
    if "per_s" in key:
        return "samples/s" if "samples" in key else "/s"
    if key.endswith("seconds") or key.endswith("_s"):
        return "s"
    if key.endswith("_mb"):
        return "MB"
    return ""


def run_benchmark(name: str, sizes: Sizes) -> dict:
    if name == "loader":
        return run_loader(sizes)
    module = importlib.import_module(f"benchmarks.bench_{name}")
    return module.run(sizes)


def with_targets(figures: dict) -> dict:
    out = {}
    for key, value in figures.items():
        value = dict(value)
        if key in TARGETS:
            op, threshold, text = TARGETS[key]
            median = value["median"]
            value["target"] = text
            value["met"] = bool({"<=": median <= threshold, "<": median < threshold, ">=": median >= threshold}[op])
        else:
            value.setdefault("target", None)
            value.setdefault("met", None)
        out[key] = value
    return out


def _format(value: float) -> str:
    if value == 0:
        return "0"
    if abs(value) >= 100:
        return f"{value:.0f}"
    if abs(value) >= 1:
        return f"{value:.2f}"
    if abs(value) >= 0.01:
        return f"{value:.3f}"
    return f"{value:.2e}"


def _table(figures: dict, keys: list[str]) -> list[str]:
    lines = ["| figure | measured | unit | runs | target | met? |", "|---|---|---|---|---|---|"]
    for key in keys:
        f = figures[key]
        measured = _format(f["median"]) if f["runs"] == 1 else \
            f"{_format(f['median'])} [{_format(f['min'])} - {_format(f['max'])}]"
        met = {True: "yes", False: "**no**", None: ""}[f["met"]]
        lines.append(f"| `{key}` | {measured} | {f['unit']} | {f['runs']} | {f['target'] or ''} | {met} |")
    return lines


def markdown(results: dict) -> str:
    m, v = results["machine"], results["versions"]
    lines = [
        f"# Benchmark results ({results['mode']})",
        "",
        f"- date: {results['date']}; wall time of the run: {results['wall_seconds'] / 60:.1f} min",
        f"- machine: {m['cpu_model']}, {m['cores']} cores ({m['cores_usable']} usable), {m['ram_gib']} GiB RAM, "
        f"{m['platform']}; load average at start {m['load_average_at_start']}, at end {m.get('load_average_at_end')}",
        f"- versions: python {v['python']}, bpy {v['bpy']}, numpy {v['numpy']}, pyarrow {v['pyarrow']}, "
        f"anymate-data {v['anymate_data']} (git {str(v.get('git_commit'))[:12]})",
        f"- headline extract figures on the {results['details'].get('extract', {}).get('headline_assets', '?')} assets; "
        "figures are median [min - max] over `runs` repeats; see benchmarks/README.md for what each one measures.",
        "",
    ]
    figures = results["figures"]
    headline = [k for k in HEADLINE if k in figures]
    lines += ["## Headline figures and their targets (docs/TARGETS.md)", ""] + _table(figures, headline)
    lines += ["", "## Every figure", ""] + _table(figures, sorted(k for k in figures if k not in HEADLINE))
    if results["errors"]:
        lines += ["", "## Errors", ""] + [f"- {name}: {error.splitlines()[-1]}" for name, error in results["errors"].items()]
    skipped = {k: d["skipped"] for k, d in results["details"].items() if isinstance(d, dict) and d.get("skipped")}
    if skipped:
        lines += ["", "## Skipped", ""] + [f"- {name}: {why}" for name, why in skipped.items()]
    return "\n".join(lines) + "\n"


def write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Run the benchmarks; write benchmarks/results/*.json and *.md")
    parser.add_argument("--quick", action="store_true", help="small sizes (~3 minutes), for development")
    parser.add_argument("--only", nargs="+", choices=BENCHMARKS, metavar="NAME",
                        help=f"run only these benchmarks ({', '.join(BENCHMARKS)})")
    parser.add_argument("--keep-work", action="store_true",
                        help="keep this invocation's run directories (benchmarks/.cache/work/<pid>)")
    args = parser.parse_args(argv)
    sizes = Sizes(quick=args.quick)
    names = [n for n in BENCHMARKS if not args.only or n in args.only]
    mode = "quick" if args.quick else ("partial" if args.only else "latest")

    started = time.perf_counter()
    clean_work()
    WORK.mkdir(parents=True, exist_ok=True)
    results = {"mode": mode, "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "benchmarks": names,
               "machine": machine(), "versions": versions(), "figures": {}, "errors": {}, "details": {}}
    for name in names:
        say(f"bench {name} ...")
        t0 = time.perf_counter()
        try:
            detail = run_benchmark(name, sizes)
        except Exception:  # one broken benchmark must not lose the others' numbers
            results["errors"][name] = traceback.format_exc()
            say(results["errors"][name])
            continue
        detail["seconds"] = time.perf_counter() - t0
        results["figures"].update(detail.pop("figures", {}))
        results["details"][name] = detail
        say(f"bench {name}: {detail['seconds']:.0f} s")
    if not args.keep_work:
        shutil.rmtree(WORK, ignore_errors=True)
    results["wall_seconds"] = time.perf_counter() - started
    results["machine"]["load_average_at_end"] = [round(x, 2) for x in os.getloadavg()]
    results["figures"] = with_targets(results["figures"])
    # The headline keys also at the top level of the file, next to machine and versions.
    document = {**results["figures"], **results}
    RESULTS.mkdir(parents=True, exist_ok=True)
    write_atomic(RESULTS / f"{mode}.json", json.dumps(document, indent=2, default=str) + "\n")
    write_atomic(RESULTS / f"{mode}.md", markdown(results))
    say(f"wrote {RESULTS / (mode + '.json')} and {mode}.md in {results['wall_seconds'] / 60:.1f} min")
    print(markdown(results))
    return 1 if results["errors"] else 0


if __name__ == "__main__":
    sys.exit(main())
