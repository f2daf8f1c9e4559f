"""Inference in runs of nearby points, each layer multiplying only the units active somewhere in the run.

A point near a trained DeepSDF's surface activates about 40% of each hidden
layer's units (their ReLU input above zero), and points close to one another
activate mostly the same ones: over the points a paper-size DeepSDF (8 x 512)
evaluates in a rendered frame, sorted in Morton order, the units active
somewhere in a run of 512 consecutive points cost 0.56 of the dense matmuls
(runs of 1024: 0.61, 4096: 0.70; bench/HISTORY.md). A unit inactive at every
point of a run outputs zeros there, so the next layer's matmul leaves its
column out. Which units are active is read from each layer's own output, so
nothing is sampled in advance and nothing has to be checked: the values are
the whole decoder's up to rounding (the same non-zero products, summed in
another blocking), wherever the points are.

Activations run transposed, units x points, so a run's active units are
rows of its activations and of the transposed weights (gathered as whole
rows). A gradient with respect to the points goes back through each run's
active units alone (:class:`_DifferentiableRun`), so the normals' backward
pass costs less than its forward pass. It is computed in the run's forward
pass, so nothing per layer is kept for autograd's backward pass (a
paper-size normal pass of 2^17 points: 90 MB against 677 MB, the same
gradients bit for bit; bench/HISTORY.md). A :class:`GroupedDecoder` evaluates
the points in the order given; :class:`model.field.ShapeField` sorts them
in Morton order first (:func:`morton_order`).
"""

from __future__ import annotations

import torch
from torch import nn

from .decoder import DeepSDFDecoder

RUN_MULTIPLY_ADDS = 2**27  # points per run: about this many multiply-adds in a dense hidden layer of the run
# (512 points at width 512, 2048 at 256): shorter runs leave out more units, but each costs about ten
# small calls per layer (bench/HISTORY.md)
MORTON_BITS = 10  # bits per axis of the Morton code that orders points over [-1, 1]^3


