"""DeepSDF's decoder as published (Park et al. 2019, Sec. 5 and supplementary).

Fully connected layers with ReLU, the input re-concatenated before each
``latent_in`` layer (the layer before it outputs its width minus the input
width, so widths stay constant), weight norm and dropout on hidden layers,
a plain linear output layer and tanh. With input 259 (latent 256 + xyz),
8 x 512 and latent_in (4,) it has 1,843,195 parameters.

The input arrives in parts (the code, the encoded point) whose
concatenation is the published input. In the layers that read it, the parts
given per point share one matmul, and a part given once per shape (a global
code, shape (B, 1, L)) is multiplied once per shape and joins the bias, so
it is neither copied to every point nor multiplied at every point.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F
from torch.nn.utils.parametrizations import weight_norm

from .dropout import FastDropout


class DeepSDFDecoder(nn.Module):
    def __init__(self, input_size: int, hidden: tuple[int, ...], latent_in: tuple[int, ...], dropout: float, use_weight_norm: bool):
        super().__init__()
        widths = [input_size, *hidden, 1]
        self.latent_in = set(latent_in)
        self.layers = nn.ModuleList()
        for index in range(len(widths) - 1):
            out_size = widths[index + 1] - input_size if index + 1 in self.latent_in else widths[index + 1]
            layer = nn.Linear(widths[index], out_size)
            hidden_layer = index < len(widths) - 2
            self.layers.append(weight_norm(layer) if use_weight_norm and hidden_layer else layer)
        self.dropout = FastDropout(dropout)

    def forward(self, inputs: list[torch.Tensor]) -> torch.Tensor:
        """The input's parts (each (..., 1 or P, width), broadcast over the points) -> sdf (..., P)."""
        x = None
        last = len(self.layers) - 1
        for index, layer in enumerate(self.layers):
            if index == 0:
                x = _joined_linear(layer, inputs)
            elif index in self.latent_in:
                x = _joined_linear(layer, [x, *inputs])
            else:
                x = layer(x)
            if index < last:
                x = self.dropout(torch.relu(x))
        return torch.tanh(x)[..., 0]


def _joined_linear(layer: nn.Linear, parts: list[torch.Tensor]) -> torch.Tensor:
    """layer(cat(parts)) for parts (B, P or 1, width): the parts given per point share one
    matmul; a part given once per shape (B, 1, width) joins the bias, added inside the matmul."""
    points = max(part.shape[-2] for part in parts)
    weights = layer.weight.split([part.shape[-1] for part in parts], dim=1)
    shared = [(part, weight) for part, weight in zip(parts, weights) if part.shape[-2] < points]
    varying = [(part, weight) for part, weight in zip(parts, weights) if part.shape[-2] == points]
    inputs = torch.cat([part for part, _ in varying], dim=-1) if len(varying) > 1 else varying[0][0]
    weight = torch.cat([weight for _, weight in varying], dim=1)
    if not shared:
        return F.linear(inputs, weight, layer.bias)
    # the per-shape term in the weights' precision (under bf16 autocast a matmul would round it
    # before it joins the bias); it is B x width products, not B x P
    bias = layer.bias + sum((part[..., None, :] * weight).sum(dim=-1) for part, weight in shared)
    return torch.baddbmm(bias, inputs, weight.t().expand(len(inputs), -1, -1))
