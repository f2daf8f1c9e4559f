"""Training: loss goes down, resume ends where an uninterrupted run ends, DDP matches one process,
and bad specs, data and checkpoints are refused with messages that name the problem."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from sdfrender.cli import main
from sdfrender_model.checkpoint import CheckpointError, checkpoint_path, load_trained, log_path, read_checkpoint
from sdfrender_model.network import SDFNetwork
from sdfrender_model.samples import SampleError, ShapeSamples
from sdfrender_model.spec import SpecError, load_spec, spec_from_dict
from sdfrender_model.training import TrainingError, train
from tests.tiny_models import TINY_NETWORK, TINY_TRAINING, quiet, spec


def test_short_run_lowers_the_loss_clearly(four_shapes, tmp_path):
    samples, _ = four_shapes
    summary = train(spec(training={"epochs": 40}), samples, tmp_path, quiet())
    losses = [json.loads(line)["loss"] for line in log_path(tmp_path).read_text().splitlines()]
    assert len(losses) == 40 and summary["epoch"] == 40
    assert np.mean(losses[:3]) / np.mean(losses[-3:]) > 2.0, losses
    model, shape_ids, _ = load_trained(tmp_path)
    assert shape_ids == samples.shape_ids and not model.training


def test_resumed_run_ends_where_an_uninterrupted_run_ends(four_shapes, tmp_path):
    samples, _ = four_shapes
    experiment = spec(network={"dropout": 0.2})  # dropout masks must be reproduced too
    train(experiment, samples, tmp_path / "straight", quiet())
    train(experiment, samples, tmp_path / "resumed", quiet(stop_after_epoch=3))
    assert read_checkpoint(tmp_path / "resumed")["epoch"] == 3
    train(experiment, samples, tmp_path / "resumed", quiet(resume=True))
    straight, resumed = read_checkpoint(tmp_path / "straight"), read_checkpoint(tmp_path / "resumed")
    assert resumed["epoch"] == straight["epoch"] == 6
    for name, tensor in straight["model"].items():
        assert torch.equal(tensor, resumed["model"][name]), name
    epochs = [json.loads(line)["epoch"] for line in log_path(tmp_path / "resumed").read_text().splitlines()]
    assert epochs == list(range(1, 7))


def test_two_processes_match_one(four_shapes, tmp_path):
    _, layout = four_shapes
    spec_file = tmp_path / "spec.json"
    # 3 scenes per batch over 4 shapes: batches of 3 and 1 scenes, so the processes get unequal
    # shares and one of them none at all (it joins the gradient average with weight 0).
    spec_file.write_text(json.dumps({"network": TINY_NETWORK, "training": {**TINY_TRAINING, "epochs": 3, "scenes_per_batch": 3}}))
    common = ["-m", "sdfrender", "train", "--spec", str(spec_file), "--data", str(layout.root), "--device", "cpu", "--quiet"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, *common, "--out", str(tmp_path / "one")], check=True, env=env)
    subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                    *common, "--out", str(tmp_path / "two")], check=True, env=env, capture_output=True)
    one, two = read_checkpoint(tmp_path / "one"), read_checkpoint(tmp_path / "two")
    assert two["epoch"] == 3
    assert two["loss"] == pytest.approx(one["loss"], rel=1e-3)
    # Same batches and gradients up to summation order; Adam turns rounding in near-zero gradients
    # into steps of up to lr (1e-3), so weights agree to a couple of learning-rate steps.
    for name, tensor in one["model"].items():
        assert (tensor - two["model"][name]).abs().max() < 2e-3, name


def test_bf16_autocast_trains(four_shapes, tmp_path):
    samples, _ = four_shapes
    summary = train(spec(training={"epochs": 10}), samples, tmp_path, quiet(precision="bf16"))
    first = json.loads(log_path(tmp_path).read_text().splitlines()[0])["loss"]
    assert np.isfinite(summary["loss"]) and summary["loss"] < first


@pytest.mark.parametrize("units", [[], ["AVX-512 BF16"]])
def test_bf16_training_warns_where_the_cpu_computes_no_bf16_natively(four_shapes, tmp_path, monkeypatch, units):
    import warnings

    import sdfrender_model.training

    monkeypatch.setattr(sdfrender_model.training, "bf16_units", lambda: units)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        train(spec(training={"epochs": 1}), four_shapes[0], tmp_path, quiet(precision="bf16"))
    assert any("no bf16 natively" in str(warning.message) for warning in caught) == (not units)


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(four_shapes, tmp_path):
    samples, _ = four_shapes
    experiment = spec()
    train(experiment, samples, tmp_path, quiet(stop_after_epoch=2))
    poisoned = ShapeSamples(samples.shape_ids, [p.clone() for p in samples.positive], samples.negative)
    for positive in poisoned.positive:
        positive[:, 3] = float("nan")
    with pytest.raises(TrainingError, match="loss is nan at epoch 3"):
        train(experiment, poisoned, tmp_path, quiet(resume=True))
    assert read_checkpoint(tmp_path)["epoch"] == 2


def test_checkpoint_of_another_architecture_is_refused(four_shapes, tmp_path):
    samples, _ = four_shapes
    train(spec(), samples, tmp_path, quiet(stop_after_epoch=1))
    with pytest.raises(CheckpointError, match="another architecture.*network.attention"):
        train(spec(network={"attention": "self", "attention_tokens": 4, "attention_width": 32}), samples, tmp_path, quiet(resume=True))
    with pytest.raises(CheckpointError, match="pass --resume"):
        train(spec(), samples, tmp_path, quiet())


def test_resume_without_checkpoint_is_an_error(four_shapes, tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        train(spec(), four_shapes[0], tmp_path, quiet(resume=True))


def test_bad_specs_name_the_key_and_the_allowed_values(tmp_path):
    with pytest.raises(SpecError, match="unknown key 'hiden'; allowed: latent_size, hidden"):
        spec_from_dict({"network": {"hiden": [512]}})
    with pytest.raises(SpecError, match="network.attention: must be one of none, self, cross_coords, cross_latent, single_token"):
        spec_from_dict({"network": {"attention": "cross"}})
    with pytest.raises(SpecError, match="training.samples_per_scene: expected an integer"):
        spec_from_dict({"training": {"samples_per_scene": "many"}})
    with pytest.raises(SpecError, match="unknown section 'optimizer'"):
        spec_from_dict({"optimizer": {}})
    with pytest.raises(SpecError, match="must be wider than the decoder input"):
        SDFNetwork(spec_from_dict({"network": {"latent_size": 64, "hidden": [32, 32], "latent_in": [1]}}).network)
    broken = tmp_path / "broken.json"
    broken.write_text("{")
    with pytest.raises(SpecError, match="not valid JSON"):
        load_spec(broken)


def test_dataset_without_samples_is_refused(four_shapes, tmp_path, capsys):
    _, layout = four_shapes
    with pytest.raises(SampleError, match="no training shapes"):
        ShapeSamples.load([], [])
    data = tmp_path / "data"
    shutil.copytree(layout.root / "splits", data / "splits")
    code = main(["train", "--spec", "deepsdf-cpu", "--data", str(data), "--out", str(tmp_path / "exp"), "--quiet"])
    assert code == 2 and "have no samples); run prepare" in capsys.readouterr().err
    code = main(["train", "--spec", "deepsdf-cpu", "--data", str(data), "--split", "val", "--out", str(tmp_path / "exp")])
    assert code == 2 and "no split 'val'; available: test, train" in capsys.readouterr().err


def test_cli_trains_and_saves_the_spec(four_shapes, tmp_path):
    _, layout = four_shapes
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps({"network": TINY_NETWORK, "training": {**TINY_TRAINING, "epochs": 2}}))
    out = tmp_path / "exp"
    assert main(["train", "--spec", str(spec_file), "--data", str(layout.root), "--out", str(out), "--device", "cpu", "--quiet"]) == 0
    assert json.loads((out / "spec.json").read_text())["network"]["hidden"] == [64, 64, 64, 64]
    assert checkpoint_path(out).is_file() and (out / "logs" / "tensorboard").is_dir()


def test_chunked_batches_train_the_same_model(four_shapes, tmp_path):
    """Gradient accumulation over chunks (DeepSDF's BatchSplit) equals one pass per batch, up to rounding."""
    samples, _ = four_shapes
    experiment = spec(training={"epochs": 2})
    train(experiment, samples, tmp_path / "whole", quiet(chunk_samples=1 << 20))
    train(experiment, samples, tmp_path / "chunked", quiet(chunk_samples=300))
    whole, chunked = read_checkpoint(tmp_path / "whole"), read_checkpoint(tmp_path / "chunked")
    assert chunked["loss"] == pytest.approx(whole["loss"], rel=1e-4)
    for name, tensor in whole["model"].items():
        assert (tensor - chunked["model"][name]).abs().max() < 2e-3, name
