"""Test-time fitting: a new shape's code (and, for local codes, its MLP) with the network frozen.

DeepSDF's reconstruction recipe by default: 800 Adam iterations, learning rate
5e-3 divided by 10 at iteration 400, 8000 samples per iteration (half
positive, half negative), clamped L1 plus 1e-4 * ||z||^2, codes initialised
with standard deviation 0.01. The same forward pass as training is used.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from .network import AutoDecoder, SDFNetwork
from .random_state import private_rng
from .samples import ShapeSamples
from .spec import TrainingSpec
from .training import clamped_l1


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
    """A one-shape auto-decoder around the frozen ``network``, and the loss per iteration (seeded by
    ``fit.seed``; the caller's random state is left as it was)."""
    with private_rng(fit.seed):
        return _fit(network, training, positive, negative, fit)


def _fit(network: SDFNetwork, training: TrainingSpec, positive: torch.Tensor, negative: torch.Tensor,
         fit: FitSpec) -> tuple[AutoDecoder, list[float]]:
    network.eval().requires_grad_(False)
    model = AutoDecoder.one_shape(network, replace(training, code_init_std=fit.init_std))
    samples = ShapeSamples(["fit"], [positive], [negative])
    optimizer = torch.optim.Adam(model.codes.parameters(), lr=fit.lr)
    index = torch.zeros(1, dtype=torch.long)
    losses = []
    for iteration in range(fit.iterations):
        for group in optimizer.param_groups:
            group["lr"] = fit.lr * (0.1 if iteration >= fit.lr_drop_at else 1.0)
        batch = samples.batch([0], fit.samples, iteration, fit.seed)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=fit.precision == "bf16"):
            predicted = model(batch[..., :3], index)
        loss = clamped_l1(predicted.float(), batch[..., 3], training.clamp_distance)
        loss = loss + fit.code_regularization * model.codes.regularization(index).pow(2).sum()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    return model.eval(), losses
