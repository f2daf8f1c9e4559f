"""The AttentionSDF family: sizes, gradients, batch independence, per-shape MLPs, the field interface."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sdfrender_model.decoder import _native_bf16
from sdfrender_model.encoding import PositionalEncoding
from sdfrender_model.field import BF16_BATCH_MULTIPLE, ShapeField
from sdfrender_model.network import AutoDecoder
from sdfrender_model.spec import NetworkSpec, TrainingSpec, resolve_spec, shipped_spec_names
from tests.markers import SLOW_WHERE_BF16_IS_EMULATED
from tests.tiny_models import VARIANTS, build

NEEDS_FUSED_LINEAR = pytest.mark.skipif(getattr(torch.ops.mkldnn, "_linear_pointwise", None) is None,
                                        reason="torch without oneDNN's fused linear")


def points(count: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(count, 3, generator=torch.Generator().manual_seed(seed)) * 2 - 1


def test_paper_size_deepsdf_has_the_published_parameter_count():
    network = AutoDecoder.build(NetworkSpec(), TrainingSpec(), 1).network
    assert sum(p.numel() for p in network.parameters()) == 1_843_195


def test_every_shipped_spec_builds():
    names = shipped_spec_names()
    assert {"deepsdf", "deepsdf-cpu", "attention-self", "attention-cross-coords", "attention-cross-latent",
            "attention-single-token", "attention-self-pe", "local-attention-self-pe-cpu"} <= set(names)
    for name in names:
        spec = resolve_spec(name)
        AutoDecoder.build(spec.network, spec.training, 2)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_variant_trains_forward_and_backward(variant):
    model = build(variant).train()
    sdf = model(points(40).reshape(2, 20, 3), torch.tensor([0, 2]))
    assert sdf.shape == (2, 20) and torch.isfinite(sdf).all()
    sdf.abs().mean().backward()
    network_grads = [p.grad for p in model.network.parameters() if p.grad is not None]
    assert network_grads and all(torch.isfinite(g).all() for g in network_grads)
    assert model.codes.latent.weight.grad[[0, 2]].abs().sum() > 0
    assert model.codes.latent.weight.grad[1].abs().sum() == 0


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_a_points_sdf_does_not_depend_on_its_batch(variant):
    field = ShapeField(build(variant), 1)
    batch = points(500)
    together = field.evaluate(batch.numpy())
    alone = np.concatenate([field.evaluate(batch[i:i + 1].numpy()) for i in range(0, 500, 50)])
    in_chunks = field.evaluate(batch.numpy(), chunk=7)
    assert np.allclose(together[::50], alone, atol=1e-6) and np.allclose(together, in_chunks, atol=1e-6)


def test_local_codes_use_each_scenes_own_mlp():
    model = build("local_self_pe").eval()
    p = points(30).reshape(1, 30, 3)
    with torch.no_grad():
        both = model(torch.cat([p, p]), torch.tensor([0, 1]))
        alone = [model(p, torch.tensor([s]))[0] for s in (0, 1)]
        assert torch.allclose(both[0], alone[0], atol=1e-6) and torch.allclose(both[1], alone[1], atol=1e-6)
        assert not torch.allclose(both[0], both[1])  # the same code space, different MLPs
        model.codes.w2[1].add_(0.5)
        changed = model(torch.cat([p, p]), torch.tensor([0, 1]))
    assert torch.equal(changed[0], both[0]) and not torch.allclose(changed[1], both[1])


@pytest.mark.parametrize("variant, degenerate", [("single_token", True), ("self", False), ("cross_latent", False)])
def test_only_the_single_token_form_ignores_queries_and_keys(variant, degenerate):
    """Softmax over one key is 1, so the paper code's form cannot use its queries and keys."""
    model = build(variant).eval()
    p = points(50).reshape(1, 50, 3)
    with torch.no_grad():
        before = model(p, torch.tensor([0]))
        width = model.network.conditioner.attention.embed_dim
        model.network.conditioner.attention.in_proj_weight[: 2 * width].normal_()  # query and key projections
        after = model(p, torch.tensor([0]))
    assert torch.allclose(before, after, atol=1e-6) == degenerate


