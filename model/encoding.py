"""NeRF's positional encoding with fixed input bounds.

gamma(p) = (p, sin(2^0 pi p), cos(2^0 pi p), ..., sin(2^(L-1) pi p), cos(2^(L-1) pi p)),
applied to each coordinate of points in the unit-sphere frame as they are.
Unlike the AttentionSDF paper's code, coordinates are never min/max-normalized
per batch, so a point's features never depend on the other points in its batch.

The encoding runs in the points' precision, and the layers that read it
(:func:`point_linear`) multiply it in that precision: bf16 inference keeps
the points in fp32, since rounded to bf16's 8 significant bits a coordinate
near 0.5 moves by up to 0.002, which was most of bf16's SDF error: 1.5e-3
of 1.8e-3 near the surface of a paper-size DeepSDF; with fp32 points the
largest error there fell to 6.8e-4, and on the shipped model from 2.9e-3 to
1.3e-3 (measured).
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F


class PositionalEncoding(nn.Module):
    def __init__(self, frequencies: int):
        super().__init__()
        self.frequencies = frequencies
        # not a buffer: module.to(torch.bfloat16) would round pi to 3.140625; cast to the points' dtype per call
        self.scales = (2.0 ** torch.arange(frequencies, dtype=torch.float64)) * math.pi

    @property
    def output_size(self) -> int:
        return 3 * (1 + 2 * self.frequencies)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        if self.frequencies == 0:
            return points
        angles = (points[..., :, None] * self.scales.to(points.device, points.dtype)).flatten(-2)
        return torch.cat([points, torch.sin(angles), torch.cos(angles)], dim=-1)


def point_linear(features: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """``F.linear`` of encoded points, to their own precision where it is finer than the weights'
    (bf16 inference; :func:`split_finer`), in the weights' dtype."""
    if not is_finer(features, weight):
        return F.linear(features, weight, bias)
    return F.linear(split_finer(features, weight.dtype), torch.cat([weight, weight], dim=-1), bias)


def is_finer(features: torch.Tensor, weight: torch.Tensor) -> bool:
    return torch.finfo(features.dtype).bits > torch.finfo(weight.dtype).bits


def split_finer(features: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """(..., F) features -> (..., 2F) in ``dtype``: a high and a low part that sum to the features
    within about twice ``dtype``'s significant bits (bf16: 16), so that a matmul in ``dtype`` with
    the weights' columns twice sees the point to about 1e-5 instead of 4e-3 relative, at the cost
    of F more columns."""
    high = features.to(dtype)
    return torch.cat([high, (features - high.to(features.dtype)).to(dtype)], dim=-1)
