"""``EXP/eval/<split>/<input>/report.html``: the evaluation of one split's reconstructions from one input as a page to look at.

A summary table (mean and median of every metric with their 95% intervals,
its unit and direction), plots (training loss, fit losses, per-shape metric distributions), one row
per shape with GT and neural thumbnails (shaded, normals, depth and normal
error maps) of the first evaluation view and links to its turntable and
frames, flagged fits, failures, the conventions, the spec and the software versions.

The page references only files inside ``EXP/eval/`` (relative links) and
inlines its plots as SVG, so the folder opens offline and can be copied
whole. A load handler counts images that failed to load; it shows a banner
and sets ``data-broken-images`` on ``<body>`` (the browser test reads it).
"""

from __future__ import annotations

import json
import platform
from datetime import datetime, timezone
from html import escape
from importlib import metadata
from pathlib import Path
from urllib.parse import quote

from sdfrender.eval.metric_info import METRICS
from sdfrender.eval.statistics import RESAMPLES
from sdfrender.eval.svg_plots import line_chart, strip_chart
from sdfrender.experiment.layout import EvaluationLayout, ExperimentLayout, input_description, input_kind
from sdfrender.render.turntable import DEPTH_ERROR_SCALE, NORMAL_ERROR_SCALE_DEG
from sdfrender.utils.atomic_io import atomic_open

FITTING_THUMBNAILS = (("target", "fit: target depth"), ("fitted", "fit: fitted depth"), ("depth_error", "fit: depth error"))
FIT_LOSSES = {"sdf": "fit loss (clamped L1 + code regularization)", "points": "fit loss (clamped L1 + code regularization)",
              "views": "fit loss (depth, normal and silhouette terms + code regularization)"}
THUMBNAILS = (("gt_shaded", "GT shaded"), ("neural_shaded", "neural shaded"), ("gt_normal", "GT normals"),
              ("neural_normal", "neural normals"), ("depth_error", "depth error"), ("normal_error", "normal error"))
ROW_METRICS = ("chamfer_deepsdf", "fscore@0.01", "normal_consistency", "silhouette_iou", "depth_abs_mean",
               "normal_angle_mean_deg")
DISTRIBUTIONS = ROW_METRICS
PACKAGES = ("sdfrender", "torch", "drjit", "mitsuba", "numpy", "trimesh", "scikit-image", "OpenEXR")

STYLE = """
body { font-family: system-ui, sans-serif; margin: 24px; color: #222; max-width: 1500px; }
table { border-collapse: collapse; margin: 8px 0 20px; }
th, td { border-bottom: 1px solid #ddd; padding: 4px 8px; text-align: right; vertical-align: middle; }
th { background: #f3f3f3; } td.text, th.text { text-align: left; }
.plots { display: flex; flex-wrap: wrap; gap: 12px; }
.shape img { width: 128px; height: 128px; image-rendering: pixelated; display: block; }
figure { margin: 0; text-align: center; font-size: 11px; }
.thumbs { display: flex; gap: 4px; }
#broken { display: none; background: #fdd; border: 1px solid #c00; padding: 8px; }
pre { background: #f7f7f7; padding: 8px; font-size: 12px; max-height: 320px; overflow: auto; }
.note { color: #555; font-size: 13px; }
"""

SCRIPT = """
window.addEventListener('load', function () {
  var images = Array.prototype.slice.call(document.images);
  var broken = images.filter(function (image) { return !image.complete || image.naturalWidth === 0; });
  document.body.setAttribute('data-images', images.length);
  document.body.setAttribute('data-broken-images', broken.length);
  if (broken.length) {
    var banner = document.getElementById('broken');
    banner.textContent = broken.length + ' of ' + images.length + ' images did not load (was the eval folder moved without renders/?)';
    banner.style.display = 'block';
  }
});
"""


