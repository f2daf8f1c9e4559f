"""Shapes the project generates itself (so it may ship models trained on them): simple watertight solids.

Deterministic: the same call always writes the same meshes. Used with the
CC0 meshes in ``scenes/meshes/cc0`` to train the shipped default model.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sdfrender.utils.atomic_io import atomic_open


def generated_meshes() -> dict[str, "trimesh.Trimesh"]:  # noqa: F821
    import trimesh
    import trimesh.creation as create

    tilt = trimesh.transformations.rotation_matrix(np.radians(30), [1, 0, 0])
    shapes = {
        "torus": create.torus(major_radius=0.6, minor_radius=0.22, major_sections=96, minor_sections=48),
        "capsule": create.capsule(height=1.0, radius=0.35, count=[48, 48]),
        "cone": create.cone(radius=0.6, height=1.2, sections=96),
        "box": create.box(extents=[1.2, 0.6, 0.8]),
        "cylinder": create.cylinder(radius=0.45, height=1.0, sections=96),
    }
    shapes["torus"].apply_transform(tilt)
    return shapes


def write_generated_meshes(folder: Path) -> list[Path]:
    """Write the generated shapes as OBJ files into ``folder`` (class = the folder's name); return their paths."""
    paths = []
    for name, mesh in generated_meshes().items():
        path = Path(folder) / f"{name}.obj"
        with atomic_open(path, "w") as handle:
            handle.write(mesh.export(file_type="obj"))
        paths.append(path)
    return paths
