"""Seconds per shape for test-time fitting and for meshing, and the SDF evaluations meshing uses.

Runs `sdfrender reconstruct`'s two steps on the first --shapes shapes of a
split, in one run: DeepSDF's fit (800 iterations of 8000 samples) and
coarse-to-fine marching cubes at --resolution, whose evaluations are
compared with the (resolution + 1)^3 points of a dense grid. Meshing runs
as `reconstruct` does (bf16 where the CPU has it, values near the surface
in fp32, in runs of nearby points through the hidden units active in each,
sdfrender_model.grouped_inference), in fp32 alone (grouped too), and, as the
baseline, through the whole fp32 network (each --repeats times, the
fastest counted); the largest distance between the first two meshes'
vertices and the baseline's is printed (0 when they are the same mesh).

    python bench/reconstruct.py EXP [--data DATA] [--split test] [--shapes 4] [--resolution 256] [--repeats 2]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sdfrender.eval.mesh_metrics import largest_vertex_gap  # noqa: E402
from sdfrender.experiment.layout import experiment_dataset  # noqa: E402
from sdfrender_model.checkpoint import load_trained  # noqa: E402
from sdfrender_model.field import ShapeField  # noqa: E402
from sdfrender_model.field import default_precision  # noqa: E402
from sdfrender_model.fitting import FitSpec, fit_shape  # noqa: E402
from sdfrender_model.meshing import extract_mesh  # noqa: E402
from sdfrender_model.samples import ShapeSamples  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("experiment", type=Path)
    parser.add_argument("--data", type=Path)
    parser.add_argument("--split", default="test")
    parser.add_argument("--shapes", type=int, default=4)
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=2, help="meshing runs per shape and way; the fastest counts")
    args = parser.parse_args()
    model, _, spec = load_trained(args.experiment)
    dataset = experiment_dataset(args.experiment, args.data)
    fit = FitSpec(precision=default_precision())
    print(f"fit: {fit.iterations} iterations x {fit.samples} samples, {fit.precision}; meshing at N = {args.resolution}")
    print(f"{'shape':<28}{'fit s':>8}{'mesh s':>8}{'total s':>9}{'evaluations':>13}{'of dense':>10}"
          f"{'fp32 mesh':>10}{'whole fp32':>11}{'vertex gap':>11}")
    rows = []
    for shape_id in dataset.split_shapes(args.split)[: args.shapes]:
        samples = ShapeSamples.load([shape_id], [dataset.samples(shape_id)])
        start = time.perf_counter()
        fitted, _ = fit_shape(model.network, spec.training, samples.positive[0], samples.negative[0], fit)
        fitted_at = time.perf_counter()
        field = ShapeField(fitted, 0)
        mixed_sdf = field.meshing_sdf(fit.precision, args.resolution)  # as reconstruct meshes
        fp32_sdf = field.meshing_sdf("fp32", args.resolution)
        whole_sdf = field.for_inference(torch.float32).evaluate  # not grouped
        mesh, mesh_s = best_of(args.repeats, lambda: extract_mesh(mixed_sdf, args.resolution))
        fp32, fp32_s = best_of(args.repeats, lambda: extract_mesh(fp32_sdf, args.resolution))
        baseline, baseline_s = best_of(args.repeats, lambda: extract_mesh(whole_sdf, args.resolution))
        rows.append((fitted_at - start, mesh_s, fp32_s, baseline_s, mesh.evaluations / mesh.dense_evaluations))
        gap = max(vertex_gap(mesh, baseline), vertex_gap(fp32, baseline))
        print(f"{shape_id:<28}{rows[-1][0]:>8.1f}{mesh_s:>8.1f}{rows[-1][0] + mesh_s:>9.1f}"
              f"{mesh.evaluations:>13,}{rows[-1][4]:>10.1%}{fp32_s:>10.1f}{baseline_s:>11.1f}{gap:>11.1e}", flush=True)
    fit_s, mesh_s, fp32_s, baseline_s, share = np.median(np.array(rows), axis=0)
    print(f"median: fit {fit_s:.1f} s, mesh {mesh_s:.1f} s, total {fit_s + mesh_s:.1f} s per shape; "
          f"meshing evaluates {share:.1%} of the dense grid; fp32 meshing {fp32_s:.1f} s, through the whole "
          f"fp32 network {baseline_s:.1f} s ({baseline_s / mesh_s:.2f}x and {baseline_s / fp32_s:.2f}x the time)")


def best_of(repeats: int, run):
    """(result, fewest seconds) of ``repeats`` runs: this machine's timings are noisy."""
    seconds = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = run()
        seconds.append(time.perf_counter() - start)
    return result, min(seconds)


def vertex_gap(mesh, other) -> float:
    return largest_vertex_gap(mesh.vertices, other.vertices) if mesh.ok and other.ok else float("nan")


if __name__ == "__main__":
    main()
