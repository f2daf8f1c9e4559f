"""``sdfrender render``: turntables of a neural SDF beside its GT mesh (sdfrender.render.turntable)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sdfrender.cli.common import EXIT_OK, evaluator_option, run_sharded, shard_option, shows_progress
from sdfrender.data.shape_ids import shape_id_argument
from sdfrender.render.turntable import DEFAULT_EVALUATOR
from sdfrender.utils.option_types import integer


def add_parser(commands) -> None:
    renderer = commands.add_parser(
        "render",
        help="turntable renders of a neural SDF (Dr.Jit sphere tracing) beside its GT mesh (Mitsuba 3)",
        description="Per frame: depth and normal EXRs, PNG previews and error maps of the neural SDF and the "
        "ground-truth mesh seen through the same pixel-centre rays; a turntable GIF; render.json with timings "
        "and image metrics. Resumable: a rerun with the same arguments keeps the frames already rendered. "
        "See docs/commands.md, 'sdfrender render'.",
    )
    renderer.add_argument("--shape", type=shape_id_argument,
                          help="shape id <class>/<id>: a training or reconstructed shape of the experiment")
    renderer.add_argument("--experiment", type=Path, help="experiment folder (default: the shipped default model)")
    renderer.add_argument("--mesh", type=Path, help="render this mesh alone (normalized to the unit sphere as prepare does)")
    renderer.add_argument("--rig", default="turntable", help="shipped rig name (turntable, evaluation) or rig JSON file (default: turntable)")
    renderer.add_argument("--frames", type=integer(minimum=1), help="override the rig's frame count (at least 1)")
    renderer.add_argument("--resolution", type=integer(minimum=8, maximum=4096),
                          help="override the rig's image size in pixels, in [8, 4096]")
    renderer.add_argument("--evaluator", **evaluator_option(), default=DEFAULT_EVALUATOR,
                          help="how the tracer evaluates the network: Dr.Jit cooperative vectors, the torch module in "
                          "fp32, or torch marching in bf16 with fp32 near the surface; auto: torch-bf16 where the CPU "
                          "has AMX, else torch (default: auto)")
    renderer.add_argument("--device", choices=["cpu", "cuda", "auto"], default="auto",
                          help="Mitsuba and Dr.Jit backend: cpu (llvm_ad_rgb), cuda (cuda_ad_rgb); auto: cuda where "
                               "Dr.Jit has a CUDA backend, else cpu (default: auto)")
    renderer.add_argument("--out", type=Path, help="output folder (default: EXP/renders/<shape>/<rig>; with the shipped "
                          "model renders/<shape>/<rig>, with --mesh renders/<mesh>/<rig>, in the working directory)")
    renderer.add_argument("--shard", **shard_option("frames", "the same render without --shard renders what the shards left "
                                                    "and assembles render.json and turntable.gif"))
    renderer.add_argument("--quiet", action="store_true", help="no progress bar")
    renderer.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from sdfrender.experiment.layout import ExperimentLayout
    from sdfrender.render.backend import use_backend
    from sdfrender.render.rigs import load_rig
    from sdfrender.render.turntable import RenderError, render_turntable
    from sdfrender.utils.shards import WHOLE, locked_for

    rig = load_rig(args.rig).with_overrides(args.frames, args.resolution)
    if (args.mesh is None) == (args.shape is None):
        both = ", not both" if args.mesh is not None else ""
        raise RenderError(f"give either --shape ID (a shape of --experiment, default: the shipped model) or --mesh PATH{both}")
    if args.mesh is not None and args.experiment is not None:
        raise RenderError("--experiment goes with --shape; --mesh renders a mesh file alone")
    use_backend(args.device)
    if args.mesh is not None:
        from sdfrender.data.prepare import load_normalized

        mesh, _ = load_normalized(args.mesh)
        out = args.out or Path("renders") / args.mesh.stem / rig.name
        subject = dict(gt_mesh=(mesh.vertices, mesh.faces), label=args.mesh.name, gt_source=str(args.mesh))
    else:
        from sdfrender.experiment.shapes import load_shape
        from sdfrender.experiment.shipped_default import shipped_experiment

        experiment = args.experiment or shipped_experiment()
        shape = load_shape(experiment, args.shape)
        if shape.gt_mesh is None:
            print(f"warning: {args.shape}: its dataset's GT mesh is not at hand; rendering the neural SDF alone", file=sys.stderr)
        # the shipped model's folder belongs to the installation: its renders go into the working directory
        out = args.out or ExperimentLayout(args.experiment or Path()).renders(args.shape, rig.name)
        subject = dict(field=shape.field, gt_mesh=shape.gt_mesh, evaluator=args.evaluator, label=args.shape, gt_source=shape.gt_source)

    def render(shard):
        with locked_for(shard, out, "render"):
            return render_turntable(rig, out, progress=shows_progress(args), shard=shard, **subject)

    return run_sharded(args.shard, render, lambda: render(WHOLE), lambda report, shard: _report(report, shard, rig, out),
                       "the same 'sdfrender render' without --shard renders what they left and assembles render.json and the GIF")


def _report(report: dict, shard, rig, out: Path) -> int:
    """Print what a render (or one shard of it) did."""
    import numpy as np

    part = f"frames of shard {shard} of" if not shard.whole else "frames of"
    seconds = [frame["seconds_neural"] for frame in report["frames"]]
    timing = f" (neural {np.median(seconds):.2f} s per frame, median)" if report["evaluator"] and seconds else ""
    print(f"rendered {len(report['frames'])} {part} {report['shape']} at {rig.resolution}^2 into {out}{timing}")
    if shard.whole and report["image_metrics"]:
        print("  " + ", ".join(f"{name} {value:.4g}" for name, value in report["image_metrics"].items()))
    return EXIT_OK
