"""What every benchmark module shares: figures (median, min, max), run directories, cached synthetic
assets, the machine and the versions.

A *figure* is ``{"median", "min", "max", "runs", "unit"}`` over repeated measurements. Ratios are
computed per repeat from measurements taken side by side (interleaved), then summarized: on a shared
machine a ratio of two things measured a second apart holds much better than either absolute time.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "benchmarks"
CACHE = BENCH / ".cache"
# Run directories, one folder per benchmark process (by pid), so that two invocations at the same time
# never touch each other's runs. The runner removes its own at the end and those of dead processes.
WORK_ROOT = CACHE / "work"
WORK = WORK_ROOT / str(os.getpid())
# ../shared/assets/real next to the checkout (the tests' real assets); benchmarks skip it when absent.
REAL_ASSETS = REPO.parent / "shared" / "assets" / "real"
SYNTH_SEED = 0


@dataclasses.dataclass
class Sizes:
    """How much each benchmark does; `quick` is the development mode (~3 minutes in all)."""

    quick: bool = False

    def pick(self, full, quick):
        return quick if self.quick else full


# ---- figures -----------------------------------------------------------------------------------


def figure(values: Iterable[float], unit: str, **extra) -> dict:
    """{median, min, max, runs, unit} of repeated measurements (plus any extra keys)."""
    values = [float(v) for v in values]
    if not values:
        raise ValueError("a figure needs at least one measurement")
    return {"median": statistics.median(values), "min": min(values), "max": max(values), "runs": len(values),
            "unit": unit, **extra}


def ratios(numerators: Sequence[float], denominators: Sequence[float]) -> list[float]:
    """Per-repeat ratios of paired measurements."""
    return [n / d for n, d in zip(numerators, denominators, strict=True)]


def timed(function: Callable, *args, **kwargs) -> tuple[float, object]:
    started = time.perf_counter()
    result = function(*args, **kwargs)
    return time.perf_counter() - started, result


def say(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def clean_work() -> None:
    """Remove this process's WORK and the WORK folders of processes that no longer exist."""
    shutil.rmtree(WORK, ignore_errors=True)
    if WORK_ROOT.is_dir():
        for folder in WORK_ROOT.iterdir():
            if folder.name.isdigit() and not _alive(int(folder.name)):
                shutil.rmtree(folder, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


# ---- run directories ------------------------------------------------------------------------------


def bench_config(workers: int = 1, **sections):
    """The package's default configuration with `run.workers` and any section overrides."""
    from anymate_data.config import Config, config_from_dict

    data = Config().to_dict()
    data["run"]["workers"] = workers
    for section, values in sections.items():
        data[section].update(values)
    return config_from_dict(data)


def new_run(root: Path, config) -> object:
    """An empty run directory (removed first if it exists) with its run.json."""
    from anymate_data.run.layout import RunDir

    root = Path(root)
    if root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True)
    run = RunDir(root)
    run.write_meta(config.to_dict(), "benchmark")
    return run


def ingested_run(root: Path, paths: Sequence[Path], source: str, config) -> object:
    """A fresh run directory into which `paths` (files or folders) were ingested through the real stage."""
    from anymate_data.run.engine import run_stage
    from anymate_data.stages.ingest import IngestStage

    run = new_run(root, config)
    result = run_stage(IngestStage([str(p) for p in paths], source=source, license="CC0-1.0"), run, config, quiet=True)
    if result.counts.get("ok", 0) == 0:
        raise RuntimeError(f"ingest of {len(paths)} paths into {root} registered nothing: {result.reasons}")
    return run


def ingested_sources(run) -> list[Path]:
    """The run's registered source files (absolute), in asset-id order: the same files every baseline reads."""
    from anymate_data.run.engine import read_stage_records

    return [run.absolute(r.output) for r in read_stage_records(run, "ingest") if r.status == "ok"]


def _registered_paths(run) -> set[str]:
    from anymate_data.run.engine import read_stage_records

    return {str(Path(r.details["local_path"] or "").resolve())
            for r in read_stage_records(run, "ingest") if r.status == "ok"}


