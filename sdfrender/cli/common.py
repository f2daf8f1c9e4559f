"""What every command shares: exit statuses, one-line usage errors, the --evaluator and --input options."""

from __future__ import annotations

import argparse
import shlex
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


def shard_option(items: str = "the split's shapes", merge: str = "'sdfrender merge' combines them") -> dict:
    """``add_argument`` keywords of --shard (reconstruct, evaluate, render, regress): ``items`` is what the
    shards share, ``merge`` what combines them."""
    from sdfrender.utils.option_types import checked_text
    from sdfrender.utils.shards import parse_shard, shard_problem

    return dict(type=lambda text: parse_shard(checked_text(shard_problem, "shard")(text)), metavar="I/N",
                help=f"do only shard I of N (0 <= I < N): {items} I, I+N, I+2N, ... (a job array: "
                f"--shard $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT); when every shard has ended, {merge}. "
                "Under torchrun each rank is a shard and rank 0 merges (docs/commands.md)")


def shows_progress(args: argparse.Namespace) -> bool:
    """Whether a command draws its progress bars: unless --quiet, and under torchrun on rank 0 alone (one bar,
    not one per rank over each other)."""
    from sdfrender.utils.shards import torchrun_rank

    return not args.quiet and torchrun_rank() == 0


def merge_command(experiment: Path, split: str | None = None) -> str:
    """The command line that merges the shards of ``split``'s reconstructions and evaluations (without a
    split: of a regress run)."""
    return f"sdfrender merge {shlex.quote(str(experiment))}" + (f" --split {split}" if split else "")


def run_sharded(requested, work, merge, report, merge_command: str) -> int:
    """Run ``work(shard)`` as this process's shard (:func:`sdfrender.utils.shards.process_shard`); under
    torchrun, once every rank is done, rank 0 runs ``merge()``. ``report(result, shard)`` prints a result
    (a shard's, or the merged one with the whole shard) and returns the exit status; a --shard run names
    ``merge_command``, which combines the shards once all have ended."""
    from sdfrender.utils.shards import WHOLE, process_shard, torchrun_world, wait_for_every_shard

    with process_shard(requested) as shard:
        result = work(shard)
        if torchrun_world() == 1:
            status = report(result, shard)
            if not shard.whole:
                print(f"once every shard of {shard.count} has ended: {merge_command}")
            return status
        status = report(result, shard) if shard.index else EXIT_OK
        wait_for_every_shard()
        if shard.index == 0:
            status = report(merge(), WHOLE)
        wait_for_every_shard()  # torchrun stops every rank when one fails: none ends before the merge has
        return status


def report_reconstruction(experiment: Path, split: str, manifest: dict, shard=None) -> int:
    """Print what a reconstruction of ``split`` (or of one shard of it) did; return its exit status."""
    from sdfrender.experiment.layout import ReconstructionLayout, input_name

    failed = [record["error"] for record in manifest["shapes"].values() if record["status"] != "ok"]
    input = input_name(manifest["settings"]["input"], manifest["settings"].get("tag", ""))
    part = f"shard {shard} of split {split!r}" if shard and not shard.whole else f"split {split!r}"
    print(f"reconstructed {len(manifest['shapes']) - len(failed)} shapes of {part} from {input}, {len(failed)} failed; "
          f"in {ReconstructionLayout(Path(experiment), split, input).root}")
    for error in failed:
        print(f"  failed: {error}", file=sys.stderr)
    return EXIT_FAILURES if failed else EXIT_OK
