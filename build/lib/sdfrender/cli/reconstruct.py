"""``sdfrender reconstruct``: codes fitted to a split's shapes and meshed (sdfrender.experiment.reconstruct)."""

from __future__ import annotations

import argparse
from pathlib import Path

from sdfrender.cli.common import RECONSTRUCT_RESOLUTION, report_reconstruction
from sdfrender.data.splits import split_name_argument
from sdfrender.utils.option_types import integer, number
from sdfrender_model.fitting import FitSpec


def add_parser(commands) -> None:
    fit_defaults = FitSpec()  # reconstruct's defaults are the fit's
    fitter = commands.add_parser(
        "reconstruct",
        help="fit codes to a split's shapes with the network frozen, and mesh them",
        description="Test-time optimization (DeepSDF's recipe) of every shape of a split, then coarse-to-fine "
        "marching cubes. Resumable; outputs in EXP/reconstructions/<split>/.",
    )
    fitter.add_argument("experiment", type=Path, help="experiment folder made by train")
    fitter.add_argument("--split", default="test", type=split_name_argument,
                        help="split of the dataset to reconstruct (default: test)")
    fitter.add_argument("--data", type=Path, help="dataset folder (default: the one the experiment was trained on)")
    fitter.add_argument("--input", choices=["sdf", "points", "learned"], default="sdf",
                        help="sdf: fit the SDF samples; points: fit the surface point cloud with normals "
                        "(0 on the points, +-0.005 along the normals); learned: no fitting, mesh the codes learned "
                        "in training (training shapes only) (default: sdf)")
    fitter.add_argument("--iterations", type=integer(minimum=1), default=fit_defaults.iterations,
                        help=f"Adam iterations, at least 1; lr drops 10x half-way (default: {fit_defaults.iterations})")
    fitter.add_argument("--samples", type=integer(minimum=2, multiple_of=2), default=fit_defaults.samples,
                        help=f"samples per iteration, half inside and half outside: an even number >= 2 "
                        f"(default: {fit_defaults.samples})")
    fitter.add_argument("--lr", type=number(above=0), default=fit_defaults.lr, help=f"learning rate, > 0 (default: {fit_defaults.lr:g})")
    fitter.add_argument("--precision", choices=["auto", "fp32", "bf16"], default="auto",
                        help="of the fit, and of meshing away from the surface (values near it are fp32); "
                             "auto: bf16 where the CPU has AVX-512 BF16 or AMX, else fp32 (default: auto)")
    fitter.add_argument("--resolution", type=integer(minimum=8, maximum=2048, multiple_of=4), default=RECONSTRUCT_RESOLUTION,
                        help="marching-cubes cells per axis: a multiple of 4 in [8, 2048] (coarse-to-fine meshing works in "
                        f"blocks of 4) (default: {RECONSTRUCT_RESOLUTION})")
    fitter.add_argument("--original-frame", action="store_true", help="also write meshes in each input mesh's frame")
    fitter.add_argument("--quiet", action="store_true", help="no progress bar")
    fitter.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from sdfrender.experiment.reconstruct import reconstruct
    from sdfrender_model.field import default_precision

    precision = default_precision() if args.precision == "auto" else args.precision
    fit = FitSpec(iterations=args.iterations, samples=args.samples, lr=args.lr, lr_drop_at=args.iterations // 2, precision=precision)
    manifest = reconstruct(args.experiment, args.split, args.data, args.input, args.resolution, fit,
                           args.original_frame, progress=not args.quiet)
    return report_reconstruction(args.experiment, args.split, manifest)
