"""Ground truth: Mitsuba 3 renders a triangle mesh's depth and normals through a rig's sensor.

The ``aov`` integrator gives the ray distance from the sensor's ray origin
(on the near plane; 0 on a miss) and the shading normal in world space.
Ground-truth meshes are shaded flat (the triangle's own normal): the
part-soup meshes of ShapeNet-like data have inconsistent winding, where
averaged vertex normals cancel. Meshes extracted by marching cubes are
consistently wound and approximate a smooth surface, so they are shaded with
interpolated vertex normals (``smooth_normals``). Normals are flipped to face
the camera, as a neural SDF's outward gradient does at every visible hit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sdfrender.render.depth_normals import DepthNormals


def mesh_scene(mesh: Path | tuple[np.ndarray, np.ndarray], smooth_normals: bool = False):
    """A Mitsuba shape from a PLY/OBJ file or (vertices, faces) arrays, shaded flat or smooth."""
    import mitsuba as mi

    if isinstance(mesh, (str, Path)):
        kind = Path(mesh).suffix.lower().lstrip(".")
        if kind not in ("ply", "obj"):
            raise ValueError(f"{mesh}: Mitsuba renders .ply or .obj meshes")
        return mi.load_dict({"type": kind, "filename": str(mesh), "face_normals": not smooth_normals})
    vertices, faces = mesh
    shape = mi.Mesh("mesh", len(vertices), len(faces), has_vertex_normals=smooth_normals)
    params = mi.traverse(shape)
    params["vertex_positions"] = mi.Float(np.ascontiguousarray(vertices, np.float32).ravel())
    params["faces"] = mi.UInt32(np.ascontiguousarray(faces, np.uint32).ravel())
    params.update()
    if smooth_normals:
        shape.recompute_vertex_normals()
    return shape


def render_mesh(shape, camera) -> DepthNormals:
    """Depth and camera-facing normals of ``shape`` (from :func:`mesh_scene`) seen by a
    :class:`~sdfrender.render.rigs.Camera`."""
    return _camera_facing(_aov_image(shape, camera.sensor_dict), camera.directions())


def render_mesh_in_variant(mesh: Path, sensor_dict: dict, variant: str, smooth_normals: bool = False) -> DepthNormals:
    """:func:`render_mesh` of a mesh file in another Mitsuba variant (e.g. ``scalar_rgb``, to cross-check
    the LLVM one); the current variant is restored afterwards."""
    import mitsuba as mi

    from sdfrender.render.rigs import directions_image, pixel_centre_rays

    previous = mi.variant()
    mi.set_variant(variant)
    try:
        image = _aov_image(mesh_scene(mesh, smooth_normals), sensor_dict)
    finally:
        mi.set_variant(previous)
    _, directions = pixel_centre_rays(mi.load_dict(sensor_dict))  # the same sensor in the current variant
    return _camera_facing(image, directions_image(directions, *image.shape[:2]))


def _aov_image(shape, sensor_dict: dict) -> np.ndarray:
    """The aov integrator's (depth, normal) image through the sensor."""
    import mitsuba as mi

    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "aov", "aovs": "dd.y:depth,nn:sh_normal"},
        "sensor": sensor_dict,
        "shape": shape,
    })
    return np.array(mi.render(scene, spp=1), dtype=np.float32)


def _camera_facing(image: np.ndarray, directions: np.ndarray) -> DepthNormals:
    """Depth and normals from an aov image, normals flipped to face the camera whose pixel-centre rays
    have ``directions`` (H, W, 3) (0 on a miss)."""
    depth, normals = image[..., 0], image[..., 1:4]
    hit = depth > 0
    facing = np.where(np.sum(normals * directions, axis=-1, keepdims=True) > 0, -1.0, 1.0)
    normals = np.where(hit[..., None], normals * facing, 0.0).astype(np.float32)
    return DepthNormals(np.where(hit, depth, 0.0).astype(np.float32), normals)
