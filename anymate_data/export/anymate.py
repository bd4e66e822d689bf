"""`export --format anymate`: a run's shards as the records of the released Anymate dataset.

The paper's official code loads `torch.save`d lists of dicts (`DIR/Anymate_train_<k>.pt`,
`DIR/Anymate_test.pt`) and batches them with a collate function that hard-codes 8192 points and pads
joints to 96 and bones to 64. This module writes exactly those records from our shard rows; each field
is described in docs/EXPORT.md. In short, per sample (a rest pose or a keyframe pose):

* the official frame: the mesh is scaled so its largest bbox side is 1, centered in x and y and set
  on z = 0 (Blender axes), written with axes (x, z, -y) (Y up), then doubled and shifted down by the
  highest *sampled* point (before doubling). `official_frame` maps our normalized space there.
* `pc` (8192, 6) float32 points and normals; `bones` (B, 6) heads and tails of the file's own bones
  (the extra bones our tail repair appends are left out, as upstream does); `joints` / `conns` from
  those bones; `skins_index` / `skins_weight` per point, padded with -1 / 0; `vox` the occupied cells
  of the 64^3 lattice the official consumers read (cell i at -1 + i / 32 in the `pc` frame; why this
  and not the published script's pooled grid: docs/EXPORT.md); test records also carry the mesh.

An asset the official collate cannot hold (more than 96 joints or 64 bones, or not 8192 points) is left
out with a counted reason, never truncated.
"""

from __future__ import annotations

import dataclasses
import json
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from anymate_data.errors import UserError
from anymate_data.export.torch_file import save_atomic
from anymate_data.geometry.joints import joints_and_connectivity
from anymate_data.geometry.sampling import bounds, cross_rows
from anymate_data.geometry.voxels import lattice_voxels
from anymate_data.shards.reader import shard_files, table_rows

OFFICIAL_POINTS = 8192
MAX_JOINTS = 96  # the official collate pads joints to 96
MAX_BONES = 64  # and bones to 64
DEFAULT_CHUNK_RECORDS = 10_000  # records per Anymate_train_<k>.pt
SPLITS = ("train", "test", "all")


@dataclasses.dataclass
class ExportResult:
    out: str
    records: dict[str, int]  # split -> records written
    left_out: dict[str, int]  # reason -> samples left out
    files: list[str]

    def line(self) -> str:
        kept = ", ".join(f"{n} {split}" for split, n in self.records.items())
        out = ", ".join(f"{n} {reason}" for reason, n in sorted(self.left_out.items())) or "none"
        return f"export: {kept} records in {len(self.files)} files ({self.out}); left out: {out}"


@dataclasses.dataclass(frozen=True)
class OfficialFrame:
    """Our normalized space -> the official frame: `official = ((p - origin) * scale) @ AXES.T`, then
    y doubled-and-shifted: `pc = 2 * official - (0, y_max, 0)`."""

    origin: np.ndarray  # (3,) float64, our space: bbox center in x, y; bbox bottom in z
    scale: float  # 1 / largest bbox side
    y_max: float  # the highest sampled point's official y, before doubling

    def points(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) float64 in the official frame (the `pc` coordinates)."""
        return self.unit_cube(points) * 2.0 - np.array([0.0, self.y_max, 0.0])

    def unit_cube(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) float64 in the frame the official mesh file is written in (before doubling)."""
        return to_y_up((np.asarray(points, np.float64) - self.origin) * self.scale)


def to_y_up(points: np.ndarray) -> np.ndarray:
    """Blender's Z-up axes to the official Y-up ones: (x, y, z) -> (x, z, -y)."""
    return np.stack([points[:, 0], points[:, 2], -points[:, 1]], axis=1)


def official_frame(mesh_vertices: np.ndarray, sample_points: np.ndarray) -> OfficialFrame:
    """The official normalization of one sample: from its mesh's bbox and its sampled points."""
    low, high = (corner.astype(np.float64) for corner in bounds(np.asarray(mesh_vertices)))
    side = float((high - low).max())
    if not side > 0:
        raise ValueError("a mesh of zero size")
    origin = np.array([(low[0] + high[0]) / 2, (low[1] + high[1]) / 2, low[2]])
    frame = OfficialFrame(origin, 1.0 / side, 0.0)
    y_max = float(frame.unit_cube(sample_points)[:, 1].max())
    return dataclasses.replace(frame, y_max=y_max)


