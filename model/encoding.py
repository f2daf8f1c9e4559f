"""NeRF's positional encoding with fixed input bounds.

gamma(p) = (p, sin(2^0 pi p), cos(2^0 pi p), ..., sin(2^(L-1) pi p), cos(2^(L-1) pi p)),
applied to each coordinate of points in the unit-sphere frame as they are.
Unlike the AttentionSDF paper's code, coordinates are never min/max-normalized
per batch, so a point's features never depend on the other points in its batch
(an imported paper network reads them as if every batch spanned [-1, 1]^3).

The encoding runs in the points' precision, and the layers that read it
(:func:`point_linear`) multiply it in that precision: bf16 inference keeps
the points in fp32, since rounded to bf16's 8 significant bits a coordinate
near 0.5 moves by up to 0.002, which would be most of bf16's SDF error near
the surface (bench/HISTORY.md).
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F


class PositionalEncoding(nn.Module):
    def __init__(self, frequencies: int, order: str = "by_coordinate"):
        """``order``: the sines (then the cosines) ``by_coordinate`` (x at every frequency, then y, z) or
        ``by_frequency`` (x, y, z at the lowest frequency, then the next; the AttentionSDF paper code's)."""
        super().__init__()
        self.frequencies = frequencies
        self.by_frequency = order == "by_frequency"
        # not a buffer: module.to(torch.bfloat16) would round pi to 3.140625; cast to the points' dtype per call
        self.scales = (2.0 ** torch.arange(frequencies, dtype=torch.float64)) * math.pi

    @property
    def output_size(self) -> int:
        return 3 * (1 + 2 * self.frequencies)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        if self.frequencies == 0:
            return points
        scales = self.scales.to(points.device, points.dtype)
        angles = (points[..., None, :] * scales[:, None] if self.by_frequency else points[..., :, None] * scales).flatten(-2)
        return torch.cat([points, torch.sin(angles), torch.cos(angles)], dim=-1)


def point_linear(features: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """``F.linear`` of encoded points, to their own precision where it is finer than the weights'
    (bf16 inference; :func:`finer_point`), in the weights' dtype."""
    return F.linear(*finer_point(features, weight, dim=1), bias)


def finer_point(features: torch.Tensor, weight: torch.Tensor, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Features and the weight (its input columns along ``dim``) for a matmul in the weights' dtype
    that sees the features to their own precision: where they are finer (fp32 points in bf16
    inference), a high and a low part of each feature in the weights' dtype, summing to it within
    about twice that dtype's significant bits (bf16: 16, so about 1e-5 instead of 4e-3 relative),
    and the weight's columns twice; otherwise both as they are."""
    if torch.finfo(features.dtype).bits <= torch.finfo(weight.dtype).bits:
        return features, weight
    high = features.to(weight.dtype)
    low = (features - high.to(features.dtype)).to(weight.dtype)
    return torch.cat([high, low], dim=-1), torch.cat([weight, weight], dim=dim)
