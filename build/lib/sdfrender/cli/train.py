"""``sdfrender train``: an auto-decoder trained on a split of a dataset (sdfrender.experiment.training)."""

from __future__ import annotations

import argparse
from pathlib import Path

from sdfrender.cli.common import EXIT_OK
from sdfrender.data.splits import split_name_argument
from sdfrender.utils.option_types import integer


def add_parser(commands) -> None:
    trainer = commands.add_parser(
        "train",
        help="train a DeepSDF / AttentionSDF auto-decoder on a prepared dataset",
        description="Train an auto-decoder with DeepSDF's recipe. Under torchrun "
        "(torchrun --nproc_per_node N -m sdfrender train ...) the work is split across processes.",
    )
    trainer.add_argument("--spec", required=True, help="spec file, or a shipped spec name (e.g. deepsdf-cpu; README, 'Commands')")
    trainer.add_argument("--data", type=Path, required=True, help="dataset folder made by prepare")
    trainer.add_argument("--out", type=Path, required=True, help="experiment folder to write")
    trainer.add_argument("--split", default="train", type=split_name_argument,
                         help="split of the dataset to train on (default: train)")
    trainer.add_argument("--device", choices=["cpu", "cuda", "auto"], default="auto",
                         help="where torch trains; auto: cuda where torch sees a GPU, else cpu (default: auto)")
    trainer.add_argument("--precision", choices=["fp32", "bf16"], default="fp32", help="bf16 autocast (default: fp32)")
    trainer.add_argument("--resume", action="store_true", help="continue the experiment from its last checkpoint")
    trainer.add_argument("--chunk-samples", type=integer(minimum=1), default=8192,
                         help="samples per forward/backward pass, at least 1; larger batches accumulate gradients "
                         "(default: 8192)")
    trainer.add_argument("--quiet", action="store_true", help="no progress bar")
    trainer.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from sdfrender.experiment.training import train_on_dataset
    from sdfrender_model.spec import resolve_spec
    from sdfrender_model.training import TrainOptions

    options = TrainOptions(device=args.device, precision=args.precision, resume=args.resume, progress=not args.quiet,
                           chunk_samples=args.chunk_samples)
    summary = train_on_dataset(resolve_spec(args.spec), args.data, args.split, args.out, options)
    if summary["writer"]:
        print(f"trained {summary['shapes']} shapes to epoch {summary['epoch']}, loss {summary['loss']:.5f}; "
              f"experiment in {args.out}")
    return EXIT_OK
