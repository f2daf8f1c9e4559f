"""``sdfrender reconstruct``: codes fitted to a split's shapes and meshed (sdfrender.experiment.reconstruct)."""

from __future__ import annotations

import argparse
from pathlib import Path

from sdfrender.cli.common import (
    RECONSTRUCT_RESOLUTION, merge_command, report_reconstruction, run_sharded, shard_option, shows_progress,
)
from sdfrender.data.splits import split_name_argument
from sdfrender.experiment.layout import tag_problem
from sdfrender.experiment.view_fitting import LOSS_TERMS, ViewFitSpec, loss_weights, schedule_levels
from sdfrender.utils.option_types import checked_text, integer, number
from sdfrender_model.fitting import FREE_SPACE_DISTANCE, FitSpec


def add_parser(commands) -> None:
    fit_defaults = FitSpec()  # reconstruct's defaults are the fit's
    fitter = commands.add_parser(
        "reconstruct",
        help="fit codes to a split's shapes with the network frozen, and mesh them",
        description="Test-time optimization (DeepSDF's recipe) of every shape of a split, then coarse-to-fine "
        "marching cubes. Resumable; outputs in EXP/reconstructions/<split>/<input>/, so reconstructions of a "
        "split from different inputs sit side by side.",
    )
    fitter.add_argument("experiment", type=Path, help="experiment folder made by train")
    fitter.add_argument("--split", default="test", type=split_name_argument,
                        help="split of the dataset to reconstruct (default: test)")
    fitter.add_argument("--data", type=Path, help="dataset folder (default: the one the experiment was trained on)")
    fitter.add_argument("--input", choices=["sdf", "points", "views", "learned"], default="sdf",
                        help="sdf: fit the SDF samples; points: fit the surface point cloud with normals "
                        "(0 on the points, +-0.005 along the normals); views: fit depth, normal and silhouette images "
                        "of the dataset's mesh over --rig through the sphere tracer, from the mean code; learned: no "
                        "fitting, mesh the codes learned in training (training shapes only) (default: sdf)")
    view_defaults = ViewFitSpec()
    fitter.add_argument("--rig", default=view_defaults.rig,
                        help=f"--input views: shipped rig name or rig JSON of the views (default: {view_defaults.rig})")
    fitter.add_argument("--images", type=Path, help="--input views: fit the user's own images instead, IMAGES/<class>/<id>/ "
                        "holding cameras.json and NNN_depth.exr (ray distance), optional NNN_normal.exr and NNN_mask.png "
                        "per view, in the shape's unit-sphere frame (docs/commands.md); the shapes are those folders")
    fitter.add_argument("--views", type=integer(minimum=1), help="--input views: the rig's (or the images') first this many "
                        "views (1: completion from a single view; default: all)")
    fitter.add_argument("--rays-per-view", type=integer(minimum=0), default=view_defaults.rays_per_view,
                        help="--input views: pixels of each view fitted per iteration, drawn at random (0: every pixel) "
                        f"(default: {view_defaults.rays_per_view})")
    fitter.add_argument("--schedule", type=checked_text(_schedule_problem, "schedule"),
                        default=",".join(f"{size}:{count}" for size, count in zip(view_defaults.levels, view_defaults.iterations)),
                        help="--input views: image size:iterations per level, coarse to fine "
                        f"(default: {','.join(f'{size}:{count}' for size, count in zip(view_defaults.levels, view_defaults.iterations))})")
    default_weights = ",".join(f"{term}={getattr(view_defaults, f'{term}_weight'):g}" for term in LOSS_TERMS)
    fitter.add_argument("--losses", type=checked_text(_losses_problem, "losses"), default=",".join(LOSS_TERMS),
                        help="--input views: the image terms fitted, comma-separated, of depth, normal and silhouette, "
                        "each optionally with its weight (term=weight); the others are left out "
                        f"(default: {default_weights}, DIST's weights)")
    fitter.add_argument("--iterations", type=integer(minimum=1), default=fit_defaults.iterations,
                        help=f"--input sdf or points: Adam iterations, at least 1; lr drops 10x half-way (--input views: "
                        f"--schedule) (default: {fit_defaults.iterations})")
    fitter.add_argument("--samples", type=integer(minimum=2, multiple_of=2), default=fit_defaults.samples,
                        help=f"--input sdf or points: samples per iteration, half inside and half outside: an even number >= 2 "
                        f"(default: {fit_defaults.samples})")
    fitter.add_argument("--lr", type=number(above=0), default=fit_defaults.lr, help=f"--input sdf or points: learning rate, > 0 (default: {fit_defaults.lr:g})")
    fitter.add_argument("--free-space", type=number(minimum=0, maximum=0.9), default=fit_defaults.free_space,
                        help=f"--input sdf: share of each iteration's samples drawn from those farther than {FREE_SPACE_DISTANCE:g} "
                        "from the surface, in [0, 0.9]; the rest as DeepSDF draws them. 0.3 removed most spurious parts of "
                        "a locally-conditioned model's fits (docs/benchmarks.md, Ablation) (default: 0, DeepSDF's recipe)")
    fitter.add_argument("--batch", type=integer(minimum=1), default=1,
                        help="--input sdf or points: shapes fitted at once, in one forward and backward through the network "
                        "per iteration; each shape's result is its own fit's up to rounding. On a CPU 1 to 4 cost about the "
                        "same per shape (README, Fitting many shapes) (default: 1)")
    fitter.add_argument("--precision", choices=["auto", "fp32", "bf16"], default="auto",
                        help="of the fit, and of meshing away from the surface (values near it are fp32); "
                             "auto: bf16 where the CPU has AVX-512 BF16 or AMX, else fp32 (default: auto)")
    fitter.add_argument("--resolution", type=integer(minimum=8, maximum=2048, multiple_of=4), default=RECONSTRUCT_RESOLUTION,
                        help="marching-cubes cells per axis: a multiple of 4 in [8, 2048] (coarse-to-fine meshing refines "
                        f"blocks of 2 cells found in blocks of 4 and 8) (default: {RECONSTRUCT_RESOLUTION})")
    fitter.add_argument("--original-frame", action="store_true", help="also write meshes in each input mesh's frame")
    fitter.add_argument("--tag", type=checked_text(tag_problem, "tag"),
                        help="write to EXP/reconstructions/<split>/<input>-<TAG>/ instead, so fits of one input with other "
                        "settings sit beside it (e.g. --input views --views 1 --tag 1view; evaluate and compare then take "
                        "--input views-1view): lower-case letters, digits, '_' and '.'")
    fitter.add_argument("--shard", **shard_option())
    fitter.add_argument("--quiet", action="store_true", help="no progress bar")
    fitter.set_defaults(run=run)