@pytest.mark.parametrize("variant", ["self", "self_pe", "cross_coords", "cross_latent", "single_token"])
def test_attention_of_a_global_code_in_closed_form_equals_the_block(variant, monkeypatch):
    """The per-point closed form of a global code's attention (sdfrender_model.global_code_attention)
    gives the block's values and gradients (codes, every parameter, the points): the block itself runs
    where the code is given per point. In float64 with every parameter moved off its initial value."""
    import sdfrender_model.attention

    model = build(variant).double()
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.add_(0.3 * torch.randn_like(parameter))
    closed_form_calls = []
    closed_form = sdfrender_model.attention.global_code_attention
    monkeypatch.setattr(sdfrender_model.attention, "global_code_attention",
                        lambda *args: closed_form_calls.append(1) or closed_form(*args))
    conditioner = model.network.conditioner
    p = points(400).double().reshape(2, 200, 3).requires_grad_(True)
    features = model.network.encoding(p)
    codes = model.codes(torch.tensor([0, 2]), features)
    closed, block = conditioner(codes, features), conditioner(codes.expand(-1, 200, -1), features)
    assert len(closed_form_calls) == 1 and closed.shape == block.shape == (2, 200, conditioner.output_size)
    assert torch.allclose(closed, block, rtol=1e-12, atol=1e-12)
    weights = torch.randn_like(block)  # a loss that weighs every output differently
    inputs = [p, model.codes.latent.weight, *conditioner.parameters()]
    for closed_grad, block_grad in zip(torch.autograd.grad((closed * weights).sum(), inputs, retain_graph=True),
                                       torch.autograd.grad((block * weights).sum(), inputs)):
        assert torch.allclose(closed_grad, block_grad, rtol=1e-10, atol=1e-12)


def test_positional_encoding_is_nerfs_gamma_with_fixed_bounds():
    encoding = PositionalEncoding(3)
    p = torch.tensor([[0.25, -0.5, 0.9]])
    expected = [0.25, -0.5, 0.9]
    expected += [np.sin(2 ** k * np.pi * c) for c in (0.25, -0.5, 0.9) for k in range(3)]
    expected += [np.cos(2 ** k * np.pi * c) for c in (0.25, -0.5, 0.9) for k in range(3)]
    assert encoding.output_size == 21
    assert np.allclose(encoding(p)[0].numpy(), expected, atol=1e-6)
    assert torch.equal(encoding(torch.cat([p, points(9) * 10]))[:1], encoding(p))


