"""A field narrowed octant by octant (model.regional_field)."""

from __future__ import annotations

import pytest
import torch

from model.field import ShapeField
from model.regional_field import ROUTED_FROM, RegionalField, cell_of
from tests.test_active_units import assert_same_values_and_gradients
from tests.test_model_networks import VARIANTS, build


def in_ball(count: int, seed: int, radius: float = 0.4) -> torch.Tensor:
    """Points of a ball around the origin, so in every octant."""
    generator = torch.Generator().manual_seed(seed)
    directions = torch.nn.functional.normalize(torch.randn(count, 3, generator=generator), dim=1)
    return directions * radius * torch.rand(count, 1, generator=generator) ** (1 / 3)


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


def test_each_octant_keeps_fewer_units_and_evaluates_its_own_points(monkeypatch):
    """Every cell's copy keeps fewer units than the one for the whole sample; a large batch reaches each
    cell's copy with exactly that cell's points, a small one only the whole-shape copy."""
    _, narrowed = regional("deepsdf")

    def kept(field: ShapeField) -> int:
        return sum(field.model.network.decoder.kept_units)

    assert all(kept(field) < kept(narrowed.whole_shape) for field in narrowed.by_cell)
    seen = {}
    for cell, field in enumerate([*narrowed.by_cell, narrowed.whole_shape]):
        evaluate = field.in_chunks
        monkeypatch.setattr(field, "in_chunks", lambda points, chunk, cell=cell, evaluate=evaluate:
                            seen.setdefault(cell, []).append(points) or evaluate(points, chunk))
    points = in_ball(ROUTED_FROM, seed=3)
    with torch.no_grad():
        narrowed.in_chunks(points, 4096)
    cells = cell_of(points)
    assert sorted(seen) == list(range(8))
    for cell, batches in seen.items():
        assert len(batches) == 1 and torch.equal(torch.sort(batches[0], dim=0).values,
                                                 torch.sort(points[cells == cell], dim=0).values)
    seen.clear()
    with torch.no_grad():
        narrowed.in_chunks(points[:ROUTED_FROM - 1], 4096)
    assert list(seen) == [8]


def test_a_cell_without_sample_points_takes_the_whole_shapes_copy():
    field = ShapeField(build("deepsdf", hidden=(128,) * 4), 1)
    narrowed = RegionalField(field, (in_ball(2048, seed=0).abs() + 0.05).numpy())  # all in the octant x, y, z > 0
    assert [cell for cell, copy in enumerate(narrowed.by_cell) if copy is not narrowed.whole_shape] == [7]
