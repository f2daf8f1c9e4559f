"""Visual regression: the renders users see, compared with the references in tests/references/.

Cases: analytic SDFs through the neural tracer; the shipped default model
(Spot) through each evaluator, with its image metrics against GT; a small
positional-encoding model (tests/references/pe_model, trained on the shipped
meshes by the command in tests/references/README.md); Mitsuba's GT render of
Spot. A change writes reference, result and amplified differences with an
HTML page into tests/artifacts/regression/<case>/ and prints its path.
``pytest tests/render/test_visual_regression.py --update-references`` rewrites the
references and prints what changed; nothing else writes them.

Mutation tests prove that real changes are caught: 1% weight noise, a lost
positional-encoding frequency, a camera moved by one pixel and a corrupted
reference region each fail the comparison with a diff page.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from sdfrender.eval.image_regression import Tolerance, compare_render_sets, load_render_set, save_render_set, write_diff_page
from sdfrender.eval.regress import render_views
from sdfrender.experiment.shipped_default import SHIPPED_EXPERIMENT
from sdfrender.render.backend import use_backend
from sdfrender.render.evaluators import AnalyticSphere, AnalyticTorus
from sdfrender.render.rigs import Rig, load_rig
from tests.paths import REPO

REFERENCES = REPO / "tests" / "references"
PE_MODEL = REFERENCES / "pe_model"
DIFFS = REPO / "tests" / "artifacts" / "regression"
TOLERANCE = Tolerance()  # repeated runs and 1 or 2 threads give identical images on one CPU (every measure 0)
RIG = load_rig("regression")
COOPVEC_RIG = dataclasses.replace(RIG, frames=2)  # the Dr.Jit-native evaluator is slow on the CPU: two views


@pytest.fixture(scope="module")
def gt_meshes(tmp_path_factory, shipped_meshes):
    """The shipped CC0 meshes normalized as prepare does, as PLY files for Mitsuba."""
    from sdfrender.data.prepare import load_normalized
    from sdfrender.utils.atomic_io import write_ply

    folder = tmp_path_factory.mktemp("gt")
    for name in ("spot", "bob"):
        mesh, _ = load_normalized(shipped_meshes / "cc0" / f"{name}.obj")
        write_ply(folder / f"{name}.ply", mesh.vertices, mesh.faces)
    return folder


def shape_field(experiment: Path, shape_id: str, mutate=None):
    from sdfrender_model.checkpoint import load_trained
    from sdfrender_model.field import ShapeField

    model, shape_ids, _ = load_trained(experiment)
    if mutate is not None:
        mutate(model)
    return ShapeField(model, shape_ids.index(shape_id))


class Renders:
    """Each case rendered once per test session, by name; mutated variants on request."""

    def __init__(self, gt_meshes: Path):
        use_backend("auto")
        self.gt_meshes, self.cache = gt_meshes, {}

    def __call__(self, case: str):
        if case not in self.cache:
            self.cache[case] = self.render(case)
        return self.cache[case]

    def render(self, case: str, rig: Rig | None = None, mutate=None):
        kind, _, evaluator = case.partition(":")
        if kind == "sphere":
            return render_views(rig or RIG, evaluator=AnalyticSphere(0.6))[0]
        if kind == "torus":
            return render_views(rig or RIG, evaluator=AnalyticTorus())[0]
        if kind == "gt-spot":
            return render_views(rig or RIG, gt_mesh=self.gt_meshes / "spot.ply")[1]
        if kind == "default-spot":
            field = shape_field(SHIPPED_EXPERIMENT, "cc0/spot", mutate)
            rig = rig or (COOPVEC_RIG if evaluator == "coopvec" else RIG)
            return render_views(rig, field, self.gt_meshes / "spot.ply", evaluator)[0]
        if kind == "pe-bob":
            return render_views(rig or RIG, shape_field(PE_MODEL, "cc0/bob", mutate), self.gt_meshes / "bob.ply", evaluator)[0]
        raise ValueError(case)


CASES = ["sphere", "torus", "gt-spot", "default-spot:torch", "default-spot:torch-bf16", "default-spot:coopvec",
         "pe-bob:torch"]


@pytest.fixture(scope="module")
def renders(gt_meshes):
    return Renders(gt_meshes)


def reference_folder(case: str) -> Path:
    return REFERENCES / case.replace(":", "-")


def check(case: str, result, reference_path: Path | None = None, diffs: Path = DIFFS):
    """The comparison with the stored reference, and its diff page when it changed."""
    reference_path = reference_path or reference_folder(case)
    if not reference_path.is_dir():
        pytest.fail(f"{reference_path}: no reference; run 'pytest tests/render/test_visual_regression.py --update-references'")
    reference = load_render_set(reference_path)
    comparison = compare_render_sets(case, reference, result, TOLERANCE)
    page = None if comparison.passed else write_diff_page(diffs / case.replace(":", "-"), reference, result, comparison,
                                                           *RIG.depth_range())
    return comparison, page


@pytest.mark.parametrize("case", CASES)
def test_renders_match_their_references(case, renders, request):
    result = renders(case)
    if request.config.getoption("--update-references"):
        if reference_folder(case).is_dir():
            print(compare_render_sets(case, load_render_set(reference_folder(case)), result, TOLERANCE).summary())
        save_render_set(reference_folder(case), result)
        print(f"{case}: reference written to {reference_folder(case)}")
        return
    comparison, page = check(case, result)
    assert comparison.passed, f"{comparison.summary()}\ndiff page: {page}"


@pytest.mark.slow  # several renders; `make test-slow`
def test_one_thread_renders_what_two_threads_render(renders):
    import drjit as dr

    threads = (dr.thread_count(), torch.get_num_threads())
    dr.set_thread_count(1)
    torch.set_num_threads(1)
    try:
        result = renders.render("default-spot:torch")
    finally:
        dr.set_thread_count(threads[0])
        torch.set_num_threads(threads[1])
    comparison, page = check("default-spot:torch", result, diffs=DIFFS / "one-thread")
    assert comparison.passed, f"{comparison.summary()}\ndiff page: {page}"


def test_mitsuba_scalar_and_llvm_variants_agree_on_gt(renders, gt_meshes):
    from sdfrender.eval.image_regression import RenderSet
    from sdfrender.render.mesh_render import render_mesh_in_variant

    scalar = RenderSet([render_mesh_in_variant(gt_meshes / "spot.ply", RIG.sensor_dict(frame), "scalar_rgb")
                        for frame in range(RIG.frames)])
    comparison = compare_render_sets("gt-spot scalar vs llvm", renders("gt-spot"), scalar, TOLERANCE)
    assert comparison.passed, comparison.summary()


@pytest.mark.parametrize("evaluator", ["torch-bf16", "coopvec"])
def test_the_evaluators_agree_with_torch(renders, evaluator):
    other = renders(f"default-spot:{evaluator}")
    torch_views = renders.render("default-spot:torch", rig=COOPVEC_RIG) if evaluator == "coopvec" else \
        renders("default-spot:torch")
    comparison = compare_render_sets(f"{evaluator} vs torch", torch_views, other, dataclasses.replace(TOLERANCE, derived=5e-3))
    assert comparison.passed, comparison.summary()


def expect_caught(case: str, result, name: str, reference_path: Path | None = None):
    comparison, page = check(case, result, reference_path, diffs=DIFFS / "mutations" / name)
    assert not comparison.passed, f"mutation {name} was not caught"
    assert page is not None and page.is_file() and "changed" in page.read_text()
    return comparison


def perturb_weights(model, fraction: float = 0.01) -> None:
    """Add seeded Gaussian noise of ``fraction`` times each network tensor's RMS."""
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for parameter in model.network.parameters():
            scale = parameter.pow(2).mean().sqrt()
            parameter.add_(fraction * scale * torch.randn(parameter.shape, generator=generator))