def test_exported_weights_reproduce_the_decoder():
    model = build("pe", hidden=(64,) * 4, latent_in=(2,))
    field = ShapeField(model, 2)
    tensors = field.export()
    p = points(20).numpy()
    x = np.concatenate([np.broadcast_to(tensors["code.latent"], (20, 32)), p], axis=1)
    angles = (p[:, :, None] * (2.0 ** np.arange(3)) * np.pi).reshape(20, -1)
    features = np.concatenate([p, np.sin(angles), np.cos(angles)], axis=1)
    inputs = np.concatenate([x[:, :32], features], axis=1)
    h = inputs
    for layer in range(5):
        if layer == 2:
            h = np.concatenate([h, inputs], axis=1)
        h = h @ tensors[f"decoder.layers.{layer}.weight"].T + tensors[f"decoder.layers.{layer}.bias"]
        h = np.maximum(h, 0) if layer < 4 else np.tanh(h)
    assert np.allclose(h[:, 0], field.evaluate(p), atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_relu_dropout_drops_the_given_fraction_and_leaves_the_scale_to_the_next_layer(dtype):
    from sdfrender_model.dropout import ReluDropout

    relu_dropout = ReluDropout(0.2)
    x = torch.randn(256, 1024, dtype=dtype, requires_grad=True)
    y = relu_dropout.train()(x)
    y.sum().backward()
    kept = y != 0
    assert y.dtype == dtype
    assert abs(kept.float().sum().item() / (x > 0).sum().item() - (1 - 51 / 256)) < 0.005  # 0.2 -> 51/256
    assert torch.equal(y[kept], x[kept]) and torch.all(x[kept] > 0)
    assert torch.equal(x.grad, kept.to(dtype))  # d(relu(x) * keep)/dx
    assert relu_dropout.output_scale == 256 / 205
    assert relu_dropout.eval().output_scale == 1.0
    assert torch.equal(relu_dropout(x), torch.relu(x))  # x needs its gradient: not overwritten
    with torch.no_grad():  # no graph: relu in place, the same values
        assert torch.equal(relu_dropout(x.detach().clone()), torch.relu(x))


def test_decoder_with_dropout_matches_the_usual_formulation():
    """The 1/(1-p) scale folded into the next layer's weights gives the values and gradients of
    relu -> dropout -> scale -> linear (the same masks, drawn again from the same seed)."""
    model = build("pe", dropout=0.2).train()
    decoder = model.network.decoder
    codes = torch.randn(3, 1, 32)
    features = model.network.encoding(points(3 * 50).view(3, 50, 3))

    torch.manual_seed(7)
    folded = decoder([codes, features])
    folded.square().sum().backward()
    folded_grads = [parameter.grad.clone() for parameter in decoder.parameters()]
    decoder.zero_grad()

    torch.manual_seed(7)
    inputs = torch.cat([codes.expand(-1, 50, -1), features], dim=-1)
    h = inputs
    for index, layer in enumerate(decoder.layers):
        if index in decoder.latent_in:
            h = torch.cat([h, inputs], dim=-1)
        h = layer(h)
        if index < len(decoder.layers) - 1:
            h = decoder.relu_dropout(h) * decoder.relu_dropout.scale
    usual = torch.tanh(h)[..., 0]
    usual.square().sum().backward()

    assert torch.allclose(folded, usual, atol=1e-6)
    assert (folded != model.eval().network.decoder([codes, features])).any()  # dropout did something
    for folded_grad, parameter in zip(folded_grads, decoder.parameters()):
        assert torch.allclose(folded_grad, parameter.grad, atol=1e-5)


@NEEDS_FUSED_LINEAR
@pytest.mark.skipif(not _native_bf16(), reason="no native bf16 on this CPU: oneDNN has no fused bf16 call here")
def test_bf16_inference_fuses_bias_and_relu_into_the_matmul_with_the_same_values(monkeypatch):
    import sdfrender_model.decoder as decoder

    field = ShapeField(build("pe"), 1).for_inference(torch.bfloat16)
    calls = []
    fused = decoder._LINEAR_POINTWISE
    monkeypatch.setattr(decoder, "_LINEAR_POINTWISE", lambda *args: calls.append(1) or fused(*args))
    batch = points(512)
    with torch.no_grad():
        fused_values = field(batch).float()
        monkeypatch.setattr(decoder, "_LINEAR_POINTWISE", None)
        plain_values = field(batch).float()
    assert len(calls) == 4  # every hidden layer, the two that read the input (and a per-shape bias) too
    assert (fused_values - plain_values).abs().max() <= 1e-2  # at most a bf16 rounding step apart


def test_bf16_inference_takes_the_plain_matmul_where_the_cpu_lacks_native_bf16(monkeypatch):
    """On an AVX2-only CPU oneDNN cannot build its fused bf16 call (it raises); bf16 inference there takes
    the plain matmul and ReLU, with the values of fp32 up to bf16 rounding."""
    import sdfrender_model.decoder as decoder

    fused = decoder._LINEAR_POINTWISE

    def as_without_native_bf16(inputs, *args):
        if inputs.dtype == torch.bfloat16:
            raise RuntimeError("could not create a primitive descriptor for the inner product forward propagation primitive")
        return fused(inputs, *args)

    model, batch = build("pe"), points(512)
    with torch.no_grad():
        reference = ShapeField(model, 1).for_inference(torch.float32)(batch)
        monkeypatch.setattr(decoder, "_native_bf16", lambda: False)
        monkeypatch.setattr(decoder, "_LINEAR_POINTWISE", as_without_native_bf16 if fused else None)
        values = ShapeField(model, 1).for_inference(torch.bfloat16)(batch).float()
    assert (values - reference).abs().max() < 0.05


@NEEDS_FUSED_LINEAR
@pytest.mark.parametrize("faster", [True, False])
def test_fp32_inference_fuses_bias_and_relu_where_that_is_the_faster(monkeypatch, faster):
    import sdfrender_model.decoder as decoder

    field = ShapeField(build("pe"), 1).for_inference(torch.float32)
    calls, timed = [], []
    fused = decoder._LINEAR_POINTWISE
    monkeypatch.setattr(decoder, "_LINEAR_POINTWISE", lambda *args: calls.append(1) or fused(*args))
    monkeypatch.setattr(decoder, "_fused_is_faster", lambda dtype, shape: timed.append(shape) or faster)
    batch = points(512)
    with torch.no_grad():
        values = field(batch)
        monkeypatch.setattr(decoder, "_LINEAR_POINTWISE", None)
        plain_values = field(batch)
    # every hidden layer, timed by its matmul's shape: the input (encoded point 21 wide; the code joins the
    # bias), 11 wide; the input again beside those 11; 64 wide
    assert len(calls) == (4 if faster else 0) and timed == [(64, 21), (11, 64), (64, 32), (64, 64)]
    assert (values - plain_values).abs().max() <= 1e-6


@NEEDS_FUSED_LINEAR
@pytest.mark.parametrize("variant", ["deepsdf", "pe", "self_pe", "local"])
def test_fused_inference_layers_give_the_gradients_of_autograd(monkeypatch, variant):
    import sdfrender_model.decoder as decoder

    monkeypatch.setattr(decoder, "_fused_is_faster", lambda dtype, shape: True)
    model = build(variant)
    field = ShapeField(model, 1).for_inference(torch.float32)
    network = model.network.eval().requires_grad_(False)  # test-time fitting: a frozen network, a code to fit
    code = model.codes.latent(torch.tensor([1]))[:, None].detach()

    def gradients():
        batch = points(300).requires_grad_(True)
        field(batch).square().sum().backward()
        fitted = code.clone().requires_grad_(True)
        codes = fitted.expand(-1, 300, -1) if model.codes.local else fitted
        features = network.encoding(points(300, seed=1)[None])
        network(codes, features).square().sum().backward()
        return batch.grad, fitted.grad

    calls = []
    fused = decoder._LINEAR_POINTWISE
    monkeypatch.setattr(decoder, "_LINEAR_POINTWISE", lambda *args: calls.append(args[3]) or fused(*args))
    fused_gradients = gradients()
    monkeypatch.setattr(decoder, "_LINEAR_POINTWISE", None)
    plain_gradients = gradients()
    assert calls.count("none") >= 3 + (not model.codes.local)  # backward passes took the oneDNN matmul
    for fused_gradient, plain_gradient in zip(fused_gradients, plain_gradients):
        assert torch.allclose(fused_gradient, plain_gradient, rtol=1e-4, atol=1e-6)


@NEEDS_FUSED_LINEAR
def test_second_derivatives_through_fused_inference_layers_raise(monkeypatch):
    import sdfrender_model.decoder as decoder

    monkeypatch.setattr(decoder, "_fused_is_faster", lambda dtype, shape: True)
    field = ShapeField(build("deepsdf"), 1).for_inference(torch.float32)
    batch = points(64).requires_grad_(True)
    gradient, = torch.autograd.grad(field(batch).sum(), batch, create_graph=True)
    with pytest.raises(RuntimeError, match="differentiate twice"):  # rather than a wrong second derivative
        gradient.sum().backward()


@NEEDS_FUSED_LINEAR
def test_bf16_autocast_keeps_its_own_matmuls_in_a_frozen_network(monkeypatch):
    import sdfrender_model.decoder as decoder

    monkeypatch.setattr(decoder, "_fused_is_faster", lambda dtype, shape: True)
    calls = []
    monkeypatch.setattr(decoder, "_LINEAR_POINTWISE", lambda *args: calls.append(1))
    field = ShapeField(build("pe"), 1)
    field.model.requires_grad_(False)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        values = field(points(64).requires_grad_(True))
    assert not calls and values.dtype == torch.bfloat16  # fitting in bf16 stays bf16 (sdfrender_model.fitting)


@NEEDS_FUSED_LINEAR
def test_the_fused_layer_choice_is_timed_once_per_shape():
    import sdfrender_model.decoder as decoder

    decoder._fused_is_faster.cache_clear()
    choice = decoder._fused_is_faster(torch.float32, (64, 64))
    assert isinstance(choice, bool) and decoder._fused_is_faster(torch.float32, (64, 64)) is choice
    assert decoder._fused_is_faster.cache_info().misses == 1


@pytest.mark.parametrize(("dtype", "multiple"), [(torch.bfloat16, BF16_BATCH_MULTIPLE), (torch.float32, 1)])
def test_bf16_chunks_are_padded_to_few_batch_sizes_and_padding_changes_no_value(dtype, multiple):
    field = ShapeField(build("self_pe"), 1).for_inference(dtype)
    sizes = []
    hook = field.model.network.register_forward_pre_hook(lambda module, inputs: sizes.append(inputs[1].shape[-2]))
    batch = points(1000)
    with torch.no_grad():
        chunked = field.in_chunks(batch, 300)
        one_by_one = torch.cat([field(batch[i:i + 1]).float() for i in range(0, 1000, 97)])
    hook.remove()
    assert chunked.shape == (1000,) and chunked.dtype == torch.float32
    assert sizes[:4] == [-(-n // multiple) * multiple for n in (300, 300, 300, 100)]
    assert torch.allclose(chunked[::97], one_by_one, atol=1e-2 if dtype == torch.bfloat16 else 1e-6)


@SLOW_WHERE_BF16_IS_EMULATED
def test_bf16_inference_does_not_round_the_points():
    """bf16 inference multiplies the encoded point in fp32 precision (sdfrender_model.encoding.finer_point):
    near the surface of the shipped trained model its error against fp32 is well below that of the
    same bf16 field given points rounded to bf16, which move by up to 2e-3 at a coordinate of 0.5."""
    from sdfrender.experiment.shipped_default import SHIPPED_EXPERIMENT
    from sdfrender_model.checkpoint import load_trained

    model, _, _ = load_trained(SHIPPED_EXPERIMENT)
    fp32, bf16 = (ShapeField(model, 0).for_inference(dtype) for dtype in (torch.float32, torch.bfloat16))
    batch = points(65536)
    with torch.no_grad():
        exact = fp32.in_chunks(batch, 4096)
        near = exact.abs() < 0.05
        error = (bf16.in_chunks(batch, 4096) - exact)[near].abs()
        error_of_rounded_points = (bf16.in_chunks(batch.to(torch.bfloat16).float(), 4096) - exact)[near].abs()
    assert near.sum() > 1000
    assert error.mean() < 0.5 * error_of_rounded_points.mean() and error.max() < 0.6 * error_of_rounded_points.max()


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_bf16_inference_of_every_variant_takes_fp32_points(variant):
    fp32, bf16 = (ShapeField(build(variant), 1).for_inference(dtype) for dtype in (torch.float32, torch.bfloat16))
    batch = points(512)
    with torch.no_grad():
        assert (bf16(batch).float() - fp32(batch)).abs().max() < 1e-2  # a few bf16 rounding steps
