"""shard: our per-asset shard work against a per-point Python loop; shard write throughput.

On the rigs that the extract benchmark left (real and synthetic), each repeat times, per asset:

* **ours**: ``ShardStage().process(...)`` on the asset as a *training* asset (the costlier split: up to
  3 keyframe poses are added): read the rig, ``sample_surface_points`` (8192 points, area-weighted
  faces, barycentric points, face normals, interpolated and renormalized weights), tail repair, joints
  and connectivity, pose selection + LBS-posed samples, the mesh row, two Parquet files written
  atomically, their sha256. Also ``sample_surface_points`` alone.
* **python loop** (the public reference pipeline's way, Anymate's ``Dataset_process.py``): for each of
  the 8192 points, in Python: an area-weighted face choice (``bisect`` on the cumulative face areas),
  a uniform barycentric point, its face normal, and the weights: a (bones x 3) matrix filled from the
  three corners' per-vertex ``{bone: weight}`` dicts, times the barycentric vector, its non-zeros
  collected by a loop over the bones (the reference's ``sparse_to_index``) and renormalized. The
  reference also builds two torch tensors per point; this loop does not, so it is the faster of the two. Face areas, normals and the per-vertex dicts are prepared outside the timing (the
  reference gets them from trimesh and JSON), so the loop is all that is timed.

``shard_vs_python_loop`` = loop time / ours (a speedup, higher is better); ours does strictly more
work (poses, tails, joints, Parquet) than the loop. ``shard_vs_extract_per_asset`` = our shard time per
asset / extract's per-asset job time on the same rigs (PRODUCT: shard is never the bottleneck).

Write throughput: ``pack_shards`` (what ``shard``'s finalize runs) over the per-asset tables written
above, into zstd shards with the index: MB/s of shards written and samples/s.
"""

from __future__ import annotations

import bisect
import json
import random
import shutil
import sys
import time

import numpy as np

from benchmarks.common import WORK, Sizes, bench_config, benchmark_rigs, figure, ratios, say


def python_loop_sample(vertices: np.ndarray, faces: np.ndarray, skin: list[dict[int, float]], n_bones: int,
                       cumulative: list[float], face_normals: np.ndarray, count: int, seed: int) -> tuple:
    """The per-point loop: points, normals, and per point (bone indices, weights)."""
    rng = random.Random(seed)
    total = cumulative[-1]
    last = len(cumulative) - 1
    points, normals, bone_lists, weight_lists = [], [], [], []
    for _ in range(count):
        face = min(bisect.bisect_right(cumulative, rng.random() * total), last)
        r1, r2 = rng.random(), rng.random()
        if r1 + r2 > 1.0:
            r1, r2 = 1.0 - r1, 1.0 - r2
        bary = np.array([1.0 - r1 - r2, r1, r2])
        corners = faces[face]
        points.append(bary @ vertices[corners])
        normals.append(face_normals[face])
        skin_matrix = np.zeros((n_bones, 3))
        for j, vertex in enumerate(corners):
            for bone, weight in skin[vertex].items():
                skin_matrix[bone, j] = weight
        combined = skin_matrix @ bary
        index, weight = [], []
        for bone in range(n_bones):  # the reference's sparse_to_index
            if combined[bone] > 0:
                index.append(bone)
                weight.append(combined[bone])
        total_weight = sum(weight)
        bone_lists.append(index)
        weight_lists.append([w / total_weight for w in weight])
    return points, normals, bone_lists, weight_lists


def loop_inputs(rig) -> dict:
    """What the loop is handed (prepared outside its timing)."""
    from anymate_data.geometry.sampling import face_areas

    vertices = rig.vertices.astype(np.float64)
    faces = rig.faces.astype(np.int64)
    areas = face_areas(vertices, faces)
    normals = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
    indptr = rig.weight_indptr
    skin = [dict(zip(rig.weight_bones[indptr[v]:indptr[v + 1]].tolist(),
                     rig.weight_values[indptr[v]:indptr[v + 1]].tolist())) for v in range(rig.n_vertices)]
    return {"vertices": vertices, "faces": faces, "skin": skin, "n_bones": rig.n_bones,
            "cumulative": np.cumsum(areas).tolist(), "face_normals": normals}


