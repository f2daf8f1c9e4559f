"""Per-shape latent codes: DeepSDF's auto-decoded embedding, plus optional local MLPs.

With ``local_codes`` each shape also owns a small MLP (its weights are
auto-decoded like the codes) that maps a point's encoded coordinates to a
per-point offset of the shape's code: code(x) = z_s + MLP_s(gamma(x)). The
MLPs of all shapes live in stacked tensors and run as one batched matmul, so
every scene of a batch uses its own MLP. The last layer starts at zero, so
training starts from plain global codes.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .encoding import finer_point


class ShapeCodes(nn.Module):
    def __init__(self, count: int, latent_size: int, init_std: float, max_norm: float,
                 local_features: int = 0, local_hidden: int = 0):
        super().__init__()
        self.count = count
        self.latent = nn.Embedding(count, latent_size, max_norm=max_norm or None)  # 0: codes without a bound
        nn.init.normal_(self.latent.weight, 0.0, init_std or 1.0 / math.sqrt(latent_size))
        self.local = local_features > 0
        if self.local:
            bound = 1.0 / math.sqrt(local_features)
            self.w1 = nn.Parameter(torch.empty(count, local_features, local_hidden).uniform_(-bound, bound))
            self.b1 = nn.Parameter(torch.zeros(count, 1, local_hidden))
            self.w2 = nn.Parameter(torch.zeros(count, local_hidden, latent_size))
            self.b2 = nn.Parameter(torch.zeros(count, 1, latent_size))

    @torch.no_grad()
    def apply_max_norm(self) -> None:
        """Scale every code longer than max_norm back to it, as the embedding does on lookup.

        Training calls this before each batch so that every process of a
        distributed run (each looking up other rows) holds the same codes."""
        if self.latent.max_norm is None:
            return
        norms = self.latent.weight.norm(dim=1, keepdim=True)
        self.latent.weight.mul_((self.latent.max_norm / (norms + 1e-7)).clamp(max=1.0))

    def forward(self, shape_index: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """Codes at the points: shape_index (B,), features (B, P, F) -> (B, P, L) with local codes,
        else the shapes' global codes (B, 1, L), which hold for every point."""
        z = self.latent(shape_index)[:, None, :]
        if not self.local:
            return z
        features, w1 = finer_point(features, self.w1[shape_index], dim=1)  # bf16 inference: the point to its precision
        hidden = torch.relu(torch.baddbmm(self.b1[shape_index], features, w1))
        return z + torch.baddbmm(self.b2[shape_index], hidden, self.w2[shape_index])

    def regularization(self, shape_index: torch.Tensor) -> torch.Tensor:
        """The L2 norm of each code, as DeepSDF's code regularizer (its code uses the
        norm, not its square); local codes add the MLP's output layer, which
        is what moves a point's code away from z_s."""
        squared = self.latent(shape_index).pow(2).sum(dim=-1)
        if self.local:
            for weight in (self.w2, self.b2):
                squared = squared + weight[shape_index].pow(2).flatten(1).sum(dim=-1)
        return squared.sqrt()
