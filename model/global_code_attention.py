"""The attention block of a global code, computed per point from a few numbers per token.

With a global code z (one per shape) every token of the block, and every query, is affine in the
encoded point f (F features): t_k(p) = c_k + G f(p), with c_k per shape and G shared. The tokens:
c_k = W_z z_k + b + e_k and G = W_f; the queries: the tokens (``self``, ``single_token``),
W_q z_k + b_q and G = 0 (``cross_latent``), or b_q and G = W_q (``cross_coords``, one query). Every
step of the block is then a function of f and of per-shape tensors computed once per shape:

- layer norm: x_k - mean(x_k) = c'_k + G' f (c'_k, G' centred over the D channels), so the variance
  |c'_k + G' f|^2 / D = (|c'_k|^2 + 2 (G'^T c'_k) . f + f^T G'^T G' f) / D, and the normed token is
  (c'_k + G' f) / s_k(p) scaled and shifted, s_k = sqrt(variance + eps);
- a projection W of a normed token is therefore (A_k + B f) / s_k + e: A_k = W (gamma * c'_k) per
  shape, B = W diag(gamma) G' and e = W beta + b shared;
- a head's score q_i . k_j of two such vectors expands into per-shape dot products (A^q_i . A^k_j),
  per-shape F-vectors dotted with f, the quadratic form f^T (B^q)^T B^k f, and the 1 / s_i, 1 / s_j
  factors;
- the values mixed by the softmax weights w_j, averaged over the queries, are
  sum_j (w_j / s_j) A^v_j + B^v f sum_j (w_j / s_j) + e^v, and the output projection (linear) is applied
  to the per-shape A^v_j once; the residual, the mean query, is mean_i c_i + G f.

So per point the block costs O(heads x queries x tokens + heads x tokens x F) numbers instead of the
tokens (tokens x D each) and their projections, forward and backward: in a fit of an
``attention-self`` code most of the block's time went to those (bench/fit_throughput.py;
bench/HISTORY.md). The result is :meth:`sdfrender_model.attention.AttentionConditioner.forward`'s,
the same parameters, up to rounding (tests/model/test_networks.py); it is computed in at least fp32
(under bf16 autocast too: its per-point work is small, and a bf16 sum of the expansion's terms would
round away their differences) and returned in the weights' dtype.
"""

from __future__ import annotations

import torch
from torch.nn import functional as F


