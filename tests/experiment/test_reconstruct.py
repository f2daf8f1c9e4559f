"""Reconstruction (test-time fitting + meshing) and evaluation of a split, end to end on a tiny model."""

from __future__ import annotations

import csv
import functools
import json
import shutil

import numpy as np
import pytest
import torch
import trimesh

import sdfrender.experiment.reconstruct
import sdfrender_model.meshing
from sdfrender.cli import main
from sdfrender.data.normalization import Normalization
from sdfrender.eval.mesh_metrics import METRIC_NAMES
from sdfrender.experiment.layout import EvaluationLayout, ReconstructionLayout
from sdfrender_model.checkpoint import load_trained
from sdfrender_model.fitting import FitSpec, fit_shape, surface_point_samples
from sdfrender_model.network import SDFNetwork
from sdfrender_model.spec import spec_from_dict

FAST = ["--iterations", "40", "--resolution", "32", "--quiet", "--split", "train"]


def test_fitting_a_code_lowers_the_loss_and_leaves_the_network_alone(trained):
    experiment, samples = trained
    network_model, _, experiment_spec = load_trained(experiment)
    before = {name: value.clone() for name, value in network_model.network.state_dict().items()}
    fitted, losses = fit_shape(network_model.network, experiment_spec.training, samples.positive[0], samples.negative[0],
                               FitSpec(iterations=200, lr_drop_at=150, samples=4000))
    # The tiny model leaves little for a code to explain (loss 0.035 -> 0.031); a broken fit stays flat.
    assert np.mean(losses[-10:]) < 0.95 * np.mean(losses[:10]), losses[::20]
    assert all(torch.equal(before[name], value) for name, value in network_model.network.state_dict().items())


def test_point_cloud_samples_straddle_the_surface():
    points, normals = torch.zeros(5, 3), torch.tensor([[0.0, 0.0, 1.0]]).repeat(5, 1)
    positive, negative = surface_point_samples(points, normals, offset=0.01)
    assert (positive[:, 3] >= 0).all() and (negative[:, 3] < 0).all()
    assert torch.allclose(negative[:, 2], torch.full((5,), -0.01))


def test_reconstruct_and_evaluate_a_split(trained, capsys):
    experiment, samples = trained
    assert main(["reconstruct", str(experiment), *FAST]) == 0
    layout = ReconstructionLayout(experiment, "train", "sdf")
    manifest = json.loads(layout.manifest.read_text())
    assert sorted(manifest["shapes"]) == samples.shape_ids
    for shape_id, record in manifest["shapes"].items():
        assert record["status"] == "ok" and layout.mesh(shape_id).is_file() and layout.code(shape_id).is_file()
    stamp = layout.mesh(samples.shape_ids[0]).stat().st_mtime_ns
    assert main(["reconstruct", str(experiment), *FAST]) == 0  # resumes: nothing to redo
    assert layout.mesh(samples.shape_ids[0]).stat().st_mtime_ns == stamp

    assert main(["evaluate", str(experiment), "--split", "train", "--no-images"]) == 0
    report = json.loads((experiment / "eval" / "train" / "sdf" / "metrics.json").read_text())
    assert report["shapes_ok"] == 4 and set(report["summary"]) == set(METRIC_NAMES)
    assert all(set(values) == {"mean", "median", "mean_interval", "median_interval"} for values in report["summary"].values())
    for name, values in report["summary"].items():  # the intervals over the 4 shapes hold their statistic
        for statistic in ("mean", "median"):
            low, high = values[f"{statistic}_interval"]
            assert low <= values[statistic] <= high, (name, statistic)
    assert "x1000" in report["conventions"]["chamfer_deepsdf"] and "images" not in report
    rows = list(csv.DictReader((experiment / "eval" / "train" / "sdf" / "metrics.csv").open()))
    assert len(rows) == 4 and float(rows[0]["chamfer_deepsdf"]) >= 0



def test_reconstruct_in_batches_fits_as_one_shape_at_a_time(trained, tmp_path):
    """--batch 3 over the 4 shapes (a batch of 3, then one of 1): each shape's code and losses are its
    unbatched fit's up to rounding, and the manifest says which shapes shared a batch."""
    experiment, samples = trained
    copy = copy_trained(experiment, tmp_path / "exp")
    assert main(["reconstruct", str(copy), *FAST]) == 0
    assert main(["reconstruct", str(copy), *FAST, "--batch", "3", "--tag", "batched"]) == 0
    alone, batched = ReconstructionLayout(copy, "train", "sdf"), ReconstructionLayout(copy, "train", "sdf-batched")
    records = json.loads(batched.manifest.read_text())["shapes"]
    assert [records[shape_id].get("fit_batch") for shape_id in samples.shape_ids] == [3, 3, 3, None]
    assert all(record["status"] == "ok" and batched.mesh(shape_id).is_file() for shape_id, record in records.items())
    for shape_id in samples.shape_ids:
        one, many = (torch.load(layout.code(shape_id), weights_only=True) for layout in (alone, batched))
        assert many["losses"] == pytest.approx(one["losses"], rel=1e-4, abs=1e-6), shape_id
        for name, value in one["codes"].items():
            torch.testing.assert_close(many["codes"][name], value, rtol=1e-4, atol=1e-6)


