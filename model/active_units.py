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
                 count: int = 1, chunk: int = 4096) -> list[torch.Tensor]:
    """Per hidden layer of an inference ``decoder``, a (count, width) bool: the units active (ReLU input
    above zero) at some sample point of each region. ``sample_inputs``: the input's parts at the sample
    points (P of them); ``regions``: each one's region, in [0, count) (all in region 0 where None).
    The points go through ``chunk`` at a time, sorted by region, so each chunk's rows of a region are
    contiguous (1.7x faster than one scatter over all the points, on 16384 of the paper-size DeepSDF)."""
    _check_inference_copy(decoder)
    points = max(part.shape[-2] for part in sample_inputs)
    regions = torch.zeros(points, dtype=torch.long) if regions is None else regions
    order = torch.argsort(regions, stable=True)
    sample_inputs = [part[..., order, :] if part.shape[-2] > 1 else part for part in sample_inputs]
    regions = regions[order]
    layers = [torch.zeros(count, len(layer.bias), dtype=torch.bool) for layer in decoder.layers[:-1]]
    with torch.no_grad():
        for start in range(0, points, chunk):
            rows = slice(start, start + chunk)
            present, rows_per_region = torch.unique_consecutive(regions[rows], return_counts=True)
            chunk_inputs = [part[..., rows, :] if part.shape[-2] > 1 else part for part in sample_inputs]
            for layer, x in zip(layers, decoder.hidden(chunk_inputs)):
                for region, units in zip(present.tolist(), x.flatten(0, -2).split(rows_per_region.tolist())):
                    layer[region] |= units.amax(dim=0) > 0
    return layers


def kept_count(units: torch.Tensor) -> int:
    """How many of a layer's units a narrowed copy keeps: the active ones (``units``, a (width,) bool),
    rounded up to a multiple of ``KEPT_MULTIPLE``, at most all."""
    return min(len(units), max(KEPT_MULTIPLE, -(-int(units.sum()) // KEPT_MULTIPLE) * KEPT_MULTIPLE))


def matmul_cost(active: list[torch.Tensor]) -> int:
    """Multiply-adds per point of the hidden and output matmuls after the first layer of a decoder
    narrowed to ``active`` (per hidden layer, a (width,) bool): each layer's kept units times all the
    units of the next, which checks those it leaves out."""
    widths = [len(units) for units in active[1:]] + [1]
    return sum(kept_count(units) * width for units, width in zip(active, widths))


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
        self.kept_units = [kept_count(units) for units in active]
        self.matmul_cost = matmul_cost(active)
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
