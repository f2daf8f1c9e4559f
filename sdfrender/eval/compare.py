"""``sdfrender compare EXP...``: the ablation table of the AttentionSDF paper (its Table 2) over evaluated experiments.

One row per experiment and input (what its codes were fitted to: sdf, views,
..., with the tag it was reconstructed under: views-1view), named by its spec's variant (DeepSDF, each attention form, attention +
PE, local + attention + PE, the one-token baseline) and ordered as in the
paper; columns: chamfer_deepsdf mean and median, the other mesh metrics'
means and the image metrics' means, from each experiment's
``EXP/eval/<split>/<input>/metrics.json`` of the same split. Writes ``compare.md``,
``compare.csv``, ``compare.html`` (table and bar plots) and ``chamfer.svg``
into OUT, each atomically. The best value of each column is marked.
Experiments are compared only when they were evaluated on the same dataset
(the one each was trained on, ``EXP/dataset.json``) and, for image metrics,
over the same rig.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from html import escape
from pathlib import Path

from sdfrender.eval.metric_info import METRICS
from sdfrender.eval.svg_plots import bar_chart
from sdfrender.experiment.layout import ExperimentLayout, input_order
from sdfrender.utils.atomic_io import atomic_open

ATTENTION_NAMES = {"self": "self-attention", "cross_coords": "cross-attention, coordinates as query",
                   "cross_latent": "cross-attention, latent tokens as query",
                   "single_token": "one-token attention (degenerate baseline)",
                   # networks of the AttentionSDF paper's code (sdfrender import)
                   "paper_self": "paper code's transformer, self-attention",
                   "paper_cross_coords": "paper code's transformer, coordinates as query",
                   "paper_cross_latent": "paper code's transformer, latent as query"}
ROW_ORDER = ("DeepSDF", *(f"attention: {name}" for name in ATTENTION_NAMES.values()))
COLUMNS = (("chamfer_deepsdf", "mean"), ("chamfer_deepsdf", "median"), ("chamfer_l1", "mean"),
           ("normal_consistency", "mean"), ("fscore@0.01", "mean"), ("fscore@0.02", "mean"),
           ("silhouette_iou", "mean"), ("depth_abs_mean", "mean"), ("normal_angle_mean_deg", "mean"),
           ("normal_within_11.25", "mean"))


class CompareError(ValueError):
    """An experiment that cannot be compared, with a one-line reason naming it."""


@dataclass
class Row:
    variant: str
    experiment: Path
    input: str  # what the codes were fitted to (reconstruct --input)
    shapes_ok: int
    shapes_failed: int
    epochs: int
    parameters: int
    values: dict[tuple[str, str], float | None]
    dataset: str | None = None  # the dataset folder it was trained on, where recorded
    rig: str | None = None      # the rig of its image metrics, where it has them


def variant_name(network) -> str:
    """The paper's name of a network spec: DeepSDF, or its attention form with PE and local codes."""
    if network.attention == "none" and not network.positional_frequencies and not network.local_codes:
        return "DeepSDF"
    parts = ["local codes"] if network.local_codes else []
    if network.attention != "none":
        parts.append(f"attention: {ATTENTION_NAMES[network.attention]}")
    if network.positional_frequencies:
        parts.append(f"PE (L={network.positional_frequencies})")
    return " + ".join(parts)


def _order(row: Row) -> tuple:
    base = next((index for index, name in enumerate(ROW_ORDER) if row.variant == name), len(ROW_ORDER))
    return (row.variant.count("+"), base, row.variant, str(row.experiment), input_order(row.input))


def read_rows(experiment: Path, split: str, input: str | None = None) -> list[Row]:
    """A row per input that ``split`` of ``experiment`` was evaluated from (only ``input``, where given)."""
    from sdfrender_model.checkpoint import spec_path
    from sdfrender_model.network import SDFNetwork
    from sdfrender_model.spec import load_spec

    experiment = Path(experiment)
    evaluations = [layout for layout in ExperimentLayout(experiment).evaluations(split) if input in (None, layout.input)]
    if not evaluations:
        inputs = f" --input {input}" if input else ""
        raise CompareError(f"{experiment}: split {split!r} not evaluated{f' from input {input!r}' if input else ''}; "
                           f"run 'sdfrender evaluate {experiment} --split {split}{inputs}' first")
    spec = load_spec(spec_path(experiment))
    parameters = sum(parameter.numel() for parameter in SDFNetwork(spec.network).parameters())
    rows = []
    for evaluation in evaluations:
        try:
            metrics = json.loads(evaluation.metrics.read_text())
            metrics["summary"].items()
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            raise CompareError(f"{evaluation.metrics}: unreadable; run 'sdfrender evaluate {experiment} --split {split} "
                               f"--input {evaluation.input}' again") from None
        values = {(name, statistic): metrics["summary"].get(name, {}).get(statistic) for name, statistic in COLUMNS}
        rows.append(Row(variant_name(spec.network), experiment, evaluation.input, metrics["shapes_ok"], metrics["shapes_failed"],
                        spec.training.epochs, parameters, values, _trained_on(experiment), (metrics.get("images") or {}).get("rig")))
    return rows


def _trained_on(experiment: Path) -> str | None:
    from sdfrender.experiment.layout import ReconstructError, experiment_dataset

    try:
        return str(experiment_dataset(experiment, None).root)
    except ReconstructError:
        return None


