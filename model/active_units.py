"""Inference that leaves out the hidden units a shape does not use where it is evaluated.

Near one shape's surface, many of a trained decoder's hidden units are never
active (their ReLU input is below zero for every point there): on the
paper-size DeepSDF airplane, 54-208 of each hidden layer's 512 over 32k
points of the blocks that may hold surface (the renderer's empty-space
grid), and a fresh point there activated one with a probability of 1e-4
(bench/HISTORY.md). Their outputs are zeros, so the next layer's matmul can
leave their columns out.

:func:`active_units` finds those units at sample points (per region of
space too: :mod:`model.regional_field`), and :class:`ActiveUnitDecoder`
orders each layer's units active first. Every layer's matmul then reads only the
previous layer's kept units (the active ones, rounded up to a multiple of
``KEPT_MULTIPLE``). A layer's left-out units are still computed, but only
to be checked: a point where one is non-zero is evaluated again by the
whole decoder, so every value is the whole decoder's, up to rounding (the
same non-zero products, summed in another order). Batches of
``SEPARATE_FROM`` points or more compute the left-out units in a matmul of
their own, so the next layer reads a contiguous output and the backward
pass (normals) runs through the kept units alone; smaller ones in the kept
units' matmul, one call per layer as in the whole decoder. Both give the
same values bit for bit (oneDNN sums each output over its inputs in the
same order whatever the other outputs), so a point's value does not depend
on its batch. On the paper-size DeepSDF (8 x 512) the forward pass is
1.04-1.14x faster from 512 points up (0.8x at 16-64, where the checks'
calls cost more than they save), forward and backward 1.35x.
"""

from __future__ import annotations

import torch
from torch import nn

from .decoder import DeepSDFDecoder, hidden_layer, join_parts, linear

KEPT_MULTIPLE = 16  # kept units per layer are rounded up to this (AVX-512 holds 16 fp32 values)
SEPARATE_FROM = 1024  # batches of this many points or more compute the left-out units in a matmul of their own
BATCH_MULTIPLE = 256  # ... and are padded to a multiple of this: oneDNN builds kernels for each new batch size


def active_units(decoder: DeepSDFDecoder, sample_inputs: list[torch.Tensor], regions: torch.Tensor | None = None,
                 count: int = 1) -> list[torch.Tensor]:
    """Per hidden layer of an inference ``decoder``, a (count, width) bool: the units active (ReLU input
    above zero) at some sample point of each region. ``sample_inputs``: the input's parts at the sample
    points (P of them); ``regions``: each one's region, in [0, count) (all in region 0 where None)."""
    _check_inference_copy(decoder)
    regions = torch.zeros(max(part.shape[-2] for part in sample_inputs), dtype=torch.long) if regions is None else regions
    layers = []
    with torch.no_grad():
        for x in decoder.hidden(sample_inputs):
            active = (x > 0).flatten(0, -2).to(torch.int32)
            layers.append(torch.zeros(count, active.shape[1], dtype=torch.int32).index_add_(0, regions, active) > 0)
    return layers


def _check_inference_copy(decoder: DeepSDFDecoder) -> None:
    if decoder.training or decoder.relu_dropout.output_scale != 1.0:
        raise ValueError("narrowing needs an inference copy of the decoder (eval mode, no dropout)")


