"""Signed distances to triangle meshes that need not be closed.

Method (documented in docs/signs.md):

1. **Orientation.** Faces are made consistently wound inside every
   edge-connected patch (breadth-first search, ``igl.bfs_orient``), then each
   patch is flipped if its normals point, on average, towards its own centroid
   (``igl.orient_outward``). This repairs the inconsistent winding of CAD
   "part soups" before any sign is taken.
2. **Distance.** The exact Euclidean distance to the nearest triangle, from an
   AABB tree searched by all points at once with bounds from their
   neighbours (:mod:`sdfrender.data.nearest_triangle`, Dr.Jit; checked against a
   brute-force search over all triangles and against libigl in the tests);
   meshes of more than 50k triangles use libigl's tree, faster there.
3. **Sign.** The generalized winding number w (Jacobson et al. 2013),
   inside where w > 0.5. It is a sum over triangles: the triangles longer
   than a length chosen per mesh are summed exactly in float64
   (:mod:`sdfrender.data.exact_winding_number`, a Dr.Jit kernel), the rest in the
   fast hierarchical form of Barill et al. 2018 (``igl.fast_winding_number``),
   split where the predicted cost is least. For a closed mesh w is exactly 1 inside and 0
   outside; for open, multi-part or self-intersecting meshes it degrades
   smoothly (a hole lowers w near it instead of flipping whole regions, and
   overlapping parts add up to w >= 1, still inside). A ball around a point,
   as wide as its distance to the mesh, holds no surface, so its points share
   one sign: w is evaluated at a few points per grid cell and lent to the
   points inside their balls (:func:`inside_mask`).

Known failure modes: a zero-thickness open sheet (a single-sided wing or
table top) has no inside, and w ~ 0.5 +- 0.5 near it, so the sign of points
close to such a sheet is noisy; a patch whose normals point inwards on
average (a deep, open bowl) can be flipped the wrong way; a shape made of
nested shells (a box inside a box) is treated as solid between them; where
parts overlap, distances are measured to the buried faces too, so |sdf| dips
towards 0 inside the overlap (the sign stays negative and the zero level set
is unaffected).
"""

from __future__ import annotations

from functools import partial

import numpy as np

from sdfrender.data.exact_winding_number import exact_winding_number
from sdfrender.data.mesh_loading import TriangleMesh
from sdfrender.data.morton_order import MORTON_BITS, morton_code
from sdfrender.data.nearest_triangle import nearest_triangle_distance

INSIDE_WINDING_NUMBER = 0.5
GRID_LEVELS = (8, 16, 32, 64, 128, 256, 512, 1024)  # cells per side of [-1,1]^3, coarse to fine
WAVEFRONT_MAX_FACES = 50_000  # larger meshes get their distances from libigl (see _ordered_distance)
FAST_WINDING_NUMBER_BETA = 2.0  # libigl's accuracy factor of the hierarchical winding number
# seconds on one core here, fitted on the shared meshes (see _cheaper_winding_number):
EXACT_SECONDS_PER_TRIANGLE, EXACT_SECONDS_PER_PAIR = 84e-6, 3.8e-9  # tracing the kernels; a point and a triangle
FAST_SECONDS_PER_POINT, FAST_SECONDS_PER_NEAR_TRIANGLE = 2.8e-7, 1.1e-7  # a point; a triangle of its near field
SPLIT_LENGTHS = (0.0, 0.05, 0.1, 0.2, 0.4, np.inf)  # triangles longer than this are summed exactly (see _cheaper_winding_number)


def orient_faces(mesh: TriangleMesh) -> TriangleMesh:
    """Consistent winding per patch, each patch facing away from its centroid."""
    import igl

    faces, patches = igl.bfs_orient(mesh.faces)
    faces, _ = igl.orient_outward(mesh.vertices, faces, patches.reshape(-1, 1))
    return TriangleMesh(mesh.vertices, np.ascontiguousarray(faces, dtype=np.int64))


def unsigned_distance(mesh: TriangleMesh, points: np.ndarray) -> np.ndarray:
    """Exact distance from each point to the nearest triangle."""
    order, ordered, _ = _spatial_order(points)
    return _unsorted(order, _ordered_distance(mesh, ordered))