def copy_trained(experiment, destination):
    shutil.copytree(experiment, destination, ignore=shutil.ignore_patterns("reconstructions", "eval"))
    return destination


def test_reconstruct_from_points_and_in_the_original_frame(trained, four_shapes, tmp_path):
    experiment, samples = trained
    copy = copy_trained(experiment, tmp_path / "exp")
    assert main(["reconstruct", str(copy), *FAST, "--input", "points", "--original-frame"]) == 0
    layout = ReconstructionLayout(copy, "train", "points")
    shape_id = samples.shape_ids[0]
    normalized = trimesh.load(layout.mesh(shape_id), process=False).vertices
    original = trimesh.load(layout.mesh(shape_id, True), process=False).vertices
    normalization = Normalization.from_npz(np.load(four_shapes[1].normalization(shape_id)))
    np.testing.assert_allclose(original, normalization.invert(normalized), atol=1e-5)


def test_a_shape_without_surface_is_recorded_and_others_go_on(trained, tmp_path, monkeypatch, capsys):
    experiment, samples = trained
    real = sdfrender_model.meshing.extract_mesh
    calls = []

    def second_is_empty(sdf, resolution=256, **kwargs):
        calls.append(1)
        return real(lambda p: np.full(len(p), 0.5, np.float32) if len(calls) == 2 else sdf(p), resolution, **kwargs)

    monkeypatch.setattr(sdfrender_model.meshing, "extract_mesh", second_is_empty)
    out = copy_trained(experiment, tmp_path / "exp")
    assert main(["reconstruct", str(out), *FAST]) == 1
    assert "no surface found" in capsys.readouterr().err
    manifest = json.loads(ReconstructionLayout(out, "train", "sdf").manifest.read_text())["shapes"]
    assert manifest[samples.shape_ids[1]]["status"] == "failed" and sum(r["status"] == "ok" for r in manifest.values()) == 3
    assert main(["evaluate", str(out), "--split", "train", "--no-images"]) == 1  # exit 1: a shape failed
    assert json.loads((out / "eval" / "train" / "sdf" / "metrics.json").read_text())["shapes_failed"] == 1


def test_reconstructions_of_a_split_from_different_inputs_sit_side_by_side(trained, tmp_path, capsys):
    experiment, samples = trained
    copy = copy_trained(experiment, tmp_path / "exp")
    assert main(["reconstruct", str(copy), *FAST, "--iterations", "5"]) == 0  # the folders are tested, not the fit
    assert main(["reconstruct", str(copy), "--split", "train", "--input", "learned", "--resolution", "32", "--quiet"]) == 0
    # the same input with other settings, under a tag
    assert main(["reconstruct", str(copy), *FAST, "--iterations", "3", "--tag", "short"]) == 0
    names = ("sdf", "learned", "sdf-short")
    sdf, learned, short = (ReconstructionLayout(copy, "train", name) for name in names)
    assert all(layout.mesh(shape_id).is_file() for layout in (sdf, learned, short) for shape_id in samples.shape_ids)
    assert json.loads(sdf.manifest.read_text())["settings"]["input"] == "sdf"
    assert json.loads(learned.manifest.read_text())["settings"]["input"] == "learned"
    assert {key: json.loads(short.manifest.read_text())["settings"][key] for key in ("input", "tag")} == {"input": "sdf", "tag": "short"}
    assert json.loads(short.manifest.read_text())["settings"]["fit"]["iterations"] == 3
    fits = [*json.loads(sdf.manifest.read_text())["shapes"].values(), *json.loads(short.manifest.read_text())["shapes"].values()]
    assert all("fit_flag" not in record for record in fits), fits
    assert main(["evaluate", str(copy), "--split", "train", "--no-images", "--quiet"]) == 2  # which one?
    assert "split 'train' has reconstructions from sdf, sdf-short, learned; pass --input" in capsys.readouterr().err
    for name in names:
        assert main(["evaluate", str(copy), "--split", "train", "--input", name, "--no-images", "--quiet"]) == 0
        assert json.loads(EvaluationLayout(copy, "train", name).metrics.read_text())["input"] == name
    learned_page = EvaluationLayout(copy, "train", "learned").report.read_text()
    assert "codes fitted to <b>learned</b>" in learned_page and "per iteration" not in learned_page  # nothing fitted
    assert "fit loss (clamped L1 + code regularization) per iteration" in EvaluationLayout(copy, "train", "sdf").report.read_text()
    assert "the dataset&#x27;s SDF samples (tag short)" in EvaluationLayout(copy, "train", "sdf-short").report.read_text()
    assert main(["compare", str(copy), "--split", "train", "--out", str(tmp_path / "compare")]) == 0
    assert [row["input"] for row in csv.DictReader((tmp_path / "compare" / "compare.csv").open())] == ["sdf", "sdf-short", "learned"]
    assert main(["compare", str(copy), "--split", "train", "--input", "sdf-short", "--out", str(tmp_path / "short")]) == 0
    assert [row["input"] for row in csv.DictReader((tmp_path / "short" / "compare.csv").open())] == ["sdf-short"]


