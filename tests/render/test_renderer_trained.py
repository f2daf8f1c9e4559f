"""The tracer on the shipped default model: against Mitsuba's render of the model's own mesh, and across evaluators."""

from __future__ import annotations

import numpy as np
import pytest

mi = pytest.importorskip("mitsuba")

from sdfrender.experiment.shipped_default import shipped_experiment  # noqa: E402
from sdfrender.render.backend import use_backend  # noqa: E402
from sdfrender.render.evaluators import EVALUATORS  # noqa: E402
from sdfrender.render.image_metrics import normal_angles_deg, view_metrics  # noqa: E402
from sdfrender.render.mesh_render import mesh_scene, render_mesh  # noqa: E402
from sdfrender.render.rigs import load_rig  # noqa: E402
from sdfrender.render.turntable import ShapeRenderer  # noqa: E402
from sdfrender_model.checkpoint import load_trained  # noqa: E402
from sdfrender_model.field import ShapeField  # noqa: E402
from sdfrender_model.meshing import extract_mesh  # noqa: E402
from tests.geometry import ray_cosines  # noqa: E402
from tests.markers import SLOW_WHERE_BF16_IS_EMULATED  # noqa: E402

SHAPE, FRAMES = "cc0/spot", (0, 9)


@pytest.fixture(scope="module")
def spot():
    use_backend("cpu")
    model, shape_ids, _ = load_trained(shipped_experiment())
    return ShapeField(model, shape_ids.index(SHAPE))


@pytest.fixture(scope="module")
def renders(spot):
    """Per evaluator, the traced views, each evaluator's traced when a test first asks for them."""
    rig = load_rig("turntable")

    class Renders(dict):
        def __missing__(self, name):
            self[name] = [ShapeRenderer(rig, spot, evaluator=name).view(frame).neural for frame in FRAMES]
            return self[name]

    return Renders()


def test_traced_network_matches_mitsuba_render_of_its_own_marching_cubes_mesh(spot, renders):
    mesh = extract_mesh(spot.evaluate, 256)
    shape = mesh_scene((mesh.vertices, mesh.faces), smooth_normals=True)
    rig = load_rig("turntable")
    for frame, traced in zip(FRAMES, renders["torch"]):
        metrics = view_metrics(traced, render_mesh(shape, rig.camera(frame)))
        assert metrics["silhouette_iou"] >= 0.99, metrics
        assert metrics["normal_angle_mean_deg"] < 3.0, metrics
        assert metrics["depth_abs_mean"] < 2e-3, metrics


# coopvec traces these views in about 20 s (Dr.Jit's LLVM matvec); it is compared with the torch module's values
# and gradients in the default run (test_renderer.py), its images here in the slow one
@pytest.mark.parametrize("name", [pytest.param(name, marks={"coopvec": pytest.mark.slow, "torch-bf16": SLOW_WHERE_BF16_IS_EMULATED}.get(name, ()))
                                  for name in EVALUATORS if name != "torch"])
def test_every_evaluator_gives_the_same_images(renders, name):
    for reference, image in zip(renders["torch"], renders[name]):
        assert (reference.hit != image.hit).mean() <= 0.001
        both = reference.hit & image.hit
        # depth within 1e-3 on all but 0.1% of the pixels (the tolerance for hit masks): at grazing
        # angles a sliver thinner than the minimum step can be crossed by one evaluator's samples and not another's
        depth_error = np.abs(reference.depth[both] - image.depth[both])
        assert (depth_error > 1e-3).mean() <= 0.001 and depth_error.max() < 5e-3
        assert np.percentile(normal_angles_deg(reference.normals[both], image.normals[both]), 99) < 0.5


@SLOW_WHERE_BF16_IS_EMULATED
def test_the_bf16_band_covers_the_bf16_error_on_points_it_did_not_measure(spot):
    import torch

    from sdfrender.render.evaluators import make_evaluator
    from sdfrender.render.sphere_tracer import TraceSettings

    assert make_evaluator("torch", spot).march_error == 0.0
    evaluator = make_evaluator("torch-bf16", spot)
    assert evaluator.march_error > 0
    points = torch.rand(200000, 3, generator=torch.Generator().manual_seed(1)) * 2 - 1
    with torch.no_grad():
        fp32 = evaluator.precise_field.in_chunks(points, 4096)
        bf16 = evaluator.march_field.in_chunks(points, 4096)
    near = fp32.abs() < 0.05
    assert near.sum() > 1000
    assert (bf16 - fp32)[near].abs().max() < TraceSettings().band_over_error * evaluator.march_error


