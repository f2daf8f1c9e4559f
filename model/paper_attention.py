"""The AttentionSDF paper code's conditioning, for networks trained with it (``NetworkArch`` ``models``).

The paper's code (Kristen-Z/Attention_sdf, ``Attention_SDF``) runs a stack of
pre-norm transformer blocks, each an attention layer (8 heads of 64, no bias on
the projections) and a GEGLU feed-forward layer (4x wide), both with residual
connections, on one token per point, and hands the result alone to a DeepSDF
decoder. The token is, by form:

- ``paper_self``: [z, gamma(x)], attending to itself;
- ``paper_cross_coords``: gamma(x), attending to the code z as context;
- ``paper_cross_latent``: z, attending to gamma(x) as context.

Each point is a single token with a single key, so the softmax weight is
exactly 1 and the attention layer's output is its value projection: queries
and keys never change the SDF (their weights are kept, so an import carries
every tensor). In the cross forms the paper code's feed-forward pre-norm also
holds a context norm, which its forward pass reads from an argument it is never
given (it raises there); here that norm is kept and unused, the feed-forward
layer reading the token alone, as in the self form.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

FEEDFORWARD_MULTIPLE = 4  # the paper code's FeedForward(mult=4): 2 x 4 x width for GEGLU's value and gate


class PaperTransformer(nn.Module):
    def __init__(self, form: str, latent_size: int, feature_size: int, blocks: int, heads: int, inner_width: int):
        super().__init__()
        self.form = form
        width = {"paper_self": latent_size + feature_size, "paper_cross_coords": feature_size,
                 "paper_cross_latent": latent_size}[form]
        context = {"paper_self": 0, "paper_cross_coords": latent_size, "paper_cross_latent": feature_size}[form]
        self.blocks = nn.ModuleList(TransformerBlock(width, context, heads, inner_width) for _ in range(blocks))
        self.output_size = width

    def forward(self, latent: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """latent (B, P or 1, L) and features (B, P, F) -> the decoder's input (B, P, width)."""
        if self.form == "paper_self":
            token, context = torch.cat([latent.expand(*features.shape[:-1], -1), features], dim=-1), None
        elif self.form == "paper_cross_coords":
            token, context = features, latent
        else:
            token, context = latent.expand(*features.shape[:-1], -1), features
        for block in self.blocks:
            token = block(token, context)
        return token


class TransformerBlock(nn.Module):
    """Pre-norm attention and feed-forward layers with residual connections, on one token per point."""

    def __init__(self, width: int, context: int, heads: int, inner_width: int):
        super().__init__()
        self.attention_norm = nn.LayerNorm(width)
        if context:
            self.context_norm = nn.LayerNorm(context)
            self.feedforward_context_norm = nn.LayerNorm(context)  # the paper code's, unused (module docstring)
            self.to_q = nn.Linear(width, inner_width, bias=False)
            self.to_kv = nn.Linear(context, 2 * inner_width, bias=False)
        else:
            self.to_qkv = nn.Linear(width, 3 * inner_width, bias=False)
        # the paper code projects the heads back unless there is one head as wide as the token
        self.to_out = nn.Linear(inner_width, width) if not (heads == 1 and inner_width == width) else nn.Identity()
        self.feedforward_norm = nn.LayerNorm(width)
        self.feedforward_in = nn.Linear(width, 2 * FEEDFORWARD_MULTIPLE * width)
        self.feedforward_out = nn.Linear(FEEDFORWARD_MULTIPLE * width, width)

    def forward(self, token: torch.Tensor, context: torch.Tensor | None) -> torch.Tensor:
        token = self.to_out(self._value(token, context)) + token
        value, gate = self.feedforward_in(_normed(self.feedforward_norm, token, self.feedforward_in.weight.dtype)).chunk(2, dim=-1)
        return self.feedforward_out(value * F.gelu(gate)) + token

    def _value(self, token: torch.Tensor, context: torch.Tensor | None) -> torch.Tensor:
        """The attention layer's output before its projection: the single key's value (softmax weight 1)."""
        if context is None:
            value = self.to_qkv.weight.chunk(3)[2]
            return F.linear(_normed(self.attention_norm, token, value.dtype), value)
        value = self.to_kv.weight.chunk(2)[1]
        return F.linear(_normed(self.context_norm, context, value.dtype), value).expand(*token.shape[:-1], -1)


def _normed(norm: nn.LayerNorm, x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``norm(x)`` computed in x's precision, handed on in ``dtype`` (the next layer's weights'). In bf16 inference
    the tokens hold fp32 encoded points (sdfrender_model.encoding) and the residual stream keeps them in fp32;
    only the matmuls run in bf16."""
    return F.layer_norm(x, norm.normalized_shape, norm.weight.to(x.dtype), norm.bias.to(x.dtype), norm.eps).to(dtype)
