"""What every command shares: exit statuses, one-line usage errors, the --evaluator option."""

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


def report_reconstruction(experiment: Path, split: str, manifest: dict) -> int:
    """Print what a reconstruction of ``split`` did; return its exit status."""
    from sdfrender.experiment.layout import ReconstructionLayout

    failed = [record["error"] for record in manifest["shapes"].values() if record["status"] != "ok"]
    source = manifest["settings"]["input"]
    print(f"reconstructed {len(manifest['shapes']) - len(failed)} shapes of split {split!r} from {source}, {len(failed)} failed; "
          f"in {ReconstructionLayout(Path(experiment), split, source).root}")
    for error in failed:
        print(f"  failed: {error}", file=sys.stderr)
    return EXIT_FAILURES if failed else EXIT_OK