def _ordered_distance(mesh: TriangleMesh, points: np.ndarray) -> np.ndarray:
    """Distances of points in Morton order, where neighbours in the order bound each other's distance.

    Up to ``WAVEFRONT_MAX_FACES`` triangles from :mod:`sdfrender.data.nearest_triangle`,
    the faster there; on larger meshes from libigl's tree, where many small
    triangles lie within the neighbours' bounds (bench/HISTORY.md)."""
    if len(mesh.faces) <= WAVEFRONT_MAX_FACES:
        return nearest_triangle_distance(mesh.vertices[mesh.faces], points)
    import igl

    return np.sqrt(igl.point_mesh_squared_distance(points, mesh.vertices, mesh.faces)[0])


def _edge_lengths(corners: np.ndarray) -> np.ndarray:
    """(F, 3, 3) triangle corners -> (F, 3) edge lengths, edge k opposite corner k."""
    return np.linalg.norm(corners[:, [1, 2, 0]] - corners[:, [2, 0, 1]], axis=2)


def winding_number(mesh: TriangleMesh, points: np.ndarray) -> np.ndarray:
    """Fast generalized winding number of the (oriented) mesh at each point."""
    order, ordered, _ = _spatial_order(points)
    return _unsorted(order, _fast_winding_number(mesh, ordered))


def _fast_winding_number(mesh: TriangleMesh, points: np.ndarray) -> np.ndarray:
    import igl

    return igl.fast_winding_number(mesh.vertices, mesh.faces, points)


def signed_distance(mesh: TriangleMesh, points: np.ndarray) -> np.ndarray:
    """Exact distance, negative inside (winding number above 0.5).

    ``mesh`` should already be oriented with :func:`orient_faces`.
    """
    order, ordered, code = _spatial_order(points)
    distance = _ordered_distance(mesh, ordered)
    return _unsorted(order, np.where(_ordered_inside(mesh, ordered, distance, code), -distance, distance))


