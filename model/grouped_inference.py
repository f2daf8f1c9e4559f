"""Inference in runs of nearby points, each layer multiplying only the units that can be active in the run.

A point near a trained DeepSDF's surface activates about 40% of each hidden
layer's units (their ReLU input above zero), and points close to one another
activate mostly the same ones: over the points a paper-size DeepSDF (8 x 512)
evaluates in a rendered frame, sorted in Morton order, the units active
somewhere in a run of 512 consecutive points cost 0.56 of the dense matmuls
(runs of 1024: 0.61, 4096: 0.70; bench/HISTORY.md). Two kinds of unit are
left out of a run's matmuls, and neither changes a value beyond rounding:

- *inputs*: a unit inactive at every point of the run outputs zeros there, so
  the next layer's matmul leaves its column out. Which units are active is
  read from each layer's own output, so nothing is sampled in advance;
- *outputs*: before a hidden layer's matmul, an interval bound over the run
  (each weight times the largest or smallest value its input takes in the
  run, by the weight's sign, plus the bias) proves some of its units
  inactive at every point of the run; their rows are left out of the matmul.
  In compact runs it proves most of the inactive units (bench/HISTORY.md
  has the fractions and the speed-up). Spread-out runs, such as most of a single frame's,
  skip it (``MAX_FIRST_ACTIVE``). The bound rounds like the matmul: a unit
  it leaves out is at most a rounding error above zero anywhere in the run.

Activations run transposed, units x points, so a run's active units are
rows of its activations. The runs of a call go through the network layer by
layer, so one product gives every run's bound. A gradient with respect to the
points goes back through each run's active units alone, so the normals'
backward pass costs less than its forward pass. It is computed in the
forward pass, so nothing per layer is kept for autograd's backward pass
(several times less memory, the same gradients bit for bit; bench/HISTORY.md). A :class:`GroupedDecoder`
evaluates the points in the order given; :class:`sdfrender_model.field.ShapeField`
sorts them in Morton order first (:func:`morton_order`).
"""

from __future__ import annotations

import torch
from torch import nn

from .decoder import DeepSDFDecoder

RUN_MULTIPLY_ADDS = 2**27  # points per run: about this many multiply-adds in a dense hidden layer of the run
# (512 points at width 512, 2048 at 256): shorter runs leave out more units, but each costs about ten
# small calls per layer (bench/HISTORY.md)
MORTON_BITS = 10  # bits per axis of the Morton code that orders points over [-1, 1]^3
# Where the bound does not pay, a run skips it: its small calls cost more than it saves there
MIN_BOUNDED_POINTS = 256  # runs of fewer points (the last rays still marching) ...
MAX_FIRST_ACTIVE = 0.6  # ... and runs with more of the first layer's units active somewhere: they are spread out,
# and the bound proves few of the later layers' units inactive there (bench/HISTORY.md)


