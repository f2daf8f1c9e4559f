"""``reconstruct --input views``: a code fitted to Mitsuba's images of the dataset's mesh through the tracer."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import pytest

from sdfrender.cli import main
from sdfrender.demo import install_shipped
from sdfrender.experiment.shipped_default import shipped_experiment


@pytest.fixture(scope="module")
def spot_dataset(shipped_meshes, tmp_path_factory):
    root = tmp_path_factory.mktemp("spot")
    (root / "in" / "cc0").mkdir(parents=True)
    shutil.copy(shipped_meshes / "cc0" / "spot.obj", root / "in" / "cc0" / "spot.obj")
    assert main(["prepare", str(root / "in" / "cc0"), "--out", str(root / "data"), "--samples", "2000",
                 "--test-fraction", "0", "--quiet"]) == 0  # 30k surface samples: the Chamfer of the recovery test
    return root / "data"


def test_a_code_is_fitted_to_views_and_meshed(spot_dataset, tmp_path):
    shipped_experiment()
    experiment = tmp_path / "exp"
    install_shipped(experiment)
    arguments = ["reconstruct", str(experiment), "--data", str(spot_dataset), "--split", "train", "--input", "views",
                 "--views", "2", "--schedule", "16:4,24:2", "--resolution", "32", "--quiet"]
    assert main(arguments) == 0
    split = experiment / "reconstructions" / "train" / "views"
    manifest = json.loads((split / "reconstruct.json").read_text())
    assert manifest["settings"]["input"] == "views" and manifest["settings"]["fit"]["levels"] == [16, 24]
    assert manifest["shapes"]["cc0/spot"]["status"] == "ok" and (split / "meshes" / "cc0" / "spot.ply").is_file()
    import torch

    losses = torch.load(split / "codes" / "cc0" / "spot.pt", weights_only=True)["losses"]
    assert len(losses) == 6 and losses[-1] < losses[0]  # the fit lowers the image loss from the mean code
    assert main(arguments) == 0  # resumed: the finished shape is kept
    # image metrics over the fitting views would flatter the fit: refused; over other views, scored as views
    assert main(["evaluate", str(experiment), "--data", str(spot_dataset), "--split", "train", "--rig", "fitting", "--quiet"]) == 2
    rig = tmp_path / "small.json"
    rig.write_text(json.dumps({"frames": 1, "elevation_deg": 20, "distance": 3.0, "fov_deg": 40, "resolution": 16}))
    assert main(["evaluate", str(experiment), "--data", str(spot_dataset), "--split", "train", "--rig", str(rig), "--quiet"]) == 0
    evaluation = experiment / "eval" / "train" / "views"
    metrics = json.loads((evaluation / "metrics.json").read_text())
    assert metrics["input"] == "views" and metrics["shapes_ok"] == 1 and metrics["images"]["rig"] == str(rig)
    # the fit's record, its images of what it saw and reached, and the report showing them
    summary = manifest["shapes"]["cc0/spot"]["fit_losses"]
    # levels this short average one iteration at each end
    assert summary == {"first": losses[0], "final": losses[-1], "best": min(losses), "best_iteration": losses.index(min(losses)),
                       "levels": [{"resolution": 16, "iterations": 4, "first": losses[0], "final": losses[3]},
                                  {"resolution": 24, "iterations": 2, "first": losses[4], "final": losses[5]}]}
    assert metrics["shapes"]["cc0/spot"]["fit_losses"] == summary
    for view in ("000", "001"):
        for image in ("target", "fitted", "depth_error"):
            assert (split / "fitting_views" / "cc0" / "spot" / f"{view}_{image}.png").is_file()
            assert (evaluation / "renders" / "cc0" / "spot" / "fitting_views" / f"{view}_{image}.png").is_file()
    page = (evaluation / "report.html").read_text()
    assert "fit: target depth" in page and "fitting_views/000_depth_error.png" in page
    assert "fit loss (depth, normal and silhouette terms + code regularization) per iteration" in page
    # the depth term alone, under a tag beside it: the same first rays (one seed) give a smaller first loss
    assert main([*arguments, "--losses", "depth", "--tag", "depth"]) == 0
    depth_only = json.loads((experiment / "reconstructions" / "train" / "views-depth" / "reconstruct.json").read_text())
    weights = {name: depth_only["settings"]["fit"][f"{name}_weight"] for name in ("depth", "normal", "silhouette")}
    assert weights == {"depth": 10.0, "normal": 0.0, "silhouette": 0.0} and depth_only["settings"]["tag"] == "depth"
    assert depth_only["shapes"]["cc0/spot"]["fit_losses"]["first"] < summary["first"]


def fit_spot(spot_dataset, fit, frames: list[int], start_codes=None, term_gradients=None):
    """``fit_views`` of the shipped model to Spot's ``frames`` of the fitting rig, from ``start_codes``
    (default: the mean code), gathering ``term_gradients`` where given; the fitted one-shape model, its
    losses and the trained spec."""
    from sdfrender.data.dataset_layout import DatasetLayout
    from sdfrender.experiment.view_fitting import fit_views, mean_codes, mesh_views
    from sdfrender.render.backend import use_backend
    from sdfrender_model.checkpoint import load_trained

    use_backend("cpu")
    model, _, spec = load_trained(shipped_experiment())
    start = mean_codes(model) if start_codes is None else start_codes(mean_codes(model), spec)
    views = mesh_views(DatasetLayout(spot_dataset).mesh("cc0/spot"), fit.rig, frames)
    fitted, losses = fit_views(model.network, spec.training, start, views, fit, term_gradients=term_gradients)
    return fitted, losses, spec


@pytest.mark.parametrize("bounded", [True, False])
def test_a_view_fits_code_stays_within_the_training_codes_bound(spot_dataset, bounded):
    """A view fit keeps the code within training's code_max_norm, where the training codes lie (and as
    ``evaluate`` reads it); steps of Adam at learning rate 1 from just inside the bound would leave it."""
    from sdfrender.experiment.view_fitting import ViewFitSpec

    def near_the_bound(codes, spec):
        latent = codes["latent.weight"]
        return codes | {"latent.weight": latent * (0.99 * spec.training.code_max_norm / latent.norm())}

    fit = ViewFitSpec(levels=(16,), iterations=(3,), lr=1.0, bounded_code=bounded)
    fitted, _, spec = fit_spot(spot_dataset, fit, [0, 1], near_the_bound)
    bound = spec.training.code_max_norm
    norm = fitted.codes.latent.weight.detach().norm().item()
    assert norm <= bound * (1 + 1e-6) if bounded else norm > 2 * bound, norm


def test_each_levels_learning_rate_falls_on_a_half_cosine_and_starts_again_at_the_next(spot_dataset, monkeypatch):
    """Adam steps at fit.lr at a level's first iteration, fit.lr * fit.lr_floor at its last, half-way between
    at its middle, and at fit.lr again at the next level's first."""
    import torch

    from sdfrender.experiment.view_fitting import ViewFitSpec

    rates, step = [], torch.optim.Adam.step

    def recording_step(optimizer, *args, **kwargs):
        rates.append(optimizer.param_groups[0]["lr"])
        return step(optimizer, *args, **kwargs)

    monkeypatch.setattr(torch.optim.Adam, "step", recording_step)
    fit_spot(spot_dataset, ViewFitSpec(levels=(16, 16), iterations=(3, 5), lr=1e-2, lr_floor=0.1), [0, 1])
    assert rates == pytest.approx([1e-2, 5.5e-3, 1e-3, 1e-2, 1e-2 * (0.1 + 0.9 * (1 + 2 ** -0.5) / 2), 5.5e-3,
                                   1e-2 * (0.1 + 0.9 * (1 - 2 ** -0.5) / 2), 1e-3]), rates


