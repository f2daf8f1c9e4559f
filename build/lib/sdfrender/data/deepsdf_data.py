"""DeepSDF data folders as a dataset's ground truth (``prepare --deepsdf-data DIR``).

DeepSDF's preprocessing writes, per shape of its split files (``<ds>`` the split's dataset key)::

    DIR/SdfSamples/<ds>/<class>/<id>.npz               pos, neg: (N, 4) rows x, y, z, sdf, normalized frame
    DIR/SurfaceSamples/<ds>/<class>/<id>.ply           visible-surface points, the mesh's original frame, no normals
    DIR/NormalizationParameters/<ds>/<class>/<id>.npz  offset (3,), scale (1,): normalized = (original + offset) * scale

DeepSDF's normalization is sdfrender's (:mod:`sdfrender.data.normalization`: the bounding-box centre to
the origin, the farthest vertex at radius 1/1.03), so its normalized frame is sdfrender's unit-sphere
frame and the two agree on a mesh up to rounding. With ``--deepsdf-data`` a shape keeps the peer's own
files: its offset and scale, its SDF samples as they are, and its surface points moved into the
normalized frame; the mesh (still read from the sources) is normalized with the peer's offset and scale
and gives each surface point the normal of its nearest triangle, and Mitsuba its ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sdfrender.data.mesh_loading import MeshError, TriangleMesh
from sdfrender.data.normalization import Normalization
from sdfrender_model.array_files import ArrayFileError, read_npz
from sdfrender_model.samples import SampleError, read_samples


@dataclass(frozen=True)
class DeepSDFShape:
    """One shape's files in a DeepSDF data folder."""

    samples: Path
    surface: Path
    normalization: Path

    @classmethod
    def of(cls, root: Path, dataset: str, shape_id: str) -> "DeepSDFShape":
        shape_class, name = shape_id.split("/", 1)
        return cls(*(Path(root) / folder / dataset / shape_class / f"{name}{suffix}" for folder, suffix in
                     (("SdfSamples", ".npz"), ("SurfaceSamples", ".ply"), ("NormalizationParameters", ".npz"))))

    def read_normalization(self) -> Normalization:
        try:
            arrays = read_npz(self.normalization, ("offset", "scale"))
        except ArrayFileError as error:
            raise MeshError(self.normalization, str(error).removeprefix(f"{self.normalization}: ")) from None
        offset, scale = np.asarray(arrays["offset"], np.float64).reshape(-1), np.asarray(arrays["scale"], np.float64).reshape(-1)
        if offset.shape != (3,) or scale.shape != (1,) or not np.isfinite([*offset, *scale]).all() or scale[0] <= 0:
            raise MeshError(self.normalization, "needs a finite offset of 3 values and one positive scale")
        return Normalization(offset=offset, scale=float(scale[0]))

    def read_samples(self) -> tuple[np.ndarray, np.ndarray]:
        try:
            return read_samples(self.samples)
        except SampleError as error:
            raise MeshError(self.samples, str(error).removeprefix(f"{self.samples}: ")) from None

    def read_surface(self, normalization: Normalization, mesh: TriangleMesh) -> tuple[np.ndarray, np.ndarray]:
        """The surface points in the normalized frame, and the normals of their nearest triangles of ``mesh``
        (normalized, faces oriented)."""
        import igl
        import trimesh

        if not self.surface.is_file():
            raise MeshError(self.surface, "missing")
        try:
            loaded = trimesh.load(self.surface, process=False)
        except Exception as error:  # trimesh raises many kinds for a bad PLY
            raise MeshError(self.surface, f"not a readable PLY ({type(error).__name__}: {error})") from None
        points = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), np.float64)
        if points.ndim != 2 or points.shape[1:] != (3,) or len(points) == 0 or not np.isfinite(points).all():
            raise MeshError(self.surface, "needs finite surface points")
        points = normalization.apply(points)
        _, nearest, _ = igl.point_mesh_squared_distance(points, mesh.vertices, mesh.faces.astype(np.int64))
        corners = mesh.vertices[mesh.faces[nearest]]
        normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        return points, normals


def dataset_keys(split_documents: list[dict]) -> dict[str, str]:
    """The dataset key of every shape id the split documents list (DeepSDF's folders are named by it)."""
    return {f"{shape_class}/{name}": dataset for document in split_documents for dataset, classes in document.items()
            for shape_class, names in classes.items() for name in names}
