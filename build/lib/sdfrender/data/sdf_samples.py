"""Where training samples go: DeepSDF's distribution of SDF samples, and
area-weighted surface samples for evaluation."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from sdfrender.data.mesh_loading import TriangleMesh
from sdfrender.data.signed_distance import signed_distance
from sdfrender.utils.config_cli import option
from sdfrender.utils.option_types import integer, number


@dataclass(frozen=True)
class SamplingConfig:
    """How many samples a shape gets and how they are spread (DeepSDF's defaults)."""

    samples: int = option(250_000, "SDF samples per shape, at least 100", type=integer(minimum=100))
    near_fraction: float = option(
        47 / 50, "fraction of samples perturbed off the surface (DeepSDF: 47/50), in [0, 1]; the rest is uniform "
        "in [-1,1]^3", type=number(minimum=0, maximum=1)
    )
    variances: tuple[float, float] = option(
        (0.005, 0.0005), "variances (> 0) of the two Gaussian perturbations, half of the near samples each",
        type=number(above=0)
    )
    surface_samples: int = option(30_000, "area-weighted surface points with normals (ground truth of mesh metrics), "
                                  "at least 1", type=integer(minimum=1))

    def to_dict(self) -> dict:
        return {key: list(value) if isinstance(value, tuple) else value for key, value in asdict(self).items()}


def sample_surface(mesh: TriangleMesh, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Points uniform by area on the triangles, and the unit normals of their faces."""
    areas = mesh.face_areas
    face = rng.choice(len(areas), size=count, p=areas / areas.sum())
    a, b, c = (mesh.vertices[mesh.faces[face, k]] for k in range(3))
    u, v = rng.random((2, count, 1))
    flip = (u + v) > 1.0
    u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
    points = a + u * (b - a) + v * (c - a)
    return points, _unit_face_normals(mesh)[face]


def _unit_face_normals(mesh: TriangleMesh) -> np.ndarray:
    """Per face, (b - a) x (c - a) made unit length (zero-area faces, never sampled, keep a zero normal)."""
    a, b, c = (mesh.vertices[mesh.faces[:, k]] for k in range(3))
    normals = np.cross(b - a, c - a)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.where(length > 0.0, length, 1.0)


def sample_sdf_points(mesh: TriangleMesh, config: SamplingConfig, rng: np.random.Generator) -> np.ndarray:
    """Query points: surface points perturbed with each variance, plus uniform ones."""
    near = int(round(config.samples * config.near_fraction))
    per_variance = [near // 2, near - near // 2]
    groups = []
    for variance, count in zip(config.variances, per_variance):
        surface, _ = sample_surface(mesh, count, rng)
        groups.append(surface + rng.normal(0.0, np.sqrt(variance), surface.shape))
    groups.append(rng.uniform(-1.0, 1.0, (config.samples - near, 3)))
    return np.concatenate(groups)


def sample_sdf(mesh: TriangleMesh, config: SamplingConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """DeepSDF's ``pos`` (sdf > 0) and ``neg`` (sdf <= 0) arrays, float32 rows [x, y, z, sdf]."""
    points = sample_sdf_points(mesh, config, rng)
    sdf = signed_distance(mesh, points)
    rows = np.concatenate([points, sdf[:, None]], axis=1).astype(np.float32)
    positive = rows[:, 3] > 0
    return rows[positive], rows[~positive]
