"""Milliseconds per 256^2 frame (depth and normals) and SDF evaluations per pixel, per evaluator.

For each experiment given (e.g. a CPU-size and a paper-size DeepSDF), on the
first training shape, over --frames views of the turntable rig, in one run:
- the plain torch baseline: a wavefront sphere tracer written in torch alone
  (rays clipped to the unit sphere, step = f, hit at f < 1e-3, 128 steps,
  active rays compacted, normals by autograd), fp32;
- sdfrender's tracer with each evaluator (coopvec, torch, torch-bf16), with
  empty-space skipping: a frame per trace, and the rig's whole turntable
  traced as `sdfrender render` traces it (FRAMES_PER_TRACE frames together,
  fewer from 512^2; mean ms per frame, between two rounds of the single
  frames, and its gain against their mean); the grid's one-off cost per
  shape is printed apart and amortized over the turntable;
- Mitsuba's render of the shape's marching-cubes mesh (the GT path).
Per evaluator, where a frame's evaluations go (marching on the rays that hit
and on those that miss, refinement, and the normals' points; the tracer's own
counts). Also the largest bf16-vs-fp32 SDF difference near the surface (what the
tracer's precise band must exceed), and for the fp32 torch evaluator its
turntable's network arithmetic per frame (its grouped inference counts its
multiply-adds, sdfrender_model.grouped_inference) against this run's best fp32 GEMM
rate (the least time its matmuls can take here). Medians over frames;
--frames views, evenly spaced over the turntable, for the single frames and
the baseline.

    python bench/render.py EXP [EXP ...] [--frames 4] [--resolution 256] [--skip-coopvec]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import mitsuba as mi  # noqa: E402

from bench.train import gemm_peak  # noqa: E402
from sdfrender.render.backend import use_backend  # noqa: E402
from sdfrender.render.evaluators import EVALUATORS, make_evaluator, prepare_for_tracing  # noqa: E402
from sdfrender.render.mesh_render import mesh_scene, render_mesh  # noqa: E402
from sdfrender.render.rigs import load_rig  # noqa: E402
from sdfrender.render.sphere_tracer import TraceSettings, trace, trace_views  # noqa: E402
from sdfrender.render.turntable import frame_groups  # noqa: E402
from sdfrender_model.checkpoint import load_trained  # noqa: E402
from sdfrender_model.field import ShapeField  # noqa: E402
from sdfrender_model.grouped_inference import GroupedDecoder  # noqa: E402
from sdfrender_model.meshing import extract_mesh  # noqa: E402


def plain_torch_trace(field: ShapeField, origins: torch.Tensor, directions: torch.Tensor,
                      steps: int = 128, threshold: float = 1e-3, chunk: int = 16384):
    """Textbook sphere tracing in torch: returns depth, normals (N, 3) and SDF evaluations."""
    b = (origins * directions).sum(-1)
    discriminant = b * b - ((origins * origins).sum(-1) - 1.0)
    root = discriminant.clamp(min=0).sqrt()
    t = (-b - root).clamp(min=0)
    far = -b + root
    active = torch.nonzero((discriminant > 0) & (far > 0)).squeeze(1)
    hit = torch.zeros(len(origins), dtype=torch.bool)
    evaluations = 0
    with torch.no_grad():
        for _ in range(steps):
            if len(active) == 0:
                break
            points = origins[active] + directions[active] * t[active, None]
            f = torch.cat([field(points[i:i + chunk]) for i in range(0, len(points), chunk)])
            evaluations += len(active)
            converged = f < threshold
            hit[active[converged]] = True
            t[active[~converged]] += f[~converged]
            active = active[~converged & (t[active] < far[active])]
    index = torch.nonzero(hit).squeeze(1)
    points = (origins[index] + directions[index] * t[index, None]).requires_grad_(True)
    values = torch.cat([field(points[i:i + chunk]) for i in range(0, len(points), chunk)]) if len(index) else points.sum(-1)
    values.sum().backward()
    normals = torch.zeros_like(origins)
    normals[index] = torch.nn.functional.normalize(points.grad, dim=-1)
    depth = torch.where(hit, t, torch.zeros_like(t))
    return depth, normals, evaluations


def stage_line(stages: list[dict[str, int]]) -> str:
    """Where a frame's evaluations go, as the tracer counts them (``TraceResult.stages``), mean per frame."""
    mean = {key: np.mean([frame[key] for frame in stages]) for key in stages[0]}
    hits, misses = max(mean["rays that hit"], 1), max(mean["rays that miss after evaluating"], 1)
    return (f"  evaluations per frame: marching {mean['marching, rays that hit']:,.0f} on the rays that hit "
            f"({mean['marching, rays that hit'] / hits:.2f} per hit), {mean['marching, rays that miss']:,.0f} on the "
            f"{mean['rays that miss after evaluating']:,.0f} rays that miss after evaluating "
            f"({mean['marching, rays that miss'] / misses:.1f} each); refinement {mean['refinement']:,.0f} "
            f"({mean['refinement'] / hits:.2f} per hit); normals at {mean['rays that hit']:,.0f} hits")


