"""Fitting several shapes in one batch gives what fitting each alone gives."""

from __future__ import annotations

import pytest
import torch

from sdfrender_model.fitting import FREE_SPACE_DISTANCE, FitSpec, _draw, fit_shape, fit_shapes, free_space_rows
from sdfrender_model.samples import ShapeSamples
from tests.tiny_models import build, spec


def _sphere_rows(centre: tuple[float, float, float], radius: float, count: int, seed: int):
    """(positive, negative) SDF rows of a sphere, with as many rows of each sign as the draw gives."""
    generator = torch.Generator().manual_seed(seed)
    points = torch.rand(count, 3, generator=generator) * 2 - 1
    rows = torch.cat([points, (points - torch.tensor(centre)).norm(dim=1, keepdim=True) - radius], dim=1)
    return rows[rows[:, 3] > 0], rows[rows[:, 3] <= 0]


@pytest.mark.parametrize("variant, free_space", [("deepsdf", 0.0), ("self", 0.0), ("local_self_pe", 0.0), ("local_self_pe", 0.3)])
def test_a_batch_of_shapes_fits_as_each_shape_alone(variant, free_space):
    """Three different spheres (different sample counts too) batched: each shape's codes, local MLP and
    loss curve equal its own fit's up to rounding, so nothing of one shape leaks into another's fit."""
    network = build(variant).network
    shapes = [_sphere_rows((0.1, 0, 0), 0.5, 900, 1), _sphere_rows((0, -0.2, 0.1), 0.3, 700, 2),
              _sphere_rows((0, 0, 0), 0.7, 1100, 3)]
    fit = FitSpec(iterations=12, samples=256, lr_drop_at=6, free_space=free_space)
    batched = fit_shapes(network, spec().training, shapes, fit)
    assert len(batched) == len(shapes)
    for (positive, negative), (fitted, losses) in zip(shapes, batched):
        alone, alone_losses = fit_shape(network, spec().training, positive, negative, fit)
        assert len(losses) == fit.iterations
        assert losses == pytest.approx(alone_losses, rel=1e-4, abs=1e-6)
        for name, value in alone.codes.state_dict().items():
            torch.testing.assert_close(fitted.codes.state_dict()[name], value, rtol=1e-4, atol=1e-6, msg=name)
    first, second = (fitted.codes.latent.weight for fitted, _ in batched[:2])
    assert not torch.allclose(first, second)  # the shapes did fit to different codes


@pytest.mark.parametrize("free_space", [0.0, 0.3, 0.6])
def test_a_free_space_share_of_each_draw_comes_from_far_samples(free_space):
    """DeepSDF's draw puts half of each iteration in the negative samples, nearly all of which hug a thin
    shape's surface; free_space adds its share from the samples beyond FREE_SPACE_DISTANCE, of either sign."""
    positive, negative = _sphere_rows((0, 0, 0), 0.5, 4000, 4)
    negative = negative[negative[:, 3] > -0.02]  # a thin shell inside: no far negative samples
    samples, free = ShapeSamples(["s"], [positive], [negative]), free_space_rows(positive, negative)
    assert len(free) and (free[:, 3].abs() > FREE_SPACE_DISTANCE).all()
    fit = FitSpec(samples=1000, free_space=free_space)
    baseline = (samples.batch([0], 1000, 0, 0)[0, :, 3].abs() > FREE_SPACE_DISTANCE).float().mean().item()
    for iteration in range(3):
        batch = _draw(samples, free, fit, iteration)
        assert batch.shape == (1, 1000, 4)
        far = (batch[0, :, 3].abs() > FREE_SPACE_DISTANCE).float().mean().item()
        assert far >= free_space + (1 - free_space) * baseline - 0.05  # its share, on top of what DeepSDF's draw holds
    assert torch.equal(_draw(samples, free, fit, 1), _draw(samples, free, fit, 1))  # seeded by the iteration
