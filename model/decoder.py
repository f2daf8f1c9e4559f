"""DeepSDF's decoder as published (Park et al. 2019, Sec. 5 and supplementary).

Fully connected layers with ReLU, the input re-concatenated before each
``latent_in`` layer (the layer before it outputs its width minus the input
width, so widths stay constant), weight norm and dropout on hidden layers,
a plain linear output layer and tanh. Dropout's 1/(1-p) scaling is applied
to the weights that read a dropped-out layer (``ReluDropout``); in bf16
inference on the CPU a hidden layer's matmul, bias and ReLU are one oneDNN
call (``_fuses_bias_and_relu``), and in fp32 inference where that call is
the faster on this CPU (timed once per layer shape). Inference here means
no weight needs a gradient: the points (normals) and a per-shape code
(fitting) may, and the fused layers' backward pass takes the same oneDNN
call for its matmul (``_FusedLinearRelu``). With input
259 (latent 256 + xyz), 8 x 512 and latent_in (4,) it has 1,843,195
parameters.

The input arrives in parts (the code, the encoded point) whose
concatenation is the published input. In the layers that read it, the parts
given per point share one matmul, and a part given once per shape (a global
code, shape (B, 1, L)) is multiplied once per shape and joins the bias, so
it is neither copied to every point nor multiplied at every point.
"""

from __future__ import annotations

import functools
import timeit
from typing import Iterator

import torch
from torch import nn
from torch.autograd.function import once_differentiable
from torch.nn import functional as F
from torch.nn.utils.parametrizations import weight_norm

from .dropout import ReluDropout
from .encoding import finer_point


