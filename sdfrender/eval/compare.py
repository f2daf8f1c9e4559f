"""``sdfrender compare EXP...``: the ablation table of the AttentionSDF paper (its Table 2) over evaluated experiments.

One row per experiment and input (what its codes were fitted to: sdf, views,
..., with the tag it was reconstructed under: views-1view), named by its spec's variant (DeepSDF, each attention form, attention +
PE, local + attention + PE, the one-token baseline) and ordered as in the
paper; columns: chamfer_deepsdf mean and median, the other mesh metrics'
means and the image metrics' means, from each experiment's
``EXP/eval/<split>/<input>/metrics.json`` of the same split. Writes ``compare.md``,
``compare.csv``, ``compare.html`` (table and bar plots) and ``chamfer.svg``
into OUT, each atomically. Every mean and median has its 95% bootstrap
interval over the shapes; every row but the baseline (``--baseline EXP``,
default the first row: DeepSDF where it is there) has, per metric, the mean
paired per-shape difference from the baseline with its interval and a
Wilcoxon signed-rank p-value (:mod:`sdfrender.eval.statistics`). A column's
best value is bold only where a paired test finds it better than every
other row's (p < 0.05).
Experiments are compared only when they were evaluated on the same dataset
(the one each was trained on, ``EXP/dataset.json``) and, for image metrics,
over the same rig.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import asdict, dataclass, field
from html import escape
from pathlib import Path

import numpy as np

from sdfrender.eval.metric_info import METRICS
from sdfrender.eval.statistics import RESAMPLES, SEED, SIGNIFICANCE, PairedDifference, bootstrap_interval, paired_difference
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
    per_shape: dict[str, dict[str, float]] = field(default_factory=dict)  # metric -> shape id -> value (ok shapes)
    seed: int | None = None     # the training seed (None for a row of several seeds)
    spec_key: str = ""          # the spec without its seed: rows of one spec_key and input differ by seed alone
    seed_rows: list["Row"] = field(default_factory=list)  # a row of several seeds: one row per seed

    def interval(self, column: tuple[str, str]) -> tuple[float, float] | None:
        """The 95% bootstrap interval of a column's statistic over the row's shapes."""
        name, statistic = column
        return bootstrap_interval(list(self.per_shape.get(name, {}).values()), statistic)

    def seed_spread(self, column: tuple[str, str]) -> float | None:
        """The standard deviation (n - 1) of a column's value over the seeds of a row of several seeds."""
        values = [row.values[column] for row in self.seed_rows if row.values[column] is not None]
        return float(np.std(values, ddof=1)) if len(values) > 1 else None


def seeds_aggregated(rows: list[Row]) -> list[Row]:
    """``rows`` with each set of rows that differ only by training seed (one spec and input, two or more
    seeds) replaced, where its first row was, by one row of their mean: each column the mean of the seeds'
    values, each shape's metric the mean over the seeds that scored it (shapes every seed scored)."""
    groups: dict[tuple[str, str], list[Row]] = {}
    for row in rows:
        groups.setdefault((row.spec_key, row.input), []).append(row)
    aggregated = []
    for row in rows:
        group = groups[(row.spec_key, row.input)]
        if len(group) < 2 or len({member.seed for member in group}) < len(group):
            aggregated.append(row)
        elif row is group[0]:
            values = {column: _mean([member.values[column] for member in group]) for column in COLUMNS}
            per_shape = {name: {shape: float(np.mean([member.per_shape[name][shape] for member in group]))
                                for shape in set.intersection(*(set(member.per_shape.get(name, {})) for member in group))}
                         for name in PAIRED_METRICS}
            aggregated.append(Row(row.variant, row.experiment, row.input, min(member.shapes_ok for member in group),
                                  max(member.shapes_failed for member in group), row.epochs, row.parameters, values,
                                  row.dataset, row.rig, per_shape, None, row.spec_key, group))
    return aggregated


def _mean(values: list[float | None]) -> float | None:
    known = [value for value in values if value is not None]
    return float(np.mean(known)) if len(known) == len(values) and known else None