def write_report(experiment: Path, metrics: dict) -> Path:
    """Write ``EXP/eval/<split>/<input>/report.html`` from ``metrics`` (evaluate's metrics.json document);
    return its path."""
    out = evaluation_of(Path(experiment), metrics).report
    page = report_page(experiment, metrics)
    with atomic_open(out, "w") as handle:
        handle.write(page)
    return out


def report_page(experiment: Path, metrics: dict, fit_curves: dict[str, list[float]] | None = None) -> str:
    """The HTML of ``EXP/eval/<split>/<input>/report.html`` for ``metrics`` (evaluate's metrics.json document)
    and ``fit_curves``, each fitted shape's loss per iteration."""
    experiment = Path(experiment)
    out = evaluation_of(experiment, metrics).report
    sections = [
        _header(experiment, metrics),
        _summary_table(metrics),
        _plots(experiment, metrics, fit_curves or {}),
        _shape_rows(out.parent, metrics),
        _flagged_fits(metrics),
        _failures(metrics),
        _conventions(metrics),
        _provenance(experiment),
    ]
    page = ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>sdfrender report: {escape(experiment.name)}</title><style>{STYLE}</style>"
            f"<script>{SCRIPT}</script></head>\n<body>\n<div id=\"broken\"></div>\n"
            + "\n".join(section for section in sections if section) + "\n</body></html>\n")
    return page


def evaluation_of(experiment: Path, metrics: dict) -> EvaluationLayout:
    """The folder of the evaluation that ``metrics`` (a metrics.json document) describes."""
    return EvaluationLayout(experiment, metrics["split"], metrics.get("input", "sdf"))


def _number(value) -> str:
    return "&ndash;" if value is None else f"{value:.4g}"


def _header(experiment: Path, metrics: dict) -> str:
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return (f"<h1>sdfrender evaluation: {escape(experiment.name)}</h1>"
            f"<p class=\"note\">split <b>{escape(metrics['split'])}</b>, codes fitted to <b>{escape(metrics.get('input', 'sdf'))}</b>"
            f" ({escape(input_description(metrics.get('input', 'sdf')))}): {metrics['shapes_ok']} shapes evaluated, "
            f"{metrics['shapes_failed']} failed. Experiment folder <code>{escape(str(experiment))}</code>; written {stamp}. "
            "Numbers are in <code>metrics.json</code> and <code>metrics.csv</code> beside this page."
            + _image_provenance(metrics) + "</p>" + _import_notes(experiment))


def _import_notes(experiment: Path) -> str:
    """Where an imported experiment came from and what its import changed (``import.json``), as a paragraph."""
    record = ExperimentLayout(experiment).import_record
    try:
        imported = json.loads(record.read_text()) if record.is_file() else None
    except (OSError, ValueError):
        imported = None
    if not isinstance(imported, dict):
        return ""
    notes = "".join(f"<li>{escape(str(note))}</li>" for note in imported.get("notes", []))
    return (f"<p class=\"note\">Imported from a <b>{escape(str(imported.get('architecture')))}</b> experiment "
            f"(<code>{escape(str(imported.get('source')))}</code>, epoch {escape(str(imported.get('epoch')))}) by "
            f"<code>sdfrender import</code>.</p>" + (f"<ul class=\"note\">{notes}</ul>" if notes else ""))


def _image_provenance(metrics: dict) -> str:
    """Which rig and evaluator the image metrics come from, as a sentence (empty without images)."""
    if "images" not in metrics:
        return ""
    images = metrics["images"]
    return (f" Image metrics over the <b>{escape(images['rig'])}</b> rig's views, the neural SDF sphere-traced with "
            f"the <b>{escape(images['evaluator'])}</b> evaluator.")


