"""Codes fitted to images (``reconstruct --input views``) against codes fitted to SDF samples, per shape.

For each of the first --shapes shapes of a split, in one run:
- the view fit: from the experiment's mean code, to Mitsuba's depth, normal
  and silhouette images of the dataset's mesh over the first --views views
  of the fitting rig, coarse to fine (--schedule, --rays-per-view), as
  ``reconstruct --input views`` fits;
- the baseline: DeepSDF's fit of the same shape to its SDF samples (800
  iterations of 8000 samples), as ``reconstruct --input sdf`` fits.
Both are meshed at --resolution and scored as ``evaluate`` scores meshes
(chamfer_deepsdf: mean squared nearest-neighbour distance both ways, summed,
x1000, against 30000 of the dataset's surface samples). Prints each shape's
seconds and Chamfer, the median ratio of the view fits' Chamfer to the
baseline's, and a view-fit iteration's milliseconds split into trace (the
march, no gradients), attach (the differentiable images' forward pass),
backward and optimizer step. With --term-gradients, also each loss term's
share of the fit's steering: per level, the mean over iterations and shapes
of the norm of each weighted term's gradient with respect to the code, over
the mean norm of the whole loss's (the extra backward pass per term makes
those runs' times longer).

    python bench/fit_views.py EXP [--data DATA] [--split test] [--shapes 8] [--views 8]
        [--schedule 32:60,64:60,128:40] [--rays-per-view 256] [--march-steps 40] [--code-regularization 1e-4] [--unbounded-code]
        [--resolution 128] [--no-baseline] [--term-gradients] [--losses depth,normal,silhouette] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sdfrender.data.mesh_loading import TriangleMesh  # noqa: E402
from sdfrender.eval.evaluate import mesh_scores  # noqa: E402
from sdfrender.experiment.layout import experiment_dataset  # noqa: E402
from sdfrender.experiment.view_fitting import (  # noqa: E402
    FIT_PARTS, LOSS_TERMS, ViewFitSpec, fit_views, loss_weights, mean_codes, mesh_views, schedule_levels,
)
from sdfrender.render.backend import use_backend  # noqa: E402
from sdfrender_model.checkpoint import load_trained  # noqa: E402
from sdfrender_model.field import ShapeField, default_precision  # noqa: E402
from sdfrender_model.fitting import FitSpec, fit_shape  # noqa: E402
from sdfrender_model.meshing import extract_mesh  # noqa: E402
from sdfrender_model.samples import ShapeSamples  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("experiment", type=Path)
    parser.add_argument("--data", type=Path)
    parser.add_argument("--split", default="test")
    parser.add_argument("--shapes", type=int, default=8)
    parser.add_argument("--views", type=int, default=8)
    defaults = ViewFitSpec()
    parser.add_argument("--schedule", default=",".join(f"{size}:{count}" for size, count in zip(defaults.levels, defaults.iterations)))
    parser.add_argument("--rays-per-view", type=int, default=defaults.rays_per_view)
    parser.add_argument("--code-regularization", type=float, default=defaults.code_regularization)
    parser.add_argument("--unbounded-code", action="store_true", help="let the code leave training's code_max_norm")
    parser.add_argument("--resolution", type=int, default=128, help="marching-cubes cells per axis of both meshes")
    parser.add_argument("--march-steps", type=int, default=defaults.march_steps, help="the march's steps per ray in a fit's trace")
    parser.add_argument("--no-baseline", action="store_true", help="view fits only")
    parser.add_argument("--term-gradients", action="store_true", help="print each loss term's gradient norm per level")
    parser.add_argument("--losses", default=",".join(LOSS_TERMS),
                        help="the image terms and their weights, as reconstruct --losses takes them (e.g. depth,normal=1,silhouette)")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="the seed of the fits' draws of pixels")
    args = parser.parse_args()
    weights = loss_weights(args.losses)
    if weights is None:
        parser.error(f"--losses {args.losses!r}: terms of {', '.join(LOSS_TERMS)}, each once, optionally term=weight above 0")
    use_backend("auto")
    model, _, spec = load_trained(args.experiment)
    dataset = experiment_dataset(args.experiment, args.data)
    levels = schedule_levels(args.schedule)
    fit = ViewFitSpec(levels=tuple(size for size, _ in levels), iterations=tuple(count for _, count in levels),
                      rays_per_view=args.rays_per_view, code_regularization=args.code_regularization,
                      bounded_code=not args.unbounded_code, march_steps=args.march_steps,
                      seed=args.seed).with_losses(weights)
    precision = default_precision()
    print(f"view fit: {args.views} views of rig {fit.rig!r}, schedule {args.schedule}, "
          f"{args.rays_per_view or 'all'} rays per view and iteration, at most {fit.march_steps} march steps a ray, "
          f"code regularization {fit.code_regularization}, weights depth {fit.depth_weight:g}, normal "
          f"{fit.normal_weight:g}, silhouette {fit.silhouette_weight:g}, seed {fit.seed}"
          f"{'' if fit.bounded_code else ', the code unbounded'}; baseline: SDF-sample fit, "
          f"{FitSpec().iterations} iterations, {precision}; meshes at N = {args.resolution}")
    print(f"{'shape':<24}{'views s':>9}{'chamfer':>10}{'sdf s':>8}{'chamfer':>10}{'ratio':>8}")
    rows, timings, iterations, term_gradients = [], {}, 0, []
    for shape_id in dataset.split_shapes(args.split)[: args.shapes]:
        start = time.perf_counter()
        gradients = {} if args.term_gradients else None
        fitted, losses = fit_views(model.network, spec.training, mean_codes(model),
                                   mesh_views(dataset.mesh(shape_id), fit.rig, list(range(args.views))), fit, timings=timings,
                                   term_gradients=gradients)
        if gradients is not None:
            term_gradients.append(gradients)
        view_chamfer = chamfer(fitted, args.resolution, precision, dataset.surface(shape_id))
        view_s = time.perf_counter() - start
        iterations += len(losses)
        sdf_s = sdf_chamfer = float("nan")
        if not args.no_baseline:
            start = time.perf_counter()
            samples = ShapeSamples.load([shape_id], [dataset.samples(shape_id)])
            baseline, _ = fit_shape(model.network, spec.training, samples.positive[0], samples.negative[0], FitSpec(precision=precision))
            sdf_chamfer = chamfer(baseline, args.resolution, precision, dataset.surface(shape_id))
            sdf_s = time.perf_counter() - start
        rows.append((view_s, view_chamfer, sdf_s, sdf_chamfer))
        print(f"{shape_id:<24}{view_s:>9.1f}{view_chamfer:>10.3f}{sdf_s:>8.1f}{sdf_chamfer:>10.3f}"
              f"{view_chamfer / sdf_chamfer:>8.2f}", flush=True)
    view_s, view_chamfer, sdf_s, sdf_chamfer = np.median(np.array(rows), axis=0)
    print(f"median: view fit {view_s:.1f} s and chamfer_deepsdf {view_chamfer:.3f}; SDF-sample fit {sdf_s:.1f} s and "
          f"{sdf_chamfer:.3f}; median chamfer ratio {view_chamfer / sdf_chamfer:.2f}")
    print("view-fit iteration: " + ", ".join(f"{part} {1000 * timings.get(part, 0.0) / iterations:.0f} ms" for part in FIT_PARTS)
          + f" ({iterations} iterations)")
    if term_gradients:
        print_term_gradients(term_gradients, fit)


def print_term_gradients(per_shape: list[dict], fit: ViewFitSpec) -> None:
    """Per level, each term's mean gradient norm (over the level's iterations of every shape) and its ratio
    to the whole loss's."""
    print("gradient norm with respect to the code, mean per level (and over the whole loss's):")
    start = 0
    for size, count in zip(fit.levels, fit.iterations):
        means = {name: float(np.mean([norms[start:start + count] for norms in (shape[name] for shape in per_shape)]))
                 for name in per_shape[0]}
        print(f"  {size}^2: " + ", ".join(f"{name} {value:.3g} ({value / means['total']:.3f})"
                                         for name, value in means.items() if name != "total") + f"; total {means['total']:.3g}")
        start += count


def chamfer(fitted, resolution: int, precision: str, surface) -> float:
    """chamfer_deepsdf of the fitted code's mesh against the dataset's ``surface`` file, as ``evaluate``
    scores it (inf where the mesh has no surface)."""
    mesh = extract_mesh(ShapeField(fitted, 0).meshing_sdf(precision, resolution), resolution)
    if not mesh.ok:
        return float("inf")
    return mesh_scores(TriangleMesh(mesh.vertices.astype(np.float64), mesh.faces), surface)["chamfer_deepsdf"]


if __name__ == "__main__":
    main()
