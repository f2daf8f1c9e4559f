"""Reference geometry for tests: brute-force point-triangle distances, simple meshes, ray angles."""

from __future__ import annotations

import numpy as np

from sdfrender.data.mesh_loading import TriangleMesh


def brute_force_distance(points: np.ndarray, mesh: TriangleMesh) -> np.ndarray:
    """Distance from each point to the nearest of all triangles (Ericson, Real-Time Collision Detection 5.1.5)."""
    a, b, c = (mesh.vertices[mesh.faces[:, k]] for k in range(3))
    return np.array([np.sqrt(np.nanmin(_squared_distance_to_triangles(p, a, b, c))) for p in points])


def _squared_distance_to_triangles(p, a, b, c):
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    bp, cp = p - b, p - c
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denominator = 1.0 / (va + vb + vc)
        v, w = vb * denominator, vc * denominator
        closest = a + ab * v[:, None] + ac * w[:, None]
        edge_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        regions = [
            (d1 <= 0) & (d2 <= 0), (d3 >= 0) & (d4 <= d3), (d6 >= 0) & (d5 <= d6),
            (vc <= 0) & (d1 >= 0) & (d3 <= 0), (vb <= 0) & (d2 >= 0) & (d6 <= 0),
            (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0),
        ]
        answers = [
            a, b, c,
            a + ab * (d1 / (d1 - d3))[:, None], a + ac * (d2 / (d2 - d6))[:, None],
            b + (c - b) * edge_bc[:, None],
        ]
    for region, answer in reversed(list(zip(regions, answers))):
        closest = np.where(region[:, None], answer, closest)
    return ((p - closest) ** 2).sum(axis=1)


def _dot(x, y):
    return (x * y).sum(axis=1)


def icosphere(radius: float = 0.5, subdivisions: int = 4, centre=(0.0, 0.0, 0.0)) -> TriangleMesh:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return TriangleMesh(np.asarray(sphere.vertices) + np.asarray(centre), np.asarray(sphere.faces, dtype=np.int64))


def ray_cosines(rig, frame: int, normals: np.ndarray) -> np.ndarray:
    """|cos| between each pixel-centre ray of the rig's frame and the (H, W, 3) normals there."""
    return np.abs((normals * rig.camera(frame).directions()).sum(-1))