def test_a_fits_trace_marches_at_most_march_steps_a_ray(spot_dataset, monkeypatch):
    """Every iteration's trace runs with the fit's march_steps as its max_steps, fewer than rendering's."""
    import sdfrender.render.sphere_tracer as sphere_tracer
    from sdfrender.experiment.view_fitting import ViewFitSpec

    steps, trace = [], sphere_tracer.trace

    def recording_trace(*args, **kwargs):
        result = trace(*args, **kwargs)
        steps.append(args[4].max_steps)
        return result

    monkeypatch.setattr(sphere_tracer, "trace", recording_trace)
    fit = ViewFitSpec(levels=(16,), iterations=(2,))
    fit_spot(spot_dataset, fit, [0])
    assert steps == [fit.march_steps] * 2 and fit.march_steps < sphere_tracer.TraceSettings().max_steps


def test_a_fit_reports_each_terms_gradient_norm_per_iteration(spot_dataset):
    """term_gradients holds, per iteration, the norm of each weighted term's gradient with respect to the code
    and of the whole loss's: a term left out has none, the first iteration's silhouette norm doubles with its
    weight while the others stay (the same code and rays), and the whole is no longer than its parts."""
    from sdfrender.experiment.view_fitting import ViewFitSpec

    runs = {}
    for weight in (0.0, 1.0, 2.0):
        runs[weight] = {}
        fit_spot(spot_dataset, ViewFitSpec(levels=(16,), iterations=(2,), silhouette_weight=weight), [0, 1], term_gradients=runs[weight])
    assert set(runs[0.0]) == {"code", "depth", "normal", "total"}
    assert set(runs[1.0]) == {"code", "depth", "normal", "silhouette", "total"}
    assert all(len(norms) == 2 for norms in runs[1.0].values())
    assert runs[2.0]["silhouette"][0] == pytest.approx(2 * runs[1.0]["silhouette"][0], rel=1e-9) and runs[1.0]["silhouette"][0] > 0
    for name in ("code", "depth", "normal"):
        assert runs[2.0][name][0] == runs[1.0][name][0] == runs[0.0][name][0]
    for norms in runs.values():
        parts = sum(norms[name][0] for name in norms if name != "total")
        assert 0 < norms["total"][0] <= parts * (1 + 1e-9)


