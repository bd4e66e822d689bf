"""extract's pre-screen: what it costs per file, and what it saves on a mostly unrigged mix.

Unrigged files are synth's planned assets exported without a skin, in every format (built once into
benchmarks/.cache/prescreen/): **static** (no armature) from every planned asset, **unbound** (an
armature beside a mesh it does not deform) from every other one. Rigged files are the clean synthetic
assets. Issue #19 names the population of the import ratio as "unrigged real files and synth static
meshes in every format"; benchmarks do not read ../shared, so it is the static meshes here.

* **extract_prescreen_vs_import**: `prescreen(file)` per static file (40, in this process), against
  `python -m benchmarks.blender_floor` on the same files (factory reset + import per file, in one
  persistent Blender): the ratio of the per-file sums, per repeat. Target <= 0.05.
* **extract_prescreen_vs_import_unbound**: the same on the unbound files (20), no target: the FBX ones
  are the pre-screen's costliest (every record of their animation curves is walked).
* **prescreen_seconds_per_file** / **prescreen_seconds_per_file_unbound**: the pre-screen's mean
  seconds per file, static and unbound.
* **extract_mixed_speedup**: the real extract stage (1 worker) on 20% rigged / 80% unrigged files (the
  static files of even plan indices and the unbound ones of odd indices) with `extract.prescreen =
  false` over the same with it on: wall clock, per repeat.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.bench_extract import _floor_command, _ours
from benchmarks.common import (CACHE, REPO, WORK, Sizes, bench_config, figure, ingested_run, ratios, say,
                               synth_assets)

RIGGED_FRACTION = 0.2


# Builds the unrigged variants in one child process with bpy (the synth handler, called directly).
_BUILD_CHILD = """import json, sys
import bpy
from anymate_data.blender.synth import synth_asset
for spec, kind, folder in json.load(sys.stdin):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    synth_asset({"spec": spec, "out_dir": folder, "rig": kind})
"""


def unrigged_assets(kind: str, indices: list[int], seed: int = 1) -> list[Path]:
    """The planned assets at `indices` exported as `kind` (static or unbound), built once and cached."""
    from anymate_data.synth.plan import plan_assets

    folder = CACHE / "prescreen" / f"seed{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    plan = plan_assets(max(indices) + 1, seed)
    specs = [dict(plan[index].to_dict(), name=f"{kind}_{plan[index].name}") for index in indices]
    files = [folder / f"{spec['name']}.{spec['format']}" for spec in specs]
    todo = [(spec, kind, str(folder)) for spec, path in zip(specs, files) if not path.is_file()]
    if todo:
        say(f"  prescreen: building {len(todo)} {kind} assets into {folder} (cached afterwards)")
        subprocess.run([sys.executable, "-c", _BUILD_CHILD], input=json.dumps(todo).encode(), cwd=REPO, check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ, "PYTHONHASHSEED": "0"})
    return files


def _prescreen_seconds(files: list[Path]) -> float:
    from anymate_data.formats.prescreen import prescreen

    prescreen(files[0])  # module imports, once per process in the stage too, are not per-file cost
    total = 0.0
    for path in files:
        started = time.perf_counter()
        verdict = prescreen(path)
        total += time.perf_counter() - started
        if verdict.reason is None:
            raise RuntimeError(f"the pre-screen left an unrigged file to Blender: {path.name}: {verdict.detail}")
    return total


def _import_seconds(files: list[Path]) -> float:
    """The floor's per-file reset + import time, summed (bpy's own start-up left out)."""
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "floor.json"
        subprocess.run(_floor_command(files, out), cwd=REPO, check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return json.loads(out.read_text())["loop_s"]


def run(sizes: Sizes | None = None) -> dict:
    sizes = sizes or Sizes()
    repeats = sizes.pick(3, 1)
    n_planned = sizes.pick(40, 8)
    static = unrigged_assets("static", list(range(n_planned)))
    unbound = unrigged_assets("unbound", list(range(1, n_planned, 2)))
    mixed = [*static[0::2], *unbound]  # one file per planned asset, the kinds in turn
    n_rigged = max(1, round(len(mixed) * RIGGED_FRACTION / (1 - RIGGED_FRACTION)))
    rigged, _ = synth_assets(n_rigged)
    say(f"  prescreen: {len(static)} static, {len(unbound)} unbound; mixed: {len(mixed)} unrigged + {n_rigged} "
        f"rigged files; {repeats} repeats")

    seconds = {"static": [], "unbound": [], "import_static": [], "import_unbound": [], "without": [], "with": []}
    run_dir = ingested_run(WORK / "prescreen-mixed", [*rigged, *mixed], source="mixed", config=bench_config(1))
    for _ in range(repeats):
        for kind, files in (("static", static), ("unbound", unbound)):
            seconds[kind].append(_prescreen_seconds(files))
            seconds[f"import_{kind}"].append(_import_seconds(files))
        seconds["without"].append(_ours(run_dir, 1, bench_config(1, extract={"prescreen": False}))["wall_s"])
        seconds["with"].append(_ours(run_dir, 1, bench_config(1, extract={"prescreen": True}))["wall_s"])
    static_assets = f"{len(static)} static synthetic (every format)"
    unbound_assets = f"{len(unbound)} unbound synthetic (armature, no skin; every format)"
    return {
        "figures": {
            "extract_prescreen_vs_import": figure(ratios(seconds["static"], seconds["import_static"]), "ratio",
                                                  assets=static_assets),
            "extract_prescreen_vs_import_unbound": figure(
                ratios(seconds["unbound"], seconds["import_unbound"]), "ratio", assets=unbound_assets),
            "extract_mixed_speedup": figure(ratios(seconds["without"], seconds["with"]), "ratio",
                                            assets=f"{len(mixed)} unrigged + {n_rigged} rigged synthetic"),
            "prescreen_seconds_per_file": figure([s / len(static) for s in seconds["static"]], "s",
                                                 assets=static_assets),
            "prescreen_seconds_per_file_unbound": figure([s / len(unbound) for s in seconds["unbound"]], "s",
                                                         assets=unbound_assets),
        },
        "prescreen_s": seconds["static"], "import_s": seconds["import_static"],
        "prescreen_unbound_s": seconds["unbound"], "import_unbound_s": seconds["import_unbound"],
        "extract_without_s": seconds["without"], "extract_with_s": seconds["with"],
    }


if __name__ == "__main__":
    print(json.dumps(run(Sizes(quick="--quick" in sys.argv)), indent=2, default=str))