def assert_batch_composition_moves_rounding_only(alone_images, views):
    """The same hit masks, normals equal up to fp32 rounding, and depths up to what a rounding of the SDF
    moves them: below 1e-6 over the cosine between ray and normal (a ray meeting the surface at angle a
    moves by df / sin(a) for a change df of the SDF; at the shipped model's most grazing hits, cosines of
    0.006, rounding moved depths by up to 1.3e-5, their product at most 2.4e-7; bench/HISTORY.md)."""
    rig = load_rig("turntable")
    for frame, alone, view in zip(FRAMES, alone_images, views, strict=True):
        assert np.array_equal(alone.hit, view.neural.hit)
        cosine = ray_cosines(rig, frame, alone.normals)
        assert (np.abs(alone.depth - view.neural.depth) * cosine).max() < 1e-6
        assert np.abs(alone.normals - view.neural.normals).max() < 1e-5


def test_frames_traced_together_give_the_images_of_frames_traced_one_by_one(spot, renders):
    together = ShapeRenderer(load_rig("turntable"), spot, evaluator="torch").views(list(FRAMES))
    assert_batch_composition_moves_rounding_only(renders["torch"], together)


def test_normals_taken_in_batches_give_the_images_of_one_pass(spot, renders, monkeypatch):
    from sdfrender.render.sphere_tracer import TraceSettings

    settings = TraceSettings(normal_batch=1000)  # a frame's hits in several passes
    batched = ShapeRenderer(load_rig("turntable"), spot, evaluator="torch", trace_settings=settings).views(list(FRAMES))
    assert all(alone.hit.sum() > 3 * 1000 for alone in renders["torch"])
    assert_batch_composition_moves_rounding_only(renders["torch"], batched)


def test_grouped_inference_in_the_torch_evaluator_changes_no_image(spot, renders):
    """The torch evaluator's fp32 field evaluates each call's points in runs of nearby points through the
    units active in each (sdfrender_model.grouped_inference); traced with the whole field on the same grid, the
    images agree up to the rounding that moves where refinement stops."""
    import torch

    from sdfrender_model.grouped_inference import GroupedDecoder

    rig = load_rig("turntable")
    renderer = ShapeRenderer(rig, spot, evaluator="torch")
    decoder = renderer.evaluator.precise_field.model.network.decoder
    assert isinstance(decoder, GroupedDecoder) and renderer.evaluator.march_field is renderer.evaluator.precise_field
    renderer.evaluator.precise_field = renderer.evaluator.march_field = spot.for_inference(torch.float32)  # the whole field
    for grouped, frame in zip(renders["torch"], FRAMES):
        whole = renderer.view(frame).neural
        assert np.array_equal(whole.hit, grouped.hit)
        assert np.abs(whole.depth - grouped.depth).max() < 1e-4
        assert np.percentile(normal_angles_deg(whole.normals[whole.hit], grouped.normals[whole.hit]), 99.9) < 0.1
    assert decoder.multiply_adds < 0.8 * decoder.dense_multiply_adds


@pytest.mark.parametrize("points, one_thread", [(5, True), (4096, False)])
def test_the_torch_evaluator_runs_small_calls_on_one_thread(spot, monkeypatch, points, one_thread):
    """A call of fewer points than a chunk evaluates on one torch thread (a march's many small calls gain
    nothing from a second); a larger one on every thread; the thread count is restored after each."""
    import mitsuba as mi
    import torch

    from sdfrender.render.evaluators import TorchEvaluator

    monkeypatch.setattr(torch, "get_num_threads", lambda: 2)  # a 2-core machine's count, whatever this one has
    seen = []
    monkeypatch.setattr(torch, "set_num_threads", seen.append)
    evaluator = TorchEvaluator(spot)
    in_chunks = evaluator.precise_field.in_chunks

    def recording(*args):
        seen.append(("evaluated", args[0].shape[0]))
        return in_chunks(*args)

    monkeypatch.setattr(evaluator.precise_field, "in_chunks", recording)
    values = evaluator(mi.Vector3f(np.zeros((3, points), np.float32)))
    assert len(values) == points
    assert seen == ([1, ("evaluated", points), 2] if one_thread else [("evaluated", points)])
