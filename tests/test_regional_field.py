"""A field narrowed octant by octant (model.regional_field)."""

from __future__ import annotations

import pytest
import torch

from model.field import ShapeField
from model.regional_field import OWN_COPY_BELOW, ROUTED_FROM, RegionalField, cell_of
from tests.test_active_units import assert_same_values_and_gradients
from tests.test_model_networks import VARIANTS, build


def in_ball(count: int, seed: int, radius: float = 0.4) -> torch.Tensor:
    """Points of a ball around the origin, so in every octant."""
    generator = torch.Generator().manual_seed(seed)
    directions = torch.nn.functional.normalize(torch.randn(count, 3, generator=generator), dim=1)
    return directions * radius * torch.rand(count, 1, generator=generator) ** (1 / 3)


def matmul_cost(field: ShapeField) -> int:
    return field.model.network.decoder.matmul_cost


def regional(variant: str) -> tuple[ShapeField, RegionalField]:
    field = ShapeField(build(variant, hidden=(128,) * 4), 1)
    return field.for_inference(torch.float32), RegionalField(field, in_ball(8192, seed=0).numpy())


def test_cells_are_the_octants():
    points = torch.tensor([[-0.5, -0.5, -0.5], [-0.5, -0.5, 0.5], [0.5, -0.5, -0.5], [0.5, 0.5, 0.5], [2.0, -3.0, 0.9]])
    assert cell_of(points).tolist() == [0, 1, 4, 7, 5]


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_a_regional_field_has_the_values_and_gradients_of_the_whole_one(variant):
    """In batches routed cell by cell and in smaller ones, in the sample's ball and far from it (where
    left-out units are active and points go through the whole decoder), for every variant."""
    whole, narrowed = regional(variant)
    far = torch.rand(ROUTED_FROM, 3, generator=torch.Generator().manual_seed(2)) * 2 - 1
    for points in (in_ball(ROUTED_FROM + 100, seed=1), in_ball(500, seed=1), far):
        assert_same_values_and_gradients(whole, narrowed, points)


def test_each_copy_is_narrower_and_evaluates_the_points_of_its_cells(monkeypatch):
    """A large batch reaches each copy once, with exactly the points of the cells it serves (here every
    cell's own copy, and the whole shape's for none), a small one only the whole-shape copy."""
    import model.regional_field as regional_field

    monkeypatch.setattr(regional_field, "OWN_COPY_BELOW", 1.0)
    _, narrowed = regional("deepsdf")
    assert narrowed.copies[0] is narrowed.whole_shape and len(narrowed.copies) == 9
    assert all(matmul_cost(copy) < matmul_cost(narrowed.whole_shape) for copy in narrowed.copies[1:])
    seen = {}
    for index, copy in enumerate(narrowed.copies):
        evaluate = copy.in_chunks
        monkeypatch.setattr(copy, "in_chunks", lambda points, chunk, index=index, evaluate=evaluate:
                            seen.setdefault(index, []).append(points) or evaluate(points, chunk))
    points = in_ball(ROUTED_FROM, seed=3)
    with torch.no_grad():
        narrowed.in_chunks(points, 4096)
    copies = narrowed.copy_of_cell[cell_of(points)]
    assert sorted(seen) == sorted(set(copies.tolist()))
    for index, batches in seen.items():
        assert len(batches) == 1 and torch.equal(torch.sort(batches[0], dim=0).values,
                                                 torch.sort(points[copies == index], dim=0).values)
    seen.clear()
    with torch.no_grad():
        narrowed.in_chunks(points[:ROUTED_FROM - 1], 4096)
    assert list(seen) == [0]


def test_cells_whose_copy_would_gain_little_share_the_whole_shapes(monkeypatch):
    import model.regional_field as regional_field

    field = ShapeField(build("deepsdf", hidden=(128,) * 4), 1)
    sample = in_ball(8192, seed=0).numpy()
    for own_copy_below in (0.0, OWN_COPY_BELOW, 1.0):
        monkeypatch.setattr(regional_field, "OWN_COPY_BELOW", own_copy_below)
        narrowed = RegionalField(field, sample)
        whole_cost = matmul_cost(narrowed.whole_shape)
        costs = [matmul_cost(copy) / whole_cost for copy in narrowed.copies[1:]]
        assert all(cost <= own_copy_below for cost in costs)
        assert len(costs) == {0.0: 0, 1.0: 8}.get(own_copy_below, len(costs))


def test_a_cell_without_sample_points_takes_the_whole_shapes_copy():
    field = ShapeField(build("deepsdf", hidden=(128,) * 4), 1)
    narrowed = RegionalField(field, (in_ball(2048, seed=0).abs() + 0.05).numpy())  # all in the octant x, y, z > 0
    assert narrowed.copy_of_cell.tolist() == [0] * 8  # the one occupied cell's copy is the whole shape's