def global_code_attention(conditioner, codes: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
    """``conditioner``'s (an ``AttentionConditioner``) output for global codes (B, 1, L) at encoded
    points (B, P, F): (B, P, D)."""
    wide = torch.promote_types(torch.promote_types(conditioner.to_token.weight.dtype, torch.float32), features.dtype)
    with torch.autocast(features.device.type, enabled=False):
        output = _attend(conditioner, codes.to(wide), features.to(wide), wide)
    return output.to(conditioner.to_token.weight.dtype)


def _attend(conditioner, codes: torch.Tensor, f: torch.Tensor, wide: torch.dtype) -> torch.Tensor:
    attention = conditioner.attention
    width, heads, tokens = attention.embed_dim, attention.num_heads, conditioner.tokens
    head_width = width // heads
    scale = head_width ** -0.5
    z = codes[:, 0].unflatten(-1, (tokens, -1))  # (B, K, L / K)
    weight_z, weight_f = conditioner.to_token.weight.to(wide).split([z.shape[-1], f.shape[-1]], dim=1)
    tokens_c = F.linear(z, weight_z, conditioner.to_token.bias.to(wide)) + conditioner.token_embedding.to(wide)  # (B, K, D)
    if conditioner.form == "cross_latent":
        queries_c = F.linear(z, conditioner.to_query.weight.to(wide), conditioner.to_query.bias.to(wide))
        queries_g = weight_f.new_zeros(weight_f.shape)
    elif conditioner.form == "cross_coords":
        queries_c, queries_g = conditioner.to_query.bias.to(wide).expand(len(z), 1, -1), conditioner.to_query.weight.to(wide)
    else:
        queries_c, queries_g = tokens_c, weight_f
    f_t = f.transpose(1, 2)  # (B, F, P): the points along the last axis, as every per-point tensor below

    def affine(c: torch.Tensor, g: torch.Tensor, norm, projections) -> tuple[torch.Tensor, list]:
        """Tokens c + G f through ``norm``'s layer norm: s (T, B, P), and for each (weight, bias) of
        ``projections`` its A (B, H, T, d), B (H, d, F) and e (H, d)."""
        c_centred, g_centred = c - c.mean(dim=-1, keepdim=True), g - g.mean(dim=0, keepdim=True)
        variance = ((c_centred * c_centred).sum(dim=-1)[..., None] + 2 * (c_centred @ g_centred) @ f_t
                    + ((g_centred.T @ g_centred @ f_t) * f_t).sum(dim=1, keepdim=True)) / width
        gamma, beta = norm.weight.to(wide), norm.bias.to(wide)
        projected = [(((c_centred * gamma) @ weight.T).unflatten(-1, (heads, head_width)).transpose(1, 2),
                      ((weight * gamma) @ g_centred).unflatten(0, (heads, head_width)),
                      (weight @ beta + bias).unflatten(0, (heads, head_width))) for weight, bias in projections]
        return (variance + norm.eps).sqrt().transpose(0, 1), projected

    weight_q, weight_k, weight_v = attention.in_proj_weight.to(wide).split(width)
    bias_q, bias_k, bias_v = attention.in_proj_bias.to(wide).split(width)
    s_query, [(aq, bq, eq)] = affine(queries_c, queries_g, conditioner.norm_query, [(weight_q * scale, bias_q * scale)])
    s_key, [(ak, bk, ek), (av, bv, ev)] = affine(tokens_c, weight_f, conditioner.norm_tokens, [(weight_k, bias_k), (weight_v, bias_v)])

    # a head's scores q_i . k_j = (A^q_i + B^q f) . (A^k_j + B^k f) / (s_i s_j) + e^q . (A^k_j + B^k f) / s_j,
    # leaving out the terms of the query i alone, which the softmax over the keys j cancels; held as
    # (K, Q, B, H, P): the softmax and the mean over the queries run over leading axes, and every
    # element-wise pass over the points' long last axis (torch's CPU kernels are slow on short inner axes)
    quadratic = ((torch.einsum("hdf,hdg->hfg", bq, bk) @ f_t[:, None]) * f_t[:, None]).sum(dim=2)  # (B, H, P)
    query_part = torch.einsum("bhid,hdf->ibhf", aq, bk) @ f_t + quadratic  # (Q, B, H, P)
    key_part = torch.einsum("hdf,bhjd->jbhf", bq, ak) @ f_t  # (K, B, H, P)
    key_bias = torch.einsum("hd,bhjd->jbh", eq, ak)[..., None] + torch.einsum("hdf,hd->hf", bk, eq) @ f_t  # (K, B, H, P)
    inverse_query, inverse_key = 1 / s_query, 1 / s_key  # (Q, B, P), (K, B, P)
    scores = (query_part + key_part[:, None]).add_(torch.einsum("bhid,bhjd->jibh", aq, ak)[..., None])
    scores = scores.mul((inverse_key[:, None] * inverse_query)[:, :, :, None]).add_((key_bias * inverse_key[:, :, None])[:, None])
    mixing = _MeanOfSoftmax.apply(scores) * inverse_key[:, :, None]  # (K, B, H, P): w_j / s_j

    # the output projection of sum_j (w_j / s_j) A^v_j + B^v f sum_j (w_j / s_j) + e^v, and the residual
    out_weight = attention.out_proj.weight.to(wide).unflatten(1, (heads, head_width))  # (D, H, d)
    per_shape_values = torch.einsum("bhjd,ehd->bjhe", av, out_weight).flatten(1, 2)  # (B, K H, D)
    per_point_values = torch.einsum("hdf,ehd->hfe", bv, out_weight).flatten(0, 1)  # (H F, D)
    constant = out_weight.flatten(1) @ ev.flatten() + attention.out_proj.bias.to(wide) + queries_c.mean(dim=1)[:, None]
    spread_f = (mixing.sum(dim=0)[:, :, None] * f_t[:, None]).flatten(1, 2)  # (B, H F, P)
    mixing = mixing.transpose(0, 1).flatten(1, 2)  # (B, K H, P)
    return torch.baddbmm(constant, mixing.transpose(1, 2), per_shape_values) + spread_f.transpose(1, 2) @ per_point_values + f @ queries_g.T


class _MeanOfSoftmax(torch.autograd.Function):
    """softmax(scores, dim=0).mean(dim=1), whose backward pass neither expands the gradient over the
    queries nor keeps more than the softmax's weights: d scores = w (g - sum_j w_j g_j) / Q."""

    @staticmethod
    def forward(ctx, scores):
        weights = torch.softmax(scores, dim=0)
        ctx.save_for_backward(weights)
        return weights.mean(dim=1)

    @staticmethod
    def backward(ctx, grad):
        weights, = ctx.saved_tensors
        weighted = weights * (grad / weights.shape[1])[:, None]
        return weighted.sub_(weights * weighted.sum(dim=0))
