"""``sdfrender prepare``: meshes to a DeepSDF-style dataset (sdfrender.data.prepare)."""

from __future__ import annotations

import argparse
import sys

from sdfrender.cli.common import EXIT_FAILURES, EXIT_OK
from sdfrender.data.prepare import PrepareConfig
from sdfrender.utils.config_cli import add_arguments, from_arguments


def add_parser(commands) -> None:
    prepare = commands.add_parser(
        "prepare",
        help="normalize meshes and sample signed distances into a DeepSDF-style dataset",
        description="Normalize meshes to the unit sphere, sample exact signed distances (signs from generalized "
        "winding numbers, robust to open part-soup meshes), surface points and splits. Resumable.",
    )
    add_arguments(prepare, PrepareConfig)
    prepare.add_argument("--quiet", action="store_true", help="no progress bar")
    prepare.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from sdfrender.data.prepare import prepare_dataset

    config = from_arguments(PrepareConfig, args)
    summary = prepare_dataset(config, progress=not args.quiet)
    print(
        f"prepared {summary.prepared} shapes, {summary.skipped} already done, {summary.failed} failed; "
        f"dataset in {config.out}"
    )
    for failure in summary.failures:
        print(f"  failed: {failure}", file=sys.stderr)
    return EXIT_FAILURES if summary.failed else EXIT_OK