def padded_weights(indptr: np.ndarray, bones: np.ndarray, values: np.ndarray, n_rows: int):
    """CSR weights as the official (rows, K) int8 bone indices (ascending, padded -1) and float16 weights
    (padded 0), K the largest number of non-zero weights of a row."""
    counts = np.diff(indptr)
    keep = values > 0
    rows = np.repeat(np.arange(n_rows), counts)[keep]
    bones, values = bones[keep], values[keep]
    key = rows * (np.int64(bones.max()) + 1 if bones.size else 1) + bones
    if not np.all(key[1:] > key[:-1]):  # rows are in order in CSR; their bones need not be
        order = np.lexsort((bones, rows))
        rows, bones, values = rows[order], bones[order], values[order]
    per_row = np.bincount(rows, minlength=n_rows)
    width = max(int(per_row.max()) if per_row.size else 0, 1)
    starts = np.zeros(n_rows + 1, dtype=np.int64)
    np.cumsum(per_row, out=starts[1:])
    slot = np.arange(rows.size) - starts[rows]
    index = np.full((n_rows, width), -1, dtype=np.int8)
    weight = np.zeros((n_rows, width), dtype=np.float16)
    index[rows, slot] = bones
    weight[rows, slot] = values
    return index, weight


#: Vectors shorter than this have no direction (trimesh's zero tolerance, so that the normals are its own).
ZERO_LENGTH = float(np.finfo(np.float64).resolution * 100)


