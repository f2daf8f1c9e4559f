"""``sdfrender evaluate``: mesh and image metrics of a split's reconstructions and the report (sdfrender.eval.evaluate)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sdfrender.cli.common import (
    EXIT_FAILURES, EXIT_OK, RECONSTRUCT_RESOLUTION, evaluator_option, input_option, merge_command, report_reconstruction,
    run_sharded, shard_option, shows_progress,
)
from sdfrender.data.splits import split_name_argument
from sdfrender.experiment.layout import ExperimentLayout, chosen_input
from sdfrender.render.turntable import DEFAULT_EVALUATOR


def add_parser(commands) -> None:
    evaluator = commands.add_parser(
        "evaluate", help="mesh and image metrics of a split's reconstructions: EXP/eval/<split>/<input>/metrics.json, "
        "metrics.csv, report.html",
        description="Mesh metrics of each reconstruction against the dataset's surface samples, and image metrics of "
        "its sphere-traced SDF against Mitsuba renders of the GT mesh over the 'evaluation' rig (renders kept in "
        "EXP/eval/<split>/<input>/renders/ and reused by later runs), written to metrics.json, metrics.csv and report.html "
        "there. "
        "Runs 'reconstruct' with its defaults first when the split has no reconstructions. Conventions: docs/metrics.md.",
    )
    evaluator.add_argument("experiment", type=Path, help="experiment folder with reconstructions")
    evaluator.add_argument("--split", default="test", type=split_name_argument,
                           help="split of the dataset whose reconstructions to evaluate (default: test)")
    evaluator.add_argument("--input", **input_option("the reconstructions to score, by what their codes were fitted to "
                                                     "(default: the only input the split has reconstructions from)"))
    evaluator.add_argument("--data", type=Path, help="dataset folder (default: the one the experiment was trained on)")
    evaluator.add_argument("--no-images", action="store_true", help="mesh metrics only: no renders, no image metrics")
    evaluator.add_argument("--evaluator", **evaluator_option(), default=DEFAULT_EVALUATOR,
                           help=f"SDF evaluator of the tracer, as for render (default: {DEFAULT_EVALUATOR})")
    evaluator.add_argument("--rig", default="evaluation", help="views of the image metrics: shipped rig name or rig JSON (default: evaluation)")
    evaluator.add_argument("--shard", **shard_option())
    evaluator.add_argument("--quiet", action="store_true", help="no progress bars")
    evaluator.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from sdfrender.eval.evaluate import evaluate, merge_evaluation
    from sdfrender.experiment.layout import reconstructed_inputs
    from sdfrender.experiment.reconstruct import reconstruct
    from sdfrender.render.backend import use_backend
    from sdfrender.render.rigs import load_rig
    from sdfrender.utils.shards import torchrun_world
    from sdfrender_model.checkpoint import require_checkpoint
    from sdfrender_model.field import default_precision
    from sdfrender_model.fitting import FitSpec

    require_checkpoint(args.experiment)  # before offering to reconstruct
    load_rig(args.rig)  # a bad rig is refused before any work
    if not args.no_images:
        use_backend("auto")
    alone = args.shard is None and torchrun_world() == 1
    if alone and not reconstructed_inputs(args.experiment, args.split) and args.input in (None, "sdf"):
        print(f"evaluate: no reconstructions of split {args.split!r} yet; running 'sdfrender reconstruct' with its "
              "defaults first", file=sys.stderr)
        fit = FitSpec(precision=default_precision())
        manifest = reconstruct(args.experiment, args.split, args.data, "sdf", RECONSTRUCT_RESOLUTION, fit,
                               progress=not args.quiet)
        report_reconstruction(args.experiment, args.split, manifest)
    return run_sharded(
        args.shard,
        lambda shard: evaluate(args.experiment, args.split, args.data, images=not args.no_images, evaluator=args.evaluator,
                               rig=args.rig, progress=shows_progress(args), input=args.input, shard=shard),
        lambda: merge_evaluation(args.experiment, args.split, chosen_input(args.experiment, args.split, args.input)),
        lambda report, shard: report_evaluation(args.experiment, args.split, report, shard),
        merge_command(args.experiment, args.split))


def report_evaluation(experiment: Path, split: str, report: dict, shard=None) -> int:
    """Print what an evaluation of ``split`` (or of one shard of it) found; return its exit status."""
    out = ExperimentLayout(experiment).evaluation(split, report["input"])
    failed = [entry.get("error") or shape_id for shape_id, entry in report["shapes"].items() if entry["status"] != "ok"]
    if shard is not None and not shard.whole:
        print(f"{len(report['shapes']) - len(failed)} shapes of shard {shard} of split {split!r} from {report['input']} "
              f"scored, {len(failed)} failed; in {shard.folder(out.root)}")
    else:
        print(f"{report['shapes_ok']} shapes of split {split!r} from {report['input']} scored, {report['shapes_failed']} "
              f"failed; {out.metrics}, report: {out.report}")
        for name, values in report["summary"].items():
            if values["mean"] is not None:
                print(f"  {name:<24} mean {values['mean']:.4f}  median {values['median']:.4f}")
    for error in failed:
        print(f"  failed: {error}", file=sys.stderr)
    return EXIT_FAILURES if failed or not report["shapes"] else EXIT_OK