PAIRED_METRICS = tuple(dict.fromkeys(name for name, _ in COLUMNS))  # each metric once, paired against the baseline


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
    spec_key = json.dumps({"network": asdict(spec.network), "training": {**asdict(spec.training), "seed": None}}, sort_keys=True)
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
                        spec.training.epochs, parameters, values, _trained_on(experiment), (metrics.get("images") or {}).get("rig"),
                        _per_shape(metrics), spec.training.seed, spec_key))
    return rows


def _per_shape(metrics: dict) -> dict[str, dict[str, float]]:
    """Each metric's finite value per evaluated shape of a metrics.json document."""
    shapes = metrics.get("shapes") if isinstance(metrics.get("shapes"), dict) else {}
    return {name: {shape_id: float(entry[name]) for shape_id, entry in shapes.items()
                   if isinstance(entry, dict) and entry.get("status") == "ok" and isinstance(entry.get(name), (int, float))
                   and math.isfinite(entry[name])}
            for name in PAIRED_METRICS}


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


def compare(experiments: list[Path], split: str, out: Path, input: str | None = None, baseline: Path | None = None) -> list[Row]:
    """The table of ``experiments``' evaluations of ``split`` (only ``input``'s, where given), paired against
    the first row of ``baseline`` (default: the table's first row), written into ``out``."""
    rows = sorted((row for experiment in experiments for row in read_rows(experiment, split, input)), key=_order)
    _check_comparable(rows)
    rows = seeds_aggregated(rows)
    table = Table(rows, _baseline(rows, baseline), split)
    out = Path(out)
    for name, text in (("compare.md", table.markdown()), ("compare.csv", table.csv()),
                       ("compare.html", table.html()), ("chamfer.svg", _chamfer_chart(rows))):
        with atomic_open(out / name, "w") as handle:
            handle.write(text)
    return rows


def _baseline(rows: list[Row], experiment: Path | None) -> Row:
    if experiment is None:
        return rows[0]
    match = [row for row in rows if Path(experiment).resolve() in {member.experiment.resolve() for member in row.seed_rows or [row]}]
    if not match:
        raise CompareError(f"{experiment}: --baseline is none of the experiments compared")
    return match[0]


