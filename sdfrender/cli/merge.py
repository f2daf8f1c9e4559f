"""``sdfrender merge``: the shards of a split's reconstructions and evaluations, and of a regress run, combined (sdfrender.utils.shards)."""

from __future__ import annotations

import argparse
from pathlib import Path

from sdfrender.cli.common import EXIT_OK, input_option
from sdfrender.data.splits import split_name_argument


def add_parser(commands) -> None:
    merger = commands.add_parser(
        "merge", help="combine what 'reconstruct', 'evaluate' and 'regress' wrote with --shard into their outputs",
        description="Once 'reconstruct --shard I/N' (or 'evaluate --shard I/N') has ended for every I, fold the shards' "
        "records into the split's reconstruct.json (and write its metrics.json, metrics.csv and report.html), for each "
        "input of the split that has shards; the shard folders are then removed. Without --input it also sums up the "
        "shards of 'regress --shard I/N' (exit 1 where a shape changed). Refused while a shard still runs, and "
        "for an evaluation whose shards miss a reconstructed shape. Under torchrun, rank 0 merges by itself.",
    )
    merger.add_argument("experiment", type=Path, help="experiment folder the shards wrote into")
    merger.add_argument("--split", default="test", type=split_name_argument, help="split whose shards to merge (default: test)")
    merger.add_argument("--input", **input_option("the input whose shards to merge (default: every input of the split "
                                                  "that has shards)"))
    merger.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from sdfrender.cli.common import report_reconstruction
    from sdfrender.cli.evaluate import report_evaluation
    from sdfrender.cli.regress import report_regression
    from sdfrender.eval.evaluate import merge_evaluation
    from sdfrender.eval.regress import merge_regression
    from sdfrender.experiment.layout import ExperimentLayout, ReconstructError, input_order, input_problem
    from sdfrender.experiment.reconstruct import merge_reconstruction
    from sdfrender.utils.shards import shard_folders

    experiment = ExperimentLayout(args.experiment)

    def sharded(folder: Path) -> set[str]:
        children = folder.iterdir() if folder.is_dir() else ()
        return {child.name for child in children if not input_problem(child.name) and shard_folders(child)}

    reconstructions = sharded(args.experiment / "reconstructions" / args.split)
    evaluations = sharded(args.experiment / "eval" / args.split)
    inputs = sorted((reconstructions | evaluations) & ({args.input} if args.input else reconstructions | evaluations), key=input_order)
    regression = not args.input and bool(shard_folders(experiment.regress))
    if not inputs and not regression:
        raise ReconstructError(f"{args.experiment}: no shards of split {args.split!r}" + (f" from input {args.input!r}" if args.input else "")
                               + " to merge; run 'reconstruct --shard I/N', 'evaluate --shard I/N' or 'regress --shard I/N' first")
    status = EXIT_OK
    if regression:
        status = report_regression(args.experiment, merge_regression(args.experiment), update=False)
    for input in inputs:
        if input in reconstructions:
            manifest = merge_reconstruction(experiment.reconstructions(args.split, input))
            status = max(status, report_reconstruction(args.experiment, args.split, manifest))
        if input in evaluations:
            report = merge_evaluation(args.experiment, args.split, input)
            status = max(status, report_evaluation(args.experiment, args.split, report))
    return status
