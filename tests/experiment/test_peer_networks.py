"""Peer network options beyond the fixtures in ../shared/peers: DeepSDF's layer norm, xyz_in_all, use_tanh and
weight norm on some layers, and the paper code's positional encoding and cross attention, each imported from
random peer-named tensors and checked against the peers' forward pass written out here from their definitions
(DeepSDF ``networks/deep_sdf_decoder.py``, Attention_sdf ``networks/models.py``)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from torch.nn import functional as F

from sdfrender.experiment.deepsdf_format import peer_network, peer_training, sdfrender_state
from sdfrender_model.network import AutoDecoder

LATENT = 6


def deepsdf_tensors(input_size: int, dims: list[int], latent_in: list[int], norm_layers: list[int], weight_norm: bool,
                    xyz_size: int, generator: torch.Generator, prefix: str = "") -> dict[str, torch.Tensor]:
    """Random tensors named as DeepSDF's Decoder names them, with its layer widths."""
    widths = [input_size, *dims, 1]
    tensors = {}
    for layer in range(len(widths) - 1):
        out = widths[layer + 1] - input_size if layer + 1 in latent_in else widths[layer + 1] - (xyz_size if layer < len(dims) else 0)
        weight = torch.randn(out, widths[layer], generator=generator) / math.sqrt(widths[layer])
        if weight_norm and layer in norm_layers:
            tensors[f"{prefix}lin{layer}.weight_v"] = weight
            tensors[f"{prefix}lin{layer}.weight_g"] = torch.rand(out, 1, generator=generator) + 0.5
        else:
            tensors[f"{prefix}lin{layer}.weight"] = weight
        tensors[f"{prefix}lin{layer}.bias"] = torch.randn(out, generator=generator) * 0.1
        if not weight_norm and layer in norm_layers:
            tensors[f"{prefix}bn{layer}.weight"] = torch.rand(out, generator=generator) + 0.5
            tensors[f"{prefix}bn{layer}.bias"] = torch.randn(out, generator=generator) * 0.1
    return tensors


def deepsdf_forward(tensors: dict, inputs: torch.Tensor, layers: int, latent_in, norm_layers, weight_norm, xyz_in_all, use_tanh,
                    xyz_size: int, prefix: str = "") -> torch.Tensor:
    """DeepSDF's Decoder.forward in eval mode."""
    xyz, x = inputs[:, -xyz_size:], inputs
    for layer in range(layers):
        if layer in latent_in:
            x = torch.cat([x, inputs], 1)
        elif layer != 0 and xyz_in_all:
            x = torch.cat([x, xyz], 1)
        name = f"{prefix}lin{layer}"
        weight = torch._weight_norm(tensors[f"{name}.weight_v"], tensors[f"{name}.weight_g"], 0) \
            if f"{name}.weight_v" in tensors else tensors[f"{name}.weight"]
        x = F.linear(x, weight, tensors[f"{name}.bias"])
        if layer == layers - 1 and use_tanh:
            x = torch.tanh(x)
        if layer < layers - 1:
            if layer in norm_layers and not weight_norm:
                x = F.layer_norm(x, x.shape[-1:], tensors[f"{prefix}bn{layer}.weight"], tensors[f"{prefix}bn{layer}.bias"])
            x = F.relu(x)
    return torch.tanh(x)


