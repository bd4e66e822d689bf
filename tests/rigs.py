"""Rig records built in code (no Blender): a tube skinned to a chain of bones, with keyframe poses.

The skinning matrices are exact (M_b = G_b(pose) @ G_b(rest)^-1 from a forward-kinematics chain), so
tests know the right answer for posed bones and posed meshes.
"""

from __future__ import annotations

import numpy as np

from anymate_data.rig import Rig


def rotation_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    m = np.eye(4)
    m[1:3, 1:3] = [[c, -s], [s, c]]
    return m


def translation(offset) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = offset
    return m


def tube(n_rings: int, ring_vertices: int, length: float, radius: float):
    """A closed tube along +z from 0 to length: (V, 3) vertices, (F, 3) faces (outward, capped)."""
    z = np.linspace(0.0, length, n_rings)
    angle = np.linspace(0.0, 2 * np.pi, ring_vertices, endpoint=False)
    ring = np.stack([radius * np.cos(angle), radius * np.sin(angle), np.zeros_like(angle)], axis=1)
    vertices = (ring[None, :, :] + np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=1)[:, None, :]).reshape(-1, 3)
    faces = []
    for r in range(n_rings - 1):
        for k in range(ring_vertices):
            a, b = r * ring_vertices + k, r * ring_vertices + (k + 1) % ring_vertices
            c, d = a + ring_vertices, b + ring_vertices
            faces += [[a, b, d], [a, d, c]]
    bottom, top = len(vertices), len(vertices) + 1
    vertices = np.vstack([vertices, [[0, 0, 0], [0, 0, length]]])
    last = (n_rings - 1) * ring_vertices
    for k in range(ring_vertices):
        faces.append([bottom, (k + 1) % ring_vertices, k])
        faces.append([top, last + k, last + (k + 1) % ring_vertices])
    return vertices, np.asarray(faces, dtype=np.int64)


def chain_rig(n_bones: int = 10, n_rings: int = 24, ring_vertices: int = 12, angles=(0.5, -0.4, 0.15),
              seed: int = 0, name_prefix: str = "bone") -> Rig:
    """A tube in [-1, 1] skinned to a straight chain of `n_bones`, one keyframe per angle."""
    rng = np.random.default_rng(seed)
    length = 2.0
    vertices, faces = tube(n_rings, ring_vertices, length, radius=0.2 + 0.05 * rng.random())
    vertices[:, 2] -= 1.0  # centered: z in [-1, 1]
    bone_length = length / n_bones
    heads = np.stack([np.zeros(n_bones), np.zeros(n_bones), -1.0 + bone_length * np.arange(n_bones)], axis=1)
    tails = heads + [0, 0, bone_length]
    parents = np.arange(-1, n_bones - 1)

    # Weights: linear falloff along z between neighbouring bone centers (1 to 2 influences per vertex).
    centers = (heads[:, 2] + tails[:, 2]) / 2
    position = np.clip((vertices[:, 2] - centers[0]) / bone_length, 0, n_bones - 1)
    lower = np.floor(position).astype(int)
    upper = np.minimum(lower + 1, n_bones - 1)
    frac = position - lower
    dense = np.zeros((len(vertices), n_bones))
    np.add.at(dense, (np.arange(len(vertices)), lower), 1 - frac)
    np.add.at(dense, (np.arange(len(vertices)), upper), frac)
    rows, cols = np.nonzero(dense > 1e-9)
    indptr = np.zeros(len(vertices) + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=len(vertices)), out=indptr[1:])

    # Forward kinematics: every bone bends by `angle` about x at its head.
    rest_global = np.stack([translation(h) for h in heads])
    poses = []
    for angle in angles:
        posed = []
        for b in range(n_bones):
            local = translation(heads[b] - (heads[parents[b]] if b else [0, 0, 0])) @ rotation_x(angle)
            posed.append(local if b == 0 else posed[parents[b]] @ local)
        poses.append(np.stack([g @ np.linalg.inv(r) for g, r in zip(posed, rest_global)]))
    pose_matrices = np.stack(poses) if poses else np.zeros((0, n_bones, 4, 4))
    return Rig(
        vertices=vertices.astype(np.float32), faces=faces.astype(np.int32),
        weight_indptr=indptr, weight_bones=cols.astype(np.int32), weight_values=dense[rows, cols].astype(np.float32),
        weight_sums_original=np.ones(len(vertices), np.float32),
        bone_names=np.asarray([f"{name_prefix}{i:02d}" for i in range(n_bones)]),
        bone_heads=heads.astype(np.float32), bone_tails=tails.astype(np.float32),
        bone_parents=parents.astype(np.int32), bone_deform=np.ones(n_bones, bool),
        bone_rest_matrices=rest_global.astype(np.float32), pose_matrices=pose_matrices.astype(np.float32),
        pose_action=np.zeros(len(angles), np.int32), pose_frame=np.arange(1, len(angles) + 1, dtype=np.float32),
        action_names=np.asarray(["bend"]), center=np.zeros(3), scale=np.asarray(1.0),
        meta={"counts": {"bones_before_pruning": n_bones}},
    )