def median_ms(seconds: list[float]) -> float:
    return 1000 * float(np.median(seconds))


def grouped_decoder(evaluator) -> GroupedDecoder | None:
    """The grouped decoder of a torch evaluator's precise field, which counts its multiply-adds."""
    field = getattr(evaluator, "precise_field", None)
    decoder = field.model.network.decoder if field is not None else None
    return decoder if isinstance(decoder, GroupedDecoder) else None


def arithmetic_bound(decoder: GroupedDecoder, frames: int) -> str:
    """A frame's network arithmetic, from the grouped decoder's count of its multiply-adds (forward passes,
    and the normals' backward pass) over ``frames`` frames, and the time this machine's matmuls take for
    it at their best rate."""
    flop, rate = 2 * decoder.multiply_adds / frames, gemm_peak(torch.float32, repeats=10, shapes=((4096, 512, 512),))
    return (f"    (the turntable's network arithmetic: about {flop / 1e9:.0f} GFLOP per frame, {decoder.multiply_adds / decoder.dense_multiply_adds:.2f} "
            f"of the whole network's for the same points; at this run's best fp32 GEMM rate, 4096 x 512 x 512: "
            f"{rate / 1e9:.0f} GFLOP/s, about {1000 * flop / rate:.0f} ms of matmuls)")


