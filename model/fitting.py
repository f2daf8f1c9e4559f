"""Test-time fitting: a new shape's code (and, for local codes, its MLP) with the network frozen.

DeepSDF's reconstruction recipe by default: 800 Adam iterations, learning rate
5e-3 divided by 10 at iteration 400, 8000 samples per iteration (half
positive, half negative), clamped L1 plus 1e-4 * ||z||^2, codes initialised
with standard deviation 0.01. The same forward pass as training is used.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from .network import AutoDecoder, SDFNetwork, new_codes
from .random_state import private_rng
from .samples import ShapeSamples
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
    optimizer = torch.optim.Adam(model.codes.parameters(), lr=fit.lr)
    index = torch.arange(len(samples))
    losses = []
    for iteration in range(fit.iterations):
        for group in optimizer.param_groups:
            group["lr"] = fit.lr * (0.1 if iteration >= fit.lr_drop_at else 1.0)
        batch = torch.cat([shape.batch([0], fit.samples, iteration, fit.seed) for shape in shapes])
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