def _losses_problem(text) -> str | None:
    if loss_weights(text) is None:
        return (f"one or more of {', '.join(LOSS_TERMS)}, comma-separated, each once, each optionally with a weight "
                "above 0, e.g. depth,normal,silhouette=10")
    return None


def _schedule_problem(text) -> str | None:
    if schedule_levels(text) is None:
        return "size:iterations pairs separated by commas, each size in [8, 1024] and at least 1 iteration, e.g. 32:100,64:60"
    return None


def run(args: argparse.Namespace) -> int:
    from sdfrender.experiment.layout import ReconstructError, ReconstructionLayout, input_name
    from sdfrender.experiment.reconstruct import merge_reconstruction, reconstruct
    from sdfrender.render.rigs import load_rig
    from sdfrender_model.field import default_precision

    precision = default_precision() if args.precision == "auto" else args.precision
    if args.free_space and args.input != "sdf":
        raise ReconstructError(f"--free-space {args.free_space:g}: only --input sdf has samples far from the surface "
                               "(point-cloud samples lie within 0.005 of it; views and learned codes fit no samples)")
    if args.batch > 1 and args.input not in ("sdf", "points"):
        raise ReconstructError(f"--batch {args.batch}: only --input sdf and points fit in batches (views fit one shape at a time, "
                           "learned codes are not fitted)")
    if args.input == "views":
        from sdfrender.render.backend import use_backend

        if args.images is None:
            load_rig(args.rig)  # a bad rig is refused before any shape is fitted
        use_backend("auto")  # the views are traced and rendered in Dr.Jit and Mitsuba
        levels = schedule_levels(args.schedule)
        fit = ViewFitSpec(levels=tuple(size for size, _ in levels), iterations=tuple(count for _, count in levels),
                          rig=args.rig, images=str(args.images.resolve()) if args.images else "", views=args.views or 0,
                          rays_per_view=args.rays_per_view).with_losses(loss_weights(args.losses))
    else:
        fit = FitSpec(iterations=args.iterations, samples=args.samples, lr=args.lr, lr_drop_at=args.iterations // 2,
                      precision=precision, free_space=args.free_space)
    layout = ReconstructionLayout(args.experiment, args.split, input_name(args.input, args.tag or ""))
    return run_sharded(
        args.shard,
        lambda shard: reconstruct(args.experiment, args.split, args.data, args.input, args.resolution, fit, args.original_frame,
                                  progress=shows_progress(args), tag=args.tag or "", shard=shard,
                                  batch=args.batch),
        lambda: merge_reconstruction(layout),
        lambda manifest, shard: report_reconstruction(args.experiment, args.split, manifest, shard),
        merge_command(args.experiment, args.split))
