"""report.html: what it shows, offline, and that a missing image is reported by the page itself."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from sdfrender.eval.mesh_metrics import METRIC_NAMES
from sdfrender.eval.report import THUMBNAILS, write_report
from sdfrender.eval.svg_plots import nice_ticks
from sdfrender.render.image_files import write_png
from sdfrender.render.image_metrics import IMAGE_METRIC_NAMES
from tests.browser import ARTIFACTS, load_in_browser


def fake_evaluation(experiment, with_renders=True):
    """An evaluated experiment: two scored shapes (one with renders of view 0), one failure, a training log."""
    names = (*METRIC_NAMES, *IMAGE_METRIC_NAMES)
    shapes = {"cls/a": {"status": "ok", **{name: 0.5 for name in names}},
              "cls/b": {"status": "ok", **{name: 0.25 for name in names}},
              "cls/c": {"status": "failed", "error": "cls/c: no surface found"}}
    metrics = {"split": "test", "conventions": {"chamfer_deepsdf": "x1000"}, "shapes_ok": 2, "shapes_failed": 1,
               "summary": {name: {"mean": 0.375, "median": 0.375} for name in names}, "shapes": shapes,
               "images": {"rig": "evaluation", "evaluator": "torch-bf16"}}
    (experiment / "logs").mkdir(parents=True)
    (experiment / "logs" / "train.jsonl").write_text("".join(json.dumps({"epoch": e, "loss": 1.0 / e}) + "\n" for e in range(1, 50)))
    (experiment / "spec.json").write_text('{"network": {"latent_size": 64}}')
    if with_renders:
        view = experiment / "eval" / "test" / "sdf" / "renders" / "cls" / "a" / "frames" / "000"
        for name, _ in THUMBNAILS:
            write_png(view / f"{name}.png", np.full((8, 8, 3), 128, np.uint8))
    return metrics


def test_the_report_tables_plots_failures_and_provenance(tmp_path):
    metrics = fake_evaluation(tmp_path)
    page = write_report(tmp_path, metrics).read_text()
    assert page.count("<svg") == 1 + 6  # training loss + six metric distributions
    for text in ("chamfer_deepsdf", "x1000, sum of mean squared distances both ways", "cls/c: no surface found",
                 "latent_size", "torch", "mitsuba", "renders/cls/a/turntable.gif", "no renders",
                 "<b>evaluation</b> rig's views", "<b>torch-bf16</b> evaluator"):
        assert text in page, text
    assert len(re.findall(r"<img ", page)) == len(THUMBNAILS)  # only cls/a has renders
    assert "http://" not in page.replace('xmlns="http://www.w3.org/2000/svg"', "") and "https://" not in page


def test_the_page_counts_images_that_do_not_load(tmp_path):
    metrics = fake_evaluation(tmp_path)
    report = write_report(tmp_path, metrics)
    assert 'data-broken-images="0"' in load_in_browser(report, ARTIFACTS / "report_ok.png")
    (tmp_path / "eval" / "test" / "sdf" / "renders" / "cls" / "a" / "frames" / "000" / "depth_error.png").unlink()
    page = load_in_browser(report, ARTIFACTS / "report_broken.png")
    assert 'data-broken-images="1"' in page and f'data-images="{len(THUMBNAILS)}"' in page


def test_nice_ticks_cover_the_range_with_round_steps():
    assert nice_ticks(0.0, 1.0) == pytest.approx([0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    ticks = nice_ticks(0.013, 0.087)
    assert ticks[0] <= 0.013 and ticks[-1] >= 0.087 and len(ticks) <= 7
