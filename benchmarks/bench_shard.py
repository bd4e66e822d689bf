"""shard: our per-asset shard work against the reference's per-point Python loop; shard write throughput.

On the rigs that the extract benchmark left (real and synthetic), each treated as a *training* asset
(the costlier split: up to 3 keyframe poses are added), mean seconds per asset:

* **ours**: ``ShardStage().process(...)``: read the rig, ``sample_surface_points`` (8192 points,
  area-weighted faces, barycentric points, face normals, interpolated and renormalized weights), tail
  repair, joints and connectivity, pose selection + LBS-posed samples, the mesh row, the two
  per-asset tables (Arrow IPC, zstd) written atomically, their sha256.
* **python loop**: the public reference pipeline's way (Anymate's ``Dataset_process.py``,
  ``process_to_tensor`` without its voxel grid), run once for each sample ours makes of the asset
  (the rest pose and the same keyframes; the reference re-runs it per exported keyframe): see
  `reference_sample`. Its inputs (OBJ, rigging and skin JSON, written from the rig and, for a
  keyframe, the LBS-posed mesh) are prepared outside the timing; reading them is timed, as reading
  the rig is in ours. One pass (it takes minutes); ``shard_vs_python_loop`` divides it by each repeat
  of ours.
* **lean python loop**: only the per-point part, as lean as Python gets (no torch tensors, no
  files, one sample per asset): for each of the 8192 points an area-weighted face choice (``bisect``),
  a barycentric point, its face normal, the (bones x 3) weight matrix from the corners' dicts, its
  product with the barycentrics and the non-zeros by a loop over the bones.
* **sampling**: ``sample_surface_points`` alone, the like-for-like kernel of the lean loop.
* **voxels**: ``lattice_voxels`` of the rest mesh (the 64^3 solid grid `export --format anymate` writes
  for every sample), ``voxels_seconds_per_asset``, and against ours (``voxels_vs_shard_per_asset``).

``shard_vs_extract_per_asset`` = our shard time per asset / extract's per-asset job time on the same
rigs (PRODUCT: shard is never the bottleneck).

Write throughput: ``pack_shards`` (what ``shard``'s finalize runs) over the per-asset tables written
above, into zstd shards with the index: MB/s of shards written and samples/s.
``shard_with_pack_vs_python_loop`` charges each asset its share of that packing too (ours per asset +
pack time / assets): the whole stage, from rigs to the published shards.
"""

from __future__ import annotations

import bisect
import json
import random
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.common import WORK, Sizes, bench_config, benchmark_rigs, figure, ratios, say


def python_loop_sample(vertices: np.ndarray, faces: np.ndarray, skin: list[dict[int, float]], n_bones: int,
                       cumulative: list[float], face_normals: np.ndarray, count: int, seed: int) -> tuple:
    """The lean per-point loop: points, normals, and per point (bone indices, weights)."""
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
    """What the lean loop is handed (prepared outside its timing)."""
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


def write_reference_inputs(folder: Path, vertices: np.ndarray, faces: np.ndarray, heads: np.ndarray,
                           parents: np.ndarray, names: list[str], skin: list[dict[str, float]]) -> None:
    """What the reference pipeline's Blender script leaves per sample: object.obj, rigging.json (bone
    heads and parents by name) and skining.json (a {bone name: weight} dict per vertex)."""
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "object.obj", "w") as obj:
        obj.writelines(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in vertices.tolist())
        obj.writelines(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces.tolist())
    bones = {name: {"head_world": heads[i].tolist(), "parent": None if parents[i] < 0 else names[parents[i]]}
             for i, name in enumerate(names)}
    (folder / "rigging.json").write_text(json.dumps({"Armature": bones}))
    (folder / "skining.json").write_text(json.dumps({"Mesh": {"weight": skin}}))


