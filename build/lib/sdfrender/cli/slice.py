"""``sdfrender slice``: a PNG cross-section of a mesh's signed distance (sdfrender.data.sdf_slice)."""

from __future__ import annotations

import argparse
from pathlib import Path

from sdfrender.cli.common import EXIT_OK
from sdfrender.utils.option_types import integer, number


def add_parser(commands) -> None:
    slicer = commands.add_parser(
        "slice", help="write a PNG cross-section of a mesh's signed distance (to check signs by eye)"
    )
    slicer.add_argument("mesh", type=Path, help="mesh file; it is normalized to the unit sphere as prepare does")
    slicer.add_argument("--out", type=Path, required=True, help="PNG to write")
    slicer.add_argument("--axis", choices=["x", "y", "z"], default="z", help="axis normal to the plane (default: z)")
    slicer.add_argument("--offset", type=number(minimum=-1, maximum=1), default=0.0,
                        help="plane position along the axis, in [-1, 1] (default: 0)")
    slicer.add_argument("--resolution", type=integer(minimum=2, maximum=4096), default=256,
                        help="pixels per side, in [2, 4096] (default: 256)")
    slicer.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from sdfrender.data.sdf_slice import write_slice

    sdf = write_slice(args.mesh, args.out, args.axis, args.offset, args.resolution)
    print(f"wrote {args.out} ({(sdf < 0).mean():.1%} of the slice inside)")
    return EXIT_OK
