"""A fit beside a busy process: how much of its quiet speed it keeps, per OpenMP wait policy.

Each measurement runs in a fresh process (OpenMP reads its settings when torch loads): DeepSDF's fit of the
shipped default's network (6 x 256, latent 64, as ``deepsdf-cpu``) to 8000 random SDF samples per
iteration, fp32, torch's default threads (one per core), timed over --iterations iterations after 5 of
warm-up. For each OMP_WAIT_POLICY (unset: GNU OpenMP's default, which spins before it sleeps; PASSIVE:
threads sleep at once; the policy sdfrender's commands set), it is run on a quiet machine and beside one
busy-loop process (a Python ``while True``), and the table gives ms per iteration and the busy run's
speed as a share of the quiet run's. On 2 cores a competitor takes one, so a share of 0.5 is the fair
one; a thread that spins waiting for a descheduled peer costs far more.

    python bench/contention.py [--iterations 40]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
POLICIES = {"unset": None, "PASSIVE": "PASSIVE"}


def child(iterations: int) -> None:
    """One measurement: ms per fit iteration (the mean over the timed ones), printed as JSON."""
    sys.path.insert(0, str(ROOT))
    import torch

    from sdfrender.experiment.shipped_default import shipped_experiment
    from sdfrender_model.checkpoint import load_trained
    from sdfrender_model.fitting import FitSpec, fit_shape

    model, _, spec = load_trained(shipped_experiment())
    generator = torch.Generator().manual_seed(0)
    samples = [torch.cat([torch.rand(20000, 3, generator=generator) * 2 - 1, sign * torch.rand(20000, 1, generator=generator) * 0.1], 1)
               for sign in (1, -1)]
    fit_shape(model.network, spec.training, *samples, FitSpec(iterations=5, precision="fp32"))  # warm-up
    start = time.perf_counter()
    fit_shape(model.network, spec.training, *samples, FitSpec(iterations=iterations, precision="fp32"))
    print(json.dumps({"ms": (time.perf_counter() - start) / iterations * 1000, "threads": torch.get_num_threads()}))


def measure(policy: str | None, iterations: int, busy: bool) -> dict:
    env = {key: value for key, value in os.environ.items() if key != "OMP_WAIT_POLICY"}
    if policy:
        env["OMP_WAIT_POLICY"] = policy
    competitor = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if busy else None
    try:
        output = subprocess.run([sys.executable, __file__, "--child", "--iterations", str(iterations)], env=env,
                                check=True, capture_output=True, text=True).stdout
    finally:
        if competitor is not None:
            competitor.kill()
            competitor.wait()
    return json.loads(output.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=40)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return child(args.iterations)
    print(f"fit iterations of the shipped default's network, 8000 samples, fp32; {os.cpu_count()} cores")
    print(f"{'OMP_WAIT_POLICY':<17}{'threads':>8}{'quiet ms':>10}{'busy ms':>9}{'share':>7}{'vs unset quiet':>16}")
    quiet_unset = None
    for name, policy in POLICIES.items():
        quiet, busy = measure(policy, args.iterations, False), measure(policy, args.iterations, True)
        quiet_unset = quiet_unset or quiet["ms"]
        print(f"{name:<17}{quiet['threads']:>8}{quiet['ms']:>10.1f}{busy['ms']:>9.1f}{quiet['ms'] / busy['ms']:>7.2f}"
              f"{quiet_unset / quiet['ms']:>15.2f}x", flush=True)


if __name__ == "__main__":
    main()
