"""``sdfrender regress``: an experiment's renders against its stored references (sdfrender.eval.regress)."""

from __future__ import annotations

import argparse
from pathlib import Path

from sdfrender.cli.common import EXIT_FAILURES, EXIT_OK, evaluator_option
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
    guard.add_argument("--quiet", action="store_true", help="no progress bar")
    guard.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from sdfrender.eval.regress import regress
    from sdfrender.render.backend import use_backend

    use_backend("auto")
    result = regress(args.experiment, args.update, args.shapes, args.evaluator, args.rig, progress=not args.quiet)
    for comparison in result.comparisons:
        if not comparison.passed:
            print(comparison.summary())
            if comparison.name in result.pages:
                print(f"  diff page: {result.pages[comparison.name]}")
    references = ExperimentLayout(args.experiment).references
    if result.stored:
        print(f"stored references of {len(result.stored)} shapes in {references}")
    if args.update or not result.comparisons:
        return EXIT_OK
    print(f"{len(result.comparisons) - len(result.changed)} of {len(result.comparisons)} shapes render as their references")
    return EXIT_FAILURES if result.changed else EXIT_OK
