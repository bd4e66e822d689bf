"""shard: kept assets -> training samples (8192 points, joints, connectivity, sparse weights) -> shards.

Per asset (in parallel tasks): sample the rest mesh uniformly by area (seeded by the asset id), repair
tails (the paper's Fig. S1) from the sampled weights, derive joints and connectivity; for a training
asset, add up to `max_poses` keyframe poses chosen by pose variation (anymate_data/geometry/poses.py):
the mesh is posed by linear blend skinning with the rig's own weights and matrices, the points keep
their rest-pose surface positions (same faces and barycentric coordinates, so weights carry over
exactly), the bones move with their own matrices, and the posed sample is re-centered and re-scaled
into [-1, 1] before its tails are repaired. Each asset's rows go to per-asset tables (Arrow IPC); once
all tasks are done, `finalize` packs them into the shards (anymate_data/shards/writer.py) with the
index, and the shards replace the previous ones whole. The rig is extract's output, found from
extract's record; the provenance columns come from the registering stages' records, by asset id.

A record's `output` is the asset's samples table. Record details (`ShardStage.Details`):

| field | type | meaning |
|---|---|---|
| split | str | the filter's split |
| samples | int | rows written: the rest pose and the keyframe poses |
| poses | list[str] | the keyframe samples' ids |
| tails_moved, bones_added | int | what tail repair did to the rest skeleton |
| weight_fallback_points | int | points whose face had no weight, given the nearest weighted vertex's |
"""

from __future__ import annotations

import dataclasses

import numpy as np

from anymate_data.config import Config
from anymate_data.geometry.joints import joints_and_connectivity
from anymate_data.geometry.poses import (SampledCorners, normalize_to_unit_box, posed_bones, posed_surfaces,
                                         select_keyframes)
from anymate_data.geometry.sampling import asset_seed, sample_surface_points
from anymate_data.geometry.skinning import linear_blend_skinning
from anymate_data.geometry.tails import repair_tails
from anymate_data.rig import Rig, read_rig
from anymate_data.run.layout import RunDir
from anymate_data.run.records import Record
from anymate_data.run.tasks import WorkItem
from anymate_data.shards.schema import SCHEMA_VERSION
from anymate_data.shards.writer import ASSET_TABLE_SUFFIX, pack_shards, rows_to_table, write_asset_table
from anymate_data.run.engine import Stage, Upstream, read_stage_records
from anymate_data.run.provenance import Provenance, provenance_by_asset

PROVENANCE_COLUMNS = {"source": "source", "file_identifier": "fileIdentifier", "license": "license",
                      "sha256": "sha256", "file_type": "file_type"}


@dataclasses.dataclass(frozen=True)
class ShardDetails:
    split: str
    samples: int
    poses: list[str]
    tails_moved: int
    bones_added: int
    weight_fallback_points: int


def provenance_columns(asset_id: str, provenance: Provenance | None) -> dict:
    """The shards' provenance columns of an asset (every one null where nothing registered it)."""
    values = {column: getattr(provenance, key, None) for column, key in PROVENANCE_COLUMNS.items()}
    values["sha256"] = values["sha256"] or asset_id
    return {k: (str(v) if v is not None else None) for k, v in values.items()}


