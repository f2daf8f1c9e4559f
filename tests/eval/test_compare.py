"""sdfrender compare: variant names, the paper's row order, intervals, paired tests, significantly best values,
every output format, clear errors."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np

from sdfrender.cli import main
from sdfrender.eval.compare import COLUMNS, variant_name
from sdfrender.eval.statistics import bootstrap_interval
from sdfrender_model.spec import SHIPPED_SPECS, load_spec

SHAPE_FACTORS = (0.8, 0.9, 1.0, 1.0, 1.0, 1.0, 1.1, 1.2)  # per-shape values around a row's value: mean and median 1


def evaluated(root, spec_name, chamfer, split="test", input="sdf", factors=SHAPE_FACTORS):
    """An experiment with a metrics.json whose 8 shapes score ``chamfer`` times ``factors`` in every metric."""
    experiment = root / spec_name
    (experiment / "eval" / split / input).mkdir(parents=True)
    shutil.copy(SHIPPED_SPECS / f"{spec_name}.json", experiment / "spec.json")
    names = {name for name, _ in COLUMNS}
    shapes = {f"airplane/{index}": {"status": "ok", **{name: chamfer * factor for name in names}}
              for index, factor in enumerate(factors)}
    values = [chamfer * factor for factor in factors]
    summary = {name: {"mean": float(np.mean(values)), "median": float(np.median(values))} for name in names}
    (experiment / "eval" / split / input / "metrics.json").write_text(json.dumps(
        {"split": split, "input": input, "shapes_ok": len(shapes), "shapes_failed": 0, "summary": summary, "shapes": shapes}))
    return experiment


def test_every_shipped_variant_has_its_own_paper_name():
    names = {spec: variant_name(load_spec(SHIPPED_SPECS / f"{spec}.json").network)
             for spec in ("deepsdf-cpu", "attention-self-cpu", "attention-cross-coords-cpu", "attention-cross-latent-cpu",
                          "attention-single-token-cpu", "attention-self-pe-cpu", "local-attention-self-pe-cpu")}
    assert len(set(names.values())) == len(names)
    assert names["deepsdf-cpu"] == "DeepSDF"
    assert names["attention-self-pe-cpu"] == "attention: self-attention + PE (L=3)"
    assert names["local-attention-self-pe-cpu"] == "local codes + attention: self-attention + PE (L=3)"
    assert "degenerate" in names["attention-single-token-cpu"]


def test_compare_orders_rows_as_the_paper_and_marks_the_best(tmp_path, capsys):
    experiments = [evaluated(tmp_path, "local-attention-self-pe-cpu", 3.0), evaluated(tmp_path, "attention-self-cpu", 2.0),
                   evaluated(tmp_path, "deepsdf-cpu", 4.0)]
    out = tmp_path / "compare"
    assert main(["compare", *map(str, experiments), "--out", str(out)]) == 0
    rows = list(csv.DictReader((out / "compare.csv").open()))
    assert [row["variant"] for row in rows] == ["DeepSDF", "attention: self-attention",
                                                "local codes + attention: self-attention + PE (L=3)"]
    assert rows[0]["chamfer_deepsdf_median"] == "4.0" and int(rows[0]["parameters"]) > 100_000
    markdown = (out / "compare.md").read_text()
    # every shape of attention-self is better than the others': bold, with the intervals over its 8 shapes
    low, high = bootstrap_interval([2.0 * factor for factor in SHAPE_FACTORS], "mean")
    median_low, median_high = bootstrap_interval([2.0 * factor for factor in SHAPE_FACTORS], "median")
    assert (f"| attention: self-attention | `attention-self-cpu` | sdf | 8 | **2 [{low:.4g}, {high:.4g}]** | "
            f"**2 [{median_low:.4g}, {median_high:.4g}]** |") in markdown
    assert float(rows[1]["chamfer_deepsdf_mean_low"]) == low and float(rows[1]["chamfer_deepsdf_mean_high"]) == high
    # paired against the DeepSDF row: -2 per shape on average, p of 8 same-sign differences (exact: 2 / 2^8)
    assert rows[1]["baseline"] == "deepsdf-cpu (sdf)" and float(rows[1]["chamfer_deepsdf_diff"]) == -2.0
    assert float(rows[1]["chamfer_deepsdf_diff_p"]) == 2 / 2 ** 8 and rows[0]["chamfer_deepsdf_diff"] == ""
    assert "Against the baseline deepsdf-cpu (sdf)" in markdown
    assert markdown in capsys.readouterr().out
    html = (out / "compare.html").read_text()
    assert html.count("<svg") == 5 and f"<b>2 [{low:.4g}, {high:.4g}]</b>" in html and "Paired against the baseline" in html


def test_only_a_significantly_best_value_is_bold_and_copies_differ_by_nothing(tmp_path):
    """Two copies of one experiment: a zero paired difference, p = 1, nothing bold. A row better on 4 shapes
    and worse on 4 (the same mean) is not significantly best either."""
    first = evaluated(tmp_path / "a", "deepsdf-cpu", 4.0)
    second = evaluated(tmp_path / "b", "deepsdf-cpu", 4.0)
    mixed = evaluated(tmp_path / "c", "attention-self-cpu", 4.0, factors=(0.5, 1.5, 0.6, 1.4, 0.7, 1.3, 0.8, 1.2))
    out = tmp_path / "compare"
    assert main(["compare", str(first), str(second), str(mixed), "--baseline", str(second), "--out", str(out)]) == 0
    rows = {row["experiment"]: row for row in csv.DictReader((out / "compare.csv").open())}
    copy = rows[str(first)]
    assert copy["baseline"] == "deepsdf-cpu (sdf)" and float(copy["chamfer_deepsdf_diff"]) == 0.0
    assert float(copy["chamfer_deepsdf_diff_p"]) == 1.0 and rows[str(second)]["chamfer_deepsdf_diff"] == ""
    assert float(rows[str(mixed)]["chamfer_deepsdf_diff_p"]) > 0.05
    assert "**" not in (out / "compare.md").read_text().split("\n\n")[0]  # the main table: nothing bold
    assert main(["compare", str(first), "--baseline", str(tmp_path / "elsewhere"), "--out", str(out)]) == 2

    assert (out / "chamfer.svg").read_text().startswith("<svg")


def test_compare_names_the_experiment_that_is_not_ready(tmp_path, capsys):
    ready = evaluated(tmp_path, "deepsdf-cpu", 1.0, split="air")
    assert main(["compare", str(ready), str(tmp_path / "missing"), "--split", "air"]) == 2
    assert "missing: split 'air' not evaluated; run 'sdfrender evaluate" in capsys.readouterr().err
    assert main(["compare", str(ready)]) == 2
    assert "split 'test' not evaluated" in capsys.readouterr().err
    assert main(["compare", str(ready), "--split", "air", "--input", "views"]) == 2
    assert "from input 'views'; run 'sdfrender evaluate" in capsys.readouterr().err


def test_evaluations_of_one_split_from_different_inputs_are_rows_side_by_side(tmp_path):
    experiment = evaluated(tmp_path, "deepsdf-cpu", 4.0)
    evaluated(tmp_path, "deepsdf-cpu", 9.0, input="views-1view")  # the same input under a tag: its own row, after it
    evaluated(tmp_path, "deepsdf-cpu", 6.0, input="views")
    out = tmp_path / "compare"
    assert main(["compare", str(experiment), "--out", str(out)]) == 0
    rows = list(csv.DictReader((out / "compare.csv").open()))
    assert [(row["input"], row["chamfer_deepsdf_mean"]) for row in rows] == [("sdf", "4.0"), ("views", "6.0"), ("views-1view", "9.0")]
    assert "(views)" in (out / "chamfer.svg").read_text()
    assert main(["compare", str(experiment), "--input", "views", "--out", str(out)]) == 0
    assert [row["input"] for row in csv.DictReader((out / "compare.csv").open())] == ["views"]


def test_experiments_of_one_spec_that_differ_by_seed_are_one_row_and_the_csv_keeps_each(tmp_path):
    seeds = []
    for seed, chamfer in enumerate((4.0, 5.0, 6.0)):
        experiment = evaluated(tmp_path / f"seed{seed}", "deepsdf-cpu", chamfer)
        spec = json.loads((experiment / "spec.json").read_text())
        spec["training"]["seed"] = seed
        (experiment / "spec.json").write_text(json.dumps(spec))
        seeds.append(experiment)
    attention = evaluated(tmp_path, "attention-self-cpu", 2.0)
    out = tmp_path / "compare"
    assert main(["compare", *map(str, seeds), str(attention), "--out", str(out)]) == 0
    markdown = (out / "compare.md").read_text()
    low, high = bootstrap_interval([5.0 * factor for factor in SHAPE_FACTORS], "mean")  # each shape's mean over the seeds
    assert f"| DeepSDF | `deepsdf-cpu`, `deepsdf-cpu`, `deepsdf-cpu` | sdf | 8 | 5 \u00b11 [{low:.4g}, {high:.4g}] |" in markdown
    assert "compare.csv keeps each seed's row" in markdown and markdown.count("| DeepSDF |") == 1
    rows = list(csv.DictReader((out / "compare.csv").open()))
    assert [(row["seeds"], row["seed"], row["chamfer_deepsdf_mean"]) for row in rows[:4]] == \
        [("3", "", "5.0"), ("1", "0", "4.0"), ("1", "1", "5.0"), ("1", "2", "6.0")]
    assert float(rows[0]["chamfer_deepsdf_mean_seed_std"]) == 1.0 and rows[1]["chamfer_deepsdf_mean_seed_std"] == ""
    # the baseline is the row of seeds; attention is paired against each shape's mean over them
    assert rows[4]["baseline"] == "deepsdf-cpu +2 seeds (sdf)" and float(rows[4]["chamfer_deepsdf_diff"]) == -3.0