@pytest.mark.parametrize("command", [["reconstruct", "--tag", "../up"], ["reconstruct", "--tag", "Views"], ["reconstruct", "--tag", ""],
                                     ["evaluate", "--input", "views-"], ["evaluate", "--input", "meshes"],
                                     ["compare", "--input", "sdf-a/b"], ["reconstruct", "--input", "views", "--batch", "2"],
                                     ["reconstruct", "--input", "points", "--free-space", "0.3"],
                                     ["reconstruct", "--batch", "0"]])
def test_bad_tags_and_inputs_are_refused_in_one_line(trained, tmp_path, command, capsys):
    experiment, _ = trained
    copy = copy_trained(experiment, tmp_path / "exp")
    assert main([command[0], str(copy), *command[1:]]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and ("tag" in err or "input" in err or "--batch" in err or "--free-space" in err), err
    assert not (copy / "reconstructions").exists() and not (copy / "eval").exists()


def test_reconstructions_in_the_layout_without_input_folders_are_named_with_what_to_move(trained, tmp_path, capsys):
    experiment, _ = trained
    copy = copy_trained(experiment, tmp_path / "exp")
    (copy / "reconstructions" / "train").mkdir(parents=True)
    (copy / "reconstructions" / "train" / "reconstruct.json").write_text('{"settings": {"input": "sdf"}, "shapes": {}}')
    for command in (["reconstruct", str(copy), *FAST], ["evaluate", str(copy), "--split", "train", "--no-images", "--quiet"]):
        assert main(command) == 2
        err = capsys.readouterr().err
        assert "layout without input folders; move its codes/" in err and len(err.strip().splitlines()) == 1


def test_evaluate_runs_reconstruct_with_its_defaults_when_a_split_has_none(trained, monkeypatch, capsys):
    experiment, _ = trained
    calls = []
    monkeypatch.setattr(sdfrender.experiment.reconstruct, "reconstruct", lambda *args, **kwargs: calls.append(args) or {"settings": {"input": args[3]}, "shapes": {}})
    assert main(["evaluate", str(experiment), "--split", "test", "--quiet"]) == 2
    (split, data, source, resolution, fit), = [call[1:6] for call in calls]
    assert (split, data, source, resolution, fit.iterations, fit.samples) == ("test", None, "sdf", 256, 800, 8000)
    err = capsys.readouterr().err
    assert "no reconstructions of split 'test' yet; running 'sdfrender reconstruct'" in err
    assert "no reconstructions of split 'test'; run 'sdfrender reconstruct" in err  # the stand-in wrote none


def test_clear_errors_for_missing_pieces(trained, tmp_path, capsys):
    experiment, _ = trained
    assert main(["reconstruct", str(experiment), "--split", "val", "--quiet"]) == 2
    assert "no split 'val'" in capsys.readouterr().err
    assert main(["reconstruct", str(tmp_path), "--quiet"]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    assert main(["evaluate", str(tmp_path), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "no checkpoint" in err and "running 'sdfrender reconstruct'" not in err  # not offered for no experiment


def test_fitting_a_local_variant_fits_its_mlp_too():
    local = spec_from_dict({"network": {"latent_size": 16, "hidden": [64, 64], "latent_in": [1], "dropout": 0.0,
                                        "attention": "self", "attention_tokens": 4, "attention_width": 16,
                                        "attention_heads": 2, "positional_frequencies": 3, "local_codes": True,
                                        "local_hidden": 8}})
    torch.manual_seed(0)
    network = SDFNetwork(local.network)
    points = torch.rand(4000, 3) * 2 - 1
    rows = torch.cat([points, (points.norm(dim=1) - 0.5)[:, None]], dim=1)
    fitted, losses = fit_shape(network, local.training, rows[rows[:, 3] > 0], rows[rows[:, 3] <= 0],
                               FitSpec(iterations=30, samples=1000))
    assert fitted.codes.local and fitted.codes.w2.abs().sum() > 0  # the shape's MLP moved off its zero start
    assert np.mean(losses[-5:]) < np.mean(losses[:5])


def test_a_diverging_fit_is_flagged_and_a_good_one_is_not(trained, tmp_path, monkeypatch, capsys):
    """A fit that climbs its loss (Adam maximizing it) ends far above its first loss: flagged in reconstruct.json,
    on stderr, in metrics.json and the report. (Fits that are fine are not flagged: the side-by-side test.)"""
    experiment, _ = trained
    copy = copy_trained(experiment, tmp_path / "exp")
    monkeypatch.setattr(torch.optim, "Adam", functools.partial(torch.optim.Adam, maximize=True))
    assert main(["reconstruct", str(copy), *FAST, "--iterations", "20", "--lr", "0.01", "--tag", "wild"]) == 0
    wild = json.loads(ReconstructionLayout(copy, "train", "sdf-wild").manifest.read_text())["shapes"]
    assert all(record["fit_flag"].startswith("diverged: final loss") for record in wild.values()), wild
    assert "warning: " in capsys.readouterr().err
    assert main(["evaluate", str(copy), "--split", "train", "--input", "sdf-wild", "--no-images", "--quiet"]) == 0
    metrics = json.loads(EvaluationLayout(copy, "train", "sdf-wild").metrics.read_text())
    assert {shape_id: entry["fit_flag"] for shape_id, entry in metrics["shapes"].items()} == \
        {shape_id: record["fit_flag"] for shape_id, record in wild.items()}
    assert "<h2>Flagged fits</h2>" in EvaluationLayout(copy, "train", "sdf-wild").report.read_text()


def test_a_fit_ending_far_above_the_training_loss_is_flagged():
    from sdfrender.experiment.fit_diagnostics import TRAINING_LOSS_RATIO, fit_flag

    summary = {"first": 0.5, "final": 0.04, "best": 0.04, "best_iteration": 9}
    assert "4.0x training's final loss 0.01" in fit_flag(summary, "sdf", 0.01)
    assert fit_flag(summary, "sdf", 0.04 / TRAINING_LOSS_RATIO * 1.01) is None  # within the ratio
    assert fit_flag(summary, "views", 0.01) is None  # an image loss is not training's loss
    assert fit_flag(summary, "sdf", None) is None  # no training log (an import)
    assert fit_flag({**summary, "final": 0.6}, "views", None) is None  # a little above the first: a noisy batch
    assert fit_flag({**summary, "final": 0.7}, "views", None).startswith("diverged: final loss 0.7 is 1.40x the first")
    assert fit_flag({**summary, "final": float("nan")}, "views", None) == "final loss nan is not finite"
    assert fit_flag(None, "learned", 0.01) is None


def test_a_view_fit_level_whose_loss_rises_is_flagged():
    """Each level's loss is summarized by the means of its first and last iterations (10, or a quarter of a
    shorter level); a level of at least LEVEL_JUDGED_ITERATIONS ending above LEVEL_RISE_RATIO times its start
    is flagged, though the whole fit ends below its first loss."""
    from sdfrender.experiment.fit_diagnostics import LEVEL_JUDGED_ITERATIONS, LEVEL_RISE_RATIO, fit_flag
    from sdfrender.experiment.view_fitting import loss_summary

    falling = [1.0 - 0.01 * i for i in range(40)]
    rising = [0.1 * (1 + 0.2 * i) for i in range(20)]  # 0.1 to 0.48: its first 5 average 0.14, its last 5 0.44
    summary = loss_summary(falling + rising, [(32, 40), (64, 20)])
    assert summary["levels"] == [
        {"resolution": 32, "iterations": 40, "first": pytest.approx(0.955), "final": pytest.approx(0.655)},
        {"resolution": 64, "iterations": 20, "first": pytest.approx(0.14), "final": pytest.approx(0.44)}]
    assert summary["final"] < summary["first"]
    assert fit_flag(summary, "views", None).startswith("diverged at 64^2: the level's loss rose from 0.14 to 0.44, 3.14x")
    slower = loss_summary(falling + [0.14 / LEVEL_RISE_RATIO * 1.01] * 5 + [0.14] * 15, [(32, 40), (64, 20)])
    assert fit_flag(slower, "views", None) is None  # risen within the ratio
    assert fit_flag(loss_summary(falling + rising), "views", None) is None  # without its levels: the whole fit fell
    short = loss_summary(falling + rising[::2], [(32, 40), (64, 10)])  # 0.1 to 0.46 in fewer iterations than judged
    assert LEVEL_JUDGED_ITERATIONS > 10 and short["levels"][1]["final"] > LEVEL_RISE_RATIO * short["levels"][1]["first"]
    assert fit_flag(short, "views", None) is None