class GroupedDecoder(nn.Module):
    def __init__(self, decoder: DeepSDFDecoder):
        """``decoder``: an fp32 inference copy (eval mode, no dropout)."""
        super().__init__()
        if decoder.training or decoder.relu_dropout.output_scale != 1.0:
            raise ValueError("grouped inference needs an inference copy of the decoder (eval mode, no dropout)")
        self.latent_in = decoder.latent_in
        self.run_length = max(64, RUN_MULTIPLY_ADDS // max(len(layer.bias) for layer in decoder.layers) ** 2)
        # the matmuls' multiply-adds so far, forward and (where the points need a gradient) backward,
        # and the whole decoder's for the same points
        self.multiply_adds, self.dense_multiply_adds = 0, 0
        self.weights = []  # per layer: the transposed columns reading the previous layer, those reading the input, bias (out, 1)
        previous = 0
        for index, layer in enumerate(decoder.layers):
            weight = layer.weight.detach()
            reads_previous = 0 if index == 0 else previous
            self.weights.append((weight[:, :reads_previous].t().contiguous(), weight[:, reads_previous:], layer.bias.detach()[:, None]))
            previous = weight.shape[0]

    def forward(self, inputs: list[torch.Tensor]) -> torch.Tensor:
        """The input's parts (each (1, 1 or P, width)) -> sdf (1, P), as :class:`DeepSDFDecoder`, one run of
        ``run_length`` consecutive points at a time; differentiable with respect to the parts given per point."""
        points = max(part.shape[-2] for part in inputs)
        if any(part.shape[0] != 1 for part in inputs):
            raise ValueError("grouped inference evaluates one shape at a time")
        if torch.is_grad_enabled() and any(part.requires_grad for part in inputs if part.shape[-2] < points):
            raise ValueError("grouped inference differentiates with respect to the points only, not the shape's code")
        varying = torch.cat([part[0].t() for part in inputs if part.shape[-2] == points])  # (features, P)
        readers = {index: self._input_terms(index, inputs, points) for index in range(len(self.weights))
                   if index == 0 or index in self.latent_in}
        if torch.is_grad_enabled() and varying.requires_grad:
            runs = [_DifferentiableRun.apply(run, self, readers) for run in varying.split(self.run_length, dim=1)]
        else:
            runs = [self._run(run, readers)[0] for run in varying.split(self.run_length, dim=1)]
        return torch.cat(runs)[None]

    def _input_terms(self, index: int, inputs: list[torch.Tensor], points: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Layer ``index``'s transposed weight rows for the input's parts given per point, and its bias (out, 1)
        with the parts given once per shape (a global code) multiplied in."""
        _, weight, bias = self.weights[index]
        columns = weight.split([part.shape[-1] for part in inputs], dim=1)
        shared = [part[0, 0] @ part_weight.t() for part, part_weight in zip(inputs, columns) if part.shape[-2] < points]
        varying = torch.cat([part_weight for part, part_weight in zip(inputs, columns) if part.shape[-2] == points], dim=1)
        return varying.t().contiguous(), bias + sum(shared, torch.zeros_like(bias[:, 0]))[:, None]

    def _run(self, varying: torch.Tensor, readers: dict, gradient: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        """SDF (n,) of one run (``varying``: its points' input parts, (features, n)) and, with ``gradient``,
        each point's SDF gradient with respect to its input parts (features, n), else None."""
        x, points, kept = None, varying.shape[1], []
        multiply_adds = dense_multiply_adds = 0  # added to the module's counters once per run (its setattr is slow)
        for index, (previous_weight, _, bias) in enumerate(self.weights):
            rows, weight_rows = ([x], [previous_weight.index_select(0, active)]) if index > 0 else ([], [])
            if index in readers:
                input_weight, bias = readers[index]
                rows.append(varying)
                weight_rows.append(input_weight)
            weight_rows = weight_rows[0] if len(weight_rows) == 1 else torch.cat(weight_rows)
            dense_rows = len(previous_weight) + (len(input_weight) if index in readers else 0)
            multiply_adds += weight_rows.numel() * points
            dense_multiply_adds += (2 if gradient else 1) * dense_rows * weight_rows.shape[1] * points
            z = torch.addmm(bias, weight_rows.t(), rows[0] if len(rows) == 1 else torch.cat(rows))
            if index == len(self.weights) - 1:
                sdf = torch.tanh(z[0])
                if gradient:
                    kept.append((weight_rows, None))
                    multiply_adds += sum(weights.numel() for weights, _ in kept) * points
                self.multiply_adds += multiply_adds
                self.dense_multiply_adds += dense_multiply_adds
                return sdf, self._point_gradient(sdf, kept, set(readers), len(varying)) if gradient else None
            z = torch.relu_(z)
            # the units active (or NaN) at some point of the run: ReLU outputs are >= 0, so a row's sum is
            # non-zero exactly there (NaN included), and it is 15x faster than any() here
            active = z.sum(dim=1).nonzero()[:, 0]
            x = z.index_select(0, active)
            if gradient:
                kept.append((weight_rows.index_select(1, active), x))

    @staticmethod
    def _point_gradient(sdf: torch.Tensor, kept: list, reads_input: set, features: int) -> torch.Tensor:
        """Each point's SDF gradient with respect to its input parts (features, n), back through the run's
        active units alone: ``kept`` holds per layer the weights joining its input rows to its active outputs
        (inputs, active) and those outputs (active, n), the last layer's its weights and None; ``reads_input``: the
        layers that read the input's parts."""
        gradient = (1 - sdf * sdf)[None]  # with respect to the last layer's outputs, (1, n)
        varying_gradient = 0
        for index in reversed(range(len(kept))):
            rows = kept[index][0] @ gradient  # with respect to the layer's input rows: the previous layer's active units, then the varying parts
            if index in reads_input:
                varying_gradient = varying_gradient + rows[-features:]
                rows = rows[:-features]
            if index > 0:
                gradient = torch.ops.aten.threshold_backward(rows, kept[index - 1][1], 0)  # through the ReLU: zero where its output is zero
        return varying_gradient


class _DifferentiableRun(torch.autograd.Function):
    """One run of :class:`GroupedDecoder` whose gradient with respect to its points' input parts goes back
    through the active units alone: autograd through the forward's ops would multiply every output row of
    each layer again, the zero gradients of its inactive units included (as many multiply-adds as the
    forward pass, against 0.52 of them on the paper-size DeepSDF's normals; bench/HISTORY.md). Each
    point's SDF depends on its own inputs alone, so the forward pass computes every point's gradient, and
    the backward pass only scales it: nothing per layer is kept in between."""

    @staticmethod
    def forward(ctx, varying: torch.Tensor, decoder: GroupedDecoder, readers: dict) -> torch.Tensor:
        sdf, gradient = decoder._run(varying, readers, gradient=True)
        ctx.save_for_backward(gradient)
        return sdf

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):
        (gradient,) = ctx.saved_tensors
        return gradient * grad, None, None


def morton_order(points: torch.Tensor) -> torch.Tensor:
    """The permutation that sorts (N, 3) points in [-1, 1]^3 (outside: clipped) by their Morton (Z-order)
    code, so that runs of consecutive points are compact in space."""
    cells = ((points.detach() + 1) * 2 ** (MORTON_BITS - 1)).long().clamp(0, 2**MORTON_BITS - 1)
    code = torch.zeros(len(points), dtype=torch.long, device=points.device)
    for bit in range(MORTON_BITS):
        for axis in range(3):
            code |= ((cells[:, axis] >> bit) & 1) << (3 * bit + 2 - axis)
    return code.argsort()
