"""Points with normals on a shape, from a mesh file or a saved ``surface`` .npz."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sdfrender.data.mesh_loading import MeshError, load_mesh
from sdfrender.data.normalization import Normalization
from sdfrender.data.sdf_samples import sample_surface
from sdfrender_model.array_files import ArrayFileError, read_npz


def read_surface(path: Path | str, count: int | None, rng: np.random.Generator | None) -> tuple[np.ndarray, np.ndarray]:
    """``count`` area-weighted samples of a mesh, or (up to ``count`` of; None: all) the points of
    an .npz with ``points`` and ``normals`` (the dataset's ``surface/`` files)."""
    path = Path(path)
    if path.suffix.lower() == ".npz":
        try:
            arrays = read_npz(path, ("points", "normals"))
        except ArrayFileError as error:
            raise MeshError(path, f"{str(error).removeprefix(f'{path}: ')}; a point file holds 'points' and 'normals'") from None
        points, normals = (np.asarray(arrays[name], np.float64) for name in ("points", "normals"))
        if points.ndim != 2 or points.shape[1:] != (3,) or len(points) == 0 or points.shape != normals.shape:
            raise MeshError(path, "needs non-empty N x 3 'points' and 'normals' of the same shape")
        if not (np.isfinite(points).all() and np.isfinite(normals).all()):
            raise MeshError(path, "'points' or 'normals' hold NaN or infinite values")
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