class DeepSDFDecoder(nn.Module):
    def __init__(self, input_size: int, hidden: tuple[int, ...], latent_in: tuple[int, ...], dropout: float, use_weight_norm: bool,
                 layer_norm: tuple[int, ...] = (), xyz_size: int = 0, extra_tanh: bool = False):
        """DeepSDF's options beyond the published network: ``layer_norm``, hidden layers whose output
        is layer-normalized before the ReLU; ``xyz_size`` > 0, the last ``xyz_size`` features of the
        input (the point) joined to every layer's input after the first but the ``latent_in`` ones
        (which read the whole input), each hidden layer that many units narrower; ``extra_tanh``, a
        second tanh on the output."""
        super().__init__()
        widths = [input_size, *hidden, 1]
        self.latent_in = set(latent_in)
        self.xyz_size, self.extra_tanh = xyz_size, extra_tanh
        self.layers = nn.ModuleList()
        for index in range(len(widths) - 1):
            hidden_layer = index < len(widths) - 2
            out_size = widths[index + 1] - input_size if index + 1 in self.latent_in else widths[index + 1] - (xyz_size if hidden_layer else 0)
            in_size = self.layers[-1].out_features + (input_size if index in self.latent_in else xyz_size) if index else input_size
            layer = nn.Linear(in_size, out_size)
            self.layers.append(weight_norm(layer) if use_weight_norm and hidden_layer else layer)
        self.layer_norms = nn.ModuleDict({str(index): nn.LayerNorm(self.layers[index].out_features) for index in layer_norm})
        self.relu_dropout = ReluDropout(dropout)

    @property
    def is_plain(self) -> bool:
        """Whether the decoder is the published network: no layer norm, no point in every layer."""
        return not self.layer_norms and not self.xyz_size

    def forward(self, inputs: list[torch.Tensor]) -> torch.Tensor:
        """The input's parts (each (..., 1 or P, width), broadcast over the points) -> sdf (..., P)."""
        x = None
        for x in self.hidden(inputs):
            pass
        sdf = torch.tanh(linear(*self.joined(len(self.layers) - 1, x, inputs)))
        return (torch.tanh(sdf) if self.extra_tanh else sdf)[..., 0]

    def hidden(self, inputs: list[torch.Tensor]) -> Iterator[torch.Tensor]:
        """Each hidden layer's output (layer norm, ReLU and dropout applied), in turn."""
        x = None
        for index in range(len(self.layers) - 1):
            joined = self.joined(index, x, inputs)
            if str(index) in self.layer_norms:
                x = self.relu_dropout(self.layer_norms[str(index)](linear(*joined)))
            else:
                x = hidden_layer(joined, self.relu_dropout)
            yield x

    def joined(self, index: int, x: torch.Tensor | None, inputs: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Layer ``index``'s matmul (inputs, weight, bias) on the previous layer's output ``x``."""
        layer = self.layers[index]
        if index == 0:
            return join_parts(layer.weight, layer.bias, inputs)
        # the previous layer's dropout left its 1/(1-p) scaling to the columns that read it
        weight = _scale_columns(layer.weight, x.shape[-1], self.relu_dropout.output_scale)
        return join_parts(weight, layer.bias, self.parts(index, x, inputs))

    def parts(self, index: int, x: torch.Tensor | None, inputs: list[torch.Tensor]) -> list[torch.Tensor]:
        """What layer ``index`` reads: the input's parts (the first layer), the previous layer's output
        ``x``, or both (the ``latent_in`` layers)."""
        if index == 0:
            return inputs
        if index in self.latent_in:
            return [x, *inputs]
        return [x, inputs[-1][..., -self.xyz_size:]] if self.xyz_size else [x]


def hidden_layer(joined: tuple[torch.Tensor, torch.Tensor, torch.Tensor], relu_dropout: ReluDropout) -> torch.Tensor:
    """A hidden layer's output from its matmul's (inputs, weight, bias): fused where that is faster, as
    timed for its weight's shape."""
    if _fuses_bias_and_relu(*joined, relu_dropout):
        return _fused_linear_relu(*joined)  # its ReLU included
    return relu_dropout(linear(*joined))


# oneDNN's matmul with bias and ReLU fused (the op torch's own CPU compiler emits); private, so looked up
_LINEAR_POINTWISE = getattr(torch.ops.mkldnn, "_linear_pointwise", None) if torch.backends.mkldnn.is_available() else None


def _fuses_bias_and_relu(inputs: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, relu_dropout: ReluDropout) -> bool:
    """Whether a hidden layer runs as one oneDNN call: inference on the CPU (no weight needs a gradient,
    no dropout, one bias for all points) in bf16 where the CPU computes it natively (elsewhere oneDNN
    has no such call: bf16 takes the plain path), and in fp32 where it beats addmm and a ReLU on this
    CPU (:func:`_fused_is_faster`: faster on some CPUs, slower on others; bench/HISTORY.md)."""
    return (_LINEAR_POINTWISE is not None and inputs.device.type == "cpu" and inputs.dtype == weight.dtype
            and inputs.dtype in (torch.float32, torch.bfloat16)  # oneDNN's call has no float64
            and relu_dropout.output_scale == 1.0 and not (torch.is_grad_enabled() and weight.requires_grad)
            and not torch.is_autocast_enabled("cpu") and bias.shape[:-1].numel() == 1
            and (_native_bf16() if inputs.dtype == torch.bfloat16 else _fused_is_faster(inputs.dtype, tuple(weight.shape))))


def bf16_units() -> list[str]:
    """The CPU's units that compute bf16 natively, as torch sees them: "AVX-512 BF16", "AMX"."""
    return [name for name, present in (("AVX-512 BF16", torch.cpu._is_avx512_bf16_supported()),
                                        ("AMX", torch.cpu._is_amx_tile_supported())) if present]


@functools.cache
def _native_bf16() -> bool:
    """Whether this CPU computes bf16 natively, as oneDNN's fused bf16 call needs: on an AVX2-only CPU it
    fails to build ("could not create a primitive descriptor"). Asked once (layers ask per call), of this
    module's own ``bf16_units``, which a test's stand-in for ``sdfrender_model.field.bf16_units`` leaves alone."""
    return bool(bf16_units())


def _scale_columns(weight: torch.Tensor, columns: int, scale: float) -> torch.Tensor:
    """weight with its first ``columns`` input columns multiplied by scale."""
    if scale == 1.0:
        return weight
    if columns == weight.shape[1]:
        return weight * scale
    return torch.cat([weight[:, :columns] * scale, weight[:, columns:]], dim=1)


def join_parts(weight: torch.Tensor, bias: torch.Tensor, parts: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """linear(cat(parts), weight, bias) for parts (B, P or 1, width) as one matmul's (inputs, weight,
    bias): the parts given per point are joined, the encoded point to its own precision where it is
    finer than the weights' (bf16 inference; ``sdfrender_model.encoding.finer_point``); a part given once per
    shape (B, 1, width) joins the bias, which is then (B, 1, out)."""
    points = max(part.shape[-2] for part in parts)
    columns = weight.split([part.shape[-1] for part in parts], dim=1)
    shared = [(part, part_weight) for part, part_weight in zip(parts, columns) if part.shape[-2] < points]
    varying = [finer_point(part, part_weight, dim=1) for part, part_weight in zip(parts, columns) if part.shape[-2] == points]
    # joined in the narrowest dtype among them (bf16 under autocast), which the matmul computes in anyway
    dtype = min((part.dtype for part, _ in varying), key=lambda dtype: torch.finfo(dtype).bits)
    inputs = torch.cat([part.to(dtype) for part, _ in varying], dim=-1) if len(varying) > 1 else varying[0][0]
    varying_weight = torch.cat([part_weight for _, part_weight in varying], dim=1) if len(varying) > 1 else varying[0][1]
    if not shared:
        return inputs, varying_weight, bias
    # the per-shape term in at least fp32 (a bf16 sum of 256 products, or under bf16 autocast a
    # matmul, would round it before it joins the bias); it is B x width products, not B x P
    wide = torch.promote_types(weight.dtype, torch.float32)
    shape_bias = bias.to(wide) + sum((part.to(wide)[..., None, :] * part_weight.to(wide)).sum(dim=-1) for part, part_weight in shared)
    return inputs, varying_weight, shape_bias.to(varying_weight.dtype)


def linear(inputs: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """inputs @ weight.T + bias, for a bias per shape (B, 1, out) too, added inside the matmul."""
    if bias.dim() == 1:
        return F.linear(inputs, weight, bias)
    return torch.baddbmm(bias, inputs, weight.t().expand(len(inputs), -1, -1))


def _fused_linear_relu(inputs: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """relu(inputs @ weight.T + bias) in one oneDNN call, differentiable for the inputs and the bias."""
    flat, weight, bias = inputs.reshape(-1, inputs.shape[-1]), weight.contiguous(), bias.reshape(-1)
    if torch.is_grad_enabled() and (inputs.requires_grad or bias.requires_grad):
        output = _FusedLinearRelu.apply(flat, weight, bias)
    else:
        output = _LINEAR_POINTWISE(flat, weight, bias, "relu", [], "")
    return output.view(*inputs.shape[:-1], weight.shape[0])


class _FusedLinearRelu(torch.autograd.Function):
    """The fused layer with a backward pass for its inputs and bias (not its weight), whose matmul
    is oneDNN's too, faster than addmm's backward (bench/HISTORY.md)."""

    @staticmethod
    def forward(ctx, inputs, weight, bias):
        output = _LINEAR_POINTWISE(inputs, weight, bias, "relu", [], "")
        ctx.save_for_backward(output, weight)
        return output

    @staticmethod
    @once_differentiable  # a second derivative through it raises instead of coming out wrong
    def backward(ctx, grad):
        output, weight = ctx.saved_tensors
        grad = torch.ops.aten.threshold_backward(grad, output, 0)  # through the ReLU
        grad_inputs = _LINEAR_POINTWISE(grad, weight.t().contiguous(), None, "none", [], "") if ctx.needs_input_grad[0] else None
        return grad_inputs, None, grad.sum(0) if ctx.needs_input_grad[2] else None


@functools.cache
def _fused_is_faster(dtype: torch.dtype, shape: tuple[int, int]) -> bool:
    """Whether the fused call beats addmm and an in-place ReLU on this CPU for a layer of this
    shape: the best of 5 calls of each on 2048 points, once per process."""
    generator = torch.Generator().manual_seed(0)  # leaves the global random state alone
    x, weight, bias = (torch.rand(size, generator=generator, dtype=dtype) for size in ((2048, shape[1]), shape, (shape[0],)))

    def best(call) -> float:
        call()  # the first call builds the kernel
        return min(timeit.repeat(call, number=1, repeat=5))

    with torch.no_grad():
        fused = best(lambda: _LINEAR_POINTWISE(x, weight, bias, "relu", [], ""))
        plain = best(lambda: torch.relu_(torch.addmm(bias, x, weight.t())))
    return fused < plain