class Table:
    """The rows of one comparison, their intervals and best values, and each row paired against the baseline."""

    def __init__(self, rows: list[Row], baseline: Row, split: str):
        self.rows, self.baseline, self.split = rows, baseline, split
        members = [member for row in rows for member in [row, *row.seed_rows]]  # the table's rows and each seed's
        self.intervals = {(id(row), column): row.interval(column) for row in members for column in COLUMNS}
        self.paired = {id(row): {name: paired_difference(row.per_shape[name], baseline.per_shape[name]) for name in PAIRED_METRICS}
                       for row in members if row is not baseline}
        self.bold = {column: self._significantly_best(column) for column in COLUMNS}

    def _significantly_best(self, column: tuple[str, str]) -> Row | None:
        """The row with the column's best value, where a paired test finds it better than every other row."""
        name = column[0]
        rows = [row for row in self.rows if row.values[column] is not None]
        if len(rows) < 2:
            return None
        higher = METRICS[name].higher_is_better
        best = (max if higher else min)(rows, key=lambda row: row.values[column])
        for other in rows:
            if other is best:
                continue
            difference = paired_difference(best.per_shape[name], other.per_shape[name])
            if difference is None or not difference.significant or (difference.mean > 0) != higher:
                return None
        return best

    def cell(self, row: Row, column: tuple[str, str], bold: tuple[str, str]) -> str:
        value = row.values[column]
        if value is None:
            return "-"
        interval, spread = self.intervals[(id(row), column)], row.seed_spread(column)
        text = (f"{value:.4g}" + (f" \u00b1{spread:.2g}" if spread is not None else "")
                + (f" [{interval[0]:.4g}, {interval[1]:.4g}]" if interval else ""))
        return f"{bold[0]}{text}{bold[1]}" if self.bold[column] is row else text

    def paired_cell(self, row: Row, name: str) -> str:
        difference = self.paired[id(row)][name]
        if difference is None:
            return "-"
        interval = f" [{difference.interval[0]:+.3g}, {difference.interval[1]:+.3g}]" if difference.interval else ""
        return f"{difference.mean:+.4g}{interval} p={difference.p_value:.2g}"

    def note(self) -> str:
        seeds = ("A row of several seeds (experiments of one spec that differ only by training.seed) gives the mean of "
                 "the seeds' values \u00b1 their standard deviation, and its shapes' values averaged over the seeds; "
                 "compare.csv keeps each seed's row. " if any(row.seed_rows for row in self.rows) else "")
        return (f"Split {self.split}. {seeds}Brackets: 95% bootstrap intervals over the shapes ({RESAMPLES_NOTE}). Bold: a column's "
                f"best value, where a paired Wilcoxon signed-rank test over the shapes both rows scored finds it better "
                f"than every other row's (p < {SIGNIFICANCE}, uncorrected); none is bold where no row is. {_conventions_note()}")

    def paired_note(self) -> str:
        return (f"Against the baseline {_label(self.baseline)}: the mean per-shape difference, row minus baseline, over the "
                "shapes both scored, its 95% bootstrap interval and the two-sided Wilcoxon signed-rank p-value.")

    def markdown(self) -> str:
        header = ["variant", "experiment", "input", "shapes", *(_header(column) for column in COLUMNS)]
        lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for row in self.rows:
            lines.append("| " + " | ".join([row.variant, _experiments(row, "`"), row.input, _shapes(row),
                                            *(self.cell(row, column, ("**", "**")) for column in COLUMNS)]) + " |")
        text = "\n".join(lines) + f"\n\n{self.note()}\n"
        if self.paired:
            header = ["variant", "experiment", "input", *(f"{name} {METRICS[name].arrow}" for name in PAIRED_METRICS)]
            lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            for row in self.rows:
                if row is not self.baseline:
                    lines.append("| " + " | ".join([row.variant, _experiments(row, "`"), row.input,
                                                    *(self.paired_cell(row, name) for name in PAIRED_METRICS)]) + " |")
            text += f"\n{self.paired_note()}\n\n" + "\n".join(lines) + "\n"
        return text

    def csv(self) -> str:
        buffer = io.StringIO()
        writer = csv.writer(buffer)
        writer.writerow(["variant", "experiment", "input", "shapes_ok", "shapes_failed", "epochs", "parameters", "seed", "seeds",
                         *(f"{name}_{statistic}{part}" for name, statistic in COLUMNS for part in ("", "_low", "_high", "_seed_std")),
                         "baseline", *(f"{name}_diff{part}" for name in PAIRED_METRICS for part in ("", "_low", "_high", "_p"))])
        for row in (member for row in self.rows for member in [row, *row.seed_rows]):  # a row of seeds, then each seed's
            values = []
            for column in COLUMNS:
                interval, spread = self.intervals[(id(row), column)] or ("", ""), row.seed_spread(column)
                values += ["" if row.values[column] is None else row.values[column], *interval, "" if spread is None else spread]
            paired = []
            for name in PAIRED_METRICS:
                difference: PairedDifference | None = self.paired.get(id(row), {}).get(name)
                paired += ["", "", "", ""] if difference is None else \
                    [difference.mean, *(difference.interval or ("", "")), difference.p_value]
            writer.writerow([row.variant, _experiments(row), row.input, row.shapes_ok, row.shapes_failed, row.epochs,
                             row.parameters, "" if row.seed is None else row.seed, len(row.seed_rows) or 1, *values,
                             _label(self.baseline), *paired])
        return buffer.getvalue()

    def html(self) -> str:
        rows = self.rows
        header = "".join(f"<th>{escape(_header(column))}</th>" for column in COLUMNS)
        body = "".join(
            f"<tr><td class=\"text\">{escape(row.variant)}</td><td class=\"text\"><code>{escape(_experiments(row))}</code></td>"
            f"<td class=\"text\">{escape(row.input)}</td><td>{escape(_shapes(row))}</td><td>{row.epochs}</td>"
            f"<td>{row.parameters:,}</td>"
            + "".join(f"<td>{self.cell(row, column, ('<b>', '</b>'))}</td>" for column in COLUMNS) + "</tr>"
            for row in rows)
        paired = ""
        if self.paired:
            paired_header = "".join(f"<th>{escape(name)} {METRICS[name].arrow}</th>" for name in PAIRED_METRICS)
            paired_body = "".join(
                f"<tr><td class=\"text\">{escape(row.variant)}</td><td class=\"text\"><code>{escape(_experiments(row))}</code></td>"
                f"<td class=\"text\">{escape(row.input)}</td>"
                + "".join(f"<td>{escape(self.paired_cell(row, name))}</td>" for name in PAIRED_METRICS) + "</tr>"
                for row in rows if row is not self.baseline)
            paired = (f"<h2>Paired against the baseline</h2><p>{escape(self.paired_note())}</p><table><tr>"
                      f"<th class=\"text\">variant</th><th class=\"text\">experiment</th><th class=\"text\">input</th>"
                      f"{paired_header}</tr>{paired_body}</table>")
        image_charts = "".join(
            bar_chart([_label(row) for row in rows], {"mean": [row.values[(name, "mean")] for row in rows]},
                      f"{name} {METRICS[name].arrow}", METRICS[name].axis_label)
            for name in ("fscore@0.01", "silhouette_iou", "depth_abs_mean", "normal_angle_mean_deg"))
        return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>sdfrender compare</title><style>"
                "body{font-family:system-ui,sans-serif;margin:24px}table{border-collapse:collapse}"
                "th,td{border-bottom:1px solid #ddd;padding:4px 8px;text-align:right}th{background:#f3f3f3}"
                ".text{text-align:left}.plots{display:flex;flex-wrap:wrap;gap:12px}</style></head><body>"
                f"<h1>Ablation (split {escape(self.split)})</h1><table><tr><th class=\"text\">variant</th>"
                f"<th class=\"text\">experiment</th><th class=\"text\">input</th><th>shapes</th><th>epochs</th>"
                f"<th>network parameters</th>{header}</tr>{body}</table><p>{escape(self.note())}</p>{paired}"
                f"<div class=\"plots\">{_chamfer_chart(rows)}{image_charts}</div></body></html>\n")