def _reference_obj(path: Path):
    """The reference's OBJ reader: line by line in Python, then a trimesh without processing."""
    import trimesh

    vertices, faces = [], []
    with open(path) as obj:
        for line in obj:
            if line.startswith("v "):
                vertices.append([float(x) for x in line.split()[1:]])
            elif line.startswith("f "):
                faces.append([int(x.split("/")[0]) for x in line.split()[1:]])
    return trimesh.Trimesh(np.array(vertices), np.array(faces) - 1, process=False)


def _reference_skin_direction(bone: int, parents: list[int | None], heads, points, skin_index, skin_weight):
    """The reference's tail for a bone without one: per bone, the (points x bones) weights are
    densified from the padded per-point lists, and the tail points along the weighted mean direction
    from the head to the points the bone influences (or away from the parent when it has none)."""
    import torch

    n_points, n_bones = skin_index.shape[0], heads.shape[0]
    dense = np.zeros((n_points, n_bones + 1))
    rows = np.repeat(np.arange(n_points)[:, None], skin_index.shape[1], axis=1)
    dense[rows, skin_index.numpy().astype(np.int64)] = skin_weight.numpy()  # padding (-1) lands in the extra column
    weights = torch.from_numpy(dense[:, :-1])[:, bone]
    mask = weights > 0
    if not torch.any(mask):
        parent = parents[bone]
        direction = heads[bone] - heads[parent] if parent is not None else torch.zeros(3)
        norm = torch.norm(direction)
        return direction / norm * 0.01 if norm > 1e-8 else torch.tensor([0.0, 0.0, 0.001])
    influenced = points[mask]
    w = weights[mask].float()
    direction = torch.sum((influenced - heads[bone]) * w[:, None], dim=0) / torch.sum(w)
    return direction * 1.25 if torch.norm(direction) >= 1e-5 else torch.tensor([0.0, 0.0, 0.001])


def reference_sample(folder: Path, count: int) -> None:
    """One sample the reference pipeline's way (its ``process_to_tensor`` without the voxel grid), timed
    whole: read the OBJ line by line and the two JSON files; trimesh's ``mesh.sample`` and face normals;
    barycentrics by trimesh; then per point, in Python, a (bones x 3) matrix filled from the corners'
    name-keyed weight dicts, times the barycentrics, its non-zeros collected by a loop over the bones
    and stored as two small torch tensors; per-point padding and a stack; tails: a child's head for its
    parent, the skinning direction (a dense points x bones matrix per such bone) for the others; joints
    as the unique head/tail positions found by pairwise comparison; ``torch.save`` of the sample.
    Its connectivity bookkeeping (a few loops over bones) is left out."""
    import torch
    import trimesh

    mesh = _reference_obj(folder / "object.obj")
    points, face_index = mesh.sample(count, return_index=True)
    normals = mesh.face_normals[face_index]
    data = {"pc": torch.tensor(np.concatenate([points, normals], axis=-1), dtype=torch.float32)}
    bones_info = json.loads((folder / "rigging.json").read_text())["Armature"]
    names = list(bones_info)
    index_of = {name: i for i, name in enumerate(names)}
    parents = [None if bones_info[n]["parent"] is None else index_of[bones_info[n]["parent"]] for n in names]
    heads = torch.tensor([bones_info[n]["head_world"] for n in names], dtype=torch.float32)
    skin = json.loads((folder / "skining.json").read_text())["Mesh"]["weight"]
    barycentric = trimesh.triangles.points_to_barycentric(mesh.triangles[face_index], points)
    skin_index, skin_weight = [], []
    for i in range(len(points)):
        matrix = np.zeros((len(names), 3))
        for j, vertex in enumerate(mesh.faces[face_index[i]]):
            for bone, weight in skin[vertex].items():
                matrix[index_of[bone], j] = weight
        combined = np.dot(matrix, barycentric[i])
        index = [b for b in range(len(combined)) if combined[b] > 0]
        skin_index.append(torch.tensor(index, dtype=torch.int16))
        skin_weight.append(torch.tensor([combined[b] for b in index], dtype=torch.float16))
    width = max(len(i) for i in skin_index)
    data["skins_index"] = torch.stack([torch.cat([i, torch.full((width - len(i),), -1, dtype=torch.int16)])
                                       for i in skin_index])
    data["skins_weight"] = torch.stack([torch.cat([w, torch.zeros(width - len(w), dtype=torch.float16)])
                                        for w in skin_weight])
    unset = torch.full((3,), -3.0)
    tails = unset.repeat(len(names), 1)
    for b, parent in enumerate(parents):  # a parent's tail is its child's head
        if parent is not None and not torch.equal(heads[b], heads[parent]):
            tails[parent] = heads[b]
    for b in range(len(names)):
        if torch.equal(tails[b], unset):
            tails[b] = heads[b] + _reference_skin_direction(b, parents, heads, data["pc"][:, :3],
                                                            data["skins_index"], data["skins_weight"])
    unique: list[torch.Tensor] = []
    for position in torch.cat([heads, tails]):
        if not any(torch.equal(position, u) for u in unique):
            unique.append(position)
    data["bones"], data["joints"] = torch.cat([heads, tails], dim=1), torch.stack(unique)
    torch.save(data, folder / "object.pt")