def inside_mask(mesh: TriangleMesh, points: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """Winding-number inside test, evaluated at as few points as the geometry allows.

    A ball around a point with radius its distance to the mesh holds no
    surface, so (for a closed mesh exactly) every point inside it has the same
    sign. Points are grouped in grid cells, coarse to fine; the point farthest
    from the surface in each cell is tested and lends its sign to the points of
    its cell inside its ball; the points no ball covers are tested one by one.
    This gives the same signs as testing every point (tested) at a fraction of
    the cost, which matters most on CAD meshes with long, overlapping
    triangles, where one evaluation near the surface costs ~100 us. Which
    points lend to which depends on distances only, so all tested points are
    evaluated in one call.

    Points are visited in Morton order of the finest grid, where every cell of
    every level is one contiguous run, so no level needs a sort.
    """
    order, ordered, code = _spatial_order(points)
    return _unsorted(order, _ordered_inside(mesh, ordered, distance[order], code))


def _ordered_inside(mesh: TriangleMesh, points: np.ndarray, distance: np.ndarray, code: np.ndarray) -> np.ndarray:
    """:func:`inside_mask` of points in Morton order, with their sorted Morton codes."""
    lender, pending = np.arange(len(points)), np.arange(len(points))  # every point its own lender at first
    for cells in GRID_LEVELS:
        cell = code >> (3 * (MORTON_BITS - (cells.bit_length() - 1)))
        pending = _lend_within_balls(points, distance, cell, lender, pending)
    tested = np.unique(lender)
    verdict = np.zeros(len(points), dtype=bool)
    evaluate = _cheaper_winding_number(mesh, points[tested], distance[tested])
    verdict[tested] = evaluate(points[tested]) > INSIDE_WINDING_NUMBER
    return verdict[lender]


def _lend_within_balls(points, distance, cell, lender, pending):
    """Make the farthest-from-surface point of each cell the lender of the ``pending`` points its
    ball covers (in ``lender``); return the points no ball covers.

    ``points`` are in Morton order, so the ``pending`` points of one ``cell`` are one run.
    """
    if len(pending) == 0:
        return pending
    q, d, key = points[pending], distance[pending], cell[pending]
    run_start = np.r_[True, key[1:] != key[:-1]]
    starts, run = np.flatnonzero(run_start), np.cumsum(run_start) - 1
    farthest = np.flatnonzero(d == np.maximum.reduceat(d, starts)[run])
    lender_of_run = farthest[np.r_[True, run[farthest][1:] != run[farthest][:-1]]]  # the first farthest point of each run
    local_lender = lender_of_run[run]
    offset = q - q[local_lender]
    covered = np.einsum("ij,ij->i", offset, offset) < d[local_lender] ** 2
    lender[pending[covered]] = pending[local_lender[covered]]
    return pending[~covered]


def _cheaper_winding_number(mesh: TriangleMesh, points: np.ndarray, distance: np.ndarray):
    """The winding-number evaluation expected to be fastest for these points of this mesh, as a function of points.

    w is a sum over triangles, so it can be split: the exact sum
    (:func:`exact_winding_number`) over the triangles longer than some length
    L, and the hierarchical one (``igl.fast_winding_number``) over the rest.
    The exact sum costs the same for every point and triangle, plus a one-off
    cost per triangle; the hierarchy must open every triangle whose bounding
    sphere, widened by its accuracy factor 2, holds the point, and long CAD
    slivers are near every point. Counted at up to 256 near-surface points,
    that near field predicts the hierarchy's cost; the L of least predicted
    cost is taken among ``SPLIT_LENGTHS`` (0: all exact; inf: all
    hierarchical). The costs were fitted on the points ``inside_mask`` tests
    for the 215 shared meshes of up to 10k faces, each method over all
    triangles (choosing between those two, the model's choices took 0.1%
    longer in all than the faster method each time, 0.03 s at most on one
    mesh). The exact sum is exact; the
    hierarchy alone differed from it at 225 of the 10.3M points tested (64
    meshes), within 0.017 of the surface where checked.
    """
    near = np.flatnonzero((distance > 0.003) & (distance < 0.03))
    probe = points[near[:: max(1, len(near) // 256)][:256]] if len(near) else points[:256]
    corners = mesh.vertices[mesh.faces]
    longest = _edge_lengths(corners).max(axis=1)
    near_probes = np.zeros(len(mesh.faces))  # per triangle, the fraction of probes in its near field
    for first in range(0, len(mesh.faces), 16384):
        chunk = corners[first : first + 16384]
        centre = chunk.mean(axis=1)
        reach = FAST_WINDING_NUMBER_BETA * np.linalg.norm(chunk - centre[:, None], axis=2).max(axis=1)
        squared = (probe**2).sum(1)[:, None] + (centre**2).sum(1)[None] - 2.0 * probe @ centre.T
        near_probes[first : first + 16384] = np.sum(squared < reach**2, axis=0) / max(len(probe), 1)

    def seconds(length):
        exact = longest > length
        fast_part = len(points) * (FAST_SECONDS_PER_POINT + FAST_SECONDS_PER_NEAR_TRIANGLE * near_probes[~exact].sum())
        return exact.sum() * (EXACT_SECONDS_PER_TRIANGLE + len(points) * EXACT_SECONDS_PER_PAIR) + (fast_part if (~exact).any() else 0.0)

    return partial(_split_winding_number, mesh, longest > min(SPLIT_LENGTHS, key=seconds))


def _split_winding_number(mesh: TriangleMesh, exact: np.ndarray, points: np.ndarray) -> np.ndarray:
    """w summed exactly over the ``exact`` triangles and hierarchically over the others."""
    w = np.zeros(len(points))
    if exact.any():
        w += exact_winding_number(mesh.vertices, mesh.faces[exact], points)
    if not exact.all():
        w += _fast_winding_number(TriangleMesh(mesh.vertices, np.ascontiguousarray(mesh.faces[~exact])), points)
    return w


def _spatial_order(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The order that sorts points by Morton code, the points in that order (float64), and their codes."""
    code = morton_code(points)
    order = np.argsort(code)  # not stable, which is faster; the order within a finest cell changes no sign
    return order, np.ascontiguousarray(points[order], dtype=np.float64), code[order]


def _unsorted(order: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Values given in ``order`` put back in the points' own order."""
    result = np.empty_like(values)
    result[order] = values
    return result