def sample_row(asset_id: str, sample_id: str, pose: tuple[str | None, float | None], points, normals, sample,
               heads, tails, parents, names, rig: Rig, common: dict) -> dict:
    """One samples-table row: tail repair and joints of a (rest or posed) skeleton over its points."""
    weights = (sample.weight_indptr, sample.weight_bones, sample.weight_values)
    repaired = repair_tails(heads, tails, parents, names, points, weights)
    graph = joints_and_connectivity(repaired.heads, repaired.tails, repaired.parents)
    action, frame = pose
    return {
        "sample_id": sample_id, "asset_id": asset_id, **common,
        "pose": "rest" if action is None else "keyframe", "pose_action": action,
        "pose_frame": None if frame is None else float(frame),
        "num_points": int(points.shape[0]),
        "points": points, "normals": normals,
        "num_joints": int(graph.joints.shape[0]), "joints": graph.joints,
        "connectivity": graph.connectivity,
        "bone_joints": np.stack([graph.bone_head_joint, graph.bone_tail_joint], axis=1),
        "num_bones": int(repaired.heads.shape[0]), "bone_names": [str(n) for n in repaired.names],
        "bone_heads": repaired.heads, "bone_tails": repaired.tails,
        "bone_parents": repaired.parents.astype(np.int32),
        "weight_indptr": sample.weight_indptr.astype(np.int32), "weight_bones": sample.weight_bones,
        "weight_values": sample.weight_values,
        "num_vertices": rig.n_vertices, "num_faces": int(rig.faces.shape[0]),
        "tails_moved": int(repaired.summary["tails_moved"]), "bones_added": int(repaired.summary["bones_added"]),
        "voxels": None,
    }


def asset_rows(asset_id: str, rig: Rig, split: str, small: bool, provenance: Provenance | None,
               config: Config) -> tuple[list[dict], dict]:
    """All sample rows of one asset (rest, then chosen keyframes) and a summary for its record."""
    s = config.shard
    sample = sample_surface_points(rig.vertices, rig.faces, rig.weight_indptr, rig.weight_bones, rig.weight_values,
                                   rig.n_bones, count=s.points, seed=asset_seed(asset_id, s.seed))
    common = {"split": split, "small": small, **provenance_columns(asset_id, provenance)}
    skeleton = (rig.bone_heads, rig.bone_tails, rig.bone_parents, rig.bone_names)
    rows = [sample_row(asset_id, asset_id, (None, None), sample.points, sample.normals, sample, *skeleton, rig, common)]
    chosen = np.zeros(0, dtype=np.int64)
    if split == "train" and rig.n_poses and s.max_poses:
        heads_k, tails_k = posed_bones(rig.bone_heads, rig.bone_tails, rig.pose_matrices)
        chosen, _ = select_keyframes(rig.bone_heads, heads_k, s.max_poses, s.min_pose_variation)
    pose_frames: list[tuple[np.ndarray, float]] = []  # each keyframe row's normalization
    if chosen.size:
        posed_points, posed_normals = posed_surfaces(SampledCorners.of(rig, sample.face_index),
                                                     rig.pose_matrices[chosen], sample)
        for k, points, normals in zip(chosen, posed_points, posed_normals):
            center, scale = normalize_to_unit_box(points)
            action = str(rig.action_names[rig.pose_action[k]])
            frame = float(rig.pose_frame[k])
            rows.append(sample_row(
                asset_id, f"{asset_id}@{action}:{frame:g}", (action, frame),
                (points - center) * scale, normals, sample,
                (heads_k[k] - center) * scale, (tails_k[k] - center) * scale, rig.bone_parents, rig.bone_names,
                rig, common,
            ))
            pose_frames.append((center, scale))
    if s.voxels:
        add_voxels(rows, rig, chosen, pose_frames, s.voxels)
    summary = {"samples": len(rows), "poses": [rows[i + 1]["sample_id"] for i in range(len(chosen))],
               "tails_moved": rows[0]["tails_moved"], "bones_added": rows[0]["bones_added"],
               "weight_fallback_points": int(sample.weight_fallback.sum())}
    return rows, summary


def add_voxels(rows: list[dict], rig: Rig, chosen: np.ndarray, pose_frames: list, resolution: int) -> None:
    """Each row's occupied voxels: the rest mesh for the rest row, then the mesh posed by each chosen
    keyframe, normalized as that row's points were (`pose_frames`: its (center, scale))."""
    from anymate_data.geometry.voxels import lattice_voxels

    meshes = [rig.vertices.astype(np.float64)]
    if chosen.size:
        posed = linear_blend_skinning(rig.vertices, rig.weight_indptr, rig.weight_bones, rig.weight_values,
                                      rig.pose_matrices[chosen])
        meshes += [(mesh - center) * scale for mesh, (center, scale) in zip(posed, pose_frames)]
    for row, mesh in zip(rows, meshes):
        row["voxels"] = lattice_voxels(mesh, rig.faces, resolution)