def _check_comparable(rows: list[Row]) -> None:
    """Refuse experiments evaluated on different datasets or over different rigs, naming two of them."""
    for what in ("dataset", "rig"):
        known = [row for row in rows if getattr(row, what) is not None]
        other = next((row for row in known if getattr(row, what) != getattr(known[0], what)), None)
        if other is not None:
            raise CompareError(f"{known[0].experiment} and {other.experiment} were evaluated on different {what}s "
                               f"({getattr(known[0], what)} and {getattr(other, what)}); compare experiments of one "
                               f"dataset, evaluated over one rig")


def compare(experiments: list[Path], split: str, out: Path, input: str | None = None) -> list[Row]:
    rows = sorted((row for experiment in experiments for row in read_rows(experiment, split, input)), key=_order)
    _check_comparable(rows)
    out = Path(out)
    best = _best(rows)
    for name, text in (("compare.md", _markdown(rows, best, split)), ("compare.csv", _csv(rows)),
                       ("compare.html", _html(rows, best, split)), ("chamfer.svg", _chamfer_chart(rows))):
        with atomic_open(out / name, "w") as handle:
            handle.write(text)
    return rows


def _best(rows: list[Row]) -> dict[tuple[str, str], float]:
    best = {}
    for column in COLUMNS:
        values = [row.values[column] for row in rows if row.values[column] is not None]
        if values:
            best[column] = max(values) if METRICS[column[0]].higher_is_better else min(values)
    return best


def _header(column: tuple[str, str]) -> str:
    name, statistic = column
    return f"{name} {statistic} {METRICS[name].arrow}"


def _cell(row: Row, column: tuple[str, str], best: dict, bold: tuple[str, str]) -> str:
    value = row.values[column]
    if value is None:
        return "-"
    text = f"{value:.4g}"
    return f"{bold[0]}{text}{bold[1]}" if value == best.get(column) else text


def _markdown(rows: list[Row], best: dict, split: str) -> str:
    header = ["variant", "experiment", "input", "shapes", *(_header(column) for column in COLUMNS)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        cells = [row.variant, f"`{row.experiment.name}`", row.input, f"{row.shapes_ok}" + (f" (+{row.shapes_failed} failed)" if row.shapes_failed else ""),
                 *(_cell(row, column, best, ("**", "**")) for column in COLUMNS)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + f"\n\nSplit `{split}`; best value per column in bold. {_conventions_note()}\n"


def _conventions_note() -> str:
    return ("chamfer_deepsdf: sum of mean squared distances both ways, x1000; chamfer_l1 in unit-sphere units; "
            "F-scores at 0.01 and 0.02 unit-sphere units; image metrics are means over the 'evaluation' rig's views "
            "(depth in unit-sphere units, normal angles in degrees).")


def _csv(rows: list[Row]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(["variant", "experiment", "input", "shapes_ok", "shapes_failed", "epochs", "parameters",
                     *(f"{name}_{statistic}" for name, statistic in COLUMNS)])
    for row in rows:
        writer.writerow([row.variant, str(row.experiment), row.input, row.shapes_ok, row.shapes_failed, row.epochs, row.parameters,
                         *("" if row.values[column] is None else row.values[column] for column in COLUMNS)])
    return buffer.getvalue()


def _chamfer_chart(rows: list[Row]) -> str:
    return bar_chart([_label(row) for row in rows],
                     {statistic: [row.values[("chamfer_deepsdf", statistic)] for row in rows] for statistic in ("mean", "median")},
                     "chamfer_deepsdf (x1000) \u2193", "x1000")


def _label(row: Row) -> str:
    return f"{row.experiment.name} ({row.input})"


def _html(rows: list[Row], best: dict, split: str) -> str:
    header = "".join(f"<th>{escape(_header(column))}</th>" for column in COLUMNS)
    body = "".join(
        f"<tr><td class=\"text\">{escape(row.variant)}</td><td class=\"text\"><code>{escape(str(row.experiment))}</code></td>"
        f"<td class=\"text\">{escape(row.input)}</td>"
        f"<td>{row.shapes_ok}{f' (+{row.shapes_failed} failed)' if row.shapes_failed else ''}</td><td>{row.epochs}</td>"
        f"<td>{row.parameters:,}</td>"
        + "".join(f"<td>{_cell(row, column, best, ('<b>', '</b>'))}</td>" for column in COLUMNS) + "</tr>"
        for row in rows)
    image_charts = "".join(
        bar_chart([_label(row) for row in rows], {"mean": [row.values[(name, "mean")] for row in rows]},
                  f"{name} {METRICS[name].arrow}", METRICS[name].axis_label)
        for name in ("fscore@0.01", "silhouette_iou", "depth_abs_mean", "normal_angle_mean_deg"))
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>sdfrender compare</title><style>"
            "body{font-family:system-ui,sans-serif;margin:24px}table{border-collapse:collapse}"
            "th,td{border-bottom:1px solid #ddd;padding:4px 8px;text-align:right}th{background:#f3f3f3}"
            ".text{text-align:left}.plots{display:flex;flex-wrap:wrap;gap:12px}</style></head><body>"
            f"<h1>Ablation (split {escape(split)})</h1><table><tr><th class=\"text\">variant</th>"
            f"<th class=\"text\">experiment</th><th class=\"text\">input</th><th>shapes</th><th>epochs</th><th>network parameters</th>{header}</tr>"
            f"{body}</table><p>Best per column in bold. {escape(_conventions_note())}</p>"
            f"<div class=\"plots\">{_chamfer_chart(rows)}{image_charts}</div></body></html>\n")
