"""Inference in runs of nearby points through the units active in each (sdfrender_model.grouped_inference)."""

from __future__ import annotations

import pytest
import torch

from sdfrender_model import grouped_inference
from sdfrender_model.field import ShapeField
from sdfrender_model.grouped_inference import GroupedDecoder, morton_order
from tests.tiny_models import VARIANTS, build


def grouped_and_whole(variant: str, hidden=(128,) * 4) -> tuple[ShapeField, ShapeField]:
    field = ShapeField(build(variant, hidden=hidden), 1)
    return field.for_inference(torch.float32, grouped=True), field.for_inference(torch.float32)


def in_ball(count: int, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(count, 3, generator=generator) * 2 - 1


@pytest.mark.parametrize("bound_from", [0, 10**9], ids=["bounded", "unbounded"])
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_a_grouped_field_has_the_values_and_gradients_of_the_whole_one(variant, bound_from):
    """For every variant, over runs that each leave units out, with and without the interval bound on
    their outputs: the SDF and its gradient up to rounding."""
    grouped, whole = grouped_and_whole(variant)
    decoder = grouped.model.network.decoder
    assert isinstance(decoder, GroupedDecoder)
    decoder.run_length = 64  # many runs over these points
    decoder.min_bounded_points = bound_from
    decoder.max_first_active = 1.0  # however spread out the runs are
    points = in_ball(3000, seed=2)
    values = []
    for field in (whole, grouped):
        batch = points.clone().requires_grad_(True)
        sdf = field.in_chunks(batch, 1024)
        sdf.square().sum().backward()
        values.append((sdf.detach(), batch.grad))
    (sdf_whole, grad_whole), (sdf_grouped, grad_grouped) = values
    assert torch.allclose(sdf_grouped, sdf_whole, atol=1e-6)
    assert torch.allclose(grad_grouped, grad_whole, rtol=1e-4, atol=1e-6)
    assert decoder.multiply_adds < decoder.dense_multiply_adds  # some units left out (both count forward and backward passes)


def test_the_backward_pass_multiplies_only_the_active_units():
    """A gradient goes back through each run's active outputs alone, so the backward pass costs less than
    its forward pass (autograd through the forward's ops would multiply every output row again: as much)."""
    grouped, _ = grouped_and_whole("deepsdf", hidden=(256,) * 4)
    decoder = grouped.model.network.decoder
    decoder.run_length = 64  # short runs, where this untrained network leaves units out (backward 0.60 of forward here)
    points = in_ball(4096, seed=6)
    with torch.no_grad():
        grouped.in_chunks(points, 4096)
    forward = decoder.multiply_adds
    decoder.multiply_adds = 0
    batch = points.clone().requires_grad_(True)
    grouped.in_chunks(batch, 4096).sum().backward()
    assert decoder.multiply_adds - forward < 0.75 * forward


def test_the_interval_bound_is_never_below_a_units_largest_input():
    """Over a run's points, no unit's ReLU input exceeds its bound (the bound is sound), and the bound proves
    some units inactive (so it is not vacuous)."""
    generator = torch.Generator().manual_seed(8)
    weight = torch.randn(64, 50, generator=generator)
    bias = torch.randn(64, generator=generator) - 4
    columns = torch.randperm(50, generator=generator)[:40].sort().values
    # nearby points: each input varies a little around its own value; input parts (coordinates) may be negative
    rows = torch.rand(40, 1, generator=generator) + 0.05 * torch.rand(40, 300, generator=generator)
    rows[-3:] -= 0.5
    reads = [(rows, columns, (rows.amax(dim=1), rows.amin(dim=1)))]
    upper = grouped_inference._upper_bounds(weight.clamp(min=0), weight.clamp(max=0), bias, reads)[:, 0]
    largest = (weight[:, columns] @ rows + bias[:, None]).amax(dim=1)
    assert bool((largest <= upper + 1e-5).all())
    assert 0 < int((upper <= 0).sum()) < 64


def test_units_the_bound_proves_inactive_are_left_out_of_the_matmuls(monkeypatch):
    """With the bound, a layer multiplies fewer output rows than without it, and the values do not change."""
    grouped, whole = grouped_and_whole("deepsdf", hidden=(256,) * 4)
    decoder = grouped.model.network.decoder
    decoder.run_length = grouped_inference.MIN_BOUNDED_POINTS
    points = 0.05 * in_ball(4096, seed=9) + torch.tensor([0.3, -0.2, 0.1])  # runs of close points, as near a surface
    costs, values = [], []
    for bound in (grouped_inference._upper_bounds, lambda positive, negative, bias, reads: bias.new_full((len(bias), len(reads)), float("inf"))):
        monkeypatch.setattr(grouped_inference, "_upper_bounds", bound)
        decoder.multiply_adds = 0
        with torch.no_grad():
            values.append(grouped.in_chunks(points, 4096))
        costs.append(decoder.multiply_adds)
    assert costs[0] < 0.9 * costs[1]
    assert torch.equal(values[0], values[1])
    with torch.no_grad():
        assert torch.allclose(values[0], whole(points), atol=1e-6)


def test_spread_out_runs_skip_the_bound(monkeypatch):
    """Runs whose points lie far apart activate most first-layer units and skip the bound, which would prove
    little there; compact runs take it."""
    grouped, _ = grouped_and_whole("deepsdf", hidden=(256,) * 4)
    grouped.model.network.decoder.run_length = grouped_inference.MIN_BOUNDED_POINTS
    calls = []
    bound = grouped_inference._upper_bounds
    monkeypatch.setattr(grouped_inference, "_upper_bounds", lambda *arguments: calls.append(1) or bound(*arguments))
    with torch.no_grad():
        grouped(in_ball(1024, seed=10))  # as given: each run spread over the cube
        assert not calls
        grouped.in_chunks(0.05 * in_ball(1024, seed=10), 1024)
        assert calls


def test_a_shape_code_that_needs_a_gradient_is_refused():
    """Grouped runs differentiate with respect to the points only; a code's gradient would be lost."""
    grouped, _ = grouped_and_whole("deepsdf")
    decoder = grouped.model.network.decoder
    code = torch.zeros(1, 1, grouped.spec.latent_size, requires_grad=True)
    with pytest.raises(ValueError, match="not the shape's code"):
        decoder([code, in_ball(10, seed=7)[None]])


def test_nearby_runs_leave_out_more_units_than_scattered_ones():
    """Sorted in Morton order, a run's points are close together, activate fewer units between them, and
    cost fewer multiply-adds than the same runs of the points in a random order; the values agree."""
    grouped, whole = grouped_and_whole("deepsdf", hidden=(256,) * 4)
    decoder = grouped.model.network.decoder
    decoder.run_length = 256
    points = in_ball(8192, seed=3)
    costs = []
    with torch.no_grad():
        exact = whole(points)
        for call in (lambda: grouped.in_chunks(points, 8192), lambda: grouped(points)):  # sorted; as given
            decoder.multiply_adds = decoder.dense_multiply_adds = 0
            values = call()
            costs.append(decoder.multiply_adds / decoder.dense_multiply_adds)
            assert torch.allclose(values, exact, atol=1e-6)
    assert costs[0] < 0.9 * costs[1] < 0.9


def test_morton_order_puts_neighbours_next_to_each_other():
    points = in_ball(4096, seed=4)
    order = morton_order(points)
    assert torch.equal(order.sort().values, torch.arange(4096))
    steps = (points[order][1:] - points[order][:-1]).norm(dim=1)
    assert steps.median() < 0.25 * (points[1:] - points[:-1]).norm(dim=1).median()
    cells = ((points[order] + 1) * 2).long().clamp(0, 3)  # the 4^3 grid's cells come one after another
    cell = (cells[:, 0] * 4 + cells[:, 1]) * 4 + cells[:, 2]
    assert int((cell[1:] != cell[:-1]).sum()) == len(cell.unique()) - 1


def test_a_point_that_is_not_a_number_gives_not_a_number():
    """As through the whole network: a NaN's units are not left out as inactive."""
    grouped, _ = grouped_and_whole("deepsdf")
    points = in_ball(100, seed=5)
    points[7] = float("nan")
    with torch.no_grad():
        values = grouped.in_chunks(points, 4096)
    assert values[7].isnan() and values.isnan().sum() == 1


def test_only_an_fp32_inference_copy_on_the_cpu_is_grouped():
    field = ShapeField(build("deepsdf", hidden=(64,) * 4), 0)
    assert not isinstance(field.for_inference(torch.bfloat16, grouped=True).model.network.decoder, GroupedDecoder)
    with pytest.raises(ValueError, match="inference copy"):
        GroupedDecoder(field.model.network.decoder.train())