def mesh_row(asset_id: str, rig: Rig, split: str, provenance: Provenance | None) -> dict:
    return {
        "asset_id": asset_id, "split": split, **provenance_columns(asset_id, provenance),
        "num_vertices": rig.n_vertices, "vertices": rig.vertices,
        "num_faces": int(rig.faces.shape[0]), "faces": rig.faces,
        "num_bones": rig.n_bones, "bone_names": [str(n) for n in rig.bone_names],
        "bone_heads": rig.bone_heads, "bone_tails": rig.bone_tails,
        "bone_parents": rig.bone_parents,
        "weight_indptr": rig.weight_indptr.astype(np.int32), "weight_bones": rig.weight_bones,
        "weight_values": rig.weight_values, "center": rig.center.astype(np.float64), "scale": float(rig.scale),
    }


class ShardStage(Stage):
    name = "shard"
    Details = ShardDetails

    def output_options(self, config: Config) -> dict:
        s = config.shard
        return {"points": s.points, "seed": s.seed, "max_poses": s.max_poses, "min_pose_variation": s.min_pose_variation,
                "asset_tables": ASSET_TABLE_SUFFIX, "voxels": s.voxels, "schema_version": SCHEMA_VERSION}

    def work_items(self, run: RunDir, config: Config, upstream: Upstream, decided: None) -> list[WorkItem]:
        provenance = provenance_by_asset(run)
        rigs = upstream.of("extract")
        return [
            WorkItem(r.asset_id, r.input_hash or "", {"rig": rigs[r.asset_id].output, "split": r.details["split"],
                                                      "small": r.details["small"],
                                                      "provenance": provenance.get(r.asset_id)})
            for r in upstream.ok()
        ]

    def process(self, item: WorkItem, run: RunDir, config: Config, resources) -> Record:
        p = item.payload
        rig = read_rig(run.absolute(p["rig"]))
        rows, summary = asset_rows(item.asset_id, rig, p["split"], p["small"], p["provenance"], config)
        samples_path = run.output_path(self.name, item.asset_id, f".samples{ASSET_TABLE_SUFFIX}")
        mesh_path = run.output_path(self.name, item.asset_id, f".mesh{ASSET_TABLE_SUFFIX}")
        mesh = mesh_row(item.asset_id, rig, p["split"], p["provenance"])
        write_asset_table(mesh_path, rows_to_table([mesh], "meshes"), "meshes")
        samples_hash = write_asset_table(samples_path, rows_to_table(rows, "samples"), "samples")
        return Record(item.asset_id, self.name, "ok", output=run.relative(samples_path),
                      output_hash=samples_hash, details=ShardDetails(split=p["split"], **summary))

    def finalize(self, run: RunDir, config: Config, upstream: Upstream) -> None:
        filter_records = upstream.records()
        kept = {r.asset_id for r in filter_records if r.status == "ok"}
        assets = [
            (r.asset_id, r.details["split"], run.absolute(r.output),
             run.output_path(self.name, r.asset_id, f".mesh{ASSET_TABLE_SUFFIX}"))
            for r in read_stage_records(run, self.name) if r.status == "ok" and r.asset_id in kept
        ]
        test_assets = sorted(r.asset_id for r in filter_records if r.status == "ok" and r.details["split"] == "test")
        test_set = set(test_assets)
        test_duplicates = sorted(r.asset_id for r in filter_records if r.details["duplicate_of"] in test_set)
        pack_shards(run.shards, assets, config.shard.rows_per_shard,
                    extra_index={"test_assets": test_assets, "test_duplicates": test_duplicates})
