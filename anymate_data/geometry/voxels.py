"""Solid occupancy grids of triangle meshes (for the official Anymate ``vox`` field).

What the official consumers expect
----------------------------------
The Anymate code (Deng et al. 2025) stores in each record ``vox``: the occupied cells of a solid
voxelization of the normalized mesh, as an (N, 3) integer array of cell indices (int8 there; not a
dense grid, whatever its README table says), columns in the axis order of the record's points (the
Y-up frame of ``pc``). Every reader of it assumes a 64^3 grid over the cube [-1, 1]^3 of that frame
and reads index ``i`` (0..63) as the coordinate ``-1 + i / 32``: the volumetric joint decoders query
the network at those points and build their Gaussian heat-map targets (sigma = 1/32) there, keypoint
extraction scatters the predictions into a 64^3 volume and maps cells back with ``i / 32 - 1``, and
the skeleton evaluation rounds bone samples to ``round(32 p + 32)`` (clipped to 0..63) to count the
samples outside the occupied cells. The trainer drops records whose ``vox`` is empty and subsamples
those with more than 50 000 cells (more than a 32^3 grid has). The published preprocessing builds the
grid from binvox's exact surface voxelization with its interior fill, OR-pools it by 2 with a one-cell
dilation towards lower indices, and shifts it into the fixed box with a ceiling; the export module
(`anymate_data.export`) decides how to reproduce that.

What this module provides
-------------------------
* `solid_voxels`: a dense (R, R, R) bool grid over an axis-aligned cube ``[low, high]^3``; cell
  ``(i, j, k)`` covers ``[low + i h, low + (i + 1) h)`` along x, y, z (``h = (high - low) / R``, array
  axis 0 is x). A cell is occupied when the surface meets its closed box (an exact triangle/box
  overlap test, binvox's ``-e`` criterion) or when its center is inside the mesh by the generalized
  winding number (`anymate_data.geometry.inside`, ``|w| >= 0.5``; the absolute value accepts
  inward-oriented meshes). Unlike binvox's flood fill from outside, this still fills meshes with holes.
  `surface_voxels` is the first part alone.
* `occupied_indices` / `indices_to_grid`: dense grid <-> (N, 3) index form, rows in C order (x
  slowest, as ``argwhere`` gives them).
* `lattice_voxels`: the (N, 3) int8 index form on the consumers' own lattice (cell ``i`` centered on
  ``-1 + 2 i / R``) for a mesh already in the record's frame, with no pooling or dilation.
* `boundary_edges`, `closed_surface`, `closing_cap`: the mesh's boundary and a cap that closes it.

Surface cells: the cells holding a triangle's corners, the points where its edges cross the grid
planes and the points where the grid lines cross it (see `surface_voxels`); where rounding could decide
the side of a plane, the separating-axis test (Akenine-Möller 2001: three box axes, the triangle
normal, nine edge cross products) does. Interior cells: the winding number of the capped mesh, an
integer, counted along vertical rays and constant on the regions of cells the surface does not touch
(see `solid_voxels`). Everything is numpy, in bounded chunks; no Python loop runs over cells or faces.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from scipy import ndimage

from anymate_data.geometry.inside import INSIDE_THRESHOLD, winding_numbers
from anymate_data.geometry.sampling import bounds

#: Official grid resolution along each axis (the consumers' 64^3 over [-1, 1]^3).
OFFICIAL_RESOLUTION = 64
#: dtype of the official (N, 3) index array (a torch int8 tensor there).
OFFICIAL_INDEX_DTYPE = np.int8
#: (triangle, cell) pairs per separating-axis pass (bounds the float64 temporaries).
SURFACE_PAIR_CHUNK = 2**17
#: Relative slack on the box half-size in the overlap test, so a triangle lying exactly on a cell
#: boundary plane marks the cells on both sides regardless of float rounding.
BOX_SLACK = 1e-9
#: Up to this many (point, triangle) pairs the exact winding number is cheaper than building the
#: approximation's tree.
EXACT_WINDING_PAIRS = 2 * 10**6
#: (triangle, grid plane) and (triangle, grid line) pairs per pass (bounds the temporaries).
CROSSING_PAIR_CHUNK = 2**17
#: In cell units: a point this close to a grid plane, or a grid line this close to a triangle's edge,
#: is decided by the exact test (overlap, winding number) rather than by the side rounding puts it on.
NEAR_GRID = 1e-6


def voxel_size(resolution: int, low: float = -1.0, high: float = 1.0) -> float:
    """Edge length ``h = (high - low) / resolution`` of one cell."""
    if resolution < 1:
        raise ValueError("resolution must be >= 1")
    if not high > low:
        raise ValueError("high must be > low")
    return (high - low) / resolution


def voxel_centers(resolution: int, low: float = -1.0, high: float = 1.0) -> np.ndarray:
    """(R,) float64 center coordinates ``low + (i + 0.5) h`` of the cells along any axis."""
    h = voxel_size(resolution, low, high)
    return low + (np.arange(resolution) + 0.5) * h


# Reductions over an axis of length 3, written out: numpy's reductions over a short inner axis are
# several times slower than three elementwise operations.
def _min3(a: np.ndarray) -> np.ndarray:
    return np.minimum(np.minimum(a[:, 0], a[:, 1]), a[:, 2])


def _max3(a: np.ndarray) -> np.ndarray:
    return np.maximum(np.maximum(a[:, 0], a[:, 1]), a[:, 2])


def _all3(a: np.ndarray) -> np.ndarray:
    return a[:, 0] & a[:, 1] & a[:, 2]


def _sum3(a: np.ndarray) -> np.ndarray:
    return a[:, 0] + a[:, 1] + a[:, 2]


def _triangles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    return vertices[faces]


def _overlaps(tri: np.ndarray, centers: np.ndarray, half: float) -> np.ndarray:
    """Separating-axis test of triangles against axis-aligned cubes (closed boxes).

    tri : (P, 3, 3) float64 corners; centers : (P, 3) float64 box centers; half : box half-size.
    Returns (P,) bool, True where triangle p and box p share at least one point.
    """
    v = tri - centers[:, None, :]
    e = half * (1.0 + BOX_SLACK)
    v0, v1, v2 = v[:, 0], v[:, 1], v[:, 2]
    edges = (v1 - v0, v2 - v1, v0 - v2)
    normal = np.cross(edges[0], v2 - v0)
    # The triangle's plane first: it rejects most candidates, so the other axes see only the rest.
    hit = np.abs(np.einsum("ij,ij->i", normal, v0)) <= e * (_sum3(np.abs(normal)))
    hit[hit] = _all3((_min3(v[hit]) <= e) & (_max3(v[hit]) >= -e))
    rest = np.flatnonzero(hit)
    v0, v1, v2 = v0[rest], v1[rest], v2[rest]
    keep = np.ones(rest.size, dtype=bool)
    for f in edges:
        f = f[rest]
        fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
        # Box axis x, y, z crossed with the edge: (0, -fz, fy), (fz, 0, -fx), (-fy, fx, 0).
        axes = (
            (np.zeros_like(fx), -fz, fy),
            (fz, np.zeros_like(fx), -fx),
            (-fy, fx, np.zeros_like(fx)),
        )
        for ax, ay, az in axes:
            p0 = ax * v0[:, 0] + ay * v0[:, 1] + az * v0[:, 2]
            p1 = ax * v1[:, 0] + ay * v1[:, 1] + az * v1[:, 2]
            p2 = ax * v2[:, 0] + ay * v2[:, 1] + az * v2[:, 2]
            r = e * (np.abs(ax) + np.abs(ay) + np.abs(az))
            keep &= (np.minimum(np.minimum(p0, p1), p2) <= r) & (np.maximum(np.maximum(p0, p1), p2) >= -r)
    hit[rest] = keep
    return hit


def _chunks(counts: np.ndarray, size: int):
    """(start, stop) ranges of consecutive items whose ``counts`` add up to about ``size`` each."""
    cuts = np.searchsorted(np.cumsum(counts), np.arange(1, counts.sum() // size + 1) * size)
    cuts = np.unique(np.concatenate([[0], cuts, [counts.size]]))
    return [(int(a), int(b)) for a, b in zip(cuts[:-1], cuts[1:]) if b > a]


def _test_pairs(tri: np.ndarray, owner: np.ndarray, linear: np.ndarray, flat: np.ndarray, r: int, low: float,
                h: float) -> None:
    """Mark the cells ``linear`` (flat indices) that triangle ``tri[owner]`` meets, skipping marked ones."""
    todo = ~flat[linear]
    owner, linear = owner[todo], linear[todo]
    for p0 in range(0, linear.size, SURFACE_PAIR_CHUNK):
        o, lin = owner[p0 : p0 + SURFACE_PAIR_CHUNK], linear[p0 : p0 + SURFACE_PAIR_CHUNK]
        ijk = np.stack([lin // (r * r), lin // r % r, lin % r], axis=1)
        hit = _overlaps(tri[o], low + (ijk + 0.5) * h, 0.5 * h)
        flat[lin[hit]] = True


def surface_voxels(
    vertices: np.ndarray, faces: np.ndarray, resolution: int = OFFICIAL_RESOLUTION, low: float = -1.0, high: float = 1.0
) -> np.ndarray:
    """Cells of the cube ``[low, high]^3`` that the surface passes through (exact overlap test).

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
    resolution : int
        Cells per axis, R.
    low, high : float
        The cube's extent along every axis; geometry outside it is ignored.

    Returns
    -------
    (R, R, R) bool
        Axis 0 is x, 1 is y, 2 is z; cell (i, j, k) is the closed box
        ``[low + i h, low + (i + 1) h] x ...``; True where some triangle shares a point with it.

    Notes
    -----
    A triangle and a box meet exactly when an edge of the triangle meets the box or an edge of the box
    meets the triangle (both are convex: a triangle cutting through a box without an edge in it holds
    the corners of the cross-section, which lie on the box's edges). The box edges are pieces of the
    grid lines. So the cells a triangle meets are those holding one of its points among: its corners,
    the points where its edges cross the grid planes, and the points where grid lines cross it: each
    such point is in every closed box around it. A point within `NEAR_GRID` of a grid plane, so that
    rounding decides which side it lies on, makes the cells across that plane candidates that the
    separating-axis test decides; so does a point off the cube. Grid lines within `NEAR_GRID` of a
    triangle's edge are left out: the edge then passes as close to the box's edge, and its own points
    above make those cells candidates.
    """
    h = voxel_size(resolution, low, high)
    r = resolution
    grid = np.zeros((r,) * 3, dtype=bool)
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    tri = vertices[faces]
    v_low, v_high = bounds(vertices) if vertices.shape[0] else (np.zeros(3), np.zeros(3))
    if not (np.all(v_low >= low) and np.all(v_high <= high)):  # some vertex off the cube: which faces?
        in_cube = _all3((_max3(tri) >= low) & (_min3(tri) <= high))
        tri, faces = tri[in_cube], faces[in_cube]
    if tri.shape[0] == 0:
        return grid
    flat = grid.reshape(-1)
    u = (vertices - low) / h  # cell units: cell i spans [i, i + 1] along each axis
    found = _SurfacePoints(r)
    # A point shared by triangles is taken once: the candidates it makes are tested against one of
    # them, which holds the point too.
    corner_owner = np.full(vertices.shape[0], -1)
    corner_owner[faces.reshape(-1)] = np.repeat(np.arange(faces.shape[0]), 3)
    corners = np.flatnonzero(corner_owner >= 0)
    found.add(u[corners], corner_owner[corners])
    # A triangle whose corners' cells span at most two cells meets no cell that its corners do not
    # make a candidate: most triangles of a mesh finer than the grid.
    corner_cells = np.floor(u).astype(np.int64)[faces]
    extent = _max3(corner_cells) - _min3(corner_cells) + 1
    rows = np.flatnonzero(extent[:, 0] * extent[:, 1] * extent[:, 2] > 2)
    edges = np.sort(faces[rows][:, [[0, 1], [1, 2], [2, 0]]], axis=2).reshape(-1, 2)
    _, first = np.unique(edges[:, 0] * np.int64(vertices.shape[0]) + edges[:, 1], return_index=True)
    edges, edge_owner = edges[first], rows[first // 3]
    tails, heads, spread = u[edges[:, 0]], u[edges[:, 1]], u[faces[rows]]
    for d in range(3):
        found.add_edge_crossings(tails, heads, d, edge_owner)
        found.add_line_crossings(spread, d, rows)
    flat[found.marked()] = True
    owner, linear = found.candidates()
    _test_pairs(tri, owner, linear, flat, r, low, h)
    return grid


class _SurfacePoints:
    """Points of triangles in cell units, as the cells whose closed boxes hold them (`marked`) and the
    (triangle, cell) pairs rounding leaves in doubt (`candidates`)."""

    def __init__(self, resolution: int):
        self.r = resolution
        self._marked: list[np.ndarray] = [np.zeros(0, dtype=np.int64)]
        self._candidates: list[tuple[np.ndarray, np.ndarray]] = [(np.zeros(0, dtype=np.int64),) * 2]

    def add(self, points: np.ndarray, owner: np.ndarray, on_planes: tuple[int, ...] = ()) -> None:
        """points : (P, 3) float64 of triangles ``owner`` (P,); along the axes ``on_planes`` they lie
        exactly on the grid plane of their (integer) coordinate."""
        if points.shape[0] == 0:
            return
        base = np.floor(points).astype(np.int64)
        frac = points - base
        off_grid = (frac > NEAR_GRID) & (frac < 1.0 - NEAR_GRID)
        near_lo = base - (frac <= NEAR_GRID)
        near_hi = base + (frac >= 1.0 - NEAR_GRID)
        for d in on_planes:
            off_grid[:, d] = True
            near_lo[:, d] = base[:, d] - 1
            near_hi[:, d] = base[:, d]
        # Points whose every cell is sure and inside the cube need no test: one cell along each axis,
        # two across each plane they lie on.
        sure = _all3(off_grid & (near_lo >= 0) & (near_hi < self.r))
        lo = near_lo[sure]
        first = (lo[:, 0] * self.r + lo[:, 1]) * self.r + lo[:, 2]
        steps = [0]
        for d in on_planes:
            steps += [step + self.r ** (2 - d) for step in steps]
        self._marked.append((first[:, None] + np.array(steps)).reshape(-1))
        doubt = ~sure
        linear, row = self._box_cells(np.maximum(near_lo[doubt], 0), np.minimum(near_hi[doubt], self.r - 1))
        self._candidates.append((owner[doubt][row], linear))

    def _box_cells(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat indices of the cells of the boxes ``lo..hi`` (P, 3) and the row of each."""
        extent = np.maximum(hi - lo + 1, 0)
        count = extent[:, 0] * extent[:, 1] * extent[:, 2]
        row = np.repeat(np.arange(lo.shape[0]), count)
        rank = _ranks(count)
        ey, ez = extent[row, 1], extent[row, 2]
        first = lo[row]
        i, j, k = first[:, 0] + rank // (ey * ez), first[:, 1] + rank // ez % ey, first[:, 2] + rank % ez
        return (i * self.r + j) * self.r + k, row

    def add_edge_crossings(self, a: np.ndarray, b: np.ndarray, d: int, rows: np.ndarray) -> None:
        """The points where the segments a[f] -> b[f] (F, 3) of triangles ``rows`` (F,) cross the grid
        planes normal to axis d."""
        lo, hi = np.minimum(a[:, d], b[:, d]), np.maximum(a[:, d], b[:, d])
        first = np.maximum(np.ceil(lo), 0).astype(np.int64)
        last = np.minimum(np.floor(hi), self.r).astype(np.int64)
        # A segment nearly parallel to the planes has its corners and its crossings of the other planes
        # within NEAR_GRID of them.
        count = np.where(hi - lo > NEAR_GRID, np.maximum(last - first + 1, 0), 0)
        for f0, f1 in _chunks(count, CROSSING_PAIR_CHUNK):
            owner = np.repeat(np.arange(f0, f1), count[f0:f1])
            plane = first[owner] + _ranks(count[f0:f1])
            t = (plane - a[owner, d]) / (b[owner, d] - a[owner, d])
            points = a[owner] + t[:, None] * (b[owner] - a[owner])
            points[:, d] = plane
            self.add(points, rows[owner], (d,))

    def add_line_crossings(self, u: np.ndarray, d: int, rows: np.ndarray) -> None:
        """The points where the grid lines along axis d cross the triangles u (F, 3, 3), rows ``rows``."""
        e1, e2 = (d + 1) % 3, (d + 2) % 3
        for owner, i, j, bary, _, _ in _projected_hits(u[:, :, [e1, e2]], 0.0, (self.r + 1, self.r + 1)):
            points = np.empty((owner.size, 3))
            points[:, d] = np.einsum("pc,pc->p", bary, u[owner, :, d])
            points[:, e1], points[:, e2] = i, j
            self.add(points, rows[owner], (e1, e2))

    def marked(self) -> np.ndarray:
        return np.concatenate(self._marked)

    def candidates(self) -> tuple[np.ndarray, np.ndarray]:
        owner = np.concatenate([o for o, _ in self._candidates])
        linear = np.concatenate([c for _, c in self._candidates])
        key = np.unique(owner * np.int64(self.r) ** 3 + linear)
        return key // self.r**3, key % self.r**3


def _ranks(counts: np.ndarray) -> np.ndarray:
    """0, 1, ..., counts[0] - 1, 0, 1, ..., counts[1] - 1, ...: each item's rank within its group."""
    total = np.arange(int(counts.sum()))
    return total - np.repeat(np.cumsum(counts) - counts, counts)


def _projected_hits(uv: np.ndarray, offset: float, size: tuple[int, int]):
    """The (triangle, lattice point) pairs of a projection where the point lies clearly inside the
    projected triangle, in chunks.

    uv : (F, 3, 2) float64, the triangles projected on two axes, in cell units. The lattice: the points
    ``(i + offset, j + offset)``, ``0 <= i < size[0]``, ``0 <= j < size[1]``.
    Yields ``(owner, i, j, bary, orientation, degenerate)``: (P,) triangle rows and lattice indices,
    (P, 3) the barycentric weights of the point in its triangle, (P,) +1 where the projected triangle
    runs counter-clockwise (its normal has a positive third component) and -1 where not; and the
    lattice indices (i, j) of the pairs whose point lies within `NEAR_GRID` of the triangle's edge, or
    whose triangle is seen edge-on, where rounding decides.
    """
    lo, hi = _min3(uv) - offset, _max3(uv) - offset
    first = np.maximum(np.ceil(lo - NEAR_GRID), 0).astype(np.int64)
    last = np.minimum(np.floor(hi + NEAR_GRID).astype(np.int64), np.array(size) - 1)
    extent = np.maximum(last - first + 1, 0)
    count = extent[:, 0] * extent[:, 1]
    # Most triangles of a fine mesh hold no lattice point: only the others go on.
    some = np.flatnonzero(count)
    uv, first, extent, count = uv[some], first[some], extent[some], count[some]
    # Per triangle and corner c, the edge p -> q opposite it (p = corner c + 1, q = corner c + 2):
    # e[:, c] below is twice the signed area of the triangle with corner c moved to the lattice point;
    # the three add up to twice the projected triangle's signed area.
    px, py = uv[:, [1, 2, 0], 0], uv[:, [1, 2, 0], 1]
    dx, dy = uv[:, [2, 0, 1], 0] - px, uv[:, [2, 0, 1], 1] - py
    edge_near = NEAR_GRID * np.hypot(dx, dy)
    for f0, f1 in _chunks(count, CROSSING_PAIR_CHUNK):
        owner = np.repeat(np.arange(f0, f1), count[f0:f1])
        rank = _ranks(count[f0:f1])
        ey = extent[owner, 1]
        i, j = first[owner, 0] + rank // ey, first[owner, 1] + rank % ey
        qx, qy = (i + offset)[:, None], (j + offset)[:, None]
        e = dx[owner] * (qy - py[owner]) - dy[owner] * (qx - px[owner])
        near = edge_near[owner]
        area = _sum3(e)
        signed = e * np.where(area >= 0, 1.0, -1.0)[:, None]
        hit = _all3(signed > near)
        degenerate = ~hit & _all3(signed >= -near)
        yield (some[owner[hit]], i[hit], j[hit], e[hit] / area[hit, None], np.sign(area[hit]),
               (i[degenerate], j[degenerate]))


def _crossing_numbers(u: np.ndarray, shape: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Signed crossing counts of a closed surface along the vertical rays from the cell centers of a grid.

    Parameters
    ----------
    u : (F, 3, 3) float64
        The triangles of a surface without boundary, in cell units of the grid (cell (i, j, m) spans
        ``[i, i + 1] x [j, j + 1] x [m, m + 1]``, its center at ``(i, j, m) + 0.5``).
    shape : (X, Y, Z)

    Returns
    -------
    k : (X, Y, Z) int64
        For the ray from each cell center towards +z: the triangles it crosses whose normal points up,
        less those whose normal points down. This is the winding number of the surface at the center,
        if the center is off the surface and its column is not degenerate.
    degenerate : (X, Y) bool
        The columns whose ray passes within `NEAR_GRID` of a triangle's projected edge or corner, or
        through a triangle seen edge-on: rounding could count that triangle twice or not at all.
    """
    nx, ny, nz = shape
    counts = np.zeros(nx * ny * (nz + 1), dtype=np.int64)
    degenerate = np.zeros(nx * ny, dtype=bool)
    for owner, i, j, bary, orientation, (di, dj) in _projected_hits(u[:, :, :2], 0.5, (nx, ny)):
        degenerate[di * ny + dj] = True
        z = np.einsum("pc,pc->p", bary, u[owner, :, 2])
        # Slot s of a column counts for its centers 0 .. s - 1, those below the crossing.
        slot = (i * ny + j) * (nz + 1) + np.clip(np.ceil(z - 0.5), 0, nz).astype(np.int64)
        counts += np.bincount(slot, weights=orientation, minlength=counts.size).astype(np.int64)  # sums of +-1: exact
    below = np.cumsum(counts.reshape(nx, ny, nz + 1), axis=2)
    return below[:, :, -1:] - below[:, :, :nz], degenerate.reshape(nx, ny)


def solid_voxels(
    vertices: np.ndarray,
    faces: np.ndarray,
    resolution: int = OFFICIAL_RESOLUTION,
    low: float = -1.0,
    high: float = 1.0,
    exact_winding: bool = False,
) -> np.ndarray:
    """Solid occupancy of a triangle mesh over the cube ``[low, high]^3``.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
        Any triangle soup: open, non-watertight, self-intersecting or inward-oriented meshes are fine.
    resolution : int
        Cells per axis, R.
    low, high : float
        The cube's extent along every axis; cell i covers ``[low + i h, low + (i + 1) h)``,
        ``h = (high - low) / R``. Geometry outside the cube is ignored.
    exact_winding : bool
        Evaluate the winding numbers that are evaluated exactly instead of by the tree approximation.

    Returns
    -------
    (R, R, R) bool
        Axis 0 is x, 1 is y, 2 is z. True where the surface passes through the cell (`surface_voxels`)
        or the cell's center has ``|winding number| >= 0.5`` (`inside.INSIDE_THRESHOLD`).

    Notes
    -----
    Evaluating the winding number at every center costs O(cells * log F) and dominates. Instead the
    mesh M is closed with a cap C: one cone per connected piece of its boundary, from the piece's
    centroid (`closing_cap`). M + C has no boundary, so its winding number k is an integer, which a
    vertical ray from the point gives by counting the triangles it crosses with their orientation
    (`_crossing_numbers`, one pass over the (triangle, column) pairs for all cells). It changes only
    across M or C, so it is constant on each 6-connected region of the cells neither touches: a cell
    whose ray is degenerate takes the count of the others of its region (regions are labelled only
    then, or for an open mesh), and a region with none, or whose counts disagree, is evaluated directly. Then ``w_M = k - w_C``; C has only as many triangles
    as M has boundary edges (none for a closed mesh), and ``|w_C| <= area(C) / (4 pi d^2)`` at distance d
    from C, so only the cells near C need it. The cells C passes through are evaluated directly.
    """
    grid = surface_voxels(vertices, faces, resolution, low, high)
    tri = _triangles(vertices, faces)
    if tri.shape[0] == 0:
        return grid
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    centers = voxel_centers(resolution, low, high)
    lo, hi = bounds(tri.reshape(-1, 3))
    # Only the centers inside the mesh's bounding box can be inside the mesh (the cap lies within it).
    first = np.searchsorted(centers, lo, side="left")
    last = np.searchsorted(centers, hi, side="right")
    if np.any(last <= first):
        return grid
    window = tuple(slice(f, t) for f, t in zip(first, last))
    box = grid[window]
    cap_vertices, cap_faces = closing_cap(vertices, faces)
    barrier = box.copy()
    if cap_faces.shape[0]:
        barrier |= surface_voxels(cap_vertices, cap_faces, resolution, low, high)[window]

    def points(cells: np.ndarray) -> np.ndarray:
        return centers[cells + first]

    def inside_mesh(cells: np.ndarray) -> np.ndarray:
        if cells.shape[0] == 0:
            return np.zeros(0, dtype=bool)
        cheap = cells.shape[0] * faces.shape[0] <= EXACT_WINDING_PAIRS
        return np.abs(winding_numbers(points(cells), vertices, faces, exact=exact_winding or cheap)) >= INSIDE_THRESHOLD

    solid = [np.argwhere(barrier & ~box)]  # cap cells off the surface: evaluated directly
    solid[0] = solid[0][inside_mesh(solid[0])]
    free = ~barrier
    if free.any():
        cap = _triangles(cap_vertices, cap_faces)
        h = voxel_size(resolution, low, high)
        k, degenerate = _crossing_numbers((np.concatenate([tri, cap]) - low) / h - first, box.shape)
        if not cap.shape[0] and not degenerate.any():
            # A closed mesh and no ray that met an edge: k is the winding number of every free cell.
            box |= free & (k != 0)
        else:
            labels, n_regions = ndimage.label(free)  # 6-connectivity
            cells = np.argwhere(free)
            region = labels[free] - 1  # same (C) order as argwhere
            k = k[free]
            known = ~degenerate[cells[:, 0], cells[:, 1]]
            k_region = np.zeros(n_regions, dtype=np.int64)
            k_region[region[known]] = k[known]  # any known cell's; checked next
            counted = np.bincount(region[known], minlength=n_regions)
            differ = np.bincount(region[known], weights=k[known] != k_region[region[known]], minlength=n_regions)
            settled = ((counted > 0) & (differ == 0))[region]
            k = k_region[region]
            inside = settled & (np.abs(k) >= 1)
            if cap.shape[0]:
                # |w_C| < 1/2 farther than sqrt(area(C) / 2 pi) from C: there k alone decides.
                area = 0.5 * np.linalg.norm(np.cross(cap[:, 1] - cap[:, 0], cap[:, 2] - cap[:, 0]), axis=1).sum()
                p = points(cells)
                cap_low, cap_high = bounds(cap.reshape(-1, 3))
                gap = np.maximum(cap_low - p, 0) + np.maximum(p - cap_high, 0)
                near = settled & (np.einsum("ij,ij->i", gap, gap) * 2 * np.pi <= area * (1 + 1e-6))
                if near.any():
                    cheap = near.sum() * cap.shape[0] <= EXACT_WINDING_PAIRS
                    w = k[near] - winding_numbers(p[near], cap_vertices, cap_faces, exact=exact_winding or cheap)
                    inside[near] = np.abs(w) >= INSIDE_THRESHOLD
            solid.append(cells[inside])
            again = cells[~settled]
            solid.append(again[inside_mesh(again)])
    solid = np.concatenate(solid)
    box[solid[:, 0], solid[:, 1], solid[:, 2]] = True
    return grid


def _weld(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(U, 3) distinct vertex positions, in lexicographic order, and the (F, 3) faces re-indexed into
    them (what ``np.unique(axis=0)`` gives, by a sort of three float keys, many times faster)."""
    order = np.lexsort((vertices[:, 2], vertices[:, 1], vertices[:, 0]))
    ordered = vertices[order]
    new = np.ones(ordered.shape[0], dtype=bool)
    new[1:] = ~_all3(ordered[1:] == ordered[:-1])
    weld = np.empty(ordered.shape[0], dtype=np.int64)
    weld[order] = np.cumsum(new) - 1
    return ordered[new], weld[faces]


def boundary_edges(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The boundary of the oriented triangles as directed edges, after merging coincident vertices.

    Each face contributes its edges a->b, b->c, c->a; an edge used as often in both directions cancels
    out. Meshes split at UV seams or hard edges (duplicated vertices) are therefore judged by their
    geometry.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int

    Returns
    -------
    welded : (U, 3) float64
        The distinct vertex positions.
    edges : (E, 2) int64
        Directed edges (tail, head) into ``welded``, an edge repeated by its net multiplicity; empty for
        a closed surface. At every vertex as many edges leave as arrive.
    """
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if faces.shape[0] == 0:
        return vertices[:0], np.zeros((0, 2), dtype=np.int64)
    welded, f = _weld(vertices, faces)
    tail, head = _net_edges(f, np.int64(welded.shape[0]))
    return welded, np.stack([tail, head], axis=1)


def _net_edges(faces: np.ndarray, n: np.int64) -> tuple[np.ndarray, np.ndarray]:
    """The (tail, head) of each directed edge of `faces` (indices below n) left after an edge and its
    reverse cancel, repeated by net multiplicity; both empty for a closed surface. Edges from a vertex
    to itself are left out."""
    a = faces.reshape(-1)
    b = np.roll(faces, -1, axis=1).reshape(-1)
    keep = a != b
    a, b = a[keep], b[keep]
    # One sort groups the undirected edges (key: lower end * n + higher end), each group's uses
    # against its direction after them (the lowest bit: 1 where the edge runs from its lower end).
    forward = a < b
    ordered = np.sort((np.minimum(a, b) * n + np.maximum(a, b)) * 2 + forward)
    key = ordered >> 1
    starts = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]]))
    uses = np.diff(np.append(starts, key.size))
    net = 2 * np.add.reduceat(ordered & 1, starts) - uses
    if not net.any():
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)  # each edge as often both ways
    key = key[starts]
    lo, hi = key // n, key % n
    count = np.abs(net)
    return np.repeat(np.where(net > 0, lo, hi), count), np.repeat(np.where(net > 0, hi, lo), count)


def _closed_as_indexed(faces: np.ndarray) -> bool:
    """Closed already by vertex index, before coincident vertices are merged. Merging keeps every
    cancelling pair cancelling (an edge that shrinks to a point goes in both directions), so such a
    mesh is closed by `boundary_edges` too, and most meshes are found so without sorting positions."""
    return faces.size > 0 and _net_edges(faces, np.int64(faces.max()) + 1)[0].size == 0


def closed_surface(vertices: np.ndarray, faces: np.ndarray) -> bool:
    """Whether the oriented triangles form a closed surface (`boundary_edges` is empty): watertight and
    consistently oriented, self-intersecting meshes and unions of closed parts included. Their winding
    number is then integer-valued off the surface."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    return _closed_as_indexed(faces) or boundary_edges(vertices, faces)[1].shape[0] == 0


def closing_cap(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangles that close a mesh: added to it, the boundary cancels (`closed_surface` is True).

    One cone per connected piece of `boundary_edges`, from the mean of the piece's vertices: the
    boundary edge a->b gets the triangle (apex, b, a). A mesh that is already closed gets none.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int

    Returns
    -------
    cap_vertices : (C, 3) float64
        The cap's own vertex list (boundary vertices and apexes).
    cap_faces : (E, 3) int64
        Indices into ``cap_vertices``; E is the number of boundary edges.
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if _closed_as_indexed(faces):
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    welded, edges = boundary_edges(vertices, faces)
    if edges.shape[0] == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    used, local = np.unique(edges, return_inverse=True)
    local = local.reshape(-1, 2)
    graph = scipy.sparse.coo_matrix((np.ones(local.shape[0]), (local[:, 0], local[:, 1])), shape=(used.size,) * 2)
    n_pieces, piece = scipy.sparse.csgraph.connected_components(graph, directed=False)
    count = np.bincount(piece, minlength=n_pieces)
    apex = np.stack([np.bincount(piece, weights=welded[used, c], minlength=n_pieces) for c in range(3)], 1)
    apex /= count[:, None]
    cap_vertices = np.concatenate([welded[used], apex])
    cap_faces = np.stack([used.size + piece[local[:, 0]], local[:, 1], local[:, 0]], axis=1)
    return cap_vertices, cap_faces


def occupied_indices(grid: np.ndarray, dtype=np.int64) -> np.ndarray:
    """(N, 3) indices of the True cells of a (R, R, R) grid, rows in C order (axis 0 slowest).

    dtype : the integer dtype of the result (`OFFICIAL_INDEX_DTYPE` for the official records; it
    must hold R - 1).
    """
    grid = np.asarray(grid, dtype=bool)
    if grid.ndim != 3:
        raise ValueError("grid must be 3-dimensional")
    if max(grid.shape, default=0) - 1 > np.iinfo(dtype).max:
        raise ValueError(f"{np.dtype(dtype)} cannot hold indices up to {max(grid.shape) - 1}")
    return np.argwhere(grid).astype(dtype)


def indices_to_grid(indices: np.ndarray, resolution: int = OFFICIAL_RESOLUTION) -> np.ndarray:
    """(R, R, R) bool grid with the cells of (N, 3) integer ``indices`` set (the inverse of
    `occupied_indices`); rows outside 0..R-1 are ignored, duplicates are harmless."""
    indices = np.asarray(indices).reshape(-1, 3).astype(np.int64)
    grid = np.zeros((resolution,) * 3, dtype=bool)
    ok = np.all((indices >= 0) & (indices < resolution), axis=1)
    grid[indices[ok, 0], indices[ok, 1], indices[ok, 2]] = True
    return grid


def lattice_voxels(
    vertices: np.ndarray, faces: np.ndarray, resolution: int = OFFICIAL_RESOLUTION, exact_winding: bool = False
) -> np.ndarray:
    """Occupied cells on the official consumers' lattice, as (N, 3) `OFFICIAL_INDEX_DTYPE` indices.

    vertices : (V, 3) float, the mesh in the record's frame (the ``pc`` coordinates, inside [-1, 1]^3).
    faces : (F, 3) int.

    Cell ``i`` is centered on ``-1 + 2 i / R`` (the point the consumers read for index ``i``), i.e. it
    covers ``[-1 + (2 i - 1) / R, -1 + (2 i + 1) / R)``; geometry in the last half cell below +1 is
    folded into cell R - 1, as the consumers clip indices to 0..R-1. No pooling or dilation: the solid
    as it is, unlike the published binvox pipeline (see the module docstring).
    """
    h = 2.0 / resolution
    grid = solid_voxels(vertices, faces, resolution + 1, -1.0 - h / 2, 1.0 + h / 2, exact_winding)
    for axis in range(3):  # fold the last layer onto the one before it
        grid = np.moveaxis(grid, axis, 0)
        grid = np.concatenate([grid[: resolution - 1], grid[resolution - 1 : resolution] | grid[resolution:]])
        grid = np.moveaxis(grid, 0, axis)
    return occupied_indices(grid, OFFICIAL_INDEX_DTYPE)
