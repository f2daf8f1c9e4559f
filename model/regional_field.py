"""A shape's fp32 field narrowed region by region: each cell of a grid over [-1, 1]^3 leaves out the
hidden units inactive in it.

Narrowing a decoder to the units active near a whole shape's surface
(:mod:`model.active_units`) leaves out the units no part of the shape uses;
a smaller part of space uses fewer. On the shipped model, over 65k points of
the empty-space grid's surface blocks, the narrowed matmuls cost 0.74 of the
whole decoder's with one set of units for the shape, 0.59 with one per
octant (bench/HISTORY.md). A :class:`RegionalField` sorts a batch's points
by their cell and evaluates each cell's points through the copy narrowed to
that cell's units. A cell whose copy would cost more than ``OWN_COPY_BELOW``
of the whole-shape copy's matmuls shares that one instead: on the
paper-size airplane, the four octants that hold most of it keep 0.86-0.90
of its cost, and with copies of their own 4-frame traces were no faster
(the other four keep 0.62-0.73; the shipped model's octants 0.73-0.81).
Every copy checks the units it leaves out (a point that needs one goes
through the whole decoder), so the values are the whole field's up to
rounding, wherever a point lies; the cells only decide how fast. Batches of
fewer than ``ROUTED_FROM`` points, where splitting them would leave the
matmuls too few rows to be efficient, go through the whole-shape copy,
narrowed to the units of all the cells together. The renderer's torch
evaluator (``sdfrender.sdf_evaluators``) and meshing
(:class:`model.field.MeshingSDF`) evaluate near the surface through one.
"""

from __future__ import annotations

import numpy as np
import torch

from .active_units import matmul_cost
from .field import ShapeField, evaluate_in_chunks

CELLS = 2  # cells per axis: octants
ROUTED_FROM = 8192  # batches of at least this many points are evaluated cell by cell
SAMPLE_POINTS = 16384  # points near where a field will be evaluated at which its users find the units each cell uses
OWN_COPY_BELOW = 0.85  # a cell gets a copy of its own where that copy's matmuls cost at most this much of the
# whole-shape copy's; elsewhere splitting the batch costs more than it saves (bench/HISTORY.md)


def cell_of(points: torch.Tensor, cells: int = CELLS) -> torch.Tensor:
    """The cell index in [0, cells^3) of each of (N, 3) points (outside [-1, 1]^3: the nearest cell's)."""
    cell = ((points.detach() + 1) * (cells / 2)).long().clamp(0, cells - 1)
    return (cell[:, 0] * cells + cell[:, 1]) * cells + cell[:, 2]


class RegionalField:
    def __init__(self, field: ShapeField, points: np.ndarray, cells: int = CELLS):
        """``field``'s fp32 inference copies narrowed to the units active at these (M, 3) points (near
        where it will be evaluated): one for all of them, and one for each cell that holds some of them
        where that one is narrower enough (``OWN_COPY_BELOW``); the other cells share the first."""
        self.cells = cells
        regions = cell_of(torch.as_tensor(points, dtype=torch.float32), cells)
        active = field.units_active_at(points, regions, cells**3)
        whole_shape = [layer.any(0) for layer in active]
        self.whole_shape = field.for_inference(torch.float32, active=whole_shape)
        occupied = torch.bincount(regions, minlength=cells**3) > 0
        self.copies, copy_of_cell = [self.whole_shape], []  # the cells' copies: the whole shape's first
        for cell in range(cells**3):
            units = [layer[cell] for layer in active]
            own = bool(occupied[cell]) and matmul_cost(units) <= OWN_COPY_BELOW * matmul_cost(whole_shape)
            if own:
                self.copies.append(field.for_inference(torch.float32, active=units))
            copy_of_cell.append(len(self.copies) - 1 if own else 0)
        self.copy_of_cell = torch.tensor(copy_of_cell)

    def in_chunks(self, points: torch.Tensor, chunk: int) -> torch.Tensor:
        """SDF (N,) of (N, 3) points, differentiable with respect to them, ``chunk`` points at a time
        through each cell's copy. A point's value may differ by rounding between batches above and below
        ``ROUTED_FROM``."""
        if points.shape[0] < ROUTED_FROM or len(self.copies) == 1:
            return self.whole_shape.in_chunks(points, chunk)
        copies = self.copy_of_cell[cell_of(points, self.cells)]
        order = torch.argsort(copies)
        counts = torch.bincount(copies, minlength=len(self.copies)).tolist()
        parts = [field.in_chunks(points[rows], chunk)
                 for field, rows in zip(self.copies, order.split(counts)) if len(rows)]
        unsorted = torch.empty_like(order)
        unsorted[order] = torch.arange(len(order))
        return torch.cat(parts)[unsorted]

    @property
    def device(self) -> torch.device:
        return self.whole_shape.device

    def evaluate(self, points: np.ndarray, chunk: int = 16384) -> np.ndarray:
        """SDF of many (N, 3) numpy points without gradients."""
        return evaluate_in_chunks(self, points, chunk)

