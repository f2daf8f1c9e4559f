"""Inference that leaves out the hidden units inactive near where a field is evaluated (model.active_units)."""

from __future__ import annotations

import pytest
import torch

from model.field import ShapeField
from tests.test_model_networks import VARIANTS, build


def near_centre(count: int, seed: int, radius: float = 0.05) -> torch.Tensor:
    """Points of a small ball around (0.2, -0.1, 0.3): a region where many units of a network keep one sign."""
    generator = torch.Generator().manual_seed(seed)
    return torch.tensor([0.2, -0.1, 0.3]) + (torch.rand(count, 3, generator=generator) * 2 - 1) * radius


def fields(variant: str) -> tuple[ShapeField, ShapeField]:
    """The whole inference copy of a variant (128 wide, so that each layer has units to leave out), and
    the copy narrowed to the units active in the small ball."""
    field = ShapeField(build(variant, hidden=(128,) * 4), 1)
    active = [layer[0] for layer in field.units_active_at(near_centre(2048, seed=0).numpy())]
    return field.for_inference(torch.float32), field.for_inference(torch.float32, active=active)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_a_narrowed_field_has_the_values_and_gradients_of_the_whole_one(monkeypatch, variant):
    """Near the sample and far from it (where left-out units are active and points go through the whole
    decoder), for every variant; units are left out in every hidden layer, and near the sample few points
    need the whole decoder."""
    from model.active_units import ActiveUnitDecoder

    whole, narrowed = fields(variant)
    decoder = narrowed.model.network.decoder
    assert all(kept < len(bias) for kept, (_, bias) in zip(decoder.kept_units, decoder.hidden_weights))
    evaluated_whole = ActiveUnitDecoder._evaluated_whole
    missed = []
    monkeypatch.setattr(ActiveUnitDecoder, "_evaluated_whole",
                        lambda self, sdf, mask, inputs: missed.append(int(mask.sum())) or evaluated_whole(self, sdf, mask, inputs))
    with torch.no_grad():
        narrowed.in_chunks(near_centre(1500, seed=1), 4096)
    assert sum(missed) < 0.05 * 1500
    for points in (near_centre(1500, seed=1), torch.rand(1500, 3, generator=torch.Generator().manual_seed(2)) * 2 - 1):
        assert_same_values_and_gradients(whole, narrowed, points)


def assert_same_values_and_gradients(whole, narrowed, points: torch.Tensor) -> None:
    """``narrowed``'s SDF and its gradient at ``points`` are ``whole``'s up to rounding."""
    values = []
    for field in (whole, narrowed):
        batch = points.clone().requires_grad_(True)
        sdf = field.in_chunks(batch, 4096)
        sdf.square().sum().backward()
        values.append((sdf.detach(), batch.grad))
    (sdf_whole, grad_whole), (sdf_narrowed, grad_narrowed) = values
    assert torch.allclose(sdf_narrowed, sdf_whole, atol=1e-6)
    assert torch.allclose(grad_narrowed, grad_whole, rtol=1e-4, atol=1e-6)


def test_points_that_need_a_left_out_unit_are_evaluated_by_the_whole_decoder(monkeypatch):
    """Without that second evaluation, points far from the sample come out wrong: the check is what
    keeps the values exact."""
    import model.active_units as active_units

    whole, narrowed = fields("deepsdf")
    far = torch.rand(1500, 3, generator=torch.Generator().manual_seed(2)) * 2 - 1
    with torch.no_grad():
        exact = whole.in_chunks(far, 4096)
        assert torch.allclose(narrowed.in_chunks(far, 4096), exact, atol=1e-6)
        monkeypatch.setattr(active_units.ActiveUnitDecoder, "_evaluated_whole", lambda self, sdf, missed, inputs: sdf)
        assert (narrowed.in_chunks(far, 4096) - exact).abs().max() > 1e-3