def test_the_fitting_views_fitted_images_are_the_codes_own_trace_of_each_view(spot_dataset):
    """fitted_images traces the views of one size in one wavefront: each view's depth is that view's own trace
    (through the same empty-space grid, at its own size), pixel for pixel, and the learned code of Spot covers
    the pixels its mesh covers."""
    import mitsuba as mi
    import numpy as np

    from sdfrender.data.dataset_layout import DatasetLayout
    from sdfrender.experiment.view_fitting import fitted_images, mesh_views
    from sdfrender.render.backend import use_backend
    from sdfrender.render.evaluators import TorchEvaluator, prepare_for_tracing
    from sdfrender.render.sphere_tracer import TraceSettings, trace
    from sdfrender_model.checkpoint import load_trained
    from sdfrender_model.field import ShapeField
    from sdfrender_model.network import AutoDecoder

    use_backend("cpu")
    model, shape_ids, spec = load_trained(shipped_experiment())
    learned = AutoDecoder.one_shape(model.network, spec.training, model.shape_codes(shape_ids.index("cc0/spot"))).eval()
    views = mesh_views(DatasetLayout(spot_dataset).mesh("cc0/spot"), "fitting", [0, 3, 5])
    targets = views(24)[:2] + views(20)[2:] + views(24)[2:]  # two sizes, as a user's cameras may have
    pairs = fitted_images(learned, targets)
    assert len(pairs) == 4
    evaluator = TorchEvaluator(ShapeField(learned, 0))
    grid = prepare_for_tracing(evaluator)
    for target, (target_image, fitted) in zip(targets, pairs):
        rays = [mi.Vector3f(part.T.float().numpy()) for part in (target.origins, target.directions)]
        alone = trace(*rays, evaluator, target.resolution, TraceSettings(normals=False).for_pixels(target.footprint), grid).image
        assert fitted.depth.shape == target.resolution[::-1]
        np.testing.assert_allclose(fitted.depth, alone.depth, atol=1e-5)
        np.testing.assert_array_equal(target_image.depth, target.depth.numpy().reshape(target.resolution[::-1]).astype(np.float32))
        overlap = (fitted.hit & target_image.hit).sum() / (fitted.hit | target_image.hit).sum()
        assert overlap > 0.9, overlap


def test_losses_name_the_fitted_terms_and_optionally_their_weights():
    """``--losses``: a term named keeps DIST's weight unless it carries its own; the terms not named weigh 0."""
    from sdfrender.experiment.view_fitting import ViewFitSpec, loss_weights

    assert loss_weights("depth,normal,silhouette") == {"depth": 10.0, "normal": 5.0, "silhouette": 1.0}
    fit = ViewFitSpec().with_losses(loss_weights("silhouette=12.5,depth"))
    assert (fit.depth_weight, fit.normal_weight, fit.silhouette_weight) == (10.0, 0.0, 12.5)
    for text in ("depth,depth", "depth,silhouette=0", "normal=-1", "depth=inf", "colour", "depth=", ""):
        assert loss_weights(text) is None, text


