"""One split reconstructed from SDF samples, from 8 views and from 1 view, evaluated and compared, through the CLI.

Runs, for experiment EXP and split SPLIT, what a user runs (each step resumes, so an
interrupted run goes on where it stopped):

    sdfrender reconstruct EXP --split SPLIT --input sdf
    sdfrender reconstruct EXP --split SPLIT --input views                          # the fitting rig's 8 views
    sdfrender reconstruct EXP --split SPLIT --input views --views 1 --tag 1view    # its first view alone
    sdfrender evaluate EXP --split SPLIT --input sdf | views | views-1view          # over the evaluation rig
    sdfrender compare EXP --split SPLIT --out OUT

then prints the compare table, and per input the seconds per shape of fit and mesh
(``reconstruct.json``'s fit_seconds + mesh_seconds: median and worst) and the median ratio
of each view input's chamfer_deepsdf to the SDF fits' (the ratio of the medians, as
``compare``'s median column).

    python bench/compare_inputs.py EXP [--split air_test8] [--out OUT] [--resolution 256]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sdfrender.experiment.layout import EvaluationLayout, ReconstructionLayout  # noqa: E402

INPUTS = {"sdf": ["--input", "sdf"], "views": ["--input", "views"],
          "views-1view": ["--input", "views", "--views", "1", "--tag", "1view"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("experiment", type=Path)
    parser.add_argument("--split", default="air_test8")
    parser.add_argument("--out", type=Path, help="compare's folder (default: EXP/compare_inputs/<split>)")
    parser.add_argument("--resolution", type=int, default=256, help="marching-cubes cells per axis (reconstruct's default)")
    args = parser.parse_args()
    out = args.out or args.experiment / "compare_inputs" / args.split
    for name, options in INPUTS.items():
        sdfrender("reconstruct", args.experiment, "--split", args.split, *options, "--resolution", str(args.resolution), "--quiet")
        sdfrender("evaluate", args.experiment, "--split", args.split, "--input", name, "--quiet")
    sdfrender("compare", args.experiment, "--split", args.split, "--out", out)
    medians = {name: median_chamfer(args.experiment, args.split, name) for name in INPUTS}
    print(f"{'input':<14}{'shapes':>7}{'s/shape median':>16}{'worst':>8}{'chamfer median':>16}{'vs sdf':>8}")
    for name in INPUTS:
        shapes = json.loads(ReconstructionLayout(args.experiment, args.split, name).manifest.read_text())["shapes"].values()
        seconds = [shape["fit_seconds"] + shape["mesh_seconds"] for shape in shapes if "fit_seconds" in shape]
        print(f"{name:<14}{len(seconds):>7}{statistics.median(seconds):>16.1f}{max(seconds):>8.1f}"
              f"{medians[name]:>16.3f}{medians[name] / medians['sdf']:>7.2f}x")


def sdfrender(*arguments) -> None:
    print("$ sdfrender " + " ".join(str(argument) for argument in arguments), flush=True)
    status = subprocess.run([sys.executable, "-m", "sdfrender", *map(str, arguments)]).returncode
    if status not in (0, 1):  # 1: some shapes failed, which the table shows
        sys.exit(f"sdfrender {arguments[0]} exited with {status}")


def median_chamfer(experiment: Path, split: str, input: str) -> float:
    return json.loads(EvaluationLayout(experiment, split, input).metrics.read_text())["summary"]["chamfer_deepsdf"]["median"]


if __name__ == "__main__":
    main()