def test_a_narrowed_points_value_does_not_depend_on_its_batch():
    """Batches are padded to a multiple of BATCH_MULTIPLE with copies of their last point; a point's value is
    the same alone, in a padded batch and in a full one."""
    _, narrowed = fields("pe")
    batch = near_centre(512, seed=3)
    with torch.no_grad():
        together = narrowed.in_chunks(batch, 4096)
        alone = torch.cat([narrowed.in_chunks(batch[i:i + 1], 4096) for i in range(0, 512, 64)])
        in_chunks = narrowed.in_chunks(batch, 100)
    assert torch.allclose(together[::64], alone, atol=1e-6) and torch.allclose(together, in_chunks, atol=1e-6)


def test_the_units_active_per_region_are_those_of_a_direct_pass(monkeypatch):
    """Chunked and sorted by region, the masks are the units above zero at some point of each region in
    one pass over all the points; a region without points keeps none; the cost counts the kept units
    (rounded up to KEPT_MULTIPLE) times the next layer's width."""
    import model.active_units
    from model.active_units import KEPT_MULTIPLE, active_units, kept_count, matmul_cost

    field = ShapeField(build("deepsdf", hidden=(128,) * 4), 1)
    points = torch.rand(3000, 3, generator=torch.Generator().manual_seed(3)) * 2 - 1
    regions = (points[:, 0] > 0).long() + 2 * (points[:, 1] > 0.5).long()  # regions 0-3
    regions[regions == 3] = 4  # region 3 is empty
    calls = []
    masks = field.units_active_at(points.numpy(), regions, 5)
    inference = field.for_inference(torch.float32).model
    network = inference.network
    with torch.no_grad():
        features = network.encoding(points[None])
        inputs = network.decoder_inputs(inference.codes(torch.tensor([field.shape_index]), features), features)
        layers = list(network.decoder.hidden(inputs))
        original = network.decoder.hidden
        monkeypatch.setattr(network.decoder, "hidden", lambda parts: calls.append(parts[-1].shape[-2]) or original(parts))
        assert all(torch.equal(a, b) for a, b in zip(active_units(network.decoder, inputs, regions, 5, chunk=1000), masks))
    assert calls == [1000] * 3
    for mask, layer in zip(masks, layers):
        assert not mask[3].any()
        for region in (0, 1, 2, 4):
            assert torch.equal(mask[region], (layer[0, regions == region] > 0).any(0))
    units = [mask[0] for mask in masks]
    kept = [kept_count(layer) for layer in units]
    assert all(k % KEPT_MULTIPLE == 0 and int(layer.sum()) <= k <= len(layer) for k, layer in zip(kept, units))
    next_widths = [len(layer.bias) for layer in network.decoder.layers[1:]]  # the output layer's is 1
    assert matmul_cost(units) == sum(k * width for k, width in zip(kept, next_widths))


def test_only_an_inference_copy_can_be_narrowed():
    from model.active_units import ActiveUnitDecoder, active_units

    decoder = build("deepsdf", dropout=0.2).network.decoder.train()
    with pytest.raises(ValueError, match="inference copy"):
        active_units(decoder, [torch.zeros(1, 1, 32), torch.zeros(1, 4, 3)])
    with pytest.raises(ValueError, match="inference copy"):
        ActiveUnitDecoder(decoder, [torch.ones(128, dtype=torch.bool)] * 4)


def test_narrowed_layers_follow_their_whole_layers_timed_choice_of_the_fused_call():
    """The fused-or-plain choice is timed once per layer shape (about 0.03 s each); the narrowed layers'
    many shapes take their whole layer's, so narrowing times nothing new."""
    import model.decoder as decoder

    whole, narrowed = fields("pe")
    decoder._fused_is_faster.cache_clear()
    with torch.no_grad():
        whole.in_chunks(near_centre(1500, seed=1), 4096)
        timed = decoder._fused_is_faster.cache_info().currsize
        for count in (100, 1500):  # one call per layer, and the left-out units apart
            narrowed.in_chunks(near_centre(count, seed=1), 4096)
    assert timed > 0 and decoder._fused_is_faster.cache_info().currsize == timed
