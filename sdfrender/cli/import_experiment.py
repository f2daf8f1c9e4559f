"""``sdfrender import``: an experiment trained with DeepSDF's or the AttentionSDF paper's code, as an
sdfrender experiment (sdfrender.experiment.peer_experiments)."""

from __future__ import annotations

import argparse
from pathlib import Path

from sdfrender.cli.common import EXIT_FAILURES, EXIT_OK, RECONSTRUCT_RESOLUTION
from sdfrender.data.splits import split_name_argument
from sdfrender.utils.option_types import checked_text, integer


def _checkpoint_problem(name) -> str | None:
    if name == "latest" or (name.isdigit() and not name.startswith("0")):
        return None
    return "latest or an epoch number (a file <name>.pth of ModelParameters/ and LatentCodes/)"


def add_parser(commands) -> None:
    importer = commands.add_parser(
        "import", help="import a DeepSDF or AttentionSDF-paper experiment folder",
        description="Reads a DeepSDF-style experiment (specs.json with NetworkArch deep_sdf_decoder or models, "
        "ModelParameters/, LatentCodes/, the split files, Reconstructions/<epoch>/) and writes an sdfrender "
        "experiment that every command accepts: spec.json, checkpoints/latest.pt (no optimizer state), import.json "
        "(source and what the import changed), and the peer's reconstructions of the checkpoint's epoch as "
        "reconstructions/<split>/imported/. Checkpoints load with torch.load(weights_only=True). See docs/commands.md, "
        "'sdfrender import'.",
    )
    importer.add_argument("source", type=Path, help="the peer's experiment folder (holding specs.json)")
    importer.add_argument("--out", type=Path, required=True, help="the new sdfrender experiment folder")
    importer.add_argument("--data", type=Path, help="an sdfrender dataset of the same shapes, recorded as the experiment's "
                          "dataset (reconstruct and evaluate read it)")
    importer.add_argument("--checkpoint", default="latest", type=checked_text(_checkpoint_problem, "checkpoint"),
                          help="which ModelParameters/LatentCodes file: latest or an epoch (default: latest)")
    importer.add_argument("--split", type=split_name_argument,
                          help="the split the peer's reconstructions are filed under (default: the name of its TestSplit "
                          "file, as 'prepare --split-file' names the dataset's split)")
    importer.add_argument("--resolution", type=integer(minimum=8, maximum=2048, multiple_of=4), default=RECONSTRUCT_RESOLUTION,
                          help=f"marching-cubes grid for reconstructed codes the peer has no mesh of (default: {RECONSTRUCT_RESOLUTION})")
    importer.add_argument("--quiet", action="store_true", help="no progress bar")
    importer.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from sdfrender.experiment.peer_experiments import import_experiment

    record = import_experiment(args.source, args.out, args.data, args.checkpoint, args.split, args.resolution, not args.quiet)
    print(f"imported {record['architecture']} experiment {args.source} (epoch {record['epoch']}) into {args.out}")
    for note in record["notes"]:
        print(f"  note: {note}")
    if record["reconstructed"]:
        print(f"  {len(record['reconstructed'])} reconstructed codes of split {record['reconstructions_split']!r}, "
              f"{len(record['failed'])} without a surface")
    for error in record["failed"]:
        print(f"  failed: {error}")
    return EXIT_FAILURES if record["failed"] else EXIT_OK
