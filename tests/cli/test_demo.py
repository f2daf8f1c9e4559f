"""The demo on the shipped default model: every metric present, and the same numbers as when the model was shipped."""

from __future__ import annotations

import json
import re

import pytest

from sdfrender.cli import main
from sdfrender.eval.mesh_metrics import METRIC_NAMES
from sdfrender.experiment.shipped_default import SHIPPED_EXPERIMENT
from sdfrender.render.evaluators import resolve_evaluator
from sdfrender.render.image_metrics import IMAGE_METRIC_NAMES
from tests.browser import ARTIFACTS, load_in_browser

# Tolerances: renders and meshes are deterministic up to thread scheduling in float sums; a change of the
# model, tracer, mesher or Mitsuba set-up moves these by far more.
ABSOLUTE = {"chamfer_deepsdf": 0.02, "depth_abs_mean": 2e-4, "depth_rmse": 3e-4, "normal_angle_mean_deg": 0.1,
            "normal_angle_median_deg": 0.1}
RELATIVE = 0.005


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "--out", str(out), "--quiet"]) == 0
    return out


def test_demo_writes_every_metric_and_every_render(demo):
    report = json.loads((demo / "experiment" / "eval" / "train" / "learned" / "metrics.json").read_text())
    assert report["shapes_failed"] == 0 and report["shapes_ok"] == 7
    assert set(report["summary"]) == set(METRIC_NAMES) | set(IMAGE_METRIC_NAMES)
    assert report["images"] == {"rig": "evaluation", "evaluator": resolve_evaluator("auto")}
    for shape_id, entry in report["shapes"].items():
        renders = demo / "experiment" / "eval" / "train" / "learned" / "renders" / shape_id
        assert (renders / "turntable.gif").is_file()
        for frame in range(8):
            for name in ("neural_depth.exr", "gt_normal.exr", "neural_shaded.png", "normal_error.png"):
                assert (renders / "frames" / f"{frame:03d}" / name).is_file()
        assert entry["silhouette_iou"] > 0.9, (shape_id, entry)


def test_demo_reproduces_the_metrics_recorded_with_the_shipped_model(demo):
    expected = json.loads((SHIPPED_EXPERIMENT / "demo_metrics.json").read_text())
    report = json.loads((demo / "experiment" / "eval" / "train" / "learned" / "metrics.json").read_text())
    for shape_id, metrics in expected.items():
        for name, value in metrics.items():
            got = report["shapes"][shape_id][name]
            tolerance = ABSOLUTE.get(name, RELATIVE * max(abs(value), 1.0))
            assert got == pytest.approx(value, abs=tolerance), (shape_id, name)


def test_a_second_demo_run_reuses_everything(demo):
    render = demo / "experiment" / "eval" / "train" / "learned" / "renders" / "cc0" / "spot" / "render.json"
    stamp = render.stat().st_mtime_ns
    assert main(["demo", "--out", str(demo), "--quiet"]) == 0
    assert render.stat().st_mtime_ns == stamp


def test_the_demo_records_the_empty_space_grid_it_traced_with(demo):
    """render.json names the grid's cost and the error of its values (bf16 where the CPU computes bf16)."""
    from sdfrender_model.field import bf16_units

    render = demo / "experiment" / "eval" / "train" / "learned" / "renders" / "cc0" / "spot" / "render.json"
    grid = json.loads(render.read_text())["empty_space_grid"]
    assert grid["sdf_evaluations"] > 0 and 0 < grid["occupied_fraction"] < 1
    assert (grid["value_error"] > 0) == bool(bf16_units()) and grid["value_error"] < 0.01


def test_the_demo_report_shows_every_image_in_a_browser(demo):
    """Headless Chromium loads report.html offline; its load handler counts broken images; a screenshot is kept."""
    report = demo / "experiment" / "eval" / "train" / "learned" / "report.html"
    page = load_in_browser(report, ARTIFACTS / "demo_report.png")
    images = int(re.search(r'data-images="(\d+)"', page).group(1))
    assert images == 7 * 6, images  # six thumbnails per shape
    assert 'data-broken-images="0"' in page
    assert (ARTIFACTS / "demo_report.png").stat().st_size > 10_000
    assert "chamfer_deepsdf" in page and "training loss" in page and "torch" in page
