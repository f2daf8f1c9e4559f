"""Points with normals on a shape, from a mesh file or a saved ``surface`` .npz."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .mesh_loading import MeshError, load_mesh
from .normalization import Normalization
from .sdf_samples import sample_surface


def read_surface(path: Path | str, count: int | None, rng: np.random.Generator | None) -> tuple[np.ndarray, np.ndarray]:
    """``count`` area-weighted samples of a mesh, or (up to ``count`` of; None: all) the points of
    an .npz with ``points`` and ``normals`` (the dataset's ``surface/`` files)."""
    path = Path(path)
    if path.suffix.lower() == ".npz":
        try:
            with np.load(path) as data:
                points, normals = np.asarray(data["points"], np.float64), np.asarray(data["normals"], np.float64)
        except (OSError, KeyError, ValueError) as error:
            raise MeshError(path, f"not a point file with 'points' and 'normals' ({error})") from None
        if len(points) == 0 or points.shape != normals.shape:
            raise MeshError(path, "needs non-empty 'points' and 'normals' of the same shape")
        if count is None or count >= len(points):
            return points, normals
        keep = rng.permutation(len(points))[:count]
        return points[keep], normals[keep]
    return sample_surface(load_mesh(path), count, rng)


def sample_in_frame(path: Path | str, count: int, normalization: Normalization | None, seed: int = 0):
    """Surface samples moved into a frame (``None``: as stored); normals keep their direction."""
    points, normals = read_surface(path, count, np.random.default_rng(seed))
    return (normalization.apply(points) if normalization else points), normals


def mesh_normalization(path: Path | str) -> Normalization:
    """The unit-sphere normalization ``prepare`` would give this shape."""
    path = Path(path)
    if path.suffix.lower() == ".npz":
        points, _ = read_surface(path, count=None, rng=None)
        return Normalization.fit(points)
    return Normalization.fit(load_mesh(path).vertices)