def test_mutation_weights_perturbed_by_one_percent_is_caught(renders):
    comparison = expect_caught("default-spot:torch", renders.render("default-spot:torch", mutate=perturb_weights),
                               "weights")
    assert any("depth_p99" in view.exceeded for view in comparison.views)
    assert check("default-spot:torch", renders("default-spot:torch"))[0].passed  # reverted


def test_mutation_a_lost_positional_encoding_frequency_is_caught(renders, monkeypatch):
    """L = 3 -> 2 in the encoding code, with the trained weights: the top band's inputs become constants."""
    from sdfrender_model.encoding import PositionalEncoding

    build = PositionalEncoding.__init__

    def two_frequencies(self, frequencies, order="by_coordinate"):
        build(self, frequencies, order)
        if frequencies == 3:
            self.scales[-1] = 0.0  # sin(0) and cos(0): the third frequency carries nothing

    monkeypatch.setattr(PositionalEncoding, "__init__", two_frequencies)
    expect_caught("pe-bob:torch", renders.render("pe-bob:torch"), "pe-frequency")
    monkeypatch.undo()
    assert check("pe-bob:torch", renders.render("pe-bob:torch"))[0].passed


class OnePixelRight(Rig):
    """The rig's cameras moved sideways by one pixel's footprint at the origin: the image shifts by a pixel."""

    def sensor_dict(self, frame: int) -> dict:
        import mitsuba as mi

        sensor = super().sensor_dict(frame)
        origin = np.array(self.origin(frame))
        right = np.cross([0.0, 1.0, 0.0], -origin)
        pixel = 2 * self.distance * math.tan(math.radians(self.fov_deg) / 2) / self.resolution
        offset = pixel * right / np.linalg.norm(right)
        sensor["to_world"] = mi.ScalarTransform4f().look_at(origin=list(origin + offset), target=list(offset), up=[0, 1, 0])
        return sensor