def imported_sdf(specs: dict, tensors: dict, codes: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    peer = peer_network(specs, Path("specs.json"))
    model = AutoDecoder.build(peer.spec, peer_training(specs, Path("specs.json")), len(codes))
    state = sdfrender_state({f"module.{name}": value for name, value in tensors.items()}, peer, Path("latest.pth"))
    state["codes.latent.weight"] = codes
    model.load_state_dict(state)
    with torch.no_grad():
        return model.eval()(points[None].expand(len(codes), -1, -1), torch.arange(len(codes)))


@pytest.mark.parametrize("weight_norm, norm_layers, xyz_in_all, use_tanh", [
    (False, [0, 1, 2, 3], False, False),  # layer norms (the output layer's is created, never applied)
    (True, [0, 2], False, False),         # weight norm on some layers: folded
    (True, [0, 1, 2], True, True),        # the point in every layer, a second tanh
    (False, [1], True, False),
])
def test_deepsdf_decoder_options_import_as_deepsdf_computes_them(weight_norm, norm_layers, xyz_in_all, use_tanh):
    generator = torch.Generator().manual_seed(len(norm_layers) + 10 * xyz_in_all)
    dims, latent_in = [32, 32, 32], [2]
    specs = {"NetworkArch": "deep_sdf_decoder", "CodeLength": LATENT, "NetworkSpecs": {
        "dims": dims, "dropout": [0, 1, 2], "dropout_prob": 0.2, "norm_layers": norm_layers, "latent_in": latent_in,
        "weight_norm": weight_norm, "xyz_in_all": xyz_in_all, "use_tanh": use_tanh, "latent_dropout": False}}
    tensors = deepsdf_tensors(LATENT + 3, dims, latent_in, norm_layers, weight_norm, 3 if xyz_in_all else 0, generator)
    codes, points = torch.randn(2, LATENT, generator=generator), torch.rand(50, 3, generator=generator) * 2 - 1
    ours = imported_sdf(specs, tensors, codes, points)
    for shape in range(2):
        inputs = torch.cat([codes[shape].expand(50, -1), points], 1)
        expected = deepsdf_forward(tensors, inputs, len(dims) + 1, latent_in, norm_layers, weight_norm, xyz_in_all, use_tanh, 3)
        assert (ours[shape] - expected[:, 0]).abs().max() < 1e-6


def paper_encoding(points: torch.Tensor, frequencies: int) -> torch.Tensor:
    """The paper code's positional_encoding with the bounds fixed to [-1, 1] (its per-batch bounds replaced)."""
    normed = 2 * (points + 1) / 2 - 1
    return torch.cat([normed, *(torch.sin((2**p) * math.pi * normed) for p in range(frequencies)),
                      *(torch.cos((2**p) * math.pi * normed) for p in range(frequencies))], 1)


def layer_norm(x, tensors, name):
    return F.layer_norm(x, x.shape[-1:], tensors[f"{name}.weight"], tensors[f"{name}.bias"])


@pytest.mark.parametrize("self_attention, coordinate_query", [(True, True), (False, True), (False, False)])
def test_the_paper_codes_transformer_imports_as_it_computes(self_attention, coordinate_query):
    generator = torch.Generator().manual_seed(3 + self_attention + 2 * coordinate_query)
    frequencies, feature = 2, 3 * 5
    width = LATENT + feature if self_attention else feature if coordinate_query else LATENT
    context = 0 if self_attention else LATENT if coordinate_query else feature
    random = lambda *shape: torch.randn(*shape, generator=generator) * 0.3
    block = "transformer.layers.0."
    tensors = {f"{block}0.norm.weight": random(width) + 1, f"{block}0.norm.bias": random(width),
               f"{block}0.fn.to_out.0.weight": random(width, 512), f"{block}0.fn.to_out.0.bias": random(width),
               f"{block}1.norm.weight": random(width) + 1, f"{block}1.norm.bias": random(width),
               f"{block}1.fn.net.0.weight": random(8 * width, width), f"{block}1.fn.net.0.bias": random(8 * width),
               f"{block}1.fn.net.2.weight": random(width, 4 * width), f"{block}1.fn.net.2.bias": random(width)}
    if self_attention:
        tensors[f"{block}0.fn.to_qkv.weight"] = random(3 * 512, width)
    else:
        tensors |= {f"{block}0.norm_latent.weight": random(context) + 1, f"{block}0.norm_latent.bias": random(context),
                    f"{block}1.norm_latent.weight": random(context) + 1, f"{block}1.norm_latent.bias": random(context),
                    f"{block}0.fn.to_q.weight": random(512, width), f"{block}0.fn.to_kv.weight": random(1024, context)}
    dims = [32, 32]
    tensors |= deepsdf_tensors(width, dims, [1], [0, 1], True, 0, generator, prefix="decoder.")
    specs = {"NetworkArch": "models", "CodeLength": LATENT, "NetworkSpecs": {
        "decoder_dims": dims, "cross_atten_num": 1, "self_attn": self_attention, "if_pos_emb": True,
        "if_coord_query": coordinate_query, "pos_emb_freq": frequencies, "dropout": [0, 1], "dropout_prob": 0.2,
        "norm_layers": [0, 1], "latent_in": [1], "weight_norm": True}}
    codes, points = random(2, LATENT) * 3, torch.rand(40, 3, generator=generator) * 2 - 1
    ours = imported_sdf(specs, tensors, codes, points)
    coords = paper_encoding(points, frequencies)
    for shape in range(2):
        latent = codes[shape].expand(40, -1)
        if self_attention:
            x = torch.cat([latent, coords], 1)
            q, k, v = F.linear(layer_norm(x, tensors, f"{block}0.norm"), tensors[f"{block}0.fn.to_qkv.weight"]).chunk(3, -1)
        else:
            x, z = (coords, latent) if coordinate_query else (latent, coords)
            k, v = F.linear(layer_norm(z, tensors, f"{block}0.norm_latent"), tensors[f"{block}0.fn.to_kv.weight"]).chunk(2, -1)
        # one token per point: 8 heads each attend to their single key with weight softmax([s]) = 1
        x = F.linear(v, tensors[f"{block}0.fn.to_out.0.weight"], tensors[f"{block}0.fn.to_out.0.bias"]) + x
        value, gate = F.linear(layer_norm(x, tensors, f"{block}1.norm"), tensors[f"{block}1.fn.net.0.weight"],
                               tensors[f"{block}1.fn.net.0.bias"]).chunk(2, -1)
        x = F.linear(value * F.gelu(gate), tensors[f"{block}1.fn.net.2.weight"], tensors[f"{block}1.fn.net.2.bias"]) + x
        expected = deepsdf_forward(tensors, x, len(dims) + 1, [1], [0, 1], True, False, False, 3, prefix="decoder.")
        assert (ours[shape] - expected[:, 0]).abs().max() < 1e-5