def reference_folders(root: Path, rig, config) -> list[Path]:
    """The reference pipeline's inputs for the samples our shard stage makes of `rig` as a training
    asset: the rest pose, then the same keyframes (mesh posed by LBS, as its Blender export would be)."""
    from anymate_data.geometry.poses import posed_bones, select_keyframes
    from anymate_data.geometry.skinning import linear_blend_skinning

    names = [str(n) for n in rig.bone_names]
    indptr = rig.weight_indptr
    skin = [{names[b]: w for b, w in zip(rig.weight_bones[indptr[v]:indptr[v + 1]].tolist(),
                                         rig.weight_values[indptr[v]:indptr[v + 1]].tolist())}
            for v in range(rig.n_vertices)]
    poses = [(rig.vertices, rig.bone_heads)]
    if rig.n_poses and config.shard.max_poses:
        heads_k, _ = posed_bones(rig.bone_heads, rig.bone_tails, rig.pose_matrices)
        chosen, _ = select_keyframes(rig.bone_heads, heads_k, config.shard.max_poses,
                                     config.shard.min_pose_variation)
        poses += [(linear_blend_skinning(rig.vertices, indptr, rig.weight_bones, rig.weight_values,
                                         rig.pose_matrices[k]), heads_k[k]) for k in chosen]
    folders = []
    for i, (vertices, heads) in enumerate(poses):
        folders.append(root / f"sample-{i}")
        write_reference_inputs(folders[-1], vertices, rig.faces, heads, rig.bone_parents, names, skin)
    return folders


