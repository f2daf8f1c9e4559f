"""Training and fitting are seeded, and leave their caller's random state as it was."""

from __future__ import annotations

import torch

from sdfrender_model.fitting import FitSpec, fit_shape
from sdfrender_model.training import train
from tests.tiny_models import build, quiet, spec


def test_fitting_is_seeded_and_leaves_the_global_generator_alone():
    network = build("local_self_pe").network
    points = torch.rand(400, 3) * 2 - 1
    rows = torch.cat([points, (points.norm(dim=1, keepdim=True) - 0.5)], dim=1)
    positive, negative = rows[rows[:, 3] > 0], rows[rows[:, 3] <= 0]
    fit = FitSpec(iterations=3, samples=64)
    torch.manual_seed(1234)
    before = torch.random.get_rng_state()
    first, first_losses = fit_shape(network, spec().training, positive, negative, fit)
    assert torch.equal(torch.random.get_rng_state(), before)
    torch.rand(10)  # whatever the caller draws in between does not change the next fit
    second, second_losses = fit_shape(network, spec().training, positive, negative, fit)
    assert first_losses == second_losses
    assert all(torch.equal(a, b) for a, b in zip(first.codes.state_dict().values(), second.codes.state_dict().values()))


def test_training_leaves_the_global_generator_alone(four_shapes, tmp_path):
    samples, _ = four_shapes
    torch.manual_seed(99)
    before = torch.random.get_rng_state()
    train(spec(network={"dropout": 0.2}, training={"epochs": 2}), samples, tmp_path, quiet())
    assert torch.equal(torch.random.get_rng_state(), before)
