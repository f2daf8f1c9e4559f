"""DeepSDF's decoder as published (Park et al. 2019, Sec. 5 and supplementary).

Fully connected layers with ReLU, the input re-concatenated before each
``latent_in`` layer (the layer before it outputs its width minus the input
width, so widths stay constant), weight norm and dropout on hidden layers,
a plain linear output layer and tanh. With input 259 (latent 256 + xyz),
8 x 512 and latent_in (4,) it has 1,843,195 parameters.
"""

from __future__ import annotations

import torch
from torch import nn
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

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        x = features
        last = len(self.layers) - 1
        for index, layer in enumerate(self.layers):
            if index in self.latent_in:
                x = torch.cat([x, features], dim=-1)
            x = layer(x)
            if index < last:
                x = self.dropout(torch.relu(x))
        return torch.tanh(x)[..., 0]
