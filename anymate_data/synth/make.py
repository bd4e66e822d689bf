"""`synth`: plan assets (pure, by seed), build and export each in a persistent Blender worker.

Assets already written by an earlier call with the same plan are kept (their manifest entry names
the spec's hash), so a rerun or a larger `--count` only builds what is missing. `synth_manifest.json`
lists every asset with its spec's hash (the spec itself is `plan_assets` of the same arguments), the
files written and the counts a correct extractor must find. FBX files are not byte-identical between
builds (Blender's FBX exporter stamps the time and derives ids from Python's randomized hash); glb is,
and dae up to its dates.
"""

from __future__ import annotations

import hashlib
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from tqdm import tqdm

from anymate_data.run.atomic import atomic_write_json

MANIFEST = "synth_manifest.json"
SYNTH_TIMEOUT_S = 300.0


def spec_hash(spec: dict) -> str:
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()


def make_assets(out: Path, count: int, seed: int, formats: tuple[str, ...], plants: dict[str, int],
                workers: int = 2, quiet: bool = False) -> dict:
    from anymate_data.synth.plan import plan_assets
    from anymate_data.workers.pool import WorkerConfig, WorkerPool

    out = Path(out).absolute()  # the Blender workers run in directories of their own
    out.mkdir(parents=True, exist_ok=True)
    specs = [s.to_dict() for s in plan_assets(count, seed, formats=formats, plants=plants or None)]
    manifest_path = out / MANIFEST
    previous = {e["name"]: e for e in json.loads(manifest_path.read_text())["assets"]} if manifest_path.is_file() else {}

    def done_before(spec: dict) -> bool:
        entry = previous.get(spec["name"])
        return bool(entry and entry.get("spec_hash") == spec_hash(spec)
                    and all((out / f).is_file() for f in entry.get("files", [])))

    entries = {s["name"]: previous[s["name"]] for s in specs if done_before(s)}
    todo = [s for s in specs if s["name"] not in entries]
    failed: dict[str, str] = {}
    logs = out / ".logs"
    logs.mkdir(exist_ok=True)
    if todo:
        # A fixed str hash: the FBX exporter orders and names objects by hash() (blender/synth.py).
        config = WorkerConfig(timeout_s=SYNTH_TIMEOUT_S, hash_seed=0)
        with WorkerPool(min(workers, len(todo)), config) as pool, \
                ThreadPoolExecutor(max_workers=min(workers, len(todo))) as threads, \
                tqdm(total=len(todo), desc="synth", unit="asset", disable=quiet, leave=False) as bar:

            def build(spec: dict):
                job = pool.run("synth", {"spec": spec, "out_dir": str(out)}, str(logs / f"{spec['name']}.log"))
                bar.update(1)
                return spec, job

            for spec, job in threads.map(build, todo):
                if job.status == "ok":
                    entries[spec["name"]] = {
                        "name": spec["name"], "spec_hash": spec_hash(spec), "files": job.result["files"],
                        "expected": job.result.get("expected", {}), "plant": spec.get("plant"),
                        "duplicate_of": spec.get("duplicate_of"), "topology": spec.get("topology"),
                    }
                else:
                    failed[spec["name"]] = f"{job.reason}: {job.error}"
    ordered = [entries[s["name"]] for s in specs if s["name"] in entries]
    atomic_write_json(manifest_path, {"count": count, "seed": seed, "formats": list(formats),
                                      "plants": plants, "assets": ordered, "failed": failed})
    return {"written": len(ordered), "built": len(todo) - len(failed), "failed": len(failed),
            "manifest": str(manifest_path), "errors": failed}
