"""``sdfrender demo``: the whole loop on the shipped default model (sdfrender.demo)."""

from __future__ import annotations

import argparse
from pathlib import Path

from sdfrender.cli.common import EXIT_OK
from sdfrender.experiment.layout import ExperimentLayout


def add_parser(commands) -> None:
    demo = commands.add_parser(
        "demo", help="the whole loop on the shipped default model: prepare, mesh, render, evaluate (offline, minutes)",
        description="Prepares the default model's shapes (the shipped CC0 meshes and generated solids), meshes the "
        "model's codes, renders GT and neural turntables over the evaluation rig and writes mesh and image metrics. "
        "Resumable.",
    )
    demo.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default: out/demo)")
    demo.add_argument("--retrain", action="store_true",
                      help="train the default model from scratch (scenes/default/default.json) instead of using the shipped one")
    demo.add_argument("--quiet", action="store_true", help="no progress bars")
    demo.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from sdfrender.demo import run_demo
    from sdfrender.render.backend import use_backend

    use_backend("auto")
    report = run_demo(args.out, retrain=args.retrain, progress=not args.quiet)
    evaluation = ExperimentLayout(args.out / "experiment").evaluation(report["split"], report["input"])
    print(f"demo: {report['shapes_ok']} shapes of the {'retrained' if args.retrain else 'shipped'} default model evaluated; "
          f"metrics in {evaluation.metrics}, turntables in {evaluation.root / 'renders'}/<class>/<id>/turntable.gif")
    for name, values in report["summary"].items():
        if values["mean"] is not None:
            print(f"  {name:<24} mean {values['mean']:.4f}  median {values['median']:.4f}")
    print(f"open the report: {evaluation.report}")
    return EXIT_OK
