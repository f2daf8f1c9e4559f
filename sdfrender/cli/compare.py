"""``sdfrender compare``: the ablation table of evaluated experiments (sdfrender.eval.compare)."""

from __future__ import annotations

import argparse
from pathlib import Path

from sdfrender.cli.common import EXIT_OK, input_option
from sdfrender.data.splits import split_name_argument


def add_parser(commands) -> None:
    comparer = commands.add_parser(
        "compare", help="the ablation table (the AttentionSDF paper's Table 2) of evaluated experiments",
        description="One row per experiment and input (what its codes were fitted to), named by its spec's variant "
        "and ordered as in the paper's Table 2; chamfer mean and median, the other mesh metrics and the image metrics "
        "from each EXP/eval/<split>/<input>/metrics.json of the split, with 95% bootstrap intervals over the shapes, and "
        "each row's per-shape difference from the baseline row with its interval and a Wilcoxon signed-rank p-value. Writes compare.md, compare.csv, compare.html (with bar plots) and chamfer.svg into --out.",
    )
    comparer.add_argument("experiments", type=Path, nargs="+", help="evaluated experiment folders")
    comparer.add_argument("--split", default="test", type=split_name_argument,
                          help="the split all of them were evaluated on (default: test)")
    comparer.add_argument("--input", **input_option("only the evaluations of this input (default: every input evaluated)"))
    comparer.add_argument("--baseline", type=Path, metavar="EXP",
                          help="the experiment whose first row the others are paired against, shape by shape (default: "
                          "the table's first row, DeepSDF where it is there)")
    comparer.add_argument("--out", type=Path, default=Path("compare"), help="output folder (default: compare)")
    comparer.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from sdfrender.eval.compare import compare

    compare(args.experiments, args.split, args.out, args.input, args.baseline)
    print((args.out / "compare.md").read_text(), end="")
    print(f"table and plots in {args.out}: compare.md, compare.csv, compare.html, chamfer.svg")
    return EXIT_OK