@pytest.mark.slow  # several renders; `make test-slow`
def test_mutation_a_camera_moved_by_one_pixel_is_caught(renders):
    shifted = OnePixelRight(**{field.name: getattr(RIG, field.name) for field in dataclasses.fields(RIG)})
    for case in ("default-spot:torch", "gt-spot", "torus"):
        comparison = expect_caught(case, renders.render(case, rig=shifted), f"camera-{case.replace(':', '-')}")
        assert any("silhouette_xor" in view.exceeded for view in comparison.views)


def test_mutation_a_corrupted_reference_region_is_caught(renders, tmp_path):
    reference = load_render_set(reference_folder("default-spot:torch"))
    corrupted = copy.deepcopy(reference)
    view = corrupted.views[1]
    rows, columns = np.nonzero(view.hit)
    top, left = int(np.median(rows)), int(np.median(columns))
    view.depth[top:top + 8, left:left + 8] += 0.01 * view.hit[top:top + 8, left:left + 8]
    save_render_set(tmp_path / "corrupted", corrupted)
    comparison = expect_caught("default-spot:torch", renders("default-spot:torch"), "corrupted-reference",
                               reference_path=tmp_path / "corrupted")
    assert [view.view for view in comparison.views if view.exceeded] == [1]
    assert check("default-spot:torch", renders("default-spot:torch"))[0].passed


@pytest.mark.slow  # several renders; `make test-slow`
def test_sdfrender_regress_stores_compares_and_catches_perturbed_weights(tmp_path, capsys):
    import shutil

    from sdfrender.cli import main
    from sdfrender_model.checkpoint import checkpoint_path, load_trained

    experiment = tmp_path / "experiment"
    for relative in ("spec.json", "checkpoints/latest.pt"):
        (experiment / relative).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(SHIPPED_EXPERIMENT / relative, experiment / relative)
    command = ["regress", str(experiment), "--shapes", "cc0/spot", "--quiet"]
    assert main(command) == 0
    assert "stored references of 1 shapes" in capsys.readouterr().out
    assert len(load_render_set(experiment / "regress" / "references" / "cc0" / "spot").views) == 4
    assert main(command) == 0
    assert "1 of 1 shapes render as their references" in capsys.readouterr().out

    state = torch.load(checkpoint_path(experiment), weights_only=True)
    model, _, _ = load_trained(experiment)
    perturb_weights(model)
    state["model"] = model.state_dict()
    torch.save(state, checkpoint_path(experiment))
    assert main(command) == 1
    out = capsys.readouterr().out
    page = experiment / "regress" / "changes" / "cc0" / "spot" / "index.html"
    assert "cc0/spot: CHANGED" in out and str(page) in out and page.is_file()

    assert main([*command, "--evaluator", "torch-bf16"]) == 2
    assert "pass the same --evaluator/--rig, or --update" in capsys.readouterr().err
    assert main([*command, "--update"]) == 0
    assert "cc0/spot: CHANGED" in capsys.readouterr().out  # the update says what it changed
    assert main(command) == 0 and not page.exists()
