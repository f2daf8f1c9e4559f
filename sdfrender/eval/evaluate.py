"""``sdfrender evaluate``: mesh and image metrics of a split's reconstructions against the ground truth.

Mesh metrics compare each reconstruction's marching-cubes mesh with the
dataset's surface samples (:mod:`sdfrender.eval.mesh_metrics`). Image metrics
compare the sphere-traced reconstructed SDF with Mitsuba's render of the
dataset's GT mesh over the fixed views of the ``evaluation`` rig
(:mod:`sdfrender.render.image_metrics`); those renders are kept in
``EXP/eval/<split>/<input>/renders/<class>/<id>/``. Writes, per split and
input (what the codes were fitted to), ``EXP/eval/<split>/<input>/metrics.json``
(conventions, summary mean and median per metric over the reconstructed
shapes with their 95% bootstrap intervals, counts, and one entry per shape,
failures included),
``metrics.csv`` (one row per shape) and ``report.html``
(:mod:`sdfrender.eval.report`). A shape whose files are missing or unreadable
fails alone, with its reason; the three outputs are all made before any is
written, so a run that stops leaves the previous complete set. Shards of one
evaluation (``--shard``, torchrun) score their shapes side by side, each into
``shards/<I>-of-<N>/metrics.json``, and :func:`merge_evaluation` writes the
three outputs from them.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from sdfrender.data.surface_samples import read_surface
from sdfrender.eval.mesh_metrics import METRIC_NAMES, mesh_metrics
from sdfrender.eval.report import report_page
from sdfrender.experiment.layout import (
    EvaluationLayout, ReconstructError, ReconstructionLayout, chosen_input, experiment_dataset, read_manifest,
)
from sdfrender.render.image_metrics import IMAGE_METRIC_NAMES
from sdfrender.render.rigs import load_rig
from sdfrender.utils.atomic_io import atomic_open, write_json
from sdfrender.utils.folder_lock import exclusive_folder
from sdfrender.utils.shards import WHOLE, Shard, locked_for, remove_shard_folders, shard_records

CONVENTIONS = {
    "frame": "unit-sphere frame of each ground-truth shape (DeepSDF normalization)",
    "points": "area-weighted samples of the reconstruction vs the dataset's surface samples",
    "chamfer_deepsdf": "mean squared NN distance pred->gt plus gt->pred (a sum), x1000",
    "chamfer_l1": "0.5 * (mean NN distance pred->gt + gt->pred), unit-sphere units",
    "normal_consistency": "0.5 * (mean |n_pred . n_gt(nn)| + gt->pred), 0..1",
    "fscore@t": "harmonic mean of precision (pred within t of gt) and recall (gt within t of pred), t in unit-sphere units",
    "image metrics": "per view of the 'evaluation' rig (pixel-centre rays), then the mean over views: silhouette_iou; on "
                     "pixels hit in both: depth_abs_mean and depth_rmse (ray distance, unit-sphere units), normal angles in "
                     "degrees (mean, median) and the fractions within 11.25/22.5/30 degrees; GT normals are the mesh's "
                     "triangle normals facing the camera",
}


def evaluate(experiment: Path, split: str, data: Path | None = None, points: int = 30000, seed: int = 0,
             images: bool = True, evaluator: str = "torch", rig: str = "evaluation", progress: bool = True,
             input: str | None = None, shard: Shard = WHOLE) -> dict:
    """Score the reconstructions of ``split`` from ``input`` (None: the only input it has); return metrics.json's
    content. A shard (:mod:`sdfrender.utils.shards`) scores its shapes alone, into its shard folder's
    metrics.json (settings and shapes, no summary); :func:`merge_evaluation` makes the outputs of the shards."""
    input = chosen_input(Path(experiment), split, input)
    layout = ReconstructionLayout(Path(experiment), split, input)
    manifest = read_manifest(layout.manifest)
    reconstructions = manifest["shapes"]
    if images and layout.kind == "views" and rig == _fitting_rig(manifest):
        raise ReconstructError(f"{layout.manifest}: the codes were fitted to rig {rig!r}; image metrics over the views "
                               "a fit saw would flatter it: pass another --rig (default: evaluation)")
    dataset = experiment_dataset(experiment, data)
    rig_used = load_rig(rig) if images else None  # a bad rig is refused before any work
    settings = {"points": points, "seed": seed, "images": {"rig": rig, "evaluator": evaluator} if images else None}
    out = EvaluationLayout(Path(experiment), split, input)
    score = (layout, out, dataset, reconstructions, points, seed, evaluator, rig_used, progress)
    with locked_for(shard, out.root, "evaluate") as folder:
        shapes = _score_shapes(shard.take(sorted(reconstructions)), *score)
        if shard.whole:
            report = _write_outputs(layout, out, reconstructions, shapes, settings)
            remove_shard_folders(out.root)  # superseded by this run
            return report
        records = {"split": split, "input": input, "settings": settings, "shapes": shapes}
        write_json(folder / out.metrics.name, records)
        return records


def merge_evaluation(experiment: Path, split: str, input: str) -> dict:
    """The outputs of an evaluation from its shards' records, which must have scored every reconstructed shape
    with the same settings; the shard folders are removed once the outputs are written. Returns metrics.json's content."""
    layout, out = ReconstructionLayout(Path(experiment), split, input), EvaluationLayout(Path(experiment), split, input)
    reconstructions = read_manifest(layout.manifest)["shapes"]
    with exclusive_folder(out.root, "merge"):
        records = shard_records(out.root, out.metrics.name, {"shapes": dict, "settings": dict})
        if not records:
            raise ReconstructError(f"{out.root}: no evaluation shards to merge")
        shapes = {}
        for path, scored in records:
            if scored["settings"] != records[0][1]["settings"]:
                raise ReconstructError(f"{path}: scored with other settings than {records[0][0]}; evaluate the split again")
            shapes.update(scored["shapes"])
        missing = sorted(set(reconstructions) - set(shapes))
        if missing:
            raise ReconstructError(f"{out.root}: its shards scored {len(reconstructions) - len(missing)} of the "
                                   f"{len(reconstructions)} reconstructed shapes ({missing[0]} is in none); run the "
                                   "missing shards, then merge")
        report = _write_outputs(layout, out, reconstructions, dict(sorted(shapes.items())), records[0][1]["settings"])
        remove_shard_folders(out.root)
    return report


