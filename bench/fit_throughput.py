"""Shapes per hour of test-time fitting: shapes batched through the network, one process or several, per spec.

One fit iteration is an iteration of `reconstruct --input sdf --batch B`'s
fit (sdfrender_model.fitting.fit_shapes): each shape's sample draw, the
network forward and backward on B x --samples points (the network frozen,
gradients to the B codes only) and an Adam step of the codes, in
--precision (reconstruct's default: bf16 where the CPU has it). Each
configuration runs --steps iterations after two warm-up ones (untrained
networks of the spec fitted to spheres: the cost does not depend on the weights),
and prints milliseconds per shape-iteration, shapes per hour at 800
iterations per shape, and the ratio to the first row of its spec (B = 1,
one process with every core). With --repeats R every configuration is
timed R times, the configurations taken in turn R times over (so that a
slow spell of a shared machine falls on all of them), and the median is
printed with the range. "P processes" runs P copies at once, each
with cores / P threads, as `torchrun --nproc-per-node P` does; its shapes
per hour are the copies' together.

    python bench/fit_throughput.py [--specs deepsdf-cpu attention-self-cpu] [--batches 1 2 4 8] [--processes 1 2] [--repeats 1]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sdfrender_model.field import default_precision  # noqa: E402
from sdfrender_model.fitting import FitSpec, fit_shapes  # noqa: E402
from sdfrender_model.network import AutoDecoder  # noqa: E402
from sdfrender_model.spec import spec_from_dict  # noqa: E402

SPECS = Path(__file__).resolve().parents[1] / "model" / "specs"
ITERATIONS_PER_SHAPE = 800  # reconstruct's default


def seconds_per_iteration(spec_name: str, batch: int, samples: int, steps: int, threads: int, precision: str) -> float:
    """Wall seconds of one iteration of ``fit_shapes`` (reconstruct's fit) over ``batch`` shapes, on ``threads`` threads."""
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    spec = spec_from_dict(json.loads((SPECS / f"{spec_name}.json").read_text()))
    network = AutoDecoder.build(spec.network, spec.training, 1).network
    shapes = [sphere_samples(shape, 4 * samples) for shape in range(batch)]
    fit_shapes(network, spec.training, shapes, FitSpec(iterations=2, samples=samples, precision=precision))  # warm-up
    start = time.perf_counter()
    fit_shapes(network, spec.training, shapes, FitSpec(iterations=steps, samples=samples, precision=precision))
    return (time.perf_counter() - start) / steps


def sphere_samples(shape: int, count: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(positive, negative) SDF rows of a sphere of radius 0.3 + 0.05 * shape: a different target per shape."""
    points = torch.rand(count, 3) * 2 - 1
    rows = torch.cat([points, points.norm(dim=1, keepdim=True) - (0.3 + 0.05 * shape)], dim=1)
    return rows[rows[:, 3] > 0], rows[rows[:, 3] <= 0]


def _copy(arguments, results):
    results.put(seconds_per_iteration(*arguments))


def shape_iterations_per_second(spec_name: str, batch: int, samples: int, steps: int, processes: int, precision: str) -> float:
    """Shape-iterations per wall second of ``processes`` copies running at once, each on its share of the cores."""
    threads = max(1, len(os.sched_getaffinity(0)) // processes)
    if processes == 1:
        return batch / seconds_per_iteration(spec_name, batch, samples, steps, threads, precision)
    context = multiprocessing.get_context("spawn")
    results = context.Queue()
    copies = [context.Process(target=_copy, args=((spec_name, batch, samples, steps, threads, precision), results)) for _ in range(processes)]
    for copy in copies:
        copy.start()
    rates = [batch / results.get() for _ in copies]
    for copy in copies:
        copy.join()
    return sum(rates)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--specs", nargs="+", default=["deepsdf-cpu", "attention-self-cpu"])
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 2, 4, 8])
    parser.add_argument("--processes", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--samples", type=int, default=8000, help="samples per shape and iteration (reconstruct's default)")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=1, help="times each configuration is timed, in turn; the median is printed")
    parser.add_argument("--precision", choices=["auto", "fp32", "bf16"], default="auto",
                        help="of the fit, as reconstruct's --precision (auto: bf16 where the CPU has it natively)")
    args = parser.parse_args()
    precision = default_precision() if args.precision == "auto" else args.precision
    cores = len(os.sched_getaffinity(0))
    print(f"{cores} cores; fit iterations of {args.samples} samples per shape in {precision}; shapes per hour at "
          f"{ITERATIONS_PER_SHAPE} iterations")
    configurations = [(spec_name, processes, batch) for spec_name in args.specs for processes in args.processes for batch in args.batches]
    rates = {configuration: [] for configuration in configurations}
    for _ in range(args.repeats):
        for spec_name, processes, batch in configurations:
            rates[spec_name, processes, batch].append(
                shape_iterations_per_second(spec_name, batch, args.samples, args.steps, processes, precision))
    print(f"{'spec':<22}{'B':>4}{'processes':>11}{'ms/shape-it':>13}{'range':>15}{'shapes/h':>10}{'vs B=1, 1 process':>20}")
    first_of_spec = {}
    for spec_name, processes, batch in configurations:
        runs = rates[spec_name, processes, batch]
        rate = statistics.median(runs)
        first_of_spec.setdefault(spec_name, rate)
        spread = f"{1000 / max(runs):.1f}-{1000 / min(runs):.1f}"
        print(f"{spec_name:<22}{batch:>4}{processes:>11}{1000 / rate:>13.1f}{spread:>15}{3600 * rate / ITERATIONS_PER_SHAPE:>10.1f}"
              f"{rate / first_of_spec[spec_name]:>19.2f}x")
    if len(args.specs) > 1:
        base = args.specs[0]
        for spec_name in args.specs[1:]:
            print(f"{spec_name} fits a shape in {first_of_spec[base] / first_of_spec[spec_name]:.2f}x {base}'s time "
                  f"(B = 1, 1 process; medians of {args.repeats})")


if __name__ == "__main__":
    main()
