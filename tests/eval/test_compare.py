"""sdfrender compare: variant names, the paper's row order, best values, every output format, clear errors."""

from __future__ import annotations

import csv
import json
import shutil

from sdfrender.cli import main
from sdfrender.eval.compare import COLUMNS, variant_name
from sdfrender_model.spec import SHIPPED_SPECS, load_spec


def evaluated(root, spec_name, chamfer, split="test", input="sdf"):
    experiment = root / spec_name
    (experiment / "eval" / split / input).mkdir(parents=True)
    shutil.copy(SHIPPED_SPECS / f"{spec_name}.json", experiment / "spec.json")
    summary = {name: {"mean": chamfer, "median": chamfer / 2} for name, _ in COLUMNS}
    (experiment / "eval" / split / input / "metrics.json").write_text(json.dumps(
        {"split": split, "input": input, "shapes_ok": 8, "shapes_failed": 0, "summary": summary, "shapes": {}}))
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
    assert rows[0]["chamfer_deepsdf_median"] == "2.0" and int(rows[0]["parameters"]) > 100_000
    markdown = (out / "compare.md").read_text()
    assert "| attention: self-attention | `attention-self-cpu` | sdf | 8 | **2** | **1** |" in markdown
    assert markdown in capsys.readouterr().out
    html = (out / "compare.html").read_text()
    assert html.count("<svg") == 5 and "<b>2</b>" in html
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
