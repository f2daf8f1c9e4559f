"""Signed distances to triangle meshes that need not be closed.

Method (documented in the README, "How signs are computed"):

1. **Orientation.** Faces are made consistently wound inside every
   edge-connected patch (breadth-first search, ``igl.bfs_orient``), then each
   patch is flipped if its normals point, on average, towards its own centroid
   (``igl.orient_outward``). This repairs the inconsistent winding of CAD
   "part soups" before any sign is taken.
2. **Distance.** The exact Euclidean distance to the nearest triangle, from an
   AABB tree (``igl.point_mesh_squared_distance``; checked against a
   brute-force search over all triangles in the tests).
3. **Sign.** The generalized winding number w (Jacobson et al. 2013) in its
   fast hierarchical form (Barill et al. 2018, ``igl.fast_winding_number``):
   inside where w > 0.5. For a closed mesh w is exactly 1 inside and 0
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

import numpy as np

from .mesh_loading import TriangleMesh

INSIDE_WINDING_NUMBER = 0.5
GRID_LEVELS = (8, 16, 32, 64, 128, 256, 512, 1024)  # cells per side of [-1,1]^3, coarse to fine


def orient_faces(mesh: TriangleMesh) -> TriangleMesh:
    """Consistent winding per patch, each patch facing away from its centroid."""
    import igl

    faces, patches = igl.bfs_orient(mesh.faces)
    faces, _ = igl.orient_outward(mesh.vertices, faces, patches.reshape(-1, 1))
    return TriangleMesh(mesh.vertices, np.ascontiguousarray(faces, dtype=np.int64))


def unsigned_distance(mesh: TriangleMesh, points: np.ndarray) -> np.ndarray:
    """Exact distance from each point to the nearest triangle."""
    import igl

    def query(batch):
        return igl.point_mesh_squared_distance(batch, mesh.vertices, mesh.faces)[0]

    return np.sqrt(_in_spatial_order(query, points))


def winding_number(mesh: TriangleMesh, points: np.ndarray) -> np.ndarray:
    """Fast generalized winding number of the (oriented) mesh at each point."""
    import igl

    return _in_spatial_order(lambda batch: igl.fast_winding_number(mesh.vertices, mesh.faces, batch), points)


def signed_distance(mesh: TriangleMesh, points: np.ndarray) -> np.ndarray:
    """Exact distance, negative inside (winding number above 0.5).

    ``mesh`` should already be oriented with :func:`orient_faces`.
    """
    distance = unsigned_distance(mesh, points)
    return np.where(inside_mask(mesh, points, distance), -distance, distance)


def inside_mask(mesh: TriangleMesh, points: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """Winding-number inside test, evaluated at as few points as the geometry allows.

    A ball around a point with radius its distance to the mesh holds no
    surface, so (for a closed mesh exactly) every point inside it has the same
    sign. Points are grouped in grid cells, coarse to fine; the point farthest
    from the surface in each cell is tested and lends its sign to the points of
    its cell inside its ball; the points no ball covers are tested one by one.
    This gives the same signs as testing every point (tested) at a fraction of
    the cost, which matters most on CAD meshes with long, overlapping
    triangles, where one evaluation near the surface costs ~100 us.
    """
    inside = np.zeros(len(points), dtype=bool)
    pending = np.arange(len(points))
    for cells in GRID_LEVELS:
        pending = _share_within_balls(mesh, points, distance, inside, pending, cells)
    inside[pending] = winding_number(mesh, points[pending]) > INSIDE_WINDING_NUMBER
    return inside


def _share_within_balls(mesh, points, distance, inside, pending, cells):
    """Test the farthest-from-surface point of each cell; return the points its ball does not cover."""
    if len(pending) == 0:
        return pending
    q, d = points[pending], distance[pending]
    cell = np.clip(((q + 1.0) * 0.5 * cells).astype(np.int64), 0, cells - 1)
    key = np.ravel_multi_index(cell.T, (cells,) * 3)
    order = np.lexsort((-d, key))
    first_of_cell = np.r_[True, key[order][1:] != key[order][:-1]]
    lender = np.empty_like(order)
    lender[order] = order[first_of_cell][np.cumsum(first_of_cell) - 1]
    covered = np.linalg.norm(q - q[lender], axis=1) < d[lender]
    tested = np.unique(lender[covered])
    verdict = np.zeros(len(q), dtype=bool)
    verdict[tested] = winding_number(mesh, q[tested]) > INSIDE_WINDING_NUMBER
    inside[pending[covered]] = verdict[lender[covered]]
    return pending[~covered]


def _in_spatial_order(query, points: np.ndarray, cells: int = 64) -> np.ndarray:
    """``query(points)``, asked with nearby points next to each other (25-40% faster tree walks)."""
    points = np.asarray(points, dtype=np.float64)
    cell = np.clip(((points + 1.0) * 0.5 * cells).astype(np.int64), 0, cells - 1)
    order = np.argsort(np.ravel_multi_index(cell.T, (cells,) * 3), kind="stable")
    result = np.empty(len(points))
    result[order] = query(np.ascontiguousarray(points[order]))
    return result
