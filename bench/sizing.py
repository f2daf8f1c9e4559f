"""What each stage costs per shape, and what a ShapeNet-size test split would take on N processes.

On the first --shapes shapes of a split that EXP has reconstructed from SDF
samples (`sdfrender reconstruct EXP --split S`), in one process, one run:

- prepare: `prepare`'s whole per-shape job (load, normalize, orient, 250k
  samples, surface points, written) on the dataset's copy of the shape's
  mesh, in this process;
- fit: DeepSDF's fit, timed over --fit-iterations iterations and scaled to
  reconstruct's 800 (the iterations cost the same);
- mesh: coarse-to-fine marching cubes at 256^3 of the shape's fitted code,
  as `reconstruct` meshes;
- mesh metrics and images: `evaluate`'s two parts, the mesh metrics (30k
  points each way) and the renders over the `evaluation` rig (8 views at
  256^2, neural and Mitsuba, and the empty-space grid) with their image metrics.

At paper size (--paper-spec, default `deepsdf`: 8 x 512, latent 256) the fit
is timed the same way on that network (untrained: the cost does not depend
on the weights); meshing and the neural renders are estimated as the
CPU-size times multiplied by the measured ratio of the two networks' cost
per SDF evaluation (forwards of 262,144 points), since they evaluate the
field at the same points for the same surface; the Mitsuba renders and
the mesh metrics do not depend on the network. Then the hours that
--split-size shapes (default 8,700, ShapeNet-13's test split) take for
reconstruct and evaluate on N processes, each as fast as this one.

    python bench/sizing.py EXP [--data DATA] [--split test] [--shapes 3] [--fit-iterations 100]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sdfrender.data.mesh_sources import ShapeSource  # noqa: E402
from sdfrender.data.prepare import prepare_shape  # noqa: E402
from sdfrender.data.sdf_samples import SamplingConfig  # noqa: E402
from sdfrender.eval.evaluate import mesh_scores  # noqa: E402
from sdfrender.experiment.layout import ReconstructionLayout, experiment_dataset  # noqa: E402
from sdfrender.experiment.shapes import reconstructed_field  # noqa: E402
from sdfrender.render.backend import use_backend  # noqa: E402
from sdfrender.render.evaluators import resolve_evaluator  # noqa: E402
from sdfrender.render.rigs import load_rig  # noqa: E402
from sdfrender.render.turntable import render_turntable  # noqa: E402
from sdfrender_model.checkpoint import load_trained  # noqa: E402
from sdfrender_model.field import default_precision  # noqa: E402
from sdfrender_model.fitting import FitSpec, fit_shape  # noqa: E402
from sdfrender_model.meshing import extract_mesh  # noqa: E402
from sdfrender_model.network import AutoDecoder  # noqa: E402
from sdfrender_model.samples import ShapeSamples  # noqa: E402
from sdfrender_model.spec import spec_from_dict  # noqa: E402

SPECS = Path(__file__).resolve().parents[1] / "model" / "specs"
FIT_ITERATIONS = FitSpec().iterations
STAGES = ("prepare", "fit", "mesh", "mesh metrics", "images")


def timed(run):
    start = time.perf_counter()
    result = run()
    return result, time.perf_counter() - start


def fit_seconds(network, training, samples: ShapeSamples, iterations: int) -> float:
    """Seconds of reconstruct's fit of samples' first shape, from ``iterations`` of them."""
    fit = FitSpec(iterations=iterations, lr_drop_at=iterations // 2, precision=default_precision())
    _, seconds = timed(lambda: fit_shape(network, training, samples.positive[0], samples.negative[0], fit))
    return seconds * FIT_ITERATIONS / iterations


def evaluation_cost(network, latent_size: int, points: int = 262144) -> float:
    """Seconds of one fp32 forward of ``points`` points with one code (the better of two)."""
    code, xyz = torch.zeros(1, 1, latent_size), torch.rand(1, points, 3) * 2 - 1
    with torch.no_grad():
        features = network.encoding(xyz)
        return min(timed(lambda: network(code, features))[1] for _ in range(2))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("experiment", type=Path)
    parser.add_argument("--data", type=Path)
    parser.add_argument("--split", default="test")
    parser.add_argument("--shapes", type=int, default=3)
    parser.add_argument("--fit-iterations", type=int, default=100)
    parser.add_argument("--paper-spec", default="deepsdf")
    parser.add_argument("--split-size", type=int, default=8700)
    args = parser.parse_args()
    use_backend("auto")
    trained = model, _, spec = load_trained(args.experiment)
    dataset = experiment_dataset(args.experiment, args.data)
    layout = ReconstructionLayout(args.experiment, args.split, "sdf")
    shape_ids = [shape_id for shape_id in dataset.split_shapes(args.split) if layout.code(shape_id).is_file()][: args.shapes]
    if not shape_ids:
        raise SystemExit(f"{layout.root}: no fitted codes; run 'sdfrender reconstruct {args.experiment} --split {args.split}' first")
    paper = spec_from_dict(json.loads((SPECS / f"{args.paper_spec}.json").read_text()))
    paper_network = AutoDecoder.build(paper.network, paper.training, 1).network.eval()
    cost_ratio = evaluation_cost(paper_network, paper.network.latent_size) / evaluation_cost(model.network, spec.network.latent_size)
    rig, evaluator = load_rig("evaluation"), resolve_evaluator("auto")
    print(f"{args.experiment} ({spec.network.latent_size}-d codes, hidden {list(spec.network.hidden)}); paper size: "
          f"{args.paper_spec} (hidden {list(paper.network.hidden)}), {cost_ratio:.2f}x the cost per SDF evaluation; "
          f"fit timed over {args.fit_iterations} iterations, scaled to {FIT_ITERATIONS}; images with {evaluator}")
    print(f"{'shape':<28}" + "".join(f"{stage:>14}" for stage in STAGES) + f"{'paper fit':>12}")
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        for shape_id in shape_ids:
            source = ShapeSource(*shape_id.split("/"), dataset.mesh(shape_id))
            _, prepare_s = timed(lambda: prepare_shape(source, scratch / "data", SamplingConfig(), 0))
            samples = ShapeSamples.load([shape_id], [dataset.samples(shape_id)])
            fit_s = fit_seconds(model.network, spec.training, samples, args.fit_iterations)
            paper_fit_s = fit_seconds(paper_network, paper.training, samples, max(1, args.fit_iterations // 4))
            field = reconstructed_field(trained, layout.code(shape_id))
            mesh, mesh_s = timed(lambda: extract_mesh(field.meshing_sdf(default_precision(), 256), 256))
            _, metrics_s = timed(lambda: mesh_scores(layout.mesh(shape_id), dataset.surface(shape_id)))
            renders = scratch / "renders" / shape_id
            report, images_s = timed(lambda: render_turntable(rig, renders, field, dataset.mesh(shape_id), evaluator,
                                                              label=shape_id, progress=False))
            gt_s = sum(frame["seconds_gt"] for frame in report["frames"])
            rows.append([prepare_s, fit_s, mesh_s, metrics_s, images_s, paper_fit_s, gt_s])
            print(f"{shape_id:<28}" + "".join(f"{value:>14.1f}" for value in rows[-1][:5]) + f"{paper_fit_s:>12.1f}", flush=True)
            shutil.rmtree(scratch / "data")
    prepare_s, fit_s, mesh_s, metrics_s, images_s, paper_fit_s, gt_s = np.median(np.array(rows), axis=0)
    paper_images_s = gt_s + (images_s - gt_s) * cost_ratio
    cpu = {"prepare": prepare_s, "fit": fit_s, "mesh": mesh_s, "mesh metrics": metrics_s, "images": images_s}
    paper_row = {"prepare": prepare_s, "fit": paper_fit_s, "mesh": mesh_s * cost_ratio, "mesh metrics": metrics_s,
                 "images": paper_images_s}
    print("\nmedian seconds per shape (paper size: fit measured; mesh and the neural part of the images: CPU size x "
          f"{cost_ratio:.2f}, estimated)")
    print(f"{'size':<12}" + "".join(f"{stage:>14}" for stage in STAGES) + f"{'reconstruct+evaluate':>22}")
    for name, costs in (("CPU", cpu), ("paper", paper_row)):
        total = costs["fit"] + costs["mesh"] + costs["mesh metrics"] + costs["images"]
        print(f"{name:<12}" + "".join(f"{costs[stage]:>14.1f}" for stage in STAGES) + f"{total:>22.1f}")
    print(f"\n{args.split_size} shapes, reconstruct + evaluate, hours on N processes as fast as this one "
          "(prepare, once per dataset, apart)")
    print(f"{'size':<12}" + "".join(f"{'N = ' + str(n):>12}" for n in (1, 2, 16, 64, 256)) + f"{'prepare, N = 16':>18}")
    for name, costs in (("CPU", cpu), ("paper", paper_row)):
        total = costs["fit"] + costs["mesh"] + costs["mesh metrics"] + costs["images"]
        print(f"{name:<12}" + "".join(f"{args.split_size * total / 3600 / n:>12.1f}" for n in (1, 2, 16, 64, 256))
              + f"{args.split_size * costs['prepare'] / 3600 / 16:>18.2f}")


if __name__ == "__main__":
    main()