def _score_shapes(shape_ids, layout, out, dataset, reconstructions, points, seed, evaluator, rig, progress) -> dict:
    """The metrics of ``shape_ids`` (image metrics over ``rig``, none where it is None), or each one's failure."""
    shapes = {}
    for shape_id in shape_ids:
        record = reconstructions[shape_id]
        if record.get("status") != "ok":
            shapes[shape_id] = {"status": "failed", "error": record.get("error", "")}
            continue
        try:
            shapes[shape_id] = {"status": "ok", **mesh_scores(layout.mesh(shape_id), dataset.surface(shape_id), points, seed)}
        except (OSError, ValueError) as error:  # MeshError, ShapeIdError: this shape alone fails
            shapes[shape_id] = {"status": "failed", "error": f"{shape_id}: {error}"}
    if rig is not None:
        _add_image_metrics(layout, out, dataset, shapes, evaluator, rig, progress)
    return shapes


def _write_outputs(layout: ReconstructionLayout, out: EvaluationLayout, reconstructions: dict, shapes: dict, settings: dict) -> dict:
    """metrics.json, metrics.csv and report.html of the scored ``shapes``; returns metrics.json's content."""
    curves = _add_fits(layout, out, shapes, reconstructions)
    scored = [entry for entry in shapes.values() if entry["status"] == "ok"]
    names = [name for name in (*METRIC_NAMES, *IMAGE_METRIC_NAMES) if scored and name in scored[0]]
    summary = {name: _summary([entry[name] for entry in scored]) for name in names}
    report = {"split": layout.split, "input": layout.input, "conventions": CONVENTIONS, "shapes_ok": len(scored),
              "shapes_failed": len(shapes) - len(scored), "summary": summary, "shapes": shapes}
    if settings["images"]:
        report["images"] = settings["images"]  # what the image metrics were traced with
    page = report_page(layout.experiment, report, curves)  # made first: a failure here leaves the old outputs
    write_json(out.metrics, report)
    with atomic_open(out.table, "w") as handle:
        handle.write(_csv(shapes))
    with atomic_open(out.report, "w") as handle:
        handle.write(page)
    return report


def _fitting_rig(manifest: dict) -> str | None:
    """The rig a view fit's codes were fitted to, as its reconstruct.json records it."""
    settings = manifest.get("settings")
    fit = settings.get("fit") if isinstance(settings, dict) else None
    return fit.get("rig") if isinstance(fit, dict) else None


