"""The exact generalized winding number, summed over every triangle in one Dr.Jit kernel per block.

w(p) = sum over triangles of Omega(p) / 4 pi, each solid angle from Van
Oosterom and Strackee (1983): tan(Omega / 2) = det / den with a, b, c the
corners minus p, det = a . n for the triangle normal n = (b - a) x (c - a)
(computed once per mesh; it carries the orientation, since den is symmetric
in the corners) and den = |a||b||c| + (a.b)|c| + (a.c)|b| + (b.c)|a|.

The triangles are laid out as strips (:func:`triangle_strips`, over shared
vertex indices: the mesh loader merges vertices by position), where
triangle i has corners i, i+1, i+2 of a corner sequence, so each corner's
|a| (a square root, the costliest step) and the dot products of neighbouring
corners are computed once for up to three triangles; CAD meshes of long
slivers form strips of 12-17 triangles. The half solid angles of a block are
summed as the argument of the product of the complex numbers den + i det,
with the turns across the negative real axis counted, so a block needs one
``atan2`` instead of one per triangle.

All in float64: in float32, w was off by up to 2.1 at points 1e-4 and more
from the long, thin triangles of CAD meshes. The cost is the same for every
point (about 4 ns per point and triangle on one core here), unlike libigl's
hierarchical forms, which slow down near the surface of meshes made of long
triangles.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

TRIANGLES_PER_KERNEL = 16
_CORNERS_PER_KERNEL = TRIANGLES_PER_KERNEL + 2
_NORMALS_AT = 3 * _CORNERS_PER_KERNEL  # a block: corners (x, y, z), then normals, then 1 per real triangle
_REAL_AT = _NORMALS_AT + 3 * TRIANGLES_PER_KERNEL
_PADDING_CORNER = 10.0  # padding corners lie outside [-1, 1]^3; their triangles are not real and add 0


def exact_winding_number(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Winding number of the triangle mesh (vertices, faces) at each of ``points`` (float64)."""
    import drjit as dr
    from drjit.llvm import Float64

    from sdfrender.utils.llvm_backend import require_llvm_backend

    require_llvm_backend()
    if len(points) == 0:
        return np.zeros(0)
    blocks = _strip_blocks(np.asarray(vertices, np.float64), np.asarray(faces, np.int64))
    point = [Float64(np.ascontiguousarray(points[:, axis], np.float64)) for axis in range(3)]
    half_solid_angles = dr.zeros(Float64, len(points))
    for block in blocks:  # the same kernel for every block (its triangles come in a buffer), so it compiles once
        half_solid_angles += _block_half_solid_angles(Float64(block), point)
        dr.eval(half_solid_angles)
    return half_solid_angles.numpy() / (2.0 * np.pi)


def _block_half_solid_angles(data, point):
    """Sum of Omega / 2 over one block's strip of triangles, at every point."""
    import drjit as dr
    from drjit.llvm import Float64

    def value(index):
        return dr.gather(Float64, data, index)

    def corner(k):
        a = [value(3 * k + axis) - point[axis] for axis in range(3)]
        return a, dr.sqrt(_dot(a, a))

    (a, length_a), (b, length_b) = corner(0), corner(1)
    ab = _dot(a, b)
    count = dr.width(point[0])
    real_part, imaginary_part, turns = dr.ones(Float64, count), dr.zeros(Float64, count), dr.zeros(Float64, count)
    for i in range(TRIANGLES_PER_KERNEL):
        c, length_c = corner(i + 2)
        bc = _dot(b, c)
        det = _dot(a, [value(_NORMALS_AT + 3 * i + axis) for axis in range(3)])
        den = length_a * length_b * length_c + ab * length_c + _dot(a, c) * length_b + bc * length_a
        real = value(_REAL_AT + i)  # 1 for a mesh triangle, 0 for the joins between strips: den -> 1 (and det = 0)
        den = den * real + (1.0 - real)
        den = dr.select((den == 0.0) & (det == 0.0), 1.0, den)  # a point on a corner: atan2(0, 0) = 0, not a zero product
        new_real = real_part * den - imaginary_part * det
        new_imaginary = real_part * det + imaginary_part * den
        # each factor turns by at most pi, so crossing the negative real axis shows as a change of half plane
        turns += dr.select((det >= 0.0) & (imaginary_part >= 0.0) & (new_imaginary < 0.0), 1.0, 0.0)
        turns -= dr.select((det < 0.0) & (imaginary_part < 0.0) & (new_imaginary >= 0.0), 1.0, 0.0)
        real_part, imaginary_part = new_real, new_imaginary
        a, length_a, b, length_b, ab = b, length_b, c, length_c, bc
    return dr.atan2(imaginary_part, real_part) + turns * (2.0 * np.pi)


