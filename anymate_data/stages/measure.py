"""measure: the per-asset values that `filter` decides on, computed in parallel from each rig record.

Counts after pruning, the skeleton-outside ratio (generalized winding numbers, valid on open and
self-intersecting meshes, on the tail-repaired skeleton), quality triage values and the skeleton fingerprint for near-duplicate
search. Nothing is decided here; every value lands in the record's details, so each decision of
`filter` can be traced to a measured number. The stage writes no per-asset file: its records' `output`
is null (the rig is extract's output).

Record details (`MeasureStage.Details`; filter keeps all but the fingerprint as its `measured`):

| field | type | meaning |
|---|---|---|
| vertices, faces, bones | int | counts of the rig (bones after pruning unweighted ones) |
| bones_before_pruning, poses | int | bones the file had; keyframe poses of the rig |
| finite | bool | no NaN or infinity in vertices, weights, bones or poses |
| surface_area | float | of the mesh, in the normalized space |
| unweighted_fraction | float | of the vertices with no weight |
| low_weight_fraction | float | of the weighted vertices whose file weights summed below `filter.low_weight_sum` |
| zero_length_fraction | float | of the bones shorter than ZERO_BONE_LENGTH |
| outside_ratio | float | of the tail-repaired skeleton outside the mesh (generalized winding numbers) |
| mesh_hash | str | of the mesh's vertices and faces (exact duplicates) |
| fingerprint | `SkeletonFingerprint` | n_bones, topology, points (list of [x, y, z]), descriptor: what the near-duplicate search compares; null when the rig is not finite or has no bone |
"""

from __future__ import annotations

import dataclasses

import numpy as np

from anymate_data.config import Config
from anymate_data.errors import AssetFailed
from anymate_data.rig import read_rig
from anymate_data.run.layout import RunDir
from anymate_data.run.records import Record
from anymate_data.run.tasks import WorkItem
from anymate_data.run.engine import Stage, Upstream

# A bone shorter than this (in the normalized [-1, 1] space) counts as zero-length.
ZERO_BONE_LENGTH = 1e-6


@dataclasses.dataclass(frozen=True)
class SkeletonFingerprint:
    n_bones: int
    topology: str
    points: list[list[float]]
    descriptor: list[float]


@dataclasses.dataclass(frozen=True)
class Measured:
    """The measured values every filter rule reads (and filter's records keep)."""

    vertices: int
    faces: int
    bones: int
    bones_before_pruning: int
    poses: int
    finite: bool
    surface_area: float
    unweighted_fraction: float
    low_weight_fraction: float
    zero_length_fraction: float
    outside_ratio: float
    mesh_hash: str


@dataclasses.dataclass(frozen=True)
class MeasureDetails(Measured):
    fingerprint: SkeletonFingerprint | None


def fingerprint_record(fingerprint) -> SkeletonFingerprint:
    return SkeletonFingerprint(n_bones=int(fingerprint.n_bones), topology=fingerprint.topology,
                               points=np.round(fingerprint.points, 6).tolist(),
                               descriptor=fingerprint.descriptor.tolist())


def fingerprint_from_dict(data: dict):
    from anymate_data.geometry.dedupe import Fingerprint

    return Fingerprint(n_bones=int(data["n_bones"]), topology=data["topology"],
                       points=np.asarray(data["points"], dtype=np.float32),
                       descriptor=np.asarray(data["descriptor"], dtype=np.float64))


def measure_rig(rig, config: Config) -> MeasureDetails:
    """Every value the filter rules use, for one rig."""
    from anymate_data.geometry.dedupe import mesh_hash, skeleton_fingerprint
    from anymate_data.geometry.inside import skeleton_outside_ratio
    from anymate_data.geometry.sampling import face_areas
    from anymate_data.geometry.tails import repair_tails

    n_vertices, n_bones = rig.n_vertices, rig.n_bones
    arrays = (rig.vertices, rig.weight_values, rig.bone_heads, rig.bone_tails, rig.pose_matrices)
    finite = bool(all(np.isfinite(a).all() for a in arrays))
    area = float(face_areas(rig.vertices, rig.faces.reshape(-1, 3)).sum())
    row_counts = np.diff(rig.weight_indptr)
    weighted = row_counts > 0
    low_sum = weighted & (rig.weight_sums_original < config.filter.low_weight_sum)
    bone_lengths = np.linalg.norm(rig.bone_tails - rig.bone_heads, axis=1)
    outside = 1.0
    if finite and n_bones and rig.faces.size:
        # Importers guess tails (FBX and glTF store none; Collada's point along +Y), so the inside test
        # runs on the repaired skeleton the shards will hold, whose bones mostly join parent and child.
        repaired = repair_tails(rig.bone_heads, rig.bone_tails, rig.bone_parents, rig.bone_names, rig.vertices,
                                (rig.weight_indptr, rig.weight_bones, rig.weight_values))
        outside = skeleton_outside_ratio(repaired.heads, repaired.tails, rig.vertices, rig.faces,
                                         per_bone=config.filter.bone_samples)
    fingerprint = skeleton_fingerprint(rig.bone_heads, rig.bone_tails, rig.bone_parents) if finite and n_bones else None
    return MeasureDetails(
        vertices=int(n_vertices),
        faces=int(rig.faces.shape[0]),
        bones=int(n_bones),
        bones_before_pruning=int(rig.meta.get("counts", {}).get("bones_before_pruning", n_bones)),
        poses=int(rig.n_poses),
        finite=finite,
        surface_area=area,
        unweighted_fraction=float(1.0 - weighted.mean()) if n_vertices else 1.0,
        low_weight_fraction=float(low_sum.sum() / max(1, weighted.sum())),
        zero_length_fraction=float((bone_lengths < ZERO_BONE_LENGTH).mean()) if n_bones else 0.0,
        outside_ratio=float(outside),
        mesh_hash=mesh_hash(rig.vertices, rig.faces),
        fingerprint=fingerprint_record(fingerprint) if fingerprint is not None else None,
    )


class MeasureStage(Stage):
    name = "measure"
    Details = MeasureDetails

    def output_options(self, config: Config) -> dict:
        return {"bone_samples": config.filter.bone_samples, "low_weight_sum": config.filter.low_weight_sum}

    def work_items(self, run: RunDir, config: Config, upstream: Upstream, decided: None) -> list[WorkItem]:
        return [WorkItem(record.asset_id, record.output_hash or "", {"rig": record.output})
                for record in upstream.ok()]

    def process(self, item: WorkItem, run: RunDir, config: Config, resources) -> Record:
        try:
            rig = read_rig(run.absolute(item.payload["rig"]))
        except (OSError, ValueError, KeyError) as exc:
            raise AssetFailed("rig_unreadable", str(exc)) from None
        return Record(item.asset_id, self.name, "ok", details=measure_rig(rig, config))
