"""DeepSDF's decoder as published (Park et al. 2019, Sec. 5 and supplementary).

Fully connected layers with ReLU, the input re-concatenated before each
``latent_in`` layer (the layer before it outputs its width minus the input
width, so widths stay constant), weight norm and dropout on hidden layers,
a plain linear output layer and tanh. With input 259 (latent 256 + xyz),
8 x 512 and latent_in (4,) it has 1,843,195 parameters.

The input arrives in parts (the code, the encoded point) whose
concatenation is the published input. The layers that read it apply each
part's columns of the weight to that part and add the results, so a part
that is the same for every point of a shape (a global code, shape (B, 1, L))
is multiplied once per shape instead of once per point, and the input is
never copied into a concatenation.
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
    """layer(cat(parts)) without the concatenation; parts broadcast against each other."""
    weights = layer.weight.split([part.shape[-1] for part in parts], dim=1)
    result = F.linear(parts[0], weights[0], layer.bias)
    for part, weight in zip(parts[1:], weights[1:]):
        result = result + F.linear(part, weight)
    return result
