"""Sign sanity on the non-watertight CAD part soups of ../shared/data/shapes.

No exact inside test exists for these meshes, so the checks are the ones any
correct signing must pass: nothing outside the bounding sphere is inside, the
share of negative samples is that of a solid object, and a person can look at
a cross-section (written to tests/artifacts/slices/ for every checked shape).
"""

from __future__ import annotations

import numpy as np
import pytest

from sdfrender.data.mesh_loading import TriangleMesh
from sdfrender.data.prepare import load_normalized
from sdfrender.data.sdf_samples import SamplingConfig, sample_sdf_points
from sdfrender.data.sdf_slice import colorize_sdf, slice_sdf
from sdfrender.data.signed_distance import signed_distance
from tests.paths import REPO, SHARED_DATA

CLASSES = ["airplane", "chair", "lamp", "table"]
SLICES = REPO / "tests" / "artifacts" / "slices"


def class_meshes(count: int | None) -> list[str]:
    if not SHARED_DATA.is_dir():
        return []
    return [f"{c}/{p.name}" for c in CLASSES for p in sorted((SHARED_DATA / "shapes" / c).glob("*.obj"))[:count]]


def has_closed_part(mesh: TriangleMesh) -> bool:
    import trimesh

    parts = trimesh.Trimesh(mesh.vertices, mesh.faces).split(only_watertight=True)
    return any(abs(part.volume) > 1e-4 for part in parts)


def check_signs(name: str) -> None:
    import imageio.v3 as iio

    mesh, _ = load_normalized(SHARED_DATA / "shapes" / name)
    config = SamplingConfig(samples=20_000)
    points = sample_sdf_points(mesh, config, np.random.default_rng(0))
    sdf = signed_distance(mesh, points)
    outside_sphere = np.linalg.norm(points, axis=1) > 1.0
    assert (sdf[outside_sphere] > 0).all(), f"{name}: samples outside the bounding sphere are negative"
    near = sdf[: int(config.samples * config.near_fraction)]
    negative = np.mean(near <= 0)
    # Perturbing surface points both ways puts about half inside a solid; thin parts lower that,
    # and meshes made only of zero-thickness sheets (some tables here) have no inside at all.
    # An inverted or mostly-negative field cannot pass; a shape with a closed part must have an inside.
    assert negative < 0.6, f"{name}: {negative:.1%} of near-surface samples are negative"
    if has_closed_part(mesh):
        assert negative > 0.001, f"{name}: a closed part, but only {negative:.2%} of near-surface samples are negative"
    uniform = sdf[int(config.samples * config.near_fraction):]
    assert np.mean(uniform <= 0) < 0.5, f"{name}: most of the unit cube is inside"
    SLICES.mkdir(parents=True, exist_ok=True)
    image = np.concatenate([colorize_sdf(slice_sdf(mesh, axis, 0.0, 128)) for axis in "xyz"], axis=1)
    iio.imwrite(SLICES / f"{name.replace('/', '_')}.png", image)


@pytest.mark.parametrize("name", class_meshes(3))
def test_part_soup_signs_are_sane(shared_data, name):
    check_signs(name)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(set(class_meshes(None)) - set(class_meshes(3))))
def test_part_soup_signs_are_sane_on_every_shape(shared_data, name):
    check_signs(name)
