"""A shape's fp32 field narrowed region by region: each cell of a grid over [-1, 1]^3 leaves out the
hidden units inactive in it.

Narrowing a decoder to the units active near a whole shape's surface
(:mod:`model.active_units`) leaves out the units no part of the shape uses;
a smaller part of space uses fewer. On the shipped model, over 65k points of
the empty-space grid's surface blocks, the narrowed matmuls cost 0.74 of the
whole decoder's with one set of units for the shape, 0.59 with one per
octant (bench/HISTORY.md). A :class:`RegionalField` sorts a batch's points
by their cell and evaluates each cell's points through the copy narrowed to
that cell's units. Every copy checks the units it leaves out (a point that
needs one goes through the whole decoder), so the values are the whole
field's up to rounding, wherever a point lies; the cells only decide how
fast. Batches of fewer than ``ROUTED_FROM`` points, where splitting them
would leave the matmuls too few rows to be efficient, go through the copy
narrowed to the units of all the cells together.
"""

from __future__ import annotations

import numpy as np
import torch

from .field import ShapeField

CELLS = 2  # cells per axis: octants
ROUTED_FROM = 8192  # batches of at least this many points are evaluated cell by cell


def cell_of(points: torch.Tensor, cells: int = CELLS) -> torch.Tensor:
    """The cell index in [0, cells^3) of each of (N, 3) points (outside [-1, 1]^3: the nearest cell's)."""
    cell = ((points.detach() + 1) * (cells / 2)).long().clamp(0, cells - 1)
    return (cell[:, 0] * cells + cell[:, 1]) * cells + cell[:, 2]


class RegionalField:
    def __init__(self, field: ShapeField, points: np.ndarray, cells: int = CELLS):
        """``field``'s fp32 inference copies narrowed to the units active at these (M, 3) points (near
        where it will be evaluated): one per cell that holds some of them, and one for all of them."""
        self.cells = cells
        regions = cell_of(torch.as_tensor(points, dtype=torch.float32), cells)
        active = field.units_active_at(points, regions, cells**3)
        self.whole_shape = field.for_inference(torch.float32, active=[layer.any(0) for layer in active])
        occupied = torch.bincount(regions, minlength=cells**3) > 0
        self.by_cell = [field.for_inference(torch.float32, active=[layer[cell] for layer in active]) if occupied[cell]
                        else self.whole_shape for cell in range(cells**3)]

    def in_chunks(self, points: torch.Tensor, chunk: int) -> torch.Tensor:
        """SDF (N,) of (N, 3) points, differentiable with respect to them, ``chunk`` points at a time
        in each cell. A point's value may differ by rounding between batches above and below
        ``ROUTED_FROM``."""
        if points.shape[0] < ROUTED_FROM:
            return self.whole_shape.in_chunks(points, chunk)
        cells = cell_of(points, self.cells)
        order = torch.argsort(cells)
        counts = torch.bincount(cells, minlength=len(self.by_cell)).tolist()
        parts = [field.in_chunks(points[rows], chunk)
                 for field, rows in zip(self.by_cell, order.split(counts)) if len(rows)]
        unsorted = torch.empty_like(order)
        unsorted[order] = torch.arange(len(order))
        return torch.cat(parts)[unsorted]
