"""The ``sdfrender`` command: one module per subcommand, each of which parses, calls the library and prints.

Each command module has ``add_parser(commands)`` (its options and help) and
``run(args) -> int`` (its exit status, :mod:`sdfrender.cli.common`). Errors
that say what to fix end the command in one line with status 2.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import warnings

# OpenMP threads that wait for work spin briefly, then sleep: 1000 spins of GNU OpenMP (torch's on Linux),
# the count it takes itself where threads outnumber the cores. Its default of 300000 spins costs a fit
# beside another busy process (another job, the other ranks of a torchrun) far more than the share of the
# cores it lost, and sleeping at once (OMP_WAIT_POLICY=PASSIVE) paid a wake-up for each parallel region of
# a view fit's many small steps, 1.9x its time in one (bench/HISTORY.md, A busy machine). OpenMP reads it when
# torch loads, so it is set here, at the command boundary, before any command module imports torch; a
# policy or spin count the user set is kept.
WAIT_SPINS = "1000"
if "OMP_WAIT_POLICY" not in os.environ:
    os.environ.setdefault("GOMP_SPINCOUNT", WAIT_SPINS)

from sdfrender import __version__  # noqa: E402
from sdfrender.cli import (
    compare, demo, doctor, evaluate, export, import_experiment, merge, metrics, prepare, query, reconstruct, regress, render,
    slice, train,
)
from sdfrender.cli.common import EXIT_INTERRUPTED, EXIT_USAGE, OneLineParser

COMMANDS = (doctor, prepare, train, import_experiment, reconstruct, evaluate, merge, compare, regress, metrics, render, query, export,
            demo, slice)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="sdfrender",
        description="Prepare, train, reconstruct, render and evaluate neural signed-distance shape models.",
    )
    parser.add_argument("--version", action="version", version=f"sdfrender {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in COMMANDS:
        command.add_parser(commands)
    return parser


@contextlib.contextmanager
def _one_line_warnings():
    """Python warnings printed as the command's other warnings are: ``warning: message``, one line."""
    with warnings.catch_warnings():  # restores the way warnings are shown
        warnings.showwarning = lambda message, *_, **__: print(f"warning: {message}", file=sys.stderr)
        yield


def main(argv: list[str] | None = None) -> int:
    from sdfrender.data.mesh_loading import MeshError
    from sdfrender.data.prepare import PrepareError
    from sdfrender.data.shape_ids import ShapeIdError
    from sdfrender.data.splits import SplitError
    from sdfrender.eval.compare import CompareError
    from sdfrender.eval.image_regression import RenderSetError
    from sdfrender.eval.regress import RegressError
    from sdfrender.experiment.deepsdf_format import PeerFormatError
    from sdfrender.experiment.layout import ReconstructError
    from sdfrender.experiment.shapes import ShapeNotFound
    from sdfrender.experiment.shipped_default import ShippedModelMissing
    from sdfrender.render.rigs import RigError
    from sdfrender.render.turntable import RenderError
    from sdfrender.utils.folder_lock import FolderBusy, FolderNotWritable
    from sdfrender.utils.llvm_backend import EnvironmentProblem
    from sdfrender.utils.shards import ShardError
    from sdfrender_model.array_files import ArrayFileError
    from sdfrender_model.checkpoint import CheckpointError
    from sdfrender_model.samples import SampleError
    from sdfrender_model.spec import SpecError
    from sdfrender_model.training import TrainingError

    try:
        args = build_parser().parse_args(argv)
    except SystemExit as stop:  # --help, --version, or a bad command line (said in one line)
        return stop.code if isinstance(stop.code, int) else EXIT_USAGE
    try:
        with _one_line_warnings():
            return args.run(args)
    except (
        ArrayFileError, CheckpointError, CompareError, EnvironmentProblem, FolderBusy, FolderNotWritable, MeshError,
        PeerFormatError, PrepareError, ReconstructError, RegressError, RenderError, RenderSetError, RigError, SampleError, ShapeIdError,
        ShapeNotFound, ShardError, ShippedModelMissing, SpecError, SplitError, TrainingError,
    ) as error:
        print(f"sdfrender {args.command}: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as error:  # a file or folder that cannot be read or written (permissions, read-only, full disk)
        where = f"{error.filename}: " if error.filename else ""
        print(f"sdfrender {args.command}: error: {where}{error.strerror or error}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        again = "run it again with --resume to continue from the last checkpoint" if args.command == "train" else \
            "run it again to resume"
        print(f"sdfrender {args.command}: interrupted; {again}", file=sys.stderr)
        return EXIT_INTERRUPTED
