"""``sdfrender export``: a DeepSDF-architecture experiment in DeepSDF's own format (sdfrender.experiment.peer_experiments)."""

from __future__ import annotations

import argparse
from pathlib import Path

from sdfrender.cli.common import EXIT_OK


def add_parser(commands) -> None:
    exporter = commands.add_parser(
        "export", help="write an experiment in DeepSDF's format",
        description="Writes specs.json, the split files, ModelParameters/latest.pth (DataParallel names, as DeepSDF's "
        "trainer saves them), LatentCodes/latest.pth and the reconstructed codes and meshes as "
        "Reconstructions/<epoch>/, loadable by DeepSDF's own Decoder and scripts. Only networks without attention, "
        "positional encoding or local codes have a DeepSDF form.",
    )
    exporter.add_argument("experiment", type=Path, help="a trained sdfrender experiment")
    exporter.add_argument("--out", type=Path, required=True, help="the DeepSDF experiment folder to write")
    exporter.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from sdfrender.experiment.peer_experiments import export_experiment

    summary = export_experiment(args.experiment, args.out)
    print(f"exported {summary['shapes']} training codes and {len(summary['reconstructed'])} reconstructed ones "
          f"(epoch {summary['epoch']}) into {args.out}")
    return EXIT_OK