def _strip_blocks(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The strips cut into kernel blocks: (blocks, 18 corners x 3 + 16 normals x 3 + 16 real flags).

    Consecutive blocks share two corners; the sequence is padded with corners
    outside [-1, 1]^3 in triangles that are not real."""
    corners, triangle_faces = triangle_strips(faces)
    padding = -len(triangle_faces) % TRIANGLES_PER_KERNEL
    triangle_faces = np.concatenate([triangle_faces, np.full(padding, -1)])
    points = np.concatenate([vertices[corners], np.full((padding, 3), _PADDING_CORNER)])
    face_corners = vertices[faces]
    face_normals = np.cross(face_corners[:, 1] - face_corners[:, 0], face_corners[:, 2] - face_corners[:, 0])
    real = triangle_faces >= 0
    normals = np.where(real[:, None], face_normals[np.maximum(triangle_faces, 0)], 0.0)
    count = len(triangle_faces) // TRIANGLES_PER_KERNEL
    window = np.arange(count)[:, None] * TRIANGLES_PER_KERNEL + np.arange(_CORNERS_PER_KERNEL)
    return np.concatenate(
        [points[window].reshape(count, -1), normals.reshape(count, -1), real.reshape(count, -1).astype(np.float64)], axis=1
    )


def _dot(u, v):
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def triangle_strips(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Greedy strips over edge-sharing faces, joined into one sequence.

    Returns the corner sequence (vertex ids) and, per triangle (corners i, i+1,
    i+2), the face it is or -1 for the two triangles that join one strip to
    the next. Every face appears exactly once."""
    faces = np.asarray(faces).tolist()
    faces_of_edge = defaultdict(list)
    for face, (a, b, c) in enumerate(faces):
        for edge in ((a, b), (b, c), (c, a)):
            faces_of_edge[frozenset(edge)].append(face)
    used = [False] * len(faces)
    corners, triangle_faces = [], []
    for start in range(len(faces)):
        if used[start]:
            continue
        used[start] = True
        rotations = (faces[start][r:] + faces[start][:r] for r in range(3))
        best = max((_grow_strip(faces, faces_of_edge, used, first, start) for first in rotations), key=lambda grown: len(grown[1]))
        if triangle_faces:
            triangle_faces += [-1, -1]
        corners += best[0]
        triangle_faces += best[1]
        for face in best[1]:
            used[face] = True
    return np.array(corners, dtype=np.int64), np.array(triangle_faces, dtype=np.int64)


def _grow_strip(faces, faces_of_edge, used, first, start):
    """The strip that starts with face ``start`` in corner order ``first``, extended over unused faces."""
    corners, strip = list(first), [start]
    while True:
        x, y = corners[-2], corners[-1]
        following = next((f for f in faces_of_edge[frozenset((x, y))] if not used[f] and f not in strip), None)
        if following is None:
            break
        new = [v for v in faces[following] if v != x and v != y]
        if len(new) != 1:
            break
        strip.append(following)
        corners.append(new[0])
    return corners, strip
