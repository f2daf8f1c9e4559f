"""``sdfrender regress``: an experiment's renders against its stored references (sdfrender.eval.regress)."""

from __future__ import annotations

import argparse
from pathlib import Path

from sdfrender.cli.common import (
    EXIT_FAILURES, EXIT_OK, evaluator_option, merge_command, run_sharded, shard_option, shows_progress,
)
from sdfrender.data.shape_ids import shape_id_argument
from sdfrender.experiment.layout import ExperimentLayout


def add_parser(commands) -> None:
    guard = commands.add_parser(
        "regress", help="visual regression: compare an experiment's renders with its stored references",
        description="Render the experiment's training shapes over the 'regression' rig and compare depth and normal "
        "images with the references in EXP/regress/references/ (stored on first use or with --update). Exits 1 "
        "when a shape changed, with a diff page per changed shape in EXP/regress/changes/<id>/index.html. "
        "Comparison and tolerances: docs/visual-regression.md.",
    )
    guard.add_argument("experiment", type=Path, help="experiment folder made by train")
    guard.add_argument("--update", action="store_true", help="replace the references with this run's renders "
                       "(prints what changed)")
    guard.add_argument("--shapes", nargs="+", metavar="ID", type=shape_id_argument,
                       help="training shapes to render (default: all)")
    guard.add_argument("--evaluator", **evaluator_option(), default="torch",
                       help="SDF evaluator of the tracer; the references record the one they were made with, and a run "
                       "with another is refused until --update replaces them (default: torch, the same on every CPU)")
    guard.add_argument("--rig", default="regression", help="shipped rig name or rig JSON (default: regression)")
    guard.add_argument("--shard", **shard_option("the shapes", "'sdfrender merge EXP' sums up what they found"))
    guard.add_argument("--quiet", action="store_true", help="no progress bar")
    guard.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from sdfrender.eval.regress import merge_regression, regress
    from sdfrender.render.backend import use_backend

    use_backend("auto")
    return run_sharded(
        args.shard,
        lambda shard: regress(args.experiment, args.update, args.shapes, args.evaluator, args.rig, progress=shows_progress(args),
                              shard=shard),
        lambda: merge_regression(args.experiment),
        lambda outcome, shard: report_regression(args.experiment, outcome, args.update, shard),
        merge_command(args.experiment))


def report_regression(experiment: Path, outcome: dict, update: bool, shard=None) -> int:
    """Print what a regress run (or one shard of it) found: the changed shapes with their diff pages, the
    references stored, how many shapes render as their references; return the exit status (1: a shape changed)."""
    changed = [entry for entry in outcome["compared"] if not entry["passed"]]
    for entry in changed:
        print(entry["summary"])
        if entry["page"]:
            print(f"  diff page: {entry['page']}")
    part = f" (shard {shard})" if shard is not None and not shard.whole else ""
    if outcome["stored"]:
        print(f"stored references of {len(outcome['stored'])} shapes{part} in {ExperimentLayout(experiment).references}")
    if update or not outcome["compared"]:
        return EXIT_OK
    print(f"{len(outcome['compared']) - len(changed)} of {len(outcome['compared'])} shapes{part} render as their references")
    return EXIT_FAILURES if changed else EXIT_OK
