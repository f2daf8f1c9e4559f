"""The AttentionSDF family as one module: encoding -> (attention) -> DeepSDF decoder.

``SDFNetwork`` maps codes at points and the points to SDF values; with
``AutoDecoder`` (network + per-shape codes) the same forward pass serves
training, test-time fitting, meshing and rendering.
"""

from __future__ import annotations

import torch
from torch import nn

from .attention import AttentionConditioner
from .decoder import DeepSDFDecoder
from .encoding import PositionalEncoding
from .local_codes import ShapeCodes
from .paper_attention import PaperTransformer
from .spec import PAPER_ATTENTION_FORMS, NetworkSpec, SpecError, TrainingSpec


class SDFNetwork(nn.Module):
    def __init__(self, spec: NetworkSpec):
        super().__init__()
        self.spec = spec
        self.encoding = PositionalEncoding(spec.positional_frequencies, spec.encoding_order)
        features = self.encoding.output_size
        if spec.attention == "none":
            self.conditioner = None
            decoder_input = spec.latent_size + features
        elif spec.attention in PAPER_ATTENTION_FORMS:  # the decoder reads the transformer's output alone
            self.conditioner = PaperTransformer(spec.attention, spec.latent_size, features, spec.attention_blocks,
                                                spec.attention_heads, spec.attention_width)
            decoder_input = self.conditioner.output_size
        else:
            self.conditioner = AttentionConditioner(
                spec.attention, spec.latent_size, features, spec.attention_tokens, spec.attention_width, spec.attention_heads
            )
            decoder_input = self.conditioner.output_size + features
        for layer in spec.latent_in:
            if spec.hidden[layer - 1] <= decoder_input:
                raise SpecError(
                    f"invalid network.hidden: layer {layer - 1} ({spec.hidden[layer - 1]} wide) must be wider than the "
                    f"decoder input ({decoder_input}) re-joined before layer {layer} (network.latent_in)"
                )
        self.decoder = DeepSDFDecoder(decoder_input, spec.hidden, spec.latent_in, spec.dropout, spec.weight_norm,
                                      spec.layer_norm, features if spec.xyz_in_all else 0, spec.extra_tanh)

    def forward(self, codes: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """codes (B, P or 1, L) and encoded points (B, P, F) -> sdf (B, P); a code of shape (B, 1, L) holds for all P points."""
        return self.decoder(self.decoder_inputs(codes, features))

    def decoder_inputs(self, codes: torch.Tensor, features: torch.Tensor) -> list[torch.Tensor]:
        """The parts of the decoder's input: the (attention-conditioned) codes and the encoded points, or
        the paper code's transformer output alone."""
        if isinstance(self.conditioner, PaperTransformer):
            return [self.conditioner(codes, features)]
        return [codes if self.conditioner is None else self.conditioner(codes, features), features]


class AutoDecoder(nn.Module):
    """A network and the codes of the shapes it decodes (training set, or shapes being fitted)."""

    def __init__(self, network: SDFNetwork, codes: ShapeCodes):
        super().__init__()
        self.network = network
        self.codes = codes

    @classmethod
    def build(cls, network_spec: NetworkSpec, training_spec: TrainingSpec, shape_count: int) -> "AutoDecoder":
        network = SDFNetwork(network_spec)
        return cls(network, new_codes(network, training_spec, shape_count))

    @classmethod
    def one_shape(cls, network: SDFNetwork, training: TrainingSpec, codes: dict | None = None) -> "AutoDecoder":
        """One shape's code (and, for local codes, its MLP) around ``network``, the way fitting,
        reconstruction, rendering and import all hold a shape: fresh codes initialised as ``training``
        says, or ``codes``, a one-shape state (a fitted code file's, or :meth:`shape_codes` of a model)."""
        decoder = cls(network, new_codes(network, training, 1))
        if codes is not None:
            decoder.codes.load_state_dict(codes)
        return decoder

    def shape_codes(self, index: int) -> dict[str, torch.Tensor]:
        """The state of shape ``index``'s code (and local MLP) alone, for :meth:`one_shape`."""
        return {name: value[index:index + 1].clone() for name, value in self.codes.state_dict().items()}

    def forward(self, points: torch.Tensor, shape_index: torch.Tensor) -> torch.Tensor:
        """points (B, P, 3) of shapes shape_index (B,) -> sdf (B, P)."""
        features = self.network.encoding(points)
        return self.network(self.codes(shape_index, features), features)


def new_codes(network: SDFNetwork, training: TrainingSpec, count: int) -> ShapeCodes:
    spec = network.spec
    return ShapeCodes(
        count, spec.latent_size, training.code_init_std, training.code_max_norm,
        local_features=network.encoding.output_size if spec.local_codes else 0, local_hidden=spec.local_hidden,
    )