def _summary_table(metrics: dict) -> str:
    rows = [f"<tr><td class=\"text\">{escape(name)} {METRICS[name].arrow}</td><td>{_number(values['mean'])}</td>"
            f"<td>{_interval(values.get('mean_interval'))}</td><td>{_number(values['median'])}</td>"
            f"<td>{_interval(values.get('median_interval'))}</td><td class=\"text\">{escape(METRICS[name].unit)}</td></tr>"
            for name, values in metrics["summary"].items()]
    return ("<h2>Summary</h2><table><tr><th class=\"text\">metric</th><th>mean</th><th>95% interval</th><th>median</th>"
            "<th>95% interval</th><th class=\"text\">unit</th></tr>" + "".join(rows) + "</table>"
            "<p class=\"note\">\u2191 higher is better, \u2193 lower is better; over the shapes evaluated "
            f"(failures excluded); intervals: 95% percentile bootstrap over the shapes ({RESAMPLES} resamples), where "
            "there are at least 2. Conventions below.</p>")


def _interval(interval) -> str:
    return "&ndash;" if not interval else f"{interval[0]:.4g} &ndash; {interval[1]:.4g}"


def _plots(experiment: Path, metrics: dict, fit_curves: dict[str, list[float]]) -> str:
    charts = []
    loss = _training_loss(experiment)
    if loss:
        charts.append(line_chart(loss, "training loss (clamped L1 + code regularization)", "epoch",
                                 "loss (log scale)", log_y=True))
    if fit_curves:
        what = FIT_LOSSES.get(input_kind(metrics.get("input", "sdf")), "fit loss")
        charts.append(line_chart({shape_id: _thinned(losses) for shape_id, losses in fit_curves.items()},
                                 f"{what} per iteration, one line per shape", "iteration", "loss (log scale)", log_y=True))
    shapes = {shape_id: entry for shape_id, entry in metrics["shapes"].items() if entry["status"] == "ok"}
    for name in DISTRIBUTIONS:
        if name in metrics["summary"]:
            charts.append(strip_chart({shape_id: entry.get(name) for shape_id, entry in shapes.items()},
                                      f"{name} per shape {METRICS[name].arrow}", METRICS[name].axis_label))
    return "<h2>Plots</h2><div class=\"plots\">" + "".join(charts) + "</div>" if charts else ""


