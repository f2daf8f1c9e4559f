"""A cross-section image of a mesh's signed distance, for a person to check signs.

Blue is inside (sdf < 0), red outside, white at the surface; thin dark lines
are iso-contours every ``contour_step`` and the zero level set is black.
The plane is an axis-aligned slice of the unit-sphere frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sdfrender.data.mesh_loading import TriangleMesh
from sdfrender.data.prepare import load_normalized
from sdfrender.data.signed_distance import signed_distance

AXES = {"x": 0, "y": 1, "z": 2}


def slice_sdf(mesh: TriangleMesh, axis: str = "z", offset: float = 0.0, resolution: int = 256) -> np.ndarray:
    """Signed distance on a resolution^2 grid over [-1,1]^2 at ``axis = offset``; row 0 at the top."""
    coords = np.linspace(-1.0, 1.0, resolution)
    u, v = np.meshgrid(coords, coords[::-1])
    points = np.zeros((resolution * resolution, 3))
    plane_axes = [k for k in range(3) if k != AXES[axis]]
    points[:, plane_axes[0]] = u.ravel()
    points[:, plane_axes[1]] = v.ravel()
    points[:, AXES[axis]] = offset
    return signed_distance(mesh, points).reshape(resolution, resolution)


def colorize_sdf(sdf: np.ndarray, scale: float = 0.5, contour_step: float = 0.05) -> np.ndarray:
    """uint8 RGB image of a signed-distance slice."""
    t = np.clip(np.abs(sdf) / scale, 0.0, 1.0)[..., None]
    inside, outside = np.array([0.15, 0.35, 0.85]), np.array([0.85, 0.25, 0.15])
    colour = np.where(sdf[..., None] < 0, inside, outside)
    rgb = 1.0 - t * (1.0 - colour)
    pixel = 2.0 / sdf.shape[0]
    phase = np.abs(sdf) / contour_step
    on_contour = np.abs(phase - np.round(phase)) * contour_step < 0.5 * pixel
    rgb[on_contour] *= 0.6
    rgb[np.abs(sdf) < pixel] = 0.0
    return (255 * rgb).astype(np.uint8)


def write_slice(mesh_path: Path, out: Path, axis: str = "z", offset: float = 0.0, resolution: int = 256) -> np.ndarray:
    """Normalize ``mesh_path`` as ``prepare`` does and write its SDF slice to ``out`` (PNG)."""
    import imageio.v3 as iio

    from sdfrender.utils.atomic_io import atomic_open

    mesh, _ = load_normalized(mesh_path)
    sdf = slice_sdf(mesh, axis, offset, resolution)
    with atomic_open(out, "wb") as handle:
        handle.write(iio.imwrite("<bytes>", colorize_sdf(sdf), extension=".png"))
    return sdf
