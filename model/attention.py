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

The block is nn.MultiheadAttention's computation on its parameters (so
checkpoints and the Dr.Jit port read the same tensors), written out for the
CPU: the average over queries is taken before the output projection. A
global code (B, 1, L) takes the closed form per point of
:mod:`sdfrender_model.global_code_attention`; the block as written here
serves codes given per point (local codes), and is the reference the closed
form is tested against.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from .encoding import point_linear
from .global_code_attention import global_code_attention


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
        """latent (B, P or 1, L) and features (B, P, F) -> (B, P, D)."""
        if latent.dim() == features.dim() == 3 and latent.shape[1] == 1:
            return global_code_attention(self, latent, features)  # the same block, per point in closed form
        batch_shape = features.shape[:-1]
        z = latent.unflatten(-1, (self.tokens, -1))
        weight_z, weight_f = self.to_token.weight.split([z.shape[-1], features.shape[-1]], dim=1)
        # W [z_k, f] + b + e_k as W_z z_k + (W_f f + b + e_k), without joining z and f
        tokens = F.linear(z, weight_z) + (point_linear(features, weight_f, self.to_token.bias)[..., None, :] + self.token_embedding)
        tokens = tokens.reshape(-1, self.tokens, self.output_size)
        if self.form in ("self", "single_token"):
            query = tokens
        elif self.form == "cross_coords":
            query = point_linear(features, self.to_query.weight, self.to_query.bias).reshape(-1, 1, self.output_size)
        else:
            query = self.to_query(z).expand(*batch_shape, -1, -1).reshape(-1, self.tokens, self.output_size)
        attended = self._attend_mean(self.norm_query(query), self.norm_tokens(tokens))
        return (query.mean(dim=1) + attended).reshape(*batch_shape, -1)

    def _attend_mean(self, query: torch.Tensor, keys: torch.Tensor) -> torch.Tensor:
        """The mean over queries of ``self.attention(query, keys, keys)``: (N, Q, D), (N, K, D) -> (N, D).

        The same multi-head attention (and parameters) as nn.MultiheadAttention,
        averaged before the output projection, which is linear: the mean of the
        softmax weights over the queries mixes the values once per head."""
        attention = self.attention
        width, heads = attention.embed_dim, attention.num_heads
        scale = (width // heads) ** -0.5
        weight_q, weight_kv = attention.in_proj_weight.split([width, 2 * width])
        bias_q, bias_kv = attention.in_proj_bias.split([width, 2 * width])
        q = F.linear(query, weight_q * scale, bias_q * scale).unflatten(-1, (heads, -1)).transpose(1, 2)
        k, v = F.linear(keys, weight_kv, bias_kv).unflatten(-1, (2, heads, -1)).permute(2, 0, 3, 1, 4)
        # key-major scores (K, N, heads, Q): softmax over the leading axis and the mixing below run as
        # wide element-wise passes; torch's CPU kernels are slow on trailing axes of length K and Q
        scores = torch.einsum("nhqd,nhkd->knhq", q, k)
        weights = torch.softmax(scores, dim=0).mean(dim=-1)
        mixed = (weights.permute(1, 2, 0)[..., None] * v).sum(dim=-2)
        return attention.out_proj(mixed.reshape(-1, width))
