"""Fixtures of the experiment tests: a tiny model trained on the four-shape dataset."""

from __future__ import annotations

import pytest

from sdfrender.experiment.layout import record_dataset
from sdfrender_model.training import train
from tests.tiny_models import quiet, spec


@pytest.fixture(scope="module")
def trained(four_shapes, tmp_path_factory):
    """An experiment (its folder, and the samples it was trained on) of 60 epochs on Spot, Bob, a capsule and a box;
    one per test module, which may write into it."""
    samples, layout = four_shapes
    experiment = tmp_path_factory.mktemp("experiment")
    train(spec(training={"epochs": 60}), samples, experiment, quiet())
    record_dataset(experiment, layout.root, "train")
    return experiment, samples
