"""Morton (Z-order) codes: points sorted by them lie next to the points nearest them in space.

In that order every cell of every coarser grid (2, 4, ... cells per side) is
one contiguous run, which the sign sharing of :mod:`sdfrender.data.signed_distance`
relies on, and neighbours in the order are neighbours in space, which the
distance bounds of :mod:`sdfrender.data.nearest_triangle` rely on.
"""

from __future__ import annotations

import numpy as np

MORTON_BITS = 10  # the finest grid has 2^10 cells per side


def _spread_bits(values: np.ndarray) -> np.ndarray:
    """Each value's 10 bits moved to every third bit position."""
    bits = values.astype(np.int64)
    for shift, mask in ((16, 0x030000FF), (8, 0x0300F00F), (4, 0x030C30C3), (2, 0x09249249)):
        bits = (bits | (bits << shift)) & mask
    return bits


_SPREAD_CELL = _spread_bits(np.arange(1 << MORTON_BITS))  # a lookup table: faster than spreading every point


def morton_code(points: np.ndarray) -> np.ndarray:
    """Z-order index of each point's cell in the finest grid (2^MORTON_BITS cells per side of [-1,1]^3; clipped)."""
    cells = 1 << MORTON_BITS
    cell = np.clip(((points + 1.0) * 0.5 * cells).astype(np.int64), 0, cells - 1)
    return (_SPREAD_CELL[cell[:, 0]] << 2) | (_SPREAD_CELL[cell[:, 1]] << 1) | _SPREAD_CELL[cell[:, 2]]


def morton_code_in_box(points: np.ndarray) -> np.ndarray:
    """:func:`morton_code` over the points' own bounding cube instead of [-1,1]^3."""
    low = points.min(axis=0)
    size = max(float(np.ptp(points, axis=0).max()), 1e-300)
    return morton_code((points - low) / size * 2.0 - 1.0)
