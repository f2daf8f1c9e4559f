"""Test-time fitting: a new shape's code (and, for local codes, its MLP) with the network frozen.

DeepSDF's reconstruction recipe by default: 800 Adam iterations, learning rate
5e-3 divided by 10 at iteration 400, 8000 samples per iteration (half
positive, half negative), clamped L1 plus 1e-4 * ||z||^2, codes initialised
with standard deviation 0.01. The same forward pass as training is used.
``free_space`` draws a share of each iteration's samples from those far from
the surface instead (:func:`free_space_rows`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from .network import AutoDecoder, SDFNetwork, new_codes
from .random_state import private_rng
from .samples import ShapeSamples, seed_for
from .spec import TrainingSpec
from .training import clamped_l1_per_shape


@dataclass(frozen=True)
class FitSpec:
    iterations: int = 800
    lr: float = 5e-3
    lr_drop_at: int = 400
    samples: int = 8000
    code_regularization: float = 1e-4
    init_std: float = 0.01
    precision: str = "fp32"  # fp32 | bf16 (autocast)
    seed: int = 0
    free_space: float = 0.0  # share of each iteration's samples drawn from those far from the surface (free_space_rows)


FREE_SPACE_DISTANCE = 0.05  # |sdf| beyond which a sample counts as free space (unit-sphere units)


def free_space_rows(positive: torch.Tensor, negative: torch.Tensor) -> torch.Tensor:
    """A shape's samples farther than FREE_SPACE_DISTANCE from its surface, of either sign.

    DeepSDF's draw (half positive, half negative, most samples within a few hundredths of the surface)
    leaves little of each iteration far from the surface: 17-19% of it beyond 0.05 for the shared
    airplanes. A network can then hold thin surfaces there that no drawn sample contradicts (spurious
    parts where other shapes have theirs); a share of each iteration drawn from these rows constrains
    that space (docs/benchmarks.md, Ablation)."""
    rows = torch.cat([positive, negative])
    return rows[rows[:, 3].abs() > FREE_SPACE_DISTANCE]


def surface_point_samples(points: torch.Tensor, normals: torch.Tensor, offset: float = 0.005) -> tuple[torch.Tensor, torch.Tensor]:
    """SDF samples from an oriented point cloud: 0 on the points, +-offset along the normals.

    Returns DeepSDF-style (positive, negative) rows [x, y, z, sdf]; the points
    themselves (sdf 0) count as positive."""
    on = torch.cat([points, torch.zeros(len(points), 1)], dim=1)
    outside = torch.cat([points + offset * normals, torch.full((len(points), 1), offset)], dim=1)
    inside = torch.cat([points - offset * normals, torch.full((len(points), 1), -offset)], dim=1)
    return torch.cat([on, outside]), inside


def fit_shape(network: SDFNetwork, training: TrainingSpec, positive: torch.Tensor, negative: torch.Tensor,
              fit: FitSpec = FitSpec()) -> tuple[AutoDecoder, list[float]]:
    """A one-shape auto-decoder around the frozen ``network``, and the loss per iteration."""
    return fit_shapes(network, training, [(positive, negative)], fit)[0]


def fit_shapes(network: SDFNetwork, training: TrainingSpec, samples: list[tuple[torch.Tensor, torch.Tensor]],
               fit: FitSpec = FitSpec()) -> list[tuple[AutoDecoder, list[float]]]:
    """:func:`fit_shape` of several shapes at once: each iteration is one forward and backward of all
    their samples through the frozen ``network``. Each shape keeps what its own fit would have: its
    initial code (and local MLP), its sample draws, its learning-rate schedule and its loss, and its
    code's gradient is that of its own loss (the batch minimises their sum), so Adam's per-element steps
    are those of separate fits and the results equal them up to floating-point rounding. Seeded by
    ``fit.seed``; the caller's random state is left as it was."""
    with private_rng(fit.seed):
        return _fit(network, training, samples, fit)


def _fit(network: SDFNetwork, training: TrainingSpec, samples: list[tuple[torch.Tensor, torch.Tensor]],
         fit: FitSpec) -> list[tuple[AutoDecoder, list[float]]]:
    network.eval().requires_grad_(False)
    start = AutoDecoder.one_shape(network, replace(training, code_init_std=fit.init_std)).codes.state_dict()  # each shape's
    model = AutoDecoder(network, new_codes(network, training, len(samples)))
    model.codes.load_state_dict({name: value.repeat(len(samples), *[1] * (value.dim() - 1)) for name, value in start.items()})
    shapes = [ShapeSamples(["fit"], [positive], [negative]) for positive, negative in samples]
    free = [free_space_rows(positive, negative) for positive, negative in samples]
    optimizer = torch.optim.Adam(model.codes.parameters(), lr=fit.lr)
    index = torch.arange(len(samples))
    losses = []
    for iteration in range(fit.iterations):
        for group in optimizer.param_groups:
            group["lr"] = fit.lr * (0.1 if iteration >= fit.lr_drop_at else 1.0)
        batch = torch.cat([_draw(shape, rows, fit, iteration) for shape, rows in zip(shapes, free)])
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=fit.precision == "bf16"):
            predicted = model(batch[..., :3], index)
        per_shape = clamped_l1_per_shape(predicted.float(), batch[..., 3], training.clamp_distance)
        per_shape = per_shape + fit.code_regularization * model.codes.regularization(index).pow(2)
        optimizer.zero_grad(set_to_none=True)
        per_shape.sum().backward()
        optimizer.step()
        losses.append(per_shape.tolist())
    model.eval()
    return [(AutoDecoder.one_shape(network, training, model.shape_codes(shape)).eval(), [row[shape] for row in losses])
            for shape in range(len(samples))]


def _draw(samples: ShapeSamples, free: torch.Tensor, fit: FitSpec, iteration: int) -> torch.Tensor:
    """One shape's ``fit.samples`` samples of an iteration (1, fit.samples, 4): DeepSDF's draw (an even count),
    and a ``fit.free_space`` share of them from its ``free`` rows (none where it has none); seeded by
    (seed, iteration) alone, so a shape draws the same in a batch as alone."""
    free_count = 0
    if fit.free_space and len(free):
        free_count = round(fit.free_space * fit.samples)
        free_count += (fit.samples - free_count) % 2
    batch = samples.batch([0], fit.samples - free_count, iteration, fit.seed)
    if not free_count:
        return batch
    generator = torch.Generator().manual_seed(seed_for(fit.seed, iteration, 1))
    return torch.cat([batch, free[torch.randint(len(free), (1, free_count), generator=generator)]], dim=1)
