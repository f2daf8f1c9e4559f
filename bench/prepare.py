"""Seconds per mesh to compute 250k signed-distance samples, on one core.

Columns, all measured in this run on the same sample points:
  sdfrender   exact distance + winding-number signs shared within empty balls (what `prepare` does)
  igl-direct  exact distance + a fast winding number at every point
  naive       trimesh.proximity.closest_point + ray-parity inside test (mesh.contains); timed on
              --naive-points points and scaled linearly to 250k (it is too slow to run in full)
and `prepare` = the whole per-shape job of `sdfrender prepare` (load, normalize, orient, sample, write).
With --part-soups: only that job, for every mesh of ../shared/data/shapes, and its distribution over
the meshes of up to 10k faces (the issue's target is at most 2 s per mesh on one core).

    python bench/prepare.py [--naive-points 10000] [--meshes PATH ...]
    python bench/prepare.py --part-soups
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ["IGL_NUM_THREADS"] = "1"
os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

import drjit as dr  # noqa: E402
import numpy as np  # noqa: E402

dr.set_thread_count(1)

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sdfrender.data.exact_winding_number import exact_winding_number  # noqa: E402
from sdfrender.data.mesh_sources import ShapeSource  # noqa: E402
from sdfrender.data.nearest_triangle import nearest_triangle_distance  # noqa: E402
from sdfrender.data.prepare import load_normalized, prepare_shape  # noqa: E402
from sdfrender.data.sdf_samples import SamplingConfig, sample_sdf_points  # noqa: E402
from sdfrender.data.signed_distance import signed_distance, unsigned_distance, winding_number  # noqa: E402

SHARED = REPO.parent / "shared" / "data"
DEFAULT_MESHES = [REPO / "scenes/meshes/cc0/spot.obj", REPO / "scenes/meshes/cc0/bob.obj"] + [
    SHARED / name
    for name in [
        "single/bunny.off", "single/fandisk.obj", "single/fertility.off",
        "shapes/airplane/psb_1151.obj", "shapes/airplane/psb_1147.obj", "shapes/airplane/psb_1173.obj",
        "shapes/chair/psb_786.obj", "shapes/lamp/psb_603.obj", "shapes/table/psb_763.obj", "shapes/table/psb_872.obj",
    ]
]


def timed(function, *args):
    start = time.perf_counter()
    result = function(*args)
    return result, time.perf_counter() - start


def igl_direct(mesh, points):
    distance = unsigned_distance(mesh, points)
    return np.where(winding_number(mesh, points) > 0.5, -distance, distance)


def naive(mesh, points):
    import trimesh

    soup = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    _, distance, _ = trimesh.proximity.closest_point(soup, points)
    return np.where(soup.contains(points), -distance, distance)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--meshes", nargs="*", type=Path, default=[p for p in DEFAULT_MESHES if p.exists()])
    parser.add_argument("--naive-points", type=int, default=10_000)
    parser.add_argument("--part-soups", action="store_true", help="time the prepare job on every shared part soup")
    args = parser.parse_args()
    config = SamplingConfig()
    warm_up = np.random.default_rng(0).uniform(-1.0, 1.0, (64, 3, 3))  # compile the kernels (cached on disk after),
    exact_winding_number(warm_up.reshape(-1, 3), np.arange(192).reshape(-1, 3), warm_up[:, 0])  # so that the first
    nearest_triangle_distance(warm_up, warm_up.reshape(-1, 3))  # mesh is not timed with them
    if args.part_soups:
        return part_soup_distribution(config)
    print(f"one core, {config.samples} samples per mesh; seconds per mesh")
    print(f"{'mesh':<34}{'faces':>7}{'sdfrender':>11}{'igl-direct':>12}{'naive':>10}{'prepare':>9}{'vs naive':>10}")
    ratios = []
    with tempfile.TemporaryDirectory() as scratch:
        for path in args.meshes:
            mesh, _ = load_normalized(path)
            points = sample_sdf_points(mesh, config, np.random.default_rng(0))
            ours, ours_seconds = timed(signed_distance, mesh, points)
            _, direct_seconds = timed(igl_direct, mesh, points)
            subset = points[:: len(points) // args.naive_points][: args.naive_points]
            _, naive_seconds = timed(naive, mesh, subset)
            naive_seconds *= len(points) / len(subset)
            source = ShapeSource("bench", path.stem, path)
            _, job_seconds = timed(prepare_shape, source, Path(scratch), config, 0)
            ratios.append(naive_seconds / ours_seconds)
            name = f"{path.parent.name}/{path.name}"
            print(
                f"{name:<34}{len(mesh.faces):>7}{ours_seconds:>11.2f}{direct_seconds:>12.2f}"
                f"{naive_seconds:>10.1f}{job_seconds:>9.2f}{ratios[-1]:>9.1f}x",
                flush=True,
            )
    print(f"median speed-up over the naive baseline: {np.median(ratios):.1f}x")


def part_soup_distribution(config: SamplingConfig, max_faces: int = 10_000, target: float = 2.0) -> None:
    """Seconds of the whole prepare job per shared part soup, and their distribution."""
    paths = sorted((SHARED / "shapes").glob("*/*.obj"))
    seconds = []
    with tempfile.TemporaryDirectory() as scratch:
        for path in paths:
            record = prepare_shape(ShapeSource(path.parent.name, path.stem, path), Path(scratch), config, 0)
            if record["status"] != "ok":
                print(f"{path}: {record['error']}")
            elif record["faces"] <= max_faces:
                seconds.append((record["seconds"]["total"], f"{path.parent.name}/{path.stem}", record["seconds"]))
    times = np.array([entry[0] for entry in seconds])
    worst = max(seconds, key=lambda entry: entry[0])
    print(f"{len(paths)} part soups, {len(times)} of up to {max_faces} faces; seconds per mesh (one core, {config.samples} samples):")
    print(f"  median {np.median(times):.2f}, 90th percentile {np.quantile(times, 0.9):.2f}, worst {worst[0]:.2f} ({worst[1]}: {stages(worst[2])})")
    print(f"  within {target:g} s: {np.mean(times <= target):.1%} ({np.sum(times > target)} meshes over it); {times.sum():.0f} s in all")
    for over, name, parts in sorted((entry for entry in seconds if entry[0] > target), key=lambda entry: -entry[0]):
        print(f"  over {target:g} s: {name} {over:.2f} ({stages(parts)})")


def stages(seconds: dict) -> str:
    """A job's seconds per stage, as 'load 0.02, sample 1.41, write 0.05' (write: the rest of its total)."""
    return f"load {seconds['load']:.2f}, sample {seconds['sample']:.2f}, write {seconds['total'] - seconds['load'] - seconds['sample']:.2f}"


if __name__ == "__main__":
    main()