def _thinned(losses: list[float], points: int = 200) -> tuple[list[int], list[float]]:
    """At most ``points`` of a loss curve, evenly spaced, the last one kept."""
    iterations = list(range(0, len(losses), max(1, len(losses) // points)))
    if iterations[-1] != len(losses) - 1:
        iterations.append(len(losses) - 1)
    return iterations, [losses[index] for index in iterations]


def _training_loss(experiment: Path) -> dict[str, tuple[list[float], list[float]]]:
    from sdfrender_model.checkpoint import training_losses

    points = training_losses(experiment)
    return {"loss": ([x for x, _ in points], [y for _, y in points])} if points else {}


def _shape_rows(eval_folder: Path, metrics: dict) -> str:
    shapes = {shape_id: entry for shape_id, entry in metrics["shapes"].items() if entry["status"] == "ok"}
    names = [name for name in ROW_METRICS if name in metrics["summary"]]
    header = "".join(f"<th>{escape(name)} {METRICS[name].arrow}</th>" for name in names)
    rows = []
    for shape_id, entry in shapes.items():
        view = f"renders/{shape_id}/frames/000"  # on disk; in links, each part URL-encoded (ids may hold # ? %)
        url = escape(f"renders/{quote(shape_id)}")
        cells = "".join(f"<td>{_number(entry.get(name))}</td>" for name in names)
        if (eval_folder / view / "gt_shaded.png").is_file():
            figures = "".join(f"<figure><a href=\"{url}/frames/000/{file}.png\"><img src=\"{url}/frames/000/{file}.png\" "
                              f"alt=\"{escape(shape_id)} {label}\"></a>{label}</figure>"
                              for file, label in THUMBNAILS if (eval_folder / view / f"{file}.png").is_file())
            links = (f"<a href=\"{url}/turntable.gif\">turntable</a> &middot; "
                     f"<a href=\"{url}/frames/\">all views</a> &middot; "
                     f"<a href=\"{url}/render.json\">render.json</a>")
        else:
            figures, links = "<span class=\"note\">no renders (evaluated with --no-images)</span>", ""
        fitting = f"renders/{shape_id}/fitting_views"
        figures += "".join(f"<figure><a href=\"{url}/fitting_views/000_{file}.png\"><img src=\"{url}/fitting_views/000_{file}.png\" "
                           f"alt=\"{escape(shape_id)} {label}\"></a>{label}</figure>"
                           for file, label in FITTING_THUMBNAILS if (eval_folder / fitting / f"000_{file}.png").is_file())
        rows.append(f"<tr><td class=\"text\"><b>{escape(shape_id)}</b> &nbsp; {links}</td>{cells}</tr>"
                    f"<tr class=\"shape\"><td class=\"text\" colspan=\"{len(names) + 1}\"><div class=\"thumbs\">{figures}</div>"
                    "</td></tr>")
    legend = (f"<p class=\"note\">Thumbnails: evaluation view 0. Error maps use the Turbo colour map from 0 (blue) to "
              f"{DEPTH_ERROR_SCALE} unit-sphere units of depth or {NORMAL_ERROR_SCALE_DEG:g}\u00b0 of normal angle (red, "
              "clipped); magenta marks pixels that only one of GT and neural hits. The turntable shows GT | neural | "
              "normal error. Codes fitted to views also show fitting view 0 (a view of the fitting rig, not of the "
              "evaluation rig): the target's depth, the fitted code's, and their error.</p>")
    return (f"<h2>Shapes</h2>{legend}<table><tr><th class=\"text\">shape</th>{header}</tr>"
            + "".join(rows) + "</table>")


def _flagged_fits(metrics: dict) -> str:
    flagged = {shape_id: entry["fit_flag"] for shape_id, entry in metrics["shapes"].items() if entry.get("fit_flag")}
    if not flagged:
        return ""
    rows = "".join(f"<tr><td class=\"text\">{escape(shape_id)}</td><td class=\"text\">{escape(flag)}</td></tr>"
                   for shape_id, flag in flagged.items())
    return ("<h2>Flagged fits</h2><p class=\"note\">Fits whose loss says they did not find the shape "
            "(sdfrender.experiment.fit_diagnostics): a final loss far above training's, or far above the fit's first. "
            "Their metrics are in the tables above.</p>"
            f"<table><tr><th class=\"text\">shape</th><th class=\"text\">why</th></tr>{rows}</table>")


def _failures(metrics: dict) -> str:
    failed = {shape_id: entry for shape_id, entry in metrics["shapes"].items() if entry["status"] != "ok"}
    if not failed:
        return ""
    rows = "".join(f"<tr><td class=\"text\">{escape(shape_id)}</td><td class=\"text\">{escape(entry.get('error', ''))}</td></tr>"
                   for shape_id, entry in failed.items())
    return f"<h2>Failed shapes</h2><table><tr><th class=\"text\">shape</th><th class=\"text\">error</th></tr>{rows}</table>"


def _conventions(metrics: dict) -> str:
    items = "".join(f"<li><b>{escape(name)}</b>: {escape(text)}</li>" for name, text in metrics["conventions"].items())
    return f"<h2>Conventions</h2><ul>{items}</ul>"


def _provenance(experiment: Path) -> str:
    from sdfrender_model.checkpoint import spec_path

    spec = spec_path(experiment)
    spec_text = spec.read_text() if spec.is_file() else "(no spec.json)"
    rows = "".join(f"<tr><td class=\"text\">{escape(name)}</td><td class=\"text\">{escape(version)}</td></tr>"
                   for name, version in software_versions().items())
    return (f"<h2>Spec</h2><pre>{escape(spec_text)}</pre><h2>Software</h2>"
            f"<table><tr><th class=\"text\">package</th><th class=\"text\">version</th></tr>{rows}</table>")


def software_versions() -> dict[str, str]:
    """Python, the platform and the installed versions of the packages the results depend on."""
    versions = {"python": platform.python_version(), "platform": platform.platform()}
    for package in PACKAGES:
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = "not installed"
    return versions
