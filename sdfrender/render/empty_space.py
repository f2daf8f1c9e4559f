"""Empty-space skipping for sphere tracing: a grid of blocks that provably hold no surface.

A learned SDF is only a distance up to its training clamp (0.1 for DeepSDF),
so plain sphere tracing crosses empty space in steps of at most 0.1, and
most of a frame's evaluations go to rays that never come near the shape.
Once per shape, :func:`sdfrender_model.meshing.surface_blocks` classifies 128^3 blocks
of [-1, 1]^3 from the SDF at their corners, found coarse to fine (corners of
32^3 blocks first, then of 64^3 and 128^3 blocks only near the surface: the
same blocks as from 64^3 first, from fewer evaluations), with values beyond
the training clamp counted as the clamp.
For every empty block the chessboard distance k (in blocks) to the nearest
block that may hold surface is stored; a point in that block can move
``(k - 1) * block_size`` in any direction, or to the block's exit along the
ray, without meeting the surface. Rays advance through empty blocks with
these grid lookups alone and evaluate the SDF only near the surface.

Inside a block that may hold surface the grid still knows the SDF at the
block's eight corners, and the tracer trusts a value f to promise
``step_factor * f`` of free space; so a point p has at least
``max_c(step_factor * f(c) - |p - c|)`` of it, and the ray moves by that
bound while it is at least the tracer's minimum step. That is the tracer's own
assumption, applied at points already evaluated: on trained DeepSDFs it
saved 20-29% of a frame's evaluations (most rays now make their first
evaluation nearer the surface), with hit masks within 6 pixels of 65k.
A ray whose SDF rose over its last step (it is leaving the surface, often
after grazing it) moves farther on the same trust: along the ray to where
it leaves the corner's ball that reaches farthest along it (the chord's
far end, never shorter than the ball around p). On the rays that miss
after evaluating that saved 12-28% of their marching on trained DeepSDFs.
Rays approaching the surface keep the ball around p: a learned SDF's
corner balls reach into it more often on their far side, and chords there
walked 4x as many rays into the surface on the paper-size airplane (and
through a sliver of a sphere's silhouette under a grid that overestimates
by a minimum step; bench/HISTORY.md).

A grid may be built from an approximation of the SDF (a bf16 copy of the
network, twice as fast here) given the precise SDF beside it: it evaluates
up to ``ERROR_SAMPLES`` of the corners of blocks that may hold surface (the
ones the tracer reads) within ``NEAR_SURFACE`` of the surface precisely,
and the corner bound allows for the largest difference (``value_error``;
the bound's 0.9 trust leaves room for what the sample misses). The block
classification needs no allowance: its ``safety`` of 1.5 block diagonals
is 50% wider than a 1-Lipschitz SDF needs, against bf16 errors of about
1e-3 near the surface.
"""

from __future__ import annotations

import itertools

import drjit as dr
import numpy as np

MIN_ADVANCE = 1e-5  # unit-sphere units; the least step of the empty-space walk
TRUSTED_DISTANCE = 0.1  # a learned SDF is a distance only up to its training clamp (DeepSDF's delta)
ERROR_SAMPLES = 8192  # corners evaluated precisely to measure an approximate grid's error
NEAR_SURFACE = 0.05  # ... among those whose value is within this of zero (the corner bound's range)


