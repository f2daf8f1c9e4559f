"""Fits beside a busy process: how much of their quiet speed they keep, per OpenMP wait policy.

Each measurement runs in a fresh process (OpenMP reads its settings when torch loads), with torch's
default threads (one per core), timed over --iterations iterations after a warm-up, of one of two
workloads of the shipped default's network (6 x 256, latent 64, as ``deepsdf-cpu``):

- ``sdf fit``: DeepSDF's fit to 8000 random SDF samples per iteration, fp32: a few large matmuls;
- ``view fit``: ``reconstruct --input views``' fit of Spot's code to its 8 fitting views, 256 rays
  each, a third of the iterations at each of 32^2, 64^2 and 128^2: the sphere trace's many small
  evaluations (down to a few rays), then the attach and backward.

Per wait policy (unset: GNU OpenMP's default, which spins about 300000 times before it sleeps; PASSIVE:
threads sleep at once; GOMP_SPINCOUNT=1000: a short spin, then sleep, what sdfrender's commands set)
each workload runs (the tracer's calls of fewer than 4096 points on one thread under every policy,
sdfrender.render.evaluators) on a quiet machine and beside one busy-loop process (a Python ``while True``),
--repeats times in turn; the table gives the medians of ms per iteration, the busy run's speed as a
share of the quiet run's, and the quiet speed against the unset policy's. On 2 cores a competitor
takes one, so a share of 0.5 is the fair one: a thread that spins waiting for a descheduled peer costs
far more, and a thread that sleeps at once pays a wake-up for each parallel region of the fit's many
small steps.

    python bench/contention.py [--iterations 30] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
POLICIES = {"unset": {}, "PASSIVE": {"OMP_WAIT_POLICY": "PASSIVE"}, "GOMP_SPINCOUNT=1000": {"GOMP_SPINCOUNT": "1000"}}
WORKLOADS = ("sdf fit", "view fit")
OPENMP_SETTINGS = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")


def child(workload: str, iterations: int) -> None:
    """One measurement: ms per iteration of ``workload`` (the mean over the timed ones), printed as JSON."""
    sys.path.insert(0, str(ROOT))
    import torch

    from sdfrender.experiment.shipped_default import shipped_experiment
    from sdfrender_model.checkpoint import load_trained

    model, _, spec = load_trained(shipped_experiment())
    run = _sdf_fit if workload == "sdf fit" else _view_fit
    run(model, spec, 3)  # warm-up
    start = time.perf_counter()
    run(model, spec, iterations)
    print(json.dumps({"ms": (time.perf_counter() - start) / iterations * 1000, "threads": torch.get_num_threads()}))


def _sdf_fit(model, spec, iterations: int) -> None:
    import torch

    from sdfrender_model.fitting import FitSpec, fit_shape

    generator = torch.Generator().manual_seed(0)
    samples = [torch.cat([torch.rand(20000, 3, generator=generator) * 2 - 1, sign * torch.rand(20000, 1, generator=generator) * 0.1], 1)
               for sign in (1, -1)]
    fit_shape(model.network, spec.training, *samples, FitSpec(iterations=iterations, precision="fp32"))


def _view_fit(model, spec, iterations: int) -> None:
    import numpy as np

    from sdfrender.experiment.shipped_default import shipped_gt_mesh
    from sdfrender.experiment.view_fitting import ViewFitSpec, fit_views, mean_codes, mesh_views
    from sdfrender.render.backend import use_backend

    use_backend("auto")
    mesh = shipped_gt_mesh("cc0/spot")[0]
    fit = ViewFitSpec(iterations=tuple(len(part) for part in np.array_split(range(iterations), 3)))
    fit_views(model.network, spec.training, mean_codes(model), mesh_views((mesh.vertices, mesh.faces), fit.rig), fit)


def measure(policy: dict, workload: str, iterations: int, busy: bool) -> dict:
    env = {key: value for key, value in os.environ.items() if key not in OPENMP_SETTINGS} | policy
    competitor = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if busy else None
    try:
        output = subprocess.run([sys.executable, __file__, "--child", workload, "--iterations", str(iterations)], env=env,
                                check=True, capture_output=True, text=True).stdout
    finally:
        if competitor is not None:
            competitor.kill()
            competitor.wait()
    return json.loads(output.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=3, help="runs of each measurement, in turn; the table gives medians")
    parser.add_argument("--child", choices=WORKLOADS, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return child(args.child, args.iterations)
    print(f"the shipped default's network, fp32, {os.cpu_count()} cores; medians of {args.repeats} runs")
    print(f"{'workload':<10}{'policy':<21}{'threads':>8}{'quiet ms':>10}{'busy ms':>9}{'share':>7}{'quiet vs unset':>16}")
    for workload in WORKLOADS:
        runs = {(name, busy): [] for name in POLICIES for busy in (False, True)}
        for _ in range(args.repeats):
            for (name, busy), times in runs.items():
                times.append(measure(POLICIES[name], workload, args.iterations, busy))
        median = {key: statistics.median(run["ms"] for run in times) for key, times in runs.items()}
        for name in POLICIES:
            quiet, busy = median[name, False], median[name, True]
            print(f"{workload:<10}{name:<21}{runs[name, False][0]['threads']:>8}{quiet:>10.1f}{busy:>9.1f}{quiet / busy:>7.2f}"
                  f"{median['unset', False] / quiet:>15.2f}x", flush=True)


if __name__ == "__main__":
    main()
