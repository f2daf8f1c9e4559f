"""Marching cubes over [-1, 1]^3, evaluating the SDF only near the surface.

The grid has ``resolution + 1`` samples per axis at exactly
x_i = -1 + 2 i / resolution, and marching-cubes vertices are mapped back
with the same spacing and origin (DeepSDF's own script shifts them by up to
a voxel). Coarse to fine: the SDF is first evaluated at the corners of blocks
of ``block`` x ``block`` x ``block`` cells (2 by default), those corners
themselves only near the surface of blocks 2 and 4 times larger
(``coarse_blocks``); a block is refined (all its grid points evaluated) only
where every corner is within the block diagonal (times ``safety``) of the
surface and not all of them, on one side, beyond half of it
(:func:`surface_blocks`, which the renderer uses for empty-space skipping
too). Small blocks keep the refined shell thin: at N = 256 they evaluate
about 1.5x fewer points than blocks of 4 from a dense grid of corners. A true SDF is 1-Lipschitz, so in every other block the farthest
corner's ball, or the balls of all corners, cover the block, which gets their
sign: the mesh is the one a dense evaluation would give (tested), at a
fraction of the cost. A field's :meth:`~sdfrender_model.field.ShapeField.meshing_sdf`
evaluates in runs of nearby points through the hidden units active in each
(:mod:`sdfrender_model.grouped_inference`: the same values up to rounding, fewer
multiply-adds).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np

SDFFunction = Callable[[np.ndarray], np.ndarray]


@dataclass
class MeshingResult:
    """Vertices (V, 3) and faces (F, 3) in the unit-sphere frame, or a failure."""

    vertices: np.ndarray
    faces: np.ndarray
    evaluations: int
    dense_evaluations: int
    status: str = "ok"  # ok | no_surface
    message: str = ""

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def grid_coordinates(resolution: int) -> np.ndarray:
    return np.linspace(-1.0, 1.0, resolution + 1)


def extract_mesh(sdf: SDFFunction, resolution: int = 256, block: int = 2, safety: float = 1.5,
                 coarse_to_fine: bool = True, coarse_blocks: tuple[int, ...] = (2, 2)) -> MeshingResult:
    """Mesh the zero level set of ``sdf`` (points (M, 3) float32 -> values (M,)). A resolution that the
    coarsest blocks do not divide is meshed with the coarse levels that do."""
    if coarse_to_fine and resolution % block:
        raise ValueError(f"resolution {resolution} must be a multiple of the block size {block}")
    while coarse_blocks and resolution % (block * math.prod(coarse_blocks)):
        coarse_blocks = coarse_blocks[:-1]
    axis = grid_coordinates(resolution)
    samples = resolution + 1
    if coarse_to_fine:
        volume, evaluations = _coarse_to_fine_volume(sdf, axis, block, safety, coarse_blocks)
    else:
        volume, evaluations = _evaluate(sdf, _points(axis, axis, axis)).reshape((samples,) * 3), samples**3
    return _marching_cubes(volume, axis, evaluations, samples**3)


class SurfaceBlocks(NamedTuple):
    """Which blocks may hold surface, the sign of the empty ones, and the SDF at their corners."""

    may_hold_surface: np.ndarray  # (B, B, B) bool
    sign: np.ndarray              # (B, B, B) +1 or -1, meaningful where the block is empty
    corners: np.ndarray           # (B + 1,)^3 SDF at the block corners, clipped to the trusted distance; exact
    #                               evaluations at every corner of a block that may hold surface
    evaluations: int


def surface_blocks(sdf: SDFFunction, blocks: int, safety: float = 1.5, coarse_blocks: tuple[int, ...] = (),
                   trusted_distance: float = np.inf) -> SurfaceBlocks:
    """Which of blocks^3 cubes tiling [-1, 1]^3 may hold surface, from the SDF at their corners.

    A block holding a surface point has every corner within one block
    diagonal of it (a true SDF is 1-Lipschitz; ``safety`` allows for learned
    ones), so a block with a corner farther than ``safety`` diagonals is
    empty and has that corner's sign everywhere. Every point of a block lies
    within half a diagonal of some corner, so a block whose corners all have
    one sign and are all farther than ``safety`` half-diagonals is empty too
    (4% fewer evaluations for a 128^3 mesh of a trained DeepSDF, the same
    mesh). With ``coarse_blocks`` (e.g. (2, 2)) the corners are found coarse
    to fine: only near the surface of blocks that many times larger, those
    found the same way. Values beyond ``trusted_distance`` count as that
    distance: a learned SDF is one only up to its training clamp, beyond
    which it may overestimate."""
    axis = grid_coordinates(blocks)
    if coarse_blocks:
        corners, evaluations = _coarse_to_fine_volume(sdf, axis, coarse_blocks[0], safety, coarse_blocks[1:], trusted_distance)
    else:
        corners = _evaluate(sdf, _points(axis, axis, axis)).reshape((blocks + 1,) * 3)
        evaluations = corners.size
    corners = np.clip(corners, -trusted_distance, trusted_distance)
    diagonal = np.sqrt(3.0) * (axis[1] - axis[0])
    stacked = np.stack([corners[dx:blocks + dx, dy:blocks + dy, dz:blocks + dz]
                        for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)])
    farthest = np.take_along_axis(stacked, np.abs(stacked).argmax(axis=0)[None], axis=0)[0]
    nearest = np.abs(stacked).min(axis=0)
    one_sign = (stacked > 0).all(axis=0) | (stacked < 0).all(axis=0)
    empty = (np.abs(farthest) > safety * diagonal) | (one_sign & (nearest > safety * diagonal / 2))
    return SurfaceBlocks(~empty, np.where(farthest < 0, -1.0, 1.0), corners, evaluations)


def _coarse_to_fine_volume(sdf: SDFFunction, axis: np.ndarray, block: int, safety: float,
                           coarser_blocks: tuple[int, ...] = (), trusted_distance: float = np.inf):
    samples = len(axis)
    refine, sign, _, coarse_evaluations = surface_blocks(sdf, (samples - 1) // block, safety, coarser_blocks, trusted_distance)
    diagonal = np.sqrt(3.0) * (axis[block] - axis[0])
    volume = np.pad(_cells(sign, block), ((0, 1), (0, 1), (0, 1)), mode="edge").astype(np.float32) * np.float32(safety * diagonal)
    evaluate = block_corners(_cells(refine, block))  # every grid point of the blocks to refine
    points = axis[np.argwhere(evaluate)].astype(np.float32)
    volume[evaluate] = _evaluate(sdf, points)
    return volume, coarse_evaluations + len(points)


def block_corners(blocks: np.ndarray) -> np.ndarray:
    """(B + 1,)^3 bool: the corners of the (B, B, B) ``blocks`` that are true."""
    size = blocks.shape[0]
    corners = np.zeros((size + 1,) * 3, dtype=bool)
    for dx, dy, dz in itertools.product((0, 1), repeat=3):
        corners[dx:size + dx, dy:size + dy, dz:size + dz] |= blocks
    return corners


def _cells(blocks: np.ndarray, block: int) -> np.ndarray:
    """(B, B, B) values per block -> (B * block,)^3, each block's value at each of its cells."""
    return np.repeat(np.repeat(np.repeat(blocks, block, 0), block, 1), block, 2)


def _marching_cubes(volume: np.ndarray, axis: np.ndarray, evaluations: int, dense: int) -> MeshingResult:
    from skimage.measure import marching_cubes

    empty = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64)
    if not np.isfinite(volume).all():
        return MeshingResult(*empty, evaluations, dense, "no_surface", "the SDF returned NaN or infinite values")
    if volume.min() > 0 or volume.max() < 0:
        where = "outside" if volume.min() > 0 else "inside"
        return MeshingResult(*empty, evaluations, dense, "no_surface", f"no surface found: every grid point is {where}")
    spacing = axis[1] - axis[0]
    vertices, faces, _, _ = marching_cubes(volume, level=0.0, spacing=(spacing,) * 3, gradient_direction="descent")
    return MeshingResult((vertices + axis[0]).astype(np.float32), faces.astype(np.int64), evaluations, dense)


def _points(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    grid = np.stack(np.meshgrid(x, y, z, indexing="ij"), axis=-1)
    return grid.reshape(-1, 3).astype(np.float32)


def _evaluate(sdf: SDFFunction, points: np.ndarray) -> np.ndarray:
    return np.asarray(sdf(points), dtype=np.float32).reshape(-1)