def bench_experiment(experiment: Path, rig, frames: int, evaluators: list[str]) -> None:
    model, shape_ids, spec = load_trained(experiment)
    field = ShapeField(model, 0)
    network = spec.network
    size = f"{len(network.hidden)}x{max(network.hidden)}, latent {network.latent_size}"
    print(f"\n{experiment} ({size}), shape {shape_ids[0]}, {frames} frames at {rig.resolution}^2")
    pixels = rig.resolution**2
    cameras = [rig.camera(frame) for frame in range(rig.frames)]
    turntable = [camera.rays for camera in cameras]
    views = [(cameras[frame], *turntable[frame]) for frame in (index * rig.frames // frames for index in range(frames))]

    near_surface = np.random.default_rng(0).uniform(-1, 1, (200000, 3)).astype(np.float32)
    fp32 = field.for_inference(torch.float32)
    values = fp32.evaluate(near_surface)
    near_surface = near_surface[np.abs(values) < 0.05]
    bf16 = field.for_inference(torch.bfloat16)
    with torch.no_grad():
        error = np.abs(bf16(torch.from_numpy(near_surface)).float().numpy() - fp32.evaluate(near_surface))
    print(f"bf16 vs fp32 SDF within 0.05 of the surface: max |difference| {error.max():.2e}, p99 {np.percentile(error, 99):.2e}")

    print(f"{'method':<34}{'ms/frame':>10}{'evals/px':>10}{'vs baseline':>13}")
    seconds, evaluations, hits = [], [], []
    for _, origins, directions in views:
        o, d = (torch.from_numpy(np.array(a, np.float32).T.copy()) for a in (origins, directions))
        start = time.perf_counter()
        depth, _, count = plain_torch_trace(fp32, o, d)
        seconds.append(time.perf_counter() - start)
        evaluations.append(count / pixels)
        hits.append(int((depth > 0).sum()))
    baseline = median_ms(seconds)
    print(f"{'plain torch sphere tracing (fp32)':<34}{baseline:>10.0f}{np.median(evaluations):>10.2f}{1.0:>12.2f}x")
    print(f"  (pixels hit per frame: {int(np.median(hits))} of {pixels})")

    settings = TraceSettings().for_pixels(rig.pixel_footprint())  # as `sdfrender render` traces this rig
    groups = frame_groups(list(range(rig.frames)), pixels)  # ... and groups its frames
    for name in evaluators:
        evaluator = make_evaluator(name, field)
        start = time.perf_counter()
        grid = prepare_for_tracing(evaluator)
        grid_seconds = time.perf_counter() - start
        trace_views(turntable[:2], evaluator, (rig.resolution,) * 2, settings, empty_space=grid)  # compile / warm up
        seconds, evaluations, stages = [], [], []

        def single_frames():
            for _, origins, directions in views:
                start = time.perf_counter()
                result = trace(origins, directions, evaluator, (rig.resolution,) * 2, settings, empty_space=grid)
                seconds.append(time.perf_counter() - start)
                evaluations.append(result.evaluations / pixels)
                stages.append(result.stages)

        single_frames()
        decoder = grouped_decoder(evaluator)
        if decoder is not None:
            decoder.multiply_adds = decoder.dense_multiply_adds = 0  # counted over the turntable
        start, together = time.perf_counter(), 0
        for group in groups:
            together += trace_views([turntable[frame] for frame in group], evaluator, (rig.resolution,) * 2,
                                    settings, empty_space=grid)[1]
        ms_together = 1000 * (time.perf_counter() - start) / rig.frames
        # read now: the single frames after it would add to the count
        arithmetic = arithmetic_bound(decoder, rig.frames) if decoder is not None and evaluator.march_is_precise else None
        single_frames()  # the turntable between two rounds of single frames
        ms = median_ms(seconds)
        amortized = ms_together + 1000 * grid_seconds / rig.frames
        print(f"{'sdfrender tracer, ' + name:<34}{ms:>10.0f}{np.median(evaluations):>10.2f}{baseline / ms:>12.2f}x")
        label = f"  {rig.frames}-frame turntable, {len(groups[0])} per trace"
        print(f"{label:<34}{ms_together:>10.0f}{together / pixels / rig.frames:>10.2f}{baseline / ms_together:>12.2f}x"
              f"   (the single frames' mean: {1000 * np.mean(seconds):.0f} ms, {np.mean(seconds) * 1000 / ms_together:.2f}x)")
        print(stage_line(stages))
        if evaluator.march_error:
            print(f"  bf16 error measured by the evaluator: {evaluator.march_error:.2e}, "
                  f"precise band {TraceSettings().precise_band_of(evaluator):.2e}")
        print(f"  + empty-space grid once per shape: {1000 * grid_seconds:.0f} ms ({grid.evaluations / pixels:.2f} evals/px of one frame); "
              f"per frame of the turntable with it: {amortized:.0f} ms, {baseline / amortized:.2f}x")
        if arithmetic:  # all its evaluations counted
            print(arithmetic)

    mesh = extract_mesh(fp32.evaluate, 256)
    shape = mesh_scene((mesh.vertices, mesh.faces), smooth_normals=True)
    render_mesh(shape, views[0][0])
    seconds = []
    for camera, _, _ in views:
        start = time.perf_counter()
        render_mesh(shape, camera)
        seconds.append(time.perf_counter() - start)
    print(f"{'Mitsuba GT (MC mesh, ' + str(len(mesh.faces)) + ' faces)':<34}{median_ms(seconds):>10.0f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("experiments", type=Path, nargs="+")
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--skip-coopvec", action="store_true", help="leave out the (slow) cooperative-vector evaluator")
    args = parser.parse_args()
    use_backend("cpu")
    rig = load_rig("turntable").with_overrides(resolution=args.resolution)
    evaluators = [name for name in EVALUATORS if not (args.skip_coopvec and name == "coopvec")]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; Mitsuba {mi.__version__} {mi.variant()}")
    for experiment in args.experiments:
        bench_experiment(experiment, rig, args.frames, evaluators)


if __name__ == "__main__":
    main()