def run(sizes: Sizes | None = None) -> dict:
    from anymate_data.geometry.sampling import asset_seed, sample_surface_points
    from anymate_data.geometry.voxels import lattice_voxels
    from anymate_data.rig import read_rig
    from anymate_data.run.provenance import provenance_by_asset
    from anymate_data.run.tasks import WorkItem
    from anymate_data.shards.writer import ASSET_TABLE_SUFFIX, pack_shards
    from anymate_data.stages.shard import ShardStage

    sizes = sizes or Sizes()
    repeats = sizes.pick(3, 1)
    config = bench_config()
    points = config.shard.points
    stage = ShardStage()
    assets = []
    for _name, run, record in benchmark_rigs(sizes):
        provenance = provenance_by_asset(run)
        rig = read_rig(run.absolute(record.output))
        if not (rig.n_bones and rig.faces.size):
            continue
        item = WorkItem(record.asset_id, record.output_hash or "",
                        {"rig": record.output, "split": "train", "small": False,
                         "provenance": provenance.get(record.asset_id)})
        assets.append({"run": run, "item": item, "rig": rig, "loop": loop_inputs(rig),
                       "reference": reference_folders(WORK / "shard-reference" / record.asset_id, rig, config),
                       "extract_s": record.seconds or 0.0, "seed": asset_seed(record.asset_id, config.shard.seed)})
    n = len(assets)
    samples = sum(len(a["reference"]) for a in assets)
    say(f"  shard: {n} rigs ({samples} samples with their keyframe poses), {repeats} repeats")

    def ours_once(a) -> object:
        return stage.process(a["item"], a["run"], config, None)

    def sampling_once(a) -> object:
        r = a["rig"]
        return sample_surface_points(r.vertices, r.faces, r.weight_indptr, r.weight_bones, r.weight_values,
                                     r.n_bones, count=points, seed=a["seed"])

    def loop_once(a) -> object:
        return python_loop_sample(**a["loop"], count=points, seed=a["seed"])

    def voxels_once(a) -> object:
        r = a["rig"]
        return lattice_voxels(r.vertices.astype(np.float64), r.faces)

    def reference_once(a) -> None:
        for folder in a["reference"]:
            reference_sample(folder, points)

    def per_asset(function) -> float:
        started = time.perf_counter()
        for a in assets:
            function(a)
        return (time.perf_counter() - started) / n

    for a in assets:  # warm-up (imports, caches)
        ours_once(a)
        sampling_once(a)
    ours, sampling, loop, voxels = [], [], [], []
    for _ in range(repeats):  # interleaved
        ours.append(per_asset(ours_once))
        sampling.append(per_asset(sampling_once))
        loop.append(per_asset(loop_once))
        voxels.append(per_asset(voxels_once))
    # The reference takes ~0.4 s per sample (minutes over all samples): one pass, its every ratio
    # against one repeat of ours.
    reference = [per_asset(reference_once)]
    extract_per_asset = sum(a["extract_s"] for a in assets) / n

    # Write throughput over the per-asset tables the last `process` calls wrote.
    tables = []
    for a in assets:
        run, asset_id = a["run"], a["item"].asset_id
        tables.append((asset_id, "train", run.output_path("shard", asset_id, f".samples{ASSET_TABLE_SUFFIX}"),
                       run.output_path("shard", asset_id, f".mesh{ASSET_TABLE_SUFFIX}")))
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
            "shard_vs_python_loop": figure([reference[0] / o for o in ours], "x (speedup)"),
            "shard_with_pack_vs_python_loop": figure(
                [reference[0] / (o + w / n) for o, w in zip(ours, write_s)], "x (speedup)"),
            "shard_vs_lean_python_loop": figure(ratios(loop, ours), "x (speedup)"),
            "sampling_vs_python_loop": figure(ratios(loop, sampling), "x (speedup)"),
            "shard_seconds_per_asset": figure(ours, "s"),
            "sampling_seconds_per_asset": figure(sampling, "s"),
            "python_loop_seconds_per_asset": figure(reference, "s"),
            "python_loop_seconds_per_sample": figure([reference[0] * n / samples], "s"),
            "lean_python_loop_seconds_per_asset": figure(loop, "s"),
            "shard_vs_extract_per_asset": figure([o / extract_per_asset for o in ours], "ratio"),
            "voxels_seconds_per_asset": figure(voxels, "s"),
            "voxels_vs_shard_per_asset": figure(ratios(voxels, ours), "ratio"),
            "shard_write_mb_per_s": figure([shard_bytes / 2**20 / s for s in write_s], "MB/s"),
            "shard_write_samples_per_s": figure([rows / s for s in write_s], "samples/s"),
        },
        "rigs": n,
        "samples": samples,
        "points": points,
        "extract_job_seconds_per_asset": extract_per_asset,
        "write": {"shard_mb": shard_bytes / 2**20, "sample_rows": rows, "assets": n},
    }


if __name__ == "__main__":
    print(json.dumps(run(Sizes(quick="--quick" in sys.argv)), indent=2, default=str))
