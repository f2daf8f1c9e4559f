"""NeRF's positional encoding with fixed input bounds.

gamma(p) = (p, sin(2^0 pi p), cos(2^0 pi p), ..., sin(2^(L-1) pi p), cos(2^(L-1) pi p)),
applied to each coordinate of points in the unit-sphere frame as they are.
Unlike the AttentionSDF paper's code, coordinates are never min/max-normalized
per batch, so a point's features never depend on the other points in its batch.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class PositionalEncoding(nn.Module):
    def __init__(self, frequencies: int):
        super().__init__()
        self.frequencies = frequencies
        self.register_buffer("scales", (2.0 ** torch.arange(frequencies)) * math.pi, persistent=False)

    @property
    def output_size(self) -> int:
        return 3 * (1 + 2 * self.frequencies)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        if self.frequencies == 0:
            return points
        angles = (points[..., :, None] * self.scales).flatten(-2)
        return torch.cat([points, torch.sin(angles), torch.cos(angles)], dim=-1)
