"""The AttentionSDF ablation (the paper's Table 2) at CPU size: train, reconstruct, evaluate, compare.

Every variant's shipped CPU spec is trained with the same budget on the
same training split, reconstructs the same held-out split, and is evaluated
with mesh and image metrics; then ``sdfrender compare`` writes the table.
Each stage runs the public CLI and is resumable: rerunning the same command
skips finished work.

    python bench/ablation.py --data DATA --train-split air30 --test-split air_test8 --out ablation

The defaults are the specs' own budget (300 epochs, learning rates halved at
150) and reconstruction's (800 fitting iterations), with meshes at 128^3 and
image metrics at 128 px: a few hours on 2 cores. ``--epochs N`` trains every
variant for N epochs instead (the learning-rate step half-way), for a quick
comparison at an equal, smaller budget. ``--seeds K`` trains each of
``--seeded VARIANT...`` (default: every variant) with training seeds 0 to
K-1, seed s > 0 into ``OUT/<variant>-seed<s>``; ``compare`` makes one row of
each variant's seeds (their mean and spread) and keeps each seed's row in
compare.csv.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from sdfrender_model.spec import SHIPPED_SPECS

VARIANTS = [
    "deepsdf-cpu",
    "attention-self-cpu",
    "attention-cross-coords-cpu",
    "attention-cross-latent-cpu",
    "attention-single-token-cpu",
    "attention-self-pe-cpu",
    "local-attention-self-pe-cpu",
]


def sdfrender(*args: str) -> None:
    command = [sys.executable, "-m", "sdfrender", *args]
    print("+", " ".join(command[2:]), flush=True)
    subprocess.run(command, check=True)


def ablation_spec(variant: str, epochs: int | None, out: Path, seed: int = 0) -> Path:
    """The shipped spec, with ``epochs`` (the learning-rate step half-way) if given and training seed ``seed``,
    written once into OUT/specs/."""
    path = out / "specs" / f"{seeded_name(variant, seed)}.json"
    if not path.is_file():
        spec = json.loads((SHIPPED_SPECS / f"{variant}.json").read_text())
        spec["training"]["seed"] = seed
        if epochs is not None:
            training = spec["training"]
            training.update(epochs=epochs, lr_step_epochs=max(1, epochs // 2),
                            checkpoint_every=min(training.get("checkpoint_every", epochs), epochs))
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(spec, indent=2) + "\n")
    return path


def seeded_name(variant: str, seed: int) -> str:
    """A variant's experiment (and spec) name for a training seed: the variant's own for seed 0."""
    return variant if seed == 0 else f"{variant}-seed{seed}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="dataset folder made by prepare")
    parser.add_argument("--train-split", default="train")
    parser.add_argument("--test-split", default="test")
    parser.add_argument("--out", required=True, help="folder of the experiments and the comparison")
    parser.add_argument("--epochs", type=int, help="train every variant this many epochs (default: the spec's own)")
    parser.add_argument("--iterations", type=int, default=800, help="reconstruction iterations (default: 800)")
    parser.add_argument("--resolution", type=int, default=128, help="marching-cubes resolution")
    parser.add_argument("--free-space", type=float, default=0.0,
                        help="reconstruct's --free-space for every variant (default: 0, DeepSDF's draw)")
    parser.add_argument("--precision", default="bf16", choices=["fp32", "bf16"], help="training precision")
    parser.add_argument("--rig", default=str(Path(__file__).parent / "ablation_rig.json"),
                        help="views of the image metrics (default: the evaluation rig at 128 px)")
    parser.add_argument("--variants", nargs="+", default=VARIANTS, choices=VARIANTS)
    parser.add_argument("--seeds", type=int, default=1, help="training seeds 0 to K-1 of each --seeded variant (default: 1)")
    parser.add_argument("--seeded", nargs="+", choices=VARIANTS, help="the variants trained with --seeds seeds (default: all)")
    args = parser.parse_args()

    out = Path(args.out)
    experiments = []
    runs = [(variant, seed) for variant in args.variants
            for seed in range(args.seeds if args.seeded is None or variant in args.seeded else 1)]
    for variant, seed in runs:
        experiment = out / seeded_name(variant, seed)
        start = time.perf_counter()
        spec = ablation_spec(variant, args.epochs, out, seed)
        resume = ["--resume"] if (experiment / "checkpoints" / "latest.pt").is_file() else []
        sdfrender("train", "--spec", str(spec), "--data", args.data, "--split", args.train_split,
                  "--out", str(experiment), "--precision", args.precision, "--quiet", *resume)
        sdfrender("reconstruct", str(experiment), "--split", args.test_split, "--iterations", str(args.iterations),
                  "--resolution", str(args.resolution), "--free-space", str(args.free_space), "--quiet")
        sdfrender("evaluate", str(experiment), "--split", args.test_split, "--rig", args.rig, "--quiet")
        print(f"{experiment.name}: {time.perf_counter() - start:.0f} s", flush=True)
        experiments.append(str(experiment))
    sdfrender("compare", *experiments, "--split", args.test_split, "--out", str(out / "compare"))


if __name__ == "__main__":
    main()