def _unit_rows(vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) rows scaled to length 1, rows shorter than ZERO_LENGTH left as zeros; and which were not."""
    length = np.sqrt(vectors[:, 0] ** 2 + vectors[:, 1] ** 2 + vectors[:, 2] ** 2)
    valid = length > ZERO_LENGTH
    unit = np.zeros_like(vectors)
    unit[valid] = vectors[valid] / length[valid, None]
    return unit, valid


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) float64 unit vertex normals, vertex order kept: the unit normals of the faces around each
    vertex, each weighted by the face's corner angle at it (Thuermer & Wuethrich 1998), as trimesh
    computes a mesh's vertex normals (the official preprocessing reads trimesh's). Faces of zero area
    are left out; a face whose corner angles are all zero counts with weight 1 at a vertex that no
    other face weighs; a vertex of no face gets (0, 0, 0)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    tri = vertices[faces]
    face_normal, has_area = _unit_rows(cross_rows(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
    u, v, w = (_unit_rows(tri[:, b] - tri[:, a])[0] for a, b in ((0, 1), (0, 2), (1, 2)))
    angles = np.empty(faces.shape)
    angles[:, 0] = np.arccos(np.clip(_sum3(u * v), -1.0, 1.0))
    angles[:, 1] = np.arccos(np.clip(-_sum3(u * w), -1.0, 1.0))
    angles[:, 2] = np.pi - angles[:, 0] - angles[:, 1]
    faces, face_normal, angles = faces[has_area], face_normal[has_area], angles[has_area]
    corners = faces.reshape(-1)
    if not angles.all():
        total = np.bincount(corners, weights=angles.reshape(-1), minlength=vertices.shape[0])
        angles = np.where(total[faces] > 0.0, angles, 1.0)
    summed = np.stack([np.bincount(corners, weights=(angles * face_normal[:, c : c + 1]).reshape(-1),
                                   minlength=vertices.shape[0]) for c in range(3)], axis=1)
    return _unit_rows(summed)[0]


def _sum3(a: np.ndarray) -> np.ndarray:
    return a[:, 0] + a[:, 1] + a[:, 2]


def sample_record(row: dict, mesh: dict, mesh_vertices: np.ndarray, with_mesh: bool):
    """The official record of one sample row (as `iter_rows` gives it), with numpy arrays where the official
    record has tensors (`torch_file.save` turns them into tensors), or (None, reason) when it cannot be held.

    mesh_vertices : (V, 3) the asset's mesh in the row's space (posed for a keyframe sample).
    """
    if int(row["num_points"]) != OFFICIAL_POINTS:
        return None, "points_not_8192"
    n_own = int(row["num_bones"]) - int(row["bones_added"])
    if n_own > MAX_BONES:
        return None, "too_many_bones"
    heads, tails = row["bone_heads"][:n_own], row["bone_tails"][:n_own]
    graph = joints_and_connectivity(heads, tails, row["bone_parents"][:n_own])
    n_joints = int(graph.joints.shape[0])
    if n_joints > MAX_JOINTS:
        return None, "too_many_joints"
    connectivity = np.where(graph.connectivity >= 0, graph.connectivity, np.arange(n_joints))

    frame = official_frame(mesh_vertices, row["points"])
    normals = to_y_up(row["normals"])
    pc = np.concatenate([frame.points(row["points"]), normals], axis=1)
    index, weight = padded_weights(np.asarray(row["weight_indptr"]), np.asarray(row["weight_bones"]),
                                   np.asarray(row["weight_values"]), OFFICIAL_POINTS)
    faces = np.asarray(mesh["faces"], dtype=np.int64)
    record = {
        "name": row["sample_id"],
        "pc": (pc.astype(np.float32)),
        "vox": (lattice_voxels(frame.points(mesh_vertices), faces)),
        "joints": (frame.points(graph.joints).astype(np.float32)),
        "joints_num": n_joints,
        "conns": (connectivity.astype(np.int8)),
        "bones": (np.concatenate([frame.points(heads), frame.points(tails)], 1).astype(np.float32)),
        "bones_num": n_own,
        "skins_index": (index),
        "skins_weight": (weight),
    }
    if with_mesh:
        vertices = frame.points(mesh_vertices)
        mesh_index, mesh_weight = padded_weights(np.asarray(mesh["weight_indptr"]), np.asarray(mesh["weight_bones"]),
                                                 np.asarray(mesh["weight_values"]), int(mesh["num_vertices"]))
        mesh_normals = to_y_up(vertex_normals(mesh_vertices, faces))
        record.update({
            "mesh_pc": (np.concatenate([vertices, mesh_normals], 1).astype(np.float32)),
            "mesh_face": (faces.astype(np.int32)),
            "mesh_skins_index": (mesh_index),
            "mesh_skins_weight": (mesh_weight),
        })
    return record, None


def export_anymate(run_root: Path, out: Path, split: str = "all", chunk_records: int = DEFAULT_CHUNK_RECORDS,
                   workers: int | None = None, say=None) -> ExportResult:
    """Write the official records of a run's shards under `out` (see the module docstring).

    workers : processes that build the records (the run's `run.workers` by default); the files are
    the same for any number.
    """
    if split not in SPLITS:
        raise UserError(f"export: --split must be one of {', '.join(SPLITS)}; got {split!r}")
    if chunk_records < 1:
        raise UserError("export: --chunk-size must be at least 1")
    from anymate_data.config import config_from_dict
    from anymate_data.executors.local import ordered_map
    from anymate_data.run.layout import RunDir

    run = RunDir(Path(run_root))
    if not run.shards.is_dir() or not shard_files(run.shards, "samples"):
        raise UserError(f"export: {run.shards} holds no sample shards; run `anymate-data shard {run.root}` first")
    stored = config_from_dict(run.stored_config() or {})
    workers = stored.run.workers if workers is None else workers
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, int] = {}
    left_out: Counter = Counter()
    files: list[str] = []
    parts = ("train", "test") if split == "all" else (split,)
    # Both splits on one pool of workers: their start-up is paid once.
    jobs = [GroupJob(str(run.root), stored.shard, samples, group, meshes, part)
            for part in parts for samples, group, meshes in _row_groups(run, part)]
    results = iter(zip(jobs, ordered_map(group_records, jobs, workers)))
    pending = next(results, None)
    for part in parts:
        records, chunk = [], 0
        written[part] = 0
        while pending is not None and pending[0].split == part:
            for record, reason in pending[1]:
                if record is None:
                    left_out[reason] += 1
                    continue
                records.append(record)
                if part == "train" and len(records) == chunk_records:
                    files.append(save_atomic(records, out / f"Anymate_train_{chunk}.pt"))
                    written[part] += len(records)
                    records, chunk = [], chunk + 1
            pending = next(results, None)
        if part == "test":
            files.append(save_atomic(records, out / "Anymate_test.pt"))
        elif records or chunk == 0:
            files.append(save_atomic(records, out / f"Anymate_train_{chunk}.pt"))
        written[part] += len(records)
    result = ExportResult(str(out), written, dict(left_out), files)
    (out / "export.json").write_text(json.dumps(dataclasses.asdict(result), indent=2, sort_keys=True))
    return result


def _row_groups(run, part: str):
    """(samples file, row group, {asset id: (meshes file, row group)} of its assets) of each row group of
    a split's sample shards, in shard order: the workers read the rows themselves."""
    meshes = {}
    for path in shard_files(run.shards, "meshes", part):
        for group, ids in _group_asset_ids(path):
            meshes.update(dict.fromkeys(ids, (str(path), group)))
    for path in shard_files(run.shards, "samples", part):
        for group, ids in _group_asset_ids(path):
            yield str(path), group, {asset: meshes[asset] for asset in dict.fromkeys(ids)}


def _group_asset_ids(path: Path):
    parquet = pq.ParquetFile(path)
    for group in range(parquet.num_row_groups):
        yield group, parquet.read_row_group(group, columns=["asset_id"]).column("asset_id").to_pylist()


@dataclasses.dataclass(frozen=True)
class GroupJob:
    """One row group of sample rows, with where its assets' mesh rows are (sent to a worker)."""

    run_root: str
    shard: object  # the run's ShardSection: how its samples were drawn and normalized
    samples: str
    group: int
    meshes: dict  # asset id -> (meshes file, row group)
    split: str

    @property
    def with_mesh(self) -> bool:
        """Test records carry the mesh (the official evaluation reads it)."""
        return self.split == "test"


def group_records(job: GroupJob) -> list[tuple[dict | None, str | None]]:
    """`sample_record` of each row of a row group, in order."""
    from anymate_data.run.layout import RunDir

    meshes = {}
    for path, group in dict.fromkeys(job.meshes.values()):  # each mesh row group read once
        meshes.update((row["asset_id"], row) for row in table_rows(pq.ParquetFile(path).read_row_group(group))
                      if row["asset_id"] in job.meshes)
    posing = PosedMeshes(RunDir(Path(job.run_root)), job.shard)
    return [sample_record(row, meshes[row["asset_id"]], posing.mesh_of(row, meshes[row["asset_id"]]), job.with_mesh)
            for row in table_rows(pq.ParquetFile(job.samples).read_row_group(job.group))]


class PosedMeshes:
    """The asset mesh in a sample row's space: the rest mesh, or for a keyframe sample the mesh posed by
    the rig's skinning matrices and normalized as shard normalized that sample (by the bounding box of
    the rest sample's points on the posed mesh). The rig and the faces and barycentric coordinates of
    its sample are read or drawn once per asset."""

    def __init__(self, run, shard):
        self.run = run
        self.shard = shard
        self._asset = None

    def _rig_and_sample(self, asset_id: str):
        from anymate_data.geometry.poses import SampledCorners
        from anymate_data.geometry.sampling import asset_seed, sample_faces
        from anymate_data.rig import read_rig

        if self._asset is None or self._asset[0] != asset_id:
            rig = read_rig(self.run.output_path("extract", asset_id, ".npz"))
            # The draw of shard's sample_surface_points (same generator, same first use of it); only the
            # points are needed here, not their weights. Its barycentric coordinates are stored as float32.
            rng = np.random.default_rng(asset_seed(asset_id, self.shard.seed))
            face_index, barycentric = sample_faces(rig.vertices, rig.faces, self.shard.points, rng)
            self._asset = (asset_id, rig, SampledCorners.of(rig, face_index), barycentric.astype(np.float32))
        return self._asset[1:]

    def mesh_of(self, row: dict, mesh: dict) -> np.ndarray:
        vertices = np.asarray(mesh["vertices"], dtype=np.float64)
        if row["pose"] == "rest":
            return vertices
        from anymate_data.geometry.poses import normalize_to_unit_box, posed_points
        from anymate_data.geometry.skinning import linear_blend_skinning

        rig, corners, barycentric = self._rig_and_sample(row["asset_id"])
        names = [str(name) for name in rig.action_names]
        poses = np.flatnonzero((np.asarray(names)[rig.pose_action] == row["pose_action"])
                               & np.isclose(rig.pose_frame, row["pose_frame"]))
        if poses.size != 1:
            raise UserError(f"export: the rig of {row['asset_id']} has no pose {row['sample_id']}; rerun extract "
                            "and shard")
        matrices = rig.pose_matrices[poses]
        center, scale = normalize_to_unit_box(posed_points(corners, matrices, barycentric)[0])
        posed = linear_blend_skinning(rig.vertices, rig.weight_indptr, rig.weight_bones, rig.weight_values,
                                      matrices)[0]
        return (posed - center) * scale