class GroupedDecoder(nn.Module):
    def __init__(self, decoder: DeepSDFDecoder):
        """``decoder``: an fp32 inference copy (eval mode, no dropout)."""
        super().__init__()
        if decoder.training or decoder.relu_dropout.output_scale != 1.0:
            raise ValueError("grouped inference needs an inference copy of the decoder (eval mode, no dropout)")
        self.latent_in = decoder.latent_in
        self.run_length = max(64, RUN_MULTIPLY_ADDS // max(len(layer.bias) for layer in decoder.layers) ** 2)
        self.min_bounded_points, self.max_first_active = MIN_BOUNDED_POINTS, MAX_FIRST_ACTIVE  # where runs skip the bound
        # the matmuls' multiply-adds so far, forward and (where the points need a gradient) backward,
        # and the whole decoder's for the same points
        self.multiply_adds, self.dense_multiply_adds = 0, 0
        self.weights = []  # per layer: the weights reading the previous layer (out, previous), those reading the input, bias
        previous = 0
        for index, layer in enumerate(decoder.layers):
            weight = layer.weight.detach()
            reads_previous = 0 if index == 0 else previous
            self.weights.append((weight[:, :reads_previous].contiguous(), weight[:, reads_previous:], layer.bias.detach()))
            previous = weight.shape[0]
        self._joined = {}  # (layer, which input parts vary per point) -> its weights over what it reads (:meth:`_layer`)

    def forward(self, inputs: list[torch.Tensor]) -> torch.Tensor:
        """The input's parts (each (1, 1 or P, width)) -> sdf (1, P), as :class:`DeepSDFDecoder`, in runs of
        ``run_length`` consecutive points; differentiable with respect to the parts given per point."""
        points = max(part.shape[-2] for part in inputs)
        if any(part.shape[0] != 1 for part in inputs):
            raise ValueError("grouped inference evaluates one shape at a time")
        if torch.is_grad_enabled() and any(part.requires_grad for part in inputs if part.shape[-2] < points):
            raise ValueError("grouped inference differentiates with respect to the points only, not the shape's code")
        varying = torch.cat([part[0].t() for part in inputs if part.shape[-2] == points])  # (features, P)
        layers = [self._layer(index, inputs, points) for index in range(len(self.weights))]
        if torch.is_grad_enabled() and varying.requires_grad:
            return _DifferentiableRuns.apply(varying, self, layers)[None]
        return self._runs(varying, layers)[0][None]

    def _layer(self, index: int, inputs: list[torch.Tensor], points: int) -> tuple[torch.Tensor, ...]:
        """Layer ``index``'s weights over what it reads per point (the previous layer's units, then the
        input's parts given per point), also transposed, their positive and negative parts (for the bound),
        and its bias with the parts given once per shape (a global code) multiplied in."""
        previous_weight, input_weight, bias = self.weights[index]
        if index > 0 and index not in self.latent_in:
            key = (index,)
            shared = []
        else:
            varies = tuple(part.shape[-2] == points for part in inputs)
            key = (index, varies)
            columns = input_weight.split([part.shape[-1] for part in inputs], dim=1)
            shared = [part[0, 0] @ part_weight.t() for part, part_weight, per_point in zip(inputs, columns, varies) if not per_point]
        if key not in self._joined:
            weight = previous_weight
            if len(key) > 1:
                weight = torch.cat([weight, *(part_weight for part_weight, per_point in zip(columns, varies) if per_point)], dim=1)
            self._joined[key] = (weight, weight.t().contiguous(), weight.clamp(min=0), weight.clamp(max=0))
        return (*self._joined[key], bias + sum(shared) if shared else bias)

    def _runs(self, varying: torch.Tensor, layers: list, gradient: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        """SDF (P,) of the points (``varying``: their input parts, (features, P)) and, with ``gradient``,
        each point's SDF gradient with respect to its input parts (features, P), else None."""
        runs = list(varying.split(self.run_length, dim=1)) if varying.shape[1] else []
        activations, active = [None] * len(runs), [None] * len(runs)
        extremes = [None] * len(runs)  # per run: each active unit's largest and smallest output in the run
        kept = [[] for _ in runs]  # per run and layer: the weights joining its input rows to its active outputs, and those outputs
        # added to the module's counters once per call (its setattr is slow)
        multiply_adds, dense_multiply_adds, points = 0, 0, varying.shape[1]
        last = len(layers) - 1
        bounded = [run.shape[1] >= self.min_bounded_points for run in runs]
        for index, (weight, transposed, positive, negative, bias) in enumerate(layers):
            reads = [self._reads(index, *state) for state in zip(runs, activations, active, extremes)]
            dense_multiply_adds += (2 if gradient else 1) * weight.numel() * points
            if index == last:
                sdf, gradients = [], []
                for (rows, columns, _), run_kept in zip(reads, kept):
                    block = weight.index_select(1, columns)
                    sdf.append(torch.tanh(torch.addmm(bias[:, None], block, rows)[0]))
                    multiply_adds += block.numel() * rows.shape[1]
                    if gradient:
                        run_kept.append((block.t(), None))
                        multiply_adds += sum(weights.numel() for weights, _ in run_kept) * rows.shape[1]
                        gradients.append(self._point_gradient(sdf[-1], run_kept, len(varying)))
                self.multiply_adds += multiply_adds
                self.dense_multiply_adds += dense_multiply_adds
                sdf = torch.cat(sdf) if sdf else varying.new_zeros(0)
                return sdf, (torch.cat(gradients, dim=1) if gradients else torch.zeros_like(varying)) if gradient else None
            # the first layer reads only the point's few input features: its matmul is cheap
            bounds = [run for run in range(len(runs)) if bounded[run] and index > 0]
            if bounds:
                upper = _upper_bounds(positive, negative, bias, [reads[run] for run in bounds])
                multiply_adds += 2 * positive.numel() * len(bounds)
                column_of = {run: column for column, run in enumerate(bounds)}
            for run, (rows, columns, _) in enumerate(reads):
                if index > 0 and bounded[run]:
                    # the units whose bound is not below zero (or NaN), and their weights for the rows read
                    alive = (~(upper[:, column_of[run]] <= 0)).nonzero()[:, 0]
                    block = torch.gather(weight.index_select(0, alive), 1, columns.expand(len(alive), len(columns)))
                    z = torch.addmm(bias.index_select(0, alive)[:, None], block, rows)
                else:
                    alive = None
                    block = weight if index == 0 else transposed.index_select(0, columns).t()
                    z = torch.addmm(bias[:, None], block, rows)
                multiply_adds += block.numel() * rows.shape[1]
                largest = z.amax(dim=1)
                local = (~(largest <= 0)).nonzero()[:, 0]  # the units active (or NaN) at some point of the run
                activations[run] = z.index_select(0, local).relu_()
                active[run] = local if alive is None else alive.index_select(0, local)
                if index == 0:  # a run spread out in space activates many first-layer units
                    bounded[run] &= len(local) <= self.max_first_active * len(bias)
                if index + 1 < last and bounded[run]:  # the next layer's bound reads them
                    extremes[run] = (largest.index_select(0, local), activations[run].amin(dim=1))
                if gradient:
                    kept[run].append((block.index_select(0, local).t(), activations[run]))

    def _reads(self, index: int, run: torch.Tensor, x: torch.Tensor | None, units: torch.Tensor | None, extremes):
        """What layer ``index`` reads in a run (rows, columns, their largest and smallest values): the
        previous layer's active units ``x`` at the columns ``units``, with their ``extremes``, then (the
        layers that read the input) the run's input parts ``run``."""
        if index == 0:
            return run, torch.arange(len(run)), None
        if index not in self.latent_in:
            return x, units, extremes
        columns = torch.cat([units, self.weights[index][0].shape[1] + torch.arange(len(run))])
        if extremes is not None:
            extremes = (torch.cat([extremes[0], run.amax(dim=1)]), torch.cat([extremes[1], run.amin(dim=1)]))
        return torch.cat([x, run]), columns, extremes

    def _point_gradient(self, sdf: torch.Tensor, kept: list, features: int) -> torch.Tensor:
        """Each point's SDF gradient with respect to its input parts (features, n), back through the run's
        active units alone: ``kept`` holds per layer the weights joining its input rows to its active outputs
        (inputs, active) and those outputs (active, n), the last layer's its weights and None."""
        gradient = (1 - sdf * sdf)[None]  # with respect to the last layer's outputs, (1, n)
        varying_gradient = 0
        for index in reversed(range(len(kept))):
            rows = kept[index][0] @ gradient  # with respect to the layer's input rows: the previous layer's active units, then the varying parts
            if index == 0 or index in self.latent_in:
                varying_gradient = varying_gradient + rows[-features:]
                rows = rows[:-features]
            if index > 0:
                gradient = torch.ops.aten.threshold_backward(rows, kept[index - 1][1], 0)  # through the ReLU: zero where its output is zero
        return varying_gradient


def _upper_bounds(positive: torch.Tensor, negative: torch.Tensor, bias: torch.Tensor, reads: list) -> torch.Tensor:
    """Per run, an upper bound of each unit's ReLU input over the run's points (units, runs): with each
    input between its smallest and largest value in the run, the positive weights times the largest
    plus the negative weights times the smallest, plus the bias. NaN where an input is NaN."""
    extremes = bias.new_zeros(2, len(reads), positive.shape[1])  # per run, each column's largest and smallest value (0: unread)
    for run, (_, columns, (largest, smallest)) in enumerate(reads):
        extremes[0, run].index_copy_(0, columns, largest)
        extremes[1, run].index_copy_(0, columns, smallest)
    return torch.addmm(bias[:, None], positive, extremes[0].t()).addmm_(negative, extremes[1].t())


class _DifferentiableRuns(torch.autograd.Function):
    """A call's runs of :class:`GroupedDecoder` whose gradient with respect to the points' input parts goes
    back through each run's active units alone: autograd through the forward's ops would multiply every
    output row of each layer again, the zero gradients of its inactive units included (as many
    multiply-adds as the forward pass, against 0.52 of them on the paper-size DeepSDF's normals;
    bench/HISTORY.md). Each point's SDF depends on its own inputs alone, so the forward pass computes
    every point's gradient, and the backward pass only scales it: nothing per layer is kept in between."""

    @staticmethod
    def forward(ctx, varying: torch.Tensor, decoder: GroupedDecoder, layers: list) -> torch.Tensor:
        sdf, gradient = decoder._runs(varying, layers, gradient=True)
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
