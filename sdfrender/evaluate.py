"""``sdfrender evaluate``: mesh metrics of a split's reconstructions against the dataset's surface samples.

Writes ``EXP/eval/metrics.json`` (conventions, summary mean and median per
metric over the reconstructed shapes, counts, and one entry per shape,
failures included) and ``EXP/eval/metrics.csv`` (one row per shape).
Conventions: :mod:`sdfrender.mesh_metrics`.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from .atomic_io import atomic_open, write_json
from .mesh_metrics import METRIC_NAMES, mesh_metrics
from .reconstruct import ReconstructError, ReconstructionLayout, experiment_dataset
from .surface_samples import read_surface

CONVENTIONS = {
    "frame": "unit-sphere frame of each ground-truth shape (DeepSDF normalization)",
    "points": "area-weighted samples of the reconstruction vs the dataset's surface samples",
    "chamfer_deepsdf": "mean squared NN distance pred->gt plus gt->pred (a sum), x1000",
    "chamfer_l1": "0.5 * (mean NN distance pred->gt + gt->pred), unit-sphere units",
    "normal_consistency": "0.5 * (mean |n_pred . n_gt(nn)| + gt->pred), 0..1",
    "fscore@t": "harmonic mean of precision (pred within t of gt) and recall (gt within t of pred), t in unit-sphere units",
}


def evaluate(experiment: Path, split: str, data: Path | None = None, points: int = 30000, seed: int = 0) -> dict:
    layout = ReconstructionLayout(Path(experiment), split)
    if not layout.manifest.is_file():
        raise ReconstructError(f"{experiment}: no reconstructions of split {split!r}; run 'sdfrender reconstruct {experiment} --split {split}' first")
    reconstructions = json.loads(layout.manifest.read_text())["shapes"]
    dataset = experiment_dataset(experiment, data)
    shapes = {}
    for shape_id, record in sorted(reconstructions.items()):
        if record["status"] != "ok":
            shapes[shape_id] = {"status": "failed", "error": record.get("error", "")}
            continue
        rng = np.random.default_rng(seed)
        predicted = read_surface(layout.mesh(shape_id), points, rng)
        truth = read_surface(dataset.surface(shape_id), points, rng)
        shapes[shape_id] = {"status": "ok", **mesh_metrics(*predicted, *truth)}
    scored = [entry for entry in shapes.values() if entry["status"] == "ok"]
    summary = {
        name: {"mean": float(np.mean([e[name] for e in scored])), "median": float(np.median([e[name] for e in scored]))}
        for name in METRIC_NAMES
    } if scored else {}
    report = {"split": split, "conventions": CONVENTIONS, "shapes_ok": len(scored),
              "shapes_failed": len(shapes) - len(scored), "summary": summary, "shapes": shapes}
    out = Path(experiment) / "eval"
    write_json(out / "metrics.json", report)
    with atomic_open(out / "metrics.csv", "w") as handle:
        handle.write(_csv(shapes))
    return report


def _csv(shapes: dict) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(["shape_id", "status", *METRIC_NAMES, "error"])
    for shape_id, entry in shapes.items():
        writer.writerow([shape_id, entry["status"], *(entry.get(name, "") for name in METRIC_NAMES), entry.get("error", "")])
    return buffer.getvalue()
