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
   overlapping parts add up to w >= 1, still inside).

Known failure modes: a zero-thickness open sheet (a single-sided wing or
table top) has no inside, and w ~ 0.5 +- 0.5 near it, so the sign of points
close to such a sheet is noisy; a patch whose normals point inwards on
average (a deep, open bowl) can be flipped the wrong way; a shape made of
nested shells (a box inside a box) is treated as solid between them.
"""

from __future__ import annotations

import numpy as np

from .mesh_loading import TriangleMesh

INSIDE_WINDING_NUMBER = 0.5


def orient_faces(mesh: TriangleMesh) -> TriangleMesh:
    """Consistent winding per patch, each patch facing away from its centroid."""
    import igl

    faces, patches = igl.bfs_orient(mesh.faces)
    faces, _ = igl.orient_outward(mesh.vertices, faces, patches.reshape(-1, 1))
    return TriangleMesh(mesh.vertices, np.ascontiguousarray(faces, dtype=np.int64))


def unsigned_distance(mesh: TriangleMesh, points: np.ndarray) -> np.ndarray:
    """Exact distance from each point to the nearest triangle."""
    import igl

    squared, _, _ = igl.point_mesh_squared_distance(_as_f64(points), mesh.vertices, mesh.faces)
    return np.sqrt(squared)


def winding_number(mesh: TriangleMesh, points: np.ndarray) -> np.ndarray:
    """Fast generalized winding number of the (oriented) mesh at each point."""
    import igl

    return igl.fast_winding_number(mesh.vertices, mesh.faces, _as_f64(points))


def signed_distance(mesh: TriangleMesh, points: np.ndarray) -> np.ndarray:
    """Exact distance, negative inside (winding number above 0.5).

    ``mesh`` should already be oriented with :func:`orient_faces`.
    """
    distance = unsigned_distance(mesh, points)
    inside = winding_number(mesh, points) > INSIDE_WINDING_NUMBER
    return np.where(inside, -distance, distance)


def _as_f64(points: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(points, dtype=np.float64)
