"""Small networks and training settings that the tests build in seconds."""

from __future__ import annotations

import dataclasses

import torch

from sdfrender_model.network import AutoDecoder
from sdfrender_model.spec import NetworkSpec, TrainingSpec, spec_from_dict
from sdfrender_model.training import TrainOptions

SMALL = NetworkSpec(latent_size=32, hidden=(64,) * 4, latent_in=(2,), dropout=0.0, attention_tokens=4,
                    attention_width=32, attention_heads=2, local_hidden=16)
VARIANTS = {
    "deepsdf": {},
    "self": {"attention": "self"},
    "cross_coords": {"attention": "cross_coords"},
    "cross_latent": {"attention": "cross_latent"},
    "single_token": {"attention": "single_token"},
    "pe": {"positional_frequencies": 3},
    "self_pe": {"attention": "self", "positional_frequencies": 3},
    "local": {"local_codes": True, "positional_frequencies": 3},
    "local_self_pe": {"attention": "self", "positional_frequencies": 3, "local_codes": True},
    "paper_self": {"attention": "paper_self", "positional_frequencies": 3},
    "paper_cross_coords": {"attention": "paper_cross_coords", "positional_frequencies": 3},
    "paper_cross_latent": {"attention": "paper_cross_latent", "positional_frequencies": 3},
}


def build(variant: str, shapes: int = 3, **changes) -> AutoDecoder:
    torch.manual_seed(0)
    spec = dataclasses.replace(SMALL, **VARIANTS[variant], **changes)
    model = AutoDecoder.build(spec, TrainingSpec(), shapes)
    if spec.local_codes:  # give the zero-initialised output layer something to do
        with torch.no_grad():
            model.codes.w2.normal_(0, 0.1)
    return model


TINY_NETWORK = {"latent_size": 16, "hidden": [64, 64, 64, 64], "latent_in": [2], "dropout": 0.0}
TINY_TRAINING = {"epochs": 6, "scenes_per_batch": 2, "samples_per_scene": 1024, "lr_step_epochs": 100,
                 "checkpoint_every": 2, "network_lr": 1e-3, "codes_lr": 1e-3}


def spec(network=None, training=None):
    return spec_from_dict({"network": {**TINY_NETWORK, **(network or {})}, "training": {**TINY_TRAINING, **(training or {})}})


def quiet(**options) -> TrainOptions:
    return TrainOptions(device="cpu", progress=False, **options)
