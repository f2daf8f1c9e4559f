"""What every command shares: exit statuses, one-line usage errors, the --evaluator and --input options."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

# exit statuses of every command (README, "Exit status"): 0 done; 1 done, but some shapes failed (or, for
# regress, changed); 2 nothing done: bad input, usage or environment, said in one line; 130 interrupted
EXIT_OK, EXIT_FAILURES, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
RECONSTRUCT_RESOLUTION = 256


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a bad command line in one line (naming the option) and exits 2."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def evaluator_option() -> dict:
    """``add_argument`` keywords of --evaluator (evaluate, regress, render): auto becomes the evaluator it
    stands for on this machine."""
    from sdfrender.render.evaluators import AUTO, EVALUATORS, resolve_evaluator

    return dict(choices=(AUTO, *EVALUATORS), type=resolve_evaluator)


def input_option(what: str) -> dict:
    """``add_argument`` keywords of --input of evaluate and compare: a reconstruction input, tag included."""
    from sdfrender.experiment.layout import RECONSTRUCTION_INPUTS, input_problem
    from sdfrender.utils.option_types import checked_text

    return dict(type=checked_text(input_problem, "input"), metavar="INPUT",
                help=f"{what}: {', '.join(RECONSTRUCTION_INPUTS)}, or one of them with the tag it was reconstructed "
                "under (e.g. views-1view)")


def report_reconstruction(experiment: Path, split: str, manifest: dict) -> int:
    """Print what a reconstruction of ``split`` did; return its exit status."""
    from sdfrender.experiment.layout import ReconstructionLayout, input_name

    failed = [record["error"] for record in manifest["shapes"].values() if record["status"] != "ok"]
    input = input_name(manifest["settings"]["input"], manifest["settings"].get("tag", ""))
    print(f"reconstructed {len(manifest['shapes']) - len(failed)} shapes of split {split!r} from {input}, {len(failed)} failed; "
          f"in {ReconstructionLayout(Path(experiment), split, input).root}")
    for error in failed:
        print(f"  failed: {error}", file=sys.stderr)
    return EXIT_FAILURES if failed else EXIT_OK
