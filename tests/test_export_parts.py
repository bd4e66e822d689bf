"""Parts of the Anymate export that need no torch: the vertex normals of the test records' `mesh_pc`
against trimesh's own, which the official preprocessing reads (the same angle-weighted normals, on
closed, open, split and degenerate meshes), and the official padded weight rows against hand-written
ones."""

import numpy as np
import pytest
import trimesh

from anymate_data.export.anymate import padded_weights, vertex_normals


def _trimesh_normals(vertices, faces):
    return np.asarray(trimesh.Trimesh(vertices, faces, process=False).vertex_normals)


def _cases():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    yield "sphere", sphere.vertices, sphere.faces
    box = trimesh.creation.box()
    yield "box", box.vertices, box.faces
    yield "open half", sphere.vertices, sphere.faces[sphere.triangles_center[:, 2] > 0]
    # Split at a seam: the same positions twice, each copy with its own faces.
    split = np.concatenate([box.vertices, box.vertices])
    yield "split box", split, np.concatenate([box.faces[:6], box.faces[6:] + len(box.vertices)])
    rng = np.random.default_rng(5)
    points = rng.normal(size=(60, 3))
    faces = rng.integers(0, 60, size=(150, 3))
    faces[:5, 1] = faces[:5, 0]  # zero area: two corners the same vertex
    faces[5:10, 2] = faces[5:10, 1]
    yield "soup with degenerate faces and unused vertices", points, faces
    # A sliver: nonzero area, its angles 0, 0 and pi at float precision, and the only face of two vertices.
    thin = np.array([[0.0, 0, 0], [1, 0, 0], [2, 1e-9, 0], [0, 1, 0], [0, 0, 1]])
    yield "sliver", thin, np.array([[0, 1, 2], [0, 3, 4]])


@pytest.mark.parametrize("name,vertices,faces", list(_cases()), ids=[c[0] for c in _cases()])
def test_vertex_normals_are_trimeshs(name, vertices, faces):
    ours = vertex_normals(vertices, faces)
    expected = _trimesh_normals(vertices, faces)
    assert ours.shape == (len(vertices), 3)
    assert np.allclose(ours, expected, rtol=0, atol=1e-12), np.abs(ours - expected).max()
    lengths = np.linalg.norm(ours, axis=1)
    assert np.allclose(lengths[lengths > 0], 1.0)


def test_sphere_normals_point_outward():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    ours = vertex_normals(sphere.vertices, sphere.faces)
    radial = sphere.vertices / np.linalg.norm(sphere.vertices, axis=1, keepdims=True)
    assert np.min(np.sum(ours * radial, axis=1)) > 0.99


@pytest.mark.parametrize("bone_order", ["ascending", "shuffled"])
def test_padded_weights_by_hand(bone_order):
    # Row 0: bones 3, 1 (0.25, 0.75); row 1: none; row 2: bone 2 and a zero weight on bone 0; row 3: 0, 1, 4.
    rows = [[(1, 0.75), (3, 0.25)], [], [(0, 0.0), (2, 1.0)], [(0, 0.5), (1, 0.25), (4, 0.25)]]
    if bone_order == "shuffled":
        rows = [list(reversed(r)) for r in rows]
    indptr = np.cumsum([0] + [len(r) for r in rows])
    bones = np.array([b for r in rows for b, _ in r], dtype=np.int32)
    values = np.array([w for r in rows for _, w in r], dtype=np.float32)
    index, weight = padded_weights(indptr, bones, values, 4)
    assert index.dtype == np.int8 and weight.dtype == np.float16
    assert index.tolist() == [[1, 3, -1], [-1, -1, -1], [2, -1, -1], [0, 1, 4]]
    assert weight.tolist() == [[0.75, 0.25, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, 0.25, 0.25]]
