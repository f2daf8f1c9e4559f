"""Load a triangle mesh from disk and reject input that cannot be sampled.

Every problem is raised as :class:`MeshError` whose message is one line that
names the file and the reason, so callers can report it and move on.
"""

from __future__ import annotations

import io
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MESH_SUFFIXES = (".obj", ".off", ".ply", ".stl", ".glb", ".gltf")
TEXT_SUFFIXES = (".obj", ".off")  # read as text whatever the encoding of their comments and names


class MeshError(ValueError):
    """A mesh file that cannot be used, with a one-line reason."""

    def __init__(self, path: Path | str, reason: str):
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{path}: {reason}")


@dataclass(frozen=True)
class TriangleMesh:
    """Vertex positions (V x 3, float64) and triangle indices (F x 3, int64)."""

    vertices: np.ndarray
    faces: np.ndarray

    @property
    def face_areas(self) -> np.ndarray:
        a, b, c = (self.vertices[self.faces[:, k]] for k in range(3))
        return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def load_mesh(path: Path | str) -> TriangleMesh:
    """Read a mesh file (OBJ/OFF/PLY/STL/GLB), merge its parts and validate it.

    Materials, textures and UV seams are ignored: vertices are merged by
    position, so a closed mesh with UV seams is closed again. OBJ and OFF
    files are text whose numbers are ASCII; comments and names in another
    encoding than UTF-8 (Latin-1, say) are read as Latin-1, which decodes any
    byte, so the geometry is read whatever they hold.
    """
    import trimesh

    path = Path(path)
    if not path.exists():
        raise MeshError(path, "no such file")
    if not path.is_file():
        raise MeshError(path, "not a file")
    if not os.access(path, os.R_OK):
        raise MeshError(path, "file is not readable (permission denied)")
    if path.stat().st_size == 0:
        raise MeshError(path, "empty file")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise MeshError(path, f"unsupported format {path.suffix!r}; use one of {', '.join(MESH_SUFFIXES)}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if path.suffix.lower() in TEXT_SUFFIXES:
                loaded = trimesh.load(io.BytesIO(_as_utf8(path.read_bytes())), file_type=path.suffix.lower()[1:],
                                      force="mesh", process=False, skip_materials=True)
            else:
                loaded = trimesh.load(path, force="mesh", process=False, skip_materials=True)
    except Exception as error:  # trimesh raises many types for corrupt files
        reason = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise MeshError(path, f"cannot parse mesh ({reason})") from None
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64)
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64)
    return validate_mesh(path, vertices, faces)


def _as_utf8(data: bytes) -> bytes:
    """Text as UTF-8: as it is when it decodes as UTF-8, else decoded as Latin-1."""
    try:
        data.decode("utf-8")
        return data
    except UnicodeDecodeError:
        return data.decode("latin-1").encode("utf-8")


def validate_mesh(path: Path | str, vertices: np.ndarray, faces: np.ndarray) -> TriangleMesh:
    """Check for triangles, finite coordinates and non-zero area; merge duplicate vertices."""
    import trimesh

    if faces.ndim != 2 or faces.shape[0] == 0 or faces.shape[1] != 3:
        raise MeshError(path, "no triangles (empty or corrupt file, or a point cloud)")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError(path, "face indices point outside the vertex list")
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        raise MeshError(path, f"{int(bad.sum())} vertices have NaN or infinite coordinates")
    merged = trimesh.Trimesh(vertices=vertices, faces=faces, process=True, validate=False)
    mesh = TriangleMesh(np.asarray(merged.vertices, dtype=np.float64), np.asarray(merged.faces, dtype=np.int64))
    extent = float(np.ptp(mesh.vertices, axis=0).max()) if len(mesh.faces) else 0.0
    if len(mesh.faces) == 0 or extent == 0.0 or mesh.face_areas.sum() <= 1e-12 * extent**2:
        raise MeshError(path, "degenerate mesh: its triangles have zero total area")
    return mesh