RESAMPLES_NOTE = f"percentile bootstrap, {RESAMPLES} resamples, seed {SEED}"


def _shapes(row: Row) -> str:
    return f"{row.shapes_ok}" + (f" (+{row.shapes_failed} failed)" if row.shapes_failed else "")


def _header(column: tuple[str, str]) -> str:
    name, statistic = column
    return f"{name} {statistic} {METRICS[name].arrow}"


def _conventions_note() -> str:
    return ("chamfer_deepsdf: sum of mean squared distances both ways, x1000; chamfer_l1 in unit-sphere units; "
            "F-scores at 0.01 and 0.02 unit-sphere units; image metrics are means over the 'evaluation' rig's views "
            "(depth in unit-sphere units, normal angles in degrees).")


def _chamfer_chart(rows: list[Row]) -> str:
    return bar_chart([_label(row) for row in rows],
                     {statistic: [row.values[("chamfer_deepsdf", statistic)] for row in rows] for statistic in ("mean", "median")},
                     "chamfer_deepsdf (x1000) \u2193", "x1000")


def _label(row: Row) -> str:
    seeds = f" +{len(row.seed_rows) - 1} seeds" if row.seed_rows else ""
    return f"{row.experiment.name}{seeds} ({row.input})"


def _experiments(row: Row, quote: str = "") -> str:
    """The experiment folder of a row (its name, quoted, where ``quote`` is given), or each of its seeds'."""
    members = row.seed_rows or [row]
    return ", ".join(f"{quote}{member.experiment.name}{quote}" if quote else str(member.experiment) for member in members)