def run(sizes: Sizes | None = None) -> dict:
    from anymate_data.geometry.sampling import asset_seed, sample_surface_points
    from anymate_data.rig import read_rig
    from anymate_data.run.tasks import WorkItem
    from anymate_data.shards.writer import pack_shards
    from anymate_data.stages.shard import ShardStage

    sizes = sizes or Sizes()
    repeats = sizes.pick(3, 1)
    config = bench_config()
    points = config.shard.points
    stage = ShardStage()
    assets = []
    for _name, run, record in benchmark_rigs(sizes):
        rig = read_rig(run.absolute(record.output))
        if not (rig.n_bones and rig.faces.size):
            continue
        item = WorkItem(record.asset_id, record.output_hash or "",
                        {"rig": record.output, "split": "train", "small": False,
                         "provenance": record.details.get("provenance", {})})
        assets.append({"run": run, "item": item, "rig": rig, "loop": loop_inputs(rig),
                       "extract_s": record.seconds or 0.0, "seed": asset_seed(record.asset_id, config.shard.seed)})
    n = len(assets)
    say(f"  shard: {n} rigs, {repeats} repeats")

    def ours_once(a) -> object:
        return stage.process(a["item"], a["run"], config, None)

    def sampling_once(a) -> object:
        r = a["rig"]
        return sample_surface_points(r.vertices, r.faces, r.weight_indptr, r.weight_bones, r.weight_values,
                                     r.n_bones, count=points, seed=a["seed"])

    def loop_once(a) -> object:
        return python_loop_sample(**a["loop"], count=points, seed=a["seed"])

    def per_asset(function) -> float:
        started = time.perf_counter()
        for a in assets:
            function(a)
        return (time.perf_counter() - started) / n

    for a in assets:  # warm-up (imports, caches)
        ours_once(a)
        sampling_once(a)
    ours, sampling, loop = [], [], []
    for _ in range(repeats):  # interleaved
        ours.append(per_asset(ours_once))
        sampling.append(per_asset(sampling_once))
        loop.append(per_asset(loop_once))
    extract_per_asset = sum(a["extract_s"] for a in assets) / n

    # Write throughput over the per-asset tables the last `process` calls wrote.
    tables = []
    for a in assets:
        run, asset_id = a["run"], a["item"].asset_id
        tables.append((asset_id, "train", run.output_path("shard", asset_id, ".samples.parquet"),
                       run.output_path("shard", asset_id, ".mesh.parquet")))
    write_s, shard_bytes, rows = [], 0, 0
    for r in range(repeats + 1):
        out = WORK / "shard-write" / f"shards-{r}"
        started = time.perf_counter()
        index = pack_shards(out, tables, config.shard.rows_per_shard)
        elapsed = time.perf_counter() - started
        shard_bytes = sum(p.stat().st_size for p in out.rglob("*.parquet"))
        rows = sum(e["rows"] for e in index["shards"] if e["table"] == "samples")
        shutil.rmtree(out)
        if r:  # the first pass is a warm-up (page cache)
            write_s.append(elapsed)
    return {
        "figures": {
            "shard_vs_python_loop": figure(ratios(loop, ours), "x (speedup)"),
            "sampling_vs_python_loop": figure(ratios(loop, sampling), "x (speedup)"),
            "shard_seconds_per_asset": figure(ours, "s"),
            "sampling_seconds_per_asset": figure(sampling, "s"),
            "python_loop_seconds_per_asset": figure(loop, "s"),
            "shard_vs_extract_per_asset": figure([o / extract_per_asset for o in ours], "ratio"),
            "shard_write_mb_per_s": figure([shard_bytes / 2**20 / s for s in write_s], "MB/s"),
            "shard_write_samples_per_s": figure([rows / s for s in write_s], "samples/s"),
        },
        "rigs": n,
        "points": points,
        "extract_job_seconds_per_asset": extract_per_asset,
        "write": {"shard_mb": shard_bytes / 2**20, "sample_rows": rows, "assets": n},
    }


if __name__ == "__main__":
    print(json.dumps(run(Sizes(quick="--quick" in sys.argv)), indent=2, default=str))