def _summary(values: list[float]) -> dict:
    """Mean and median of the finite values, each with its 95% bootstrap interval over the shapes
    (:mod:`sdfrender.eval.statistics`; None for one shape)."""
    from sdfrender.eval.statistics import bootstrap_interval

    finite = [value for value in values if value is not None and np.isfinite(value)]
    if not finite:
        return {"mean": None, "median": None, "mean_interval": None, "median_interval": None}
    summary = {"mean": float(np.mean(finite)), "median": float(np.median(finite))}
    for statistic in ("mean", "median"):
        interval = bootstrap_interval(finite, statistic)
        summary[f"{statistic}_interval"] = list(interval) if interval else None
    return summary


def _add_image_metrics(layout: ReconstructionLayout, out: EvaluationLayout, dataset, shapes: dict, evaluator: str, rig,
                       progress: bool) -> None:
    """Render each reconstructed shape (its code of this split) and its GT mesh over the rig; add the image
    metrics, or fail the shape whose code or GT mesh is missing or unreadable. A shape's render is kept
    while its code, the network, the GT, rig and evaluator are the same
    (:func:`~sdfrender.render.turntable.render_turntable` resumes)."""
    from sdfrender.experiment.shapes import reconstructed_field
    from sdfrender.render.turntable import render_turntable
    from sdfrender_model.checkpoint import load_trained

    trained = load_trained(layout.experiment)
    for shape_id, entry in shapes.items():
        if entry["status"] != "ok":
            continue
        code, gt_mesh = layout.code(shape_id), dataset.mesh(shape_id)
        missing = [path for path in (code, gt_mesh) if not path.is_file()]
        if missing:
            shapes[shape_id] = {"status": "failed", "error": f"{shape_id}: {missing[0]} is missing"}
            continue
        try:
            report = render_turntable(rig, out.renders(shape_id), reconstructed_field(trained, code), gt_mesh, evaluator, label=shape_id,
                                      progress=progress)
        except ValueError as error:  # CheckpointError, RenderError: this shape alone fails
            shapes[shape_id] = {"status": "failed", "error": f"{shape_id}: {error}"}
            continue
        entry.update({name: _finite_or_none(value) for name, value in report["image_metrics"].items()})


def mesh_scores(predicted, truth: Path, points: int = 30000, seed: int = 0) -> dict[str, float]:
    """The mesh metrics of a reconstruction (a mesh file or a :class:`~sdfrender.data.mesh_loading.TriangleMesh`)
    against a shape's surface samples (``truth``), ``points`` of each drawn with one seeded generator."""
    from sdfrender.data.sdf_samples import sample_surface

    rng = np.random.default_rng(seed)
    predicted = read_surface(predicted, points, rng) if isinstance(predicted, (str, Path)) else sample_surface(predicted, points, rng)
    return mesh_metrics(*predicted, *read_surface(truth, points, rng))


def _add_fits(layout: ReconstructionLayout, out: EvaluationLayout, shapes: dict, reconstructions: dict) -> dict[str, list[float]]:
    """Each scored shape's fit: its loss summary (and flag, where it has one) from reconstruct.json into its entry, its view fit's images
    (input views) copied beside its renders, so the report's folder holds all it shows; and the loss per
    iteration of every fitted shape, by id."""
    from sdfrender.utils.atomic_io import copy_file, is_temporary
    from sdfrender_model.checkpoint import CheckpointError, load_tensors

    curves = {}
    for shape_id, entry in shapes.items():
        summary = reconstructions[shape_id].get("fit_losses") if entry["status"] == "ok" else None
        if not isinstance(summary, dict):
            continue
        entry["fit_losses"] = summary
        if isinstance(reconstructions[shape_id].get("fit_flag"), str):
            entry["fit_flag"] = reconstructions[shape_id]["fit_flag"]
        try:
            losses = load_tensors(layout.code(shape_id), "fitted code file").get("losses")
        except (CheckpointError, AttributeError):
            losses = None  # the code itself is checked where it is rendered; a curve is not worth a failure
        if isinstance(losses, list) and all(isinstance(loss, float) for loss in losses):
            curves[shape_id] = losses
        views = layout.fitting_views(shape_id)
        for image in sorted(path for path in views.glob("*.png") if not is_temporary(path)) if views.is_dir() else []:
            copy_file(image, out.renders(shape_id) / "fitting_views" / image.name)
    return curves


def _finite_or_none(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def _csv(shapes: dict) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    names = [*METRIC_NAMES, *IMAGE_METRIC_NAMES]
    writer.writerow(["shape_id", "status", *names, "error"])
    for shape_id, entry in shapes.items():
        writer.writerow([shape_id, entry["status"], *("" if entry.get(name) is None else entry[name] for name in names),
                         entry.get("error", "")])
    return buffer.getvalue()