class ActiveUnitDecoder(nn.Module):
    def __init__(self, decoder: DeepSDFDecoder, active: list[torch.Tensor]):
        """``decoder``: an inference copy (no dropout); ``active``: per hidden layer, a (width,) bool of
        the units to keep (:func:`active_units` at the points where it will be evaluated, or near them)."""
        super().__init__()
        _check_inference_copy(decoder)
        self.decoder = decoder  # the whole decoder, for the points where a left-out unit is active
        self.kept_units = [min(len(units), max(KEPT_MULTIPLE, -(-int(units.sum()) // KEPT_MULTIPLE) * KEPT_MULTIPLE))
                           for units in active]
        orders = [torch.argsort((~units).to(torch.int8), stable=True) for units in active]  # active first
        self.hidden_weights = []  # per hidden layer: all its units, active first, reading the kept units before
        for index, order in enumerate(orders):
            weight, bias = self._reading_kept_units(index, orders)
            self.hidden_weights.append((weight[order].contiguous(), bias[order].contiguous()))
        self.output = self._reading_kept_units(len(orders), orders)
        # the inputs each layer no longer reads: its matmuls follow the whole layer's timed fused-or-not choice
        self.left_out_inputs = [0] + [len(units) - kept for units, kept in zip(active[:-1], self.kept_units[:-1])]

    def _reading_kept_units(self, index: int, orders: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Layer ``index``'s weight and bias, its columns for the previous layer reduced to that layer's
        kept units (in their order); the columns of the input's parts stay."""
        layer = self.decoder.layers[index]
        weight = layer.weight.detach()
        if index > 0:
            previous = len(orders[index - 1])
            kept = orders[index - 1][:self.kept_units[index - 1]]
            weight = torch.cat([weight[:, :previous][:, kept], weight[:, previous:]], dim=1)
        return weight, layer.bias.detach()

    def forward(self, inputs: list[torch.Tensor]) -> torch.Tensor:
        """The input's parts (each (..., 1 or P, width)) -> sdf (..., P), as :class:`DeepSDFDecoder`."""
        points = max(part.shape[-2] for part in inputs)
        if points < SEPARATE_FROM:
            return self._narrow(inputs, separate=False)
        padding = -points % BATCH_MULTIPLE
        if padding:  # with copies of the last point, which are as likely as it to need no left-out unit
            inputs = [torch.cat([part, part[..., -1:, :].expand(*part.shape[:-2], padding, -1)], dim=-2)
                      if part.shape[-2] > 1 else part for part in inputs]
        return self._narrow(inputs, separate=True)[..., :points]

    def _narrow(self, inputs: list[torch.Tensor], separate: bool) -> torch.Tensor:
        """The decoder through the kept units; a layer's left-out units in a matmul of their own
        (``separate``: the next layer then reads a contiguous output, and the backward pass only the kept
        units) or in the kept units' matmul (one call, for small batches). Both give the same values."""
        x, missed = None, None
        for index, (weight, bias) in enumerate(self.hidden_weights):
            parts, keep = self.decoder.parts(index, x, inputs), self.kept_units[index]

            def layer(rows: slice) -> torch.Tensor:
                joined = join_parts(weight[rows], bias[rows], parts)
                whole_shape = (len(bias), joined[1].shape[1] + self.left_out_inputs[index])
                return hidden_layer(joined, self.decoder.relu_dropout, timed_as=whole_shape)

            if not separate:
                units = layer(slice(None))
                x, left_out = units[..., :keep], units[..., keep:]
            else:
                x, left_out = layer(slice(None, keep)), None
                if keep < len(bias):
                    with torch.no_grad():
                        left_out = layer(slice(keep, None))
            if left_out is not None and left_out.shape[-1]:
                active = left_out.detach().amax(dim=-1) > 0
                missed = active if missed is None else missed | active
        sdf = torch.tanh(linear(*join_parts(*self.output, self.decoder.parts(len(self.hidden_weights), x, inputs))))[..., 0]
        if missed is None or not bool(missed.any()):
            return sdf
        return self._evaluated_whole(sdf, missed, inputs)

    def _evaluated_whole(self, sdf: torch.Tensor, missed: torch.Tensor, inputs: list[torch.Tensor]) -> torch.Tensor:
        """``sdf`` (B, P) with the ``missed`` points' values from the whole decoder, one call per shape."""
        for shape in missed.any(dim=-1).nonzero()[:, 0].tolist():
            points = missed[shape].nonzero()[:, 0]
            parts = [part[shape:shape + 1, points] if part.shape[-2] > 1 else part[shape:shape + 1] for part in inputs]
            sdf = sdf.index_put((torch.full_like(points, shape), points), self.decoder(parts)[0])
        return sdf