def test_bad_view_options_are_refused_before_any_output(tmp_path, capsys):
    experiment = tmp_path / "exp"
    install_shipped(experiment)
    for option, value, named in (("--rig", "no-such-rig", "no-such-rig"), ("--schedule", "16:0", "--schedule"),
                                 ("--views", "0", "--views"), ("--losses", "depth,color", "--losses"),
                                 ("--losses", "depth,depth", "--losses"), ("--losses", "depth,silhouette=0", "--losses"),
                                 ("--losses", "normal=x", "--losses"), ("--losses", "depth=", "--losses"),
                                 ("--losses", "depth=nan", "--losses")):
        status = main(["reconstruct", str(experiment), "--input", "views", "--split", "train", option, value, "--quiet"])
        assert status == 2 and named in capsys.readouterr().err
        assert not (experiment / "reconstructions").exists()


def flipped_gradients(attach):
    """``attach`` whose images keep their values and have their gradients negated."""
    def flipped(*args, **kwargs):
        view = attach(*args, **kwargs)
        return replace(view, **{name: 2 * getattr(view, name).detach() - getattr(view, name)
                                for name in ("depth", "normals", "min_sdf")})
    return flipped


@pytest.fixture(scope="module")
def torus_dataset(tmp_path_factory):
    """The shipped default's generated torus, prepared (30k surface samples: the recovery test's Chamfer)."""
    from sdfrender.data.generated_shapes import write_generated_meshes

    root = tmp_path_factory.mktemp("torus")
    torus, = [path for path in write_generated_meshes(root / "generated") if path.stem == "torus"]
    assert main(["prepare", str(torus), "--out", str(root / "data"), "--samples", "2000", "--test-fraction", "0", "--quiet"]) == 0
    return root / "data"


@pytest.mark.slow
@pytest.mark.parametrize("mutation", [None, "flipped gradients"])
def test_a_training_shape_is_recovered_from_its_views_within_2x_the_learned_codes_chamfer(torus_dataset, mutation, monkeypatch):
    """The torus's 8 fitting views, fitted from the shipped model's mean code with reconstruct's defaults, mesh
    within 2x the Chamfer of the code training learned (both at 128^3); with the gradients' sign flipped the
    fit does not. (Without the silhouette term it still does, 1.28-1.31x: the term's gradient is 0.1-0.4% of the
    whole loss's in this fit, docs/tracer.md. Its own test is tests/render/test_differentiable.py's, which grows
    a too-small sphere and shrinks a too-large one.)"""
    import sdfrender.render.differentiable
    from sdfrender.data.dataset_layout import DatasetLayout
    from sdfrender.data.mesh_loading import TriangleMesh
    from sdfrender.eval.evaluate import mesh_scores
    from sdfrender.experiment.view_fitting import ViewFitSpec, fit_views, mean_codes, mesh_views
    from sdfrender.render.backend import use_backend
    from sdfrender_model.checkpoint import load_trained
    from sdfrender_model.field import ShapeField
    from sdfrender_model.meshing import extract_mesh
    from sdfrender_model.network import AutoDecoder

    use_backend("cpu")
    model, shape_ids, spec = load_trained(shipped_experiment())
    dataset = DatasetLayout(torus_dataset)

    def chamfer(fitted) -> float:
        mesh = extract_mesh(ShapeField(fitted, 0).evaluate, 128)
        if not mesh.ok:
            return float("inf")
        return mesh_scores(TriangleMesh(mesh.vertices.astype(float), mesh.faces), dataset.surface("generated/torus"))["chamfer_deepsdf"]

    learned = chamfer(AutoDecoder.one_shape(model.network, spec.training, model.shape_codes(shape_ids.index("generated/torus"))).eval())
    fit = ViewFitSpec()
    if mutation == "flipped gradients":
        monkeypatch.setattr(sdfrender.render.differentiable, "attach", flipped_gradients(sdfrender.render.differentiable.attach))
    fitted, _ = fit_views(model.network, spec.training, mean_codes(model), mesh_views(dataset.mesh("generated/torus"), fit.rig), fit)
    ratio = chamfer(fitted) / learned
    assert ratio <= 2.0 if mutation is None else ratio > 2.0, (mutation, ratio, learned)