def extracted_run(name: str, paths: Sequence[Path], source: str, workers: int = 1) -> object:
    """A run directory under WORK with `paths` ingested and extracted; reused when already complete."""
    from anymate_data.run.engine import run_stage
    from anymate_data.run.layout import RunDir
    from anymate_data.run.engine import plan_tasks
    from anymate_data.stages.extract import ExtractStage

    config = bench_config(workers)
    root = WORK / name
    run = RunDir(root)
    if run.exists() and _registered_paths(run) == {str(Path(p).resolve()) for p in paths}:
        tasks, pending = plan_tasks(ExtractStage(), run, config)
        if tasks and not pending:
            return run
    run = ingested_run(root, paths, source, config)
    run_stage(ExtractStage(), run, config, quiet=True)
    return run


def extract_sets(sizes: Sizes) -> dict[str, list[Path]]:
    """The asset sets of the extract benchmark, whose rigs the filter and shard benchmarks reuse:
    the real assets when present (6 of them in quick mode), and 48 (quick: 6) synthetic assets."""
    sets = {}
    real = real_assets()
    if real:
        sets["real"] = real[:6] if sizes.quick else real
    sets["synth"] = synth_assets(sizes.pick(48, 6))[0]
    return sets


def merge_set_figures(results: dict[str, dict]) -> tuple[dict, str]:
    """Figures of per-asset-set results: every figure suffixed with its set's name, and the headline
    set's (the real assets when present) also under the plain name. Returns (figures, headline set)."""
    headline = "real" if "real" in results else "synth"
    figures = {}
    for name, result in results.items():
        for key, value in result["figures"].items():
            figures[f"{key}_{name}"] = value
    figures.update(results[headline]["figures"])
    return figures, headline


def benchmark_rigs(sizes: Sizes) -> list[tuple[str, object, object]]:
    """(set name, run, extract record) of every rig extracted from `extract_sets`; the run directories
    the extract benchmark left are reused, missing ones are extracted here (1 worker)."""
    from anymate_data.run.engine import read_stage_records

    found = []
    for name, files in extract_sets(sizes).items():
        run = extracted_run(f"extract-{name}", files, name)
        found += [(name, run, r) for r in read_stage_records(run, "extract") if r.status == "ok"]
    return found


# ---- synthetic assets -------------------------------------------------------------------------------


