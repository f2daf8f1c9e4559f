"""Attention conditioning over real tokens (the AttentionSDF paper's Table 1).

A point's latent code z (global, or the local code at that point) is split
into K tokens z_1..z_K; each is joined with the point's coordinate features
f, t_k = W [z_k, f] + e_k (e_k a learned token embedding). Attention runs over
the K tokens of one point, never across points, so a point's output does not
depend on its batch. Forms:

- ``self``: query, key and value are the tokens t_k; outputs averaged.
- ``cross_coords``: the query is the coordinates (W_q f); keys/values t_k.
- ``cross_latent``: the queries are the latent tokens alone (W_q z_k); keys/values t_k; averaged.
- ``single_token``: the paper code's form, one token W [z, f] attending to
  itself. Softmax over a single key is 1, so queries and keys do nothing and
  this is a linear layer in disguise; kept as a named baseline.

Each form is one pre-norm attention block with a residual connection; the
result (width D) is what the DeepSDF decoder receives, beside f.
"""

from __future__ import annotations

import torch
from torch import nn


class AttentionConditioner(nn.Module):
    def __init__(self, form: str, latent_size: int, feature_size: int, tokens: int, width: int, heads: int):
        super().__init__()
        self.form = form
        self.tokens = 1 if form == "single_token" else tokens
        token_size = latent_size // self.tokens
        self.to_token = nn.Linear(token_size + feature_size, width)
        self.token_embedding = nn.Parameter(torch.zeros(self.tokens, width))
        if form == "cross_coords":
            self.to_query = nn.Linear(feature_size, width)
        elif form == "cross_latent":
            self.to_query = nn.Linear(token_size, width)
        self.norm_query = nn.LayerNorm(width)
        self.norm_tokens = nn.LayerNorm(width)
        self.attention = nn.MultiheadAttention(width, heads, batch_first=True)
        self.output_size = width

    def forward(self, latent: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """latent (..., L) and features (..., F) -> (..., D)."""
        batch_shape = latent.shape[:-1]
        z = latent.reshape(-1, self.tokens, latent.shape[-1] // self.tokens)
        f = features.reshape(-1, 1, features.shape[-1])
        tokens = self.to_token(torch.cat([z, f.expand(-1, self.tokens, -1)], dim=-1)) + self.token_embedding
        if self.form in ("self", "single_token"):
            query = tokens
        elif self.form == "cross_coords":
            query = self.to_query(f)
        else:
            query = self.to_query(z)
        keys = self.norm_tokens(tokens)
        attended, _ = self.attention(self.norm_query(query), keys, keys, need_weights=False)
        return (query + attended).mean(dim=1).reshape(*batch_shape, -1)
