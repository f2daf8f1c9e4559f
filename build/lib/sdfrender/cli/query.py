"""``sdfrender query``: a shape's SDF at given points, for scripts and for checking imports."""

from __future__ import annotations

import argparse
from pathlib import Path

from sdfrender.cli.common import EXIT_OK
from sdfrender.data.shape_ids import shape_id_argument


def add_parser(commands) -> None:
    query = commands.add_parser(
        "query", help="SDF values of a shape at given points",
        description="Reads P.npy, an (N, 3) array of points in the experiment's unit-sphere frame, and writes the "
        "shape's SDF at them (float32, N values, unit-sphere units; negative inside) to --out as .npy. The shape is a "
        "training shape (its learned code) or a reconstructed one (its fitted code).",
    )
    query.add_argument("experiment", type=Path, help="a trained (or imported) experiment")
    query.add_argument("--shape", required=True, type=shape_id_argument, help="shape id <class>/<id>")
    query.add_argument("--points", type=Path, required=True, help="an (N, 3) .npy array of finite points")
    query.add_argument("--out", type=Path, required=True, help="the .npy file to write")
    query.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from sdfrender.experiment.shapes import load_shape
    from sdfrender.utils.atomic_io import write_npy
    from sdfrender_model.array_files import read_points

    points = read_points(args.points)
    field = load_shape(args.experiment, args.shape).field
    write_npy(args.out, field.evaluate(points))
    print(f"wrote the SDF of {args.shape} at {len(points)} points to {args.out}")
    return EXIT_OK