def synth_assets(count: int, seed: int = SYNTH_SEED) -> tuple[list[Path], float]:
    """The first `count` clean synthetic assets of `seed` (fbx, glb, dae in turn), and the seconds spent
    building missing ones (0 when all were cached).

    Cached under benchmarks/.cache/synth/seed<S>/. Asset i of a plan depends only on (seed, i) (see
    anymate_data/synth/plan.py), so the first N assets of a 1,000-asset cache *are* the 100-asset set:
    one folder per seed serves every N, and growing N builds only the new assets.
    """
    from anymate_data.stages.synth import MANIFEST, make_assets
    from anymate_data.synth.spec import FORMATS

    folder = CACHE / "synth" / f"seed{seed}"
    manifest_path = folder / MANIFEST
    folder.parent.mkdir(parents=True, exist_ok=True)
    seconds = 0.0
    with open(folder.parent / f"seed{seed}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # another invocation may be growing the same cache
        have = json.loads(manifest_path.read_text()).get("count", 0) if manifest_path.is_file() else 0
        if have < count:
            say(f"  synth: building assets {have}..{count - 1} of seed {seed} into {folder} (cached afterwards)")
            seconds, summary = timed(make_assets, folder, count=count, seed=seed, formats=FORMATS, plants={},
                                     quiet=True)
            if summary["failed"]:
                raise RuntimeError(f"synth failed for {summary['failed']} assets: "
                                   f"{list(summary['errors'].items())[:3]}")
        entries = json.loads(manifest_path.read_text())["assets"]
    files = [folder / f for entry in entries[:count] for f in entry["files"]]
    if len(files) < count or not all(f.is_file() for f in files):
        raise RuntimeError(f"synth cache {folder} is incomplete; remove it and rerun")
    return files[:count], seconds


def real_assets() -> list[Path]:
    """The real asset files of ../shared/assets/real (a .gltf folder counts once), or [] when absent."""
    if not REAL_ASSETS.is_dir():
        return []
    from anymate_data.stages.ingest import find_asset_files

    found, _refused = find_asset_files([str(REAL_ASSETS)])
    return sorted(found)


# ---- memory of a process tree ----------------------------------------------------------------------


POLL_INTERVAL_S = 0.2


def tree_processes(root_pid: int) -> list:
    """ProcessStat of `root_pid` and of all its descendants (from /proc); [] when it is gone."""
    from anymate_data.workers.processes import all_pids, read_stat

    stats = [s for s in (read_stat(p) for p in all_pids()) if s is not None]
    children: dict[int, list] = {}
    for stat in stats:
        children.setdefault(stat.parent_pid, []).append(stat)
    tree = [s for s in stats if s.pid == root_pid]
    frontier = [root_pid] if tree else []
    while frontier:
        for child in children.get(frontier.pop(), ()):
            tree.append(child)
            frontier.append(child.pid)
    return tree


def pss_bytes(pid: int) -> int | None:
    """Proportional set size (shared pages split among the processes sharing them), or None."""
    try:
        with open(f"/proc/{pid}/smaps_rollup", "rb") as handle:
            for line in handle:
                if line.startswith(b"Pss:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    return None


BLENDER_WORKER_MODULE = "anymate_data.blender.worker"


def _command(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()[:120]
    except OSError:
        return "?"


class TreeMemory:
    """Polls the memory of a process tree in a thread, as two sums over its processes:

    * PSS (``peak``, ``samples``): proportional set size, shared pages split among their sharers, so a
      forked child (Blender forks ``sh -c xdg-user-dir`` at every factory reset) or shared libraries do
      not count twice: the memory the tree really holds;
    * RSS (``peak_rss``): resident set sizes, what ``ps`` shows and what the workers' memory cap sums;
      shared pages count once per process (an over-estimate).

    ``samples`` holds (unix time, PSS bytes, processes) of every poll; ``at_peak`` the processes at the
    PSS peak. A process whose smaps_rollup cannot be read (a zombie, one exiting) counts 0 in PSS.

    Children of a Blender worker are left out of both sums: the only ones are the short-lived forks of
    its factory reset, whose pages are the worker's own (copy-on-write) until they exec a small shell.
    The poll reads one process after the other, so a fork landing between the parent's read and the
    child's made a poll count the worker twice (+35 % on the 1,000-asset pipeline run once)."""

    def __init__(self, pid: int, interval_s: float = POLL_INTERVAL_S):
        self.pid, self.interval_s, self.peak, self.peak_rss = pid, interval_s, 0, 0
        self.at_peak: list[dict] = []
        self.samples: list[tuple[float, int, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()

    def _poll(self) -> None:
        while not self._stop.is_set():
            tree = tree_processes(self.pid)
            workers = {s.pid for s in tree if BLENDER_WORKER_MODULE in _command(s.pid)}
            tree = [s for s in tree if s.parent_pid not in workers]
            pss = [pss_bytes(s.pid) for s in tree]
            total = sum(p or 0 for p in pss)
            self.peak_rss = max(self.peak_rss, sum(s.rss_bytes for s in tree))
            self.samples.append((time.time(), total, len(tree)))
            if total > self.peak:
                self.peak = total
                self.at_peak = [{"pid": s.pid, "parent": s.parent_pid, "rss_mb": round(s.rss_bytes / 2**20, 1),
                                 "pss_mb": None if p is None else round(p / 2**20, 1), "command": _command(s.pid)}
                                for s, p in zip(tree, pss)]
            self._stop.wait(self.interval_s)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def peak_between(self, start: float, end: float) -> tuple[float, int]:
        """(peak MB, processes at that peak) over the polls between two unix times."""
        inside = [s for s in self.samples if start <= s[0] <= end]
        if not inside:
            return 0.0, 0
        best = max(inside, key=lambda s: s[1])
        return best[1] / 2**20, best[2]


# ---- machine and versions ---------------------------------------------------------------------------


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _memory_gib() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return None


def machine() -> dict:
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {
        "cpu_model": _cpu_model(),
        "cores": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "ram_gib": _memory_gib(),
        "platform": platform.platform(),
        "load_average_at_start": [round(x, 2) for x in load] if load else None,
    }


def versions() -> dict:
    import numpy
    import pyarrow

    import anymate_data
    from anymate_data.run.layout import package_git_commit

    found = {"python": platform.python_version(), "numpy": numpy.__version__, "pyarrow": pyarrow.__version__,
             "anymate_data": anymate_data.__version__, "git_commit": package_git_commit()}
    found["bpy"] = bpy_version()
    return found


def bpy_version() -> str | None:
    """Blender's version, asked of a separate process (this one never imports bpy)."""
    try:
        out = subprocess.run([sys.executable, "-c", "import bpy; print(bpy.app.version_string)"],
                             capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired):
        return None
    lines = [line for line in out.stdout.splitlines() if line.strip()]
    return lines[-1].strip() if out.returncode == 0 and lines else None