class EmptySpaceGrid:
    def __init__(self, may_hold_surface: np.ndarray, corner_values: np.ndarray, evaluations: int,
                 value_error: float = 0.0):
        """``may_hold_surface``: (B, B, B) bool; ``corner_values``: (B + 1,)^3 SDF values at the block corners,
        each within ``value_error`` of the precise SDF."""
        import mitsuba as mi
        from scipy.ndimage import distance_transform_cdt

        self.blocks = may_hold_surface.shape[0]
        self.size = 2.0 / self.blocks
        self.evaluations = evaluations
        self.value_error = value_error
        self.occupied_fraction = float(may_hold_surface.mean())
        if may_hold_surface.any():
            distance = distance_transform_cdt(~may_hold_surface, metric="chessboard")
        else:
            distance = np.full(may_hold_surface.shape, 2 * self.blocks)
        # stored in x-major order to match the block index below
        self.clearance = mi.Float(np.ascontiguousarray(distance, np.float32).ravel())
        self.corner_values = mi.Float(np.ascontiguousarray(corner_values, np.float32).ravel())  # x-major too

    @classmethod
    def from_sdf(cls, sdf, blocks: int = 128, safety: float = 1.5, coarse_blocks: tuple[int, ...] = (2, 2),
                 trusted_distance: float = TRUSTED_DISTANCE, precise_sdf=None) -> "EmptySpaceGrid":
        """``sdf``: (N, 3) float32 numpy points -> (N,) values; with ``precise_sdf`` (the same kind of
        function), ``sdf`` is an approximation of it whose error the grid measures and allows for."""
        from sdfrender_model.meshing import block_corners, grid_coordinates, surface_blocks

        found = surface_blocks(sdf, blocks, safety, coarse_blocks, trusted_distance)
        value_error, evaluations = 0.0, found.evaluations
        if precise_sdf is not None:
            # the corners the tracer reads (those of blocks that may hold surface) are evaluated ones;
            # elsewhere a corner may hold a coarser level's stand-in, which no SDF was asked for
            near = np.argwhere(block_corners(found.may_hold_surface) & (np.abs(found.corners) < NEAR_SURFACE))
            near = near[np.random.default_rng(0).permutation(len(near))[:ERROR_SAMPLES]]
            value_error = largest_error_near_surface(
                grid_coordinates(blocks)[near].astype(np.float32), found.corners[tuple(near.T)],
                lambda points: np.clip(precise_sdf(points), -trusted_distance, trusted_distance))
            evaluations += len(near)
        return cls(found.may_hold_surface, found.corners, evaluations, value_error)

    def _block(self, points):
        import mitsuba as mi

        cell = mi.Vector3i(dr.clip(dr.floor((points + 1.0) / self.size), 0, self.blocks - 1))
        return cell, mi.UInt32((cell.x * self.blocks + cell.y) * self.blocks + cell.z)

    def _corner_values(self, cell, active=True):
        """The SDF at the eight corners of each block ``cell``, keyed by the corner's offset (dx, dy, dz);
        read for ``active`` points only."""
        import mitsuba as mi

        values = {}
        for offset in itertools.product((0, 1), repeat=3):
            corner = cell + mi.Vector3i(*offset)
            index = mi.UInt32((corner.x * (self.blocks + 1) + corner.y) * (self.blocks + 1) + corner.z)
            values[offset] = dr.gather(mi.Float, self.corner_values, index, active)
        return values

    def _corner_bound(self, points, cell, low, step_factor, active=True, directions=None, along_ray=None):
        """Free space from the corners c of each point's block (``cell``, lowest corner ``low``), each
        promising a ball of radius step_factor * (f(c) - value_error): max_c of radius - |p - c|, the ball
        around p; where ``along_ray`` (a Bool per point, or None: nowhere), how far the ray from p along
        ``directions`` runs inside the ball that it leaves last (where p is inside one). Corner values are
        read for ``active`` points only."""
        import mitsuba as mi

        bound = mi.Float(-dr.inf)
        for offset, value in self._corner_values(cell, active).items():
            from_corner = points - (low + mi.Vector3f(*offset) * self.size)
            radius = step_factor * (value - self.value_error)
            around = radius - dr.norm(from_corner)
            if along_ray is not None:
                along = dr.dot(from_corner, directions)
                chord = -along + dr.safe_sqrt(along * along + radius * radius - dr.squared_norm(from_corner))
                around = dr.select(along_ray & (around > 0), chord, around)
            bound = dr.maximum(bound, around)
        return bound

    def interpolate(self, points, directions, active=True):
        """The trilinear interpolation of each point's block corners at the point, and how fast it falls
        along its direction (-(gradient . direction)): the value and slope the tracer takes for a sample
        it has not evaluated. Corner values are read for ``active`` points only."""
        import mitsuba as mi

        cell, _ = self._block(points)
        u = dr.clip((points + 1.0) / self.size - mi.Vector3f(cell), 0.0, 1.0)  # position inside the block
        f = self._corner_values(cell, active)

        def lerp(a, b, weight):
            return a + (b - a) * weight

        along_x = {(y, z): lerp(f[0, y, z], f[1, y, z], u.x) for y in (0, 1) for z in (0, 1)}
        value = lerp(lerp(along_x[0, 0], along_x[1, 0], u.y), lerp(along_x[0, 1], along_x[1, 1], u.y), u.z)
        # each partial derivative: the difference across its axis, bilinearly weighted over the other two
        gradient = mi.Vector3f(
            lerp(lerp(f[1, 0, 0] - f[0, 0, 0], f[1, 0, 1] - f[0, 0, 1], u.z), lerp(f[1, 1, 0] - f[0, 1, 0], f[1, 1, 1] - f[0, 1, 1], u.z), u.y),
            lerp(lerp(f[0, 1, 0] - f[0, 0, 0], f[0, 1, 1] - f[0, 0, 1], u.z), lerp(f[1, 1, 0] - f[1, 0, 0], f[1, 1, 1] - f[1, 0, 1], u.z), u.x),
            lerp(lerp(f[0, 0, 1] - f[0, 0, 0], f[0, 1, 1] - f[0, 1, 0], u.y), lerp(f[1, 0, 1] - f[1, 0, 0], f[1, 1, 1] - f[1, 1, 0], u.y), u.x))
        return value, -dr.dot(gradient, directions) / self.size

    def advance(self, origins, directions, t, far, step_factor: float, min_step: float, along_chords=None):
        """Move each ray's t forward through empty blocks, and through the others by their corners' bound
        while it is at least ``min_step``, until neither moves it or it is past far. Rays ``along_chords``
        (a Bool per ray: leaving the surface) move by the corners' chords along the ray, the others (all
        where it is None) by the ball around p."""
        import mitsuba as mi

        def step(t):
            points = origins + directions * t
            cell, index = self._block(points)
            k = dr.gather(mi.Float, self.clearance, index)
            low = mi.Vector3f(cell) * self.size - 1.0
            bound = dr.select(directions > 0, low + self.size, low)
            exits = dr.select(dr.abs(directions) > 1e-9, (bound - points) / directions, dr.inf)
            exit_distance = dr.minimum(dr.minimum(exits.x, exits.y), exits.z)
            # at least MIN_ADVANCE: a point that rounding (or the grid's clipping) puts outside its
            # cell has a negative exit distance, and a zero step would loop forever
            empty_step = dr.maximum(dr.maximum((k - 1.0) * self.size, exit_distance + MIN_ADVANCE), MIN_ADVANCE)
            corner_step = self._corner_bound(points, cell, low, step_factor, active=k == 0,  # empty blocks read none
                                             directions=directions, along_ray=along_chords)
            return dr.select(k > 0, empty_step, dr.select(corner_step >= min_step, corner_step, 0.0))

        def step_before_far(t):
            return dr.select(t < far, step(t), 0.0)

        t = mi.Float(t)
        return dr.while_loop(state=(t, step_before_far(t)), cond=lambda t, length: length > 0,
                             body=lambda t, length: (t + length, step_before_far(t + length)))[0]


def largest_error_near_surface(points: np.ndarray, values: np.ndarray, precise_sdf, near: float = NEAR_SURFACE) -> float:
    """The largest |values - precise_sdf(points)| over the (N, 3) points whose value is within ``near`` of
    zero; 0 if there are none."""
    close = np.abs(values) < near
    if not close.any():
        return 0.0
    return float(np.abs(values[close] - precise_sdf(points[close])).max())
