"""A user's own images of a shape as fitting targets (``reconstruct --input views --images DIR``).

``DIR/<class>/<id>/`` holds one shape's views, in the shape's unit-sphere frame (the frame ``prepare``
normalizes meshes to, where sdfrender's own renders are made):

- ``cameras.json``: either a rig (the keys of ``scenes/rigs/*.json``; view k is the rig's frame k), or
  ``{"views": [{"to_world": 4x4 camera-to-world matrix, "fov_deg": horizontal field of view,
  "width": W, "height": H, "near_clip": optional, default 0.01}, ...]}`` with Mitsuba's camera
  conventions (the camera looks along its +z; depth is measured from the near plane, as Mitsuba's);
- per view k (three digits, ``000``, ``001``, ...): ``k_depth.exr``, float channel ``Z``, the ray
  distance from the camera to the surface through each pixel centre and 0 where there is none (as
  Mitsuba's ``depth`` AOV, and as ``sdfrender render`` writes its ``*_depth.exr``); optionally
  ``k_normal.exr``, channels ``R, G, B`` = the world-space unit normal (else the normal term is left
  out for that view) and ``k_mask.png``, non-zero where the shape covers the pixel (else the depth's
  non-zero pixels).

Every file is checked before any fit starts: a missing file, a size that is not the camera's, NaN or
infinite values, negative depths, an empty silhouette or a normal that is not of unit length is one
line naming the file (:class:`ViewImagesError`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from sdfrender.data.shape_ids import check_shape_id, shape_path
from sdfrender.experiment.layout import ReconstructError
from sdfrender.experiment.view_fitting import TargetView

CAMERAS_FILE = "cameras.json"
VIEW_KEYS = {"to_world", "fov_deg", "width", "height"}
MITSUBA_NEAR_CLIP = 0.01  # Mitsuba's perspective camera's default: its depth AOV is measured from this near plane


class ViewImagesError(ReconstructError):
    """A missing or unusable image or camera file, with a one-line message naming it."""


def image_shapes(folder: Path) -> list[str]:
    """The shape ids ``<class>/<id>`` whose folders in ``folder`` hold a cameras file, sorted."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ViewImagesError(f"{folder}: no such folder of images (expected <class>/<id>/{CAMERAS_FILE} and the images)")
    shapes = sorted(f"{cameras.parent.parent.name}/{cameras.parent.name}" for cameras in folder.glob(f"*/*/{CAMERAS_FILE}"))
    if not shapes:
        raise ViewImagesError(f"{folder}: no <class>/<id>/{CAMERAS_FILE} found")
    return [check_shape_id(shape_id) for shape_id in shapes]


def image_views(folder: Path, shape_id: str, frames: list[int] | None = None):
    """``views_at(resolution)`` for :func:`~sdfrender.experiment.view_fitting.fit_views`: the shape's images
    (the first ``len(frames)`` views, or all), read and checked now; every level fits the images at their own
    resolution."""
    shape_folder = shape_path(Path(folder), shape_id)
    cameras = _cameras(shape_folder / CAMERAS_FILE)
    if frames is not None:
        if len(frames) > len(cameras):
            raise ViewImagesError(f"{shape_folder / CAMERAS_FILE}: {len(cameras)} views, fewer than the {len(frames)} asked for")
        cameras = [cameras[frame] for frame in frames]
    views = [_target(shape_folder, index, camera) for index, camera in enumerate(cameras)]
    return lambda resolution: views


def _cameras(path: Path) -> list[dict]:
    """Each view's Mitsuba sensor dictionary and pixel footprint at the unit sphere's centre."""
    from sdfrender.render.rigs import RigError, load_rig

    try:
        document = json.loads(path.read_text())
    except FileNotFoundError:
        raise ViewImagesError(f"{path}: missing (each shape's folder needs its cameras)") from None
    except (OSError, ValueError) as error:
        raise ViewImagesError(f"{path}: unreadable cameras file ({error})") from None
    if not isinstance(document, dict):
        raise ViewImagesError(f"{path}: a cameras file is a JSON object (a rig, or {{\"views\": [...]}})")
    if "views" not in document:
        try:
            rig = load_rig(str(path))
        except RigError as error:
            raise ViewImagesError(f"{error} (a cameras file is a rig or {{\"views\": [...]}})") from None
        return [{"sensor": rig.sensor_dict(frame), "size": (rig.resolution, rig.resolution),
                 "footprint": rig.pixel_footprint()} for frame in range(rig.frames)]
    views = document["views"]
    if set(document) != {"views"} or not isinstance(views, list) or not views:
        raise ViewImagesError(f"{path}: expected {{\"views\": [one object per view]}} and nothing else")
    return [_view_camera(path, index, view) for index, view in enumerate(views)]


def _view_camera(path: Path, index: int, view) -> dict:
    import mitsuba as mi

    where = f"{path}: view {index}"
    if not isinstance(view, dict) or not VIEW_KEYS <= set(view) <= VIEW_KEYS | {"near_clip"}:
        raise ViewImagesError(f"{where}: expected the keys {sorted(VIEW_KEYS)} and optionally near_clip")
    near_clip = view.get("near_clip", MITSUBA_NEAR_CLIP)
    if not _finite_number(near_clip) or not 0 < near_clip < 1:
        raise ViewImagesError(f"{where}: near_clip must be a number in (0, 1), got {near_clip!r}")
    width, height, fov = view["width"], view["height"], view["fov_deg"]
    if not all(isinstance(size, int) and not isinstance(size, bool) and 1 <= size <= 8192 for size in (width, height)):
        raise ViewImagesError(f"{where}: width and height must be integers in [1, 8192]")
    if not _finite_number(fov) or not 0 < fov < 170:
        raise ViewImagesError(f"{where}: fov_deg must be a number in (0, 170), got {fov!r}")
    try:
        matrix = np.array(view["to_world"], dtype=np.float64)
    except (TypeError, ValueError):
        matrix = None
    if matrix is None or matrix.shape != (4, 4) or not np.isfinite(matrix).all():
        raise ViewImagesError(f"{where}: to_world must be a 4 x 4 matrix of finite numbers")
    if not np.allclose(matrix[3], [0, 0, 0, 1]) or abs(np.linalg.det(matrix[:3, :3])) < 1e-9:
        raise ViewImagesError(f"{where}: to_world must be an invertible affine transform (last row 0 0 0 1)")
    distance = float(np.linalg.norm(matrix[:3, 3]))
    sensor = {"type": "perspective", "fov": float(fov), "fov_axis": "x", "near_clip": float(near_clip), "far_clip": distance + 10,
              "to_world": mi.ScalarTransform4f(matrix.tolist()),
              "sampler": {"type": "stratified", "sample_count": 1, "jitter": False},
              "film": {"type": "hdrfilm", "width": width, "height": height, "rfilter": {"type": "box"}, "pixel_format": "rgb"}}
    return {"sensor": sensor, "size": (width, height), "footprint": 2 * distance * math.tan(math.radians(fov) / 2) / width}


def _target(folder: Path, index: int, camera: dict) -> TargetView:
    """One view's checked images and the rays through its pixel centres."""
    import mitsuba as mi

    from sdfrender.render.differentiable import rays_as_tensors
    from sdfrender.render.rigs import pixel_centre_rays

    width, height = camera["size"]
    stem = f"{index:03d}"
    depth = _channels(folder / f"{stem}_depth.exr", ("Z",), (height, width))[..., 0]
    if (depth < 0).any():
        raise ViewImagesError(f"{folder / f'{stem}_depth.exr'}: negative depths (ray distance, 0 where there is no surface)")
    mask_file = folder / f"{stem}_mask.png"
    hit = _mask(mask_file, (height, width)) if mask_file.is_file() else depth > 0
    if not hit.any():
        raise ViewImagesError(f"{mask_file if mask_file.is_file() else folder / f'{stem}_depth.exr'}: empty silhouette "
                              "(no pixel covers the shape)")
    if (hit & (depth <= 0)).any():
        raise ViewImagesError(f"{folder / f'{stem}_depth.exr'}: no depth at pixels the mask covers")
    normal_file = folder / f"{stem}_normal.exr"
    if normal_file.is_file():
        normals = _channels(normal_file, ("R", "G", "B"), (height, width))
        if (np.abs(np.linalg.norm(normals[hit], axis=-1) - 1) > 1e-2).any():
            raise ViewImagesError(f"{normal_file}: normals at covered pixels must be of unit length")
    else:
        normals = np.full((height, width, 3), np.nan, np.float32)  # no normal term for this view
    origins, directions = rays_as_tensors(pixel_centre_rays(mi.load_dict(camera["sensor"])))
    flat_depth = np.where(hit, depth, 0.0).reshape(-1)
    return TargetView(origins, directions, (width, height), torch.from_numpy(flat_depth.astype(np.float64)),
                      torch.from_numpy(normals.reshape(-1, 3).astype(np.float64)), camera["footprint"])


def _channels(path: Path, names: tuple[str, ...], shape: tuple[int, int]) -> np.ndarray:
    """The named float channels of an EXR as (H, W, len(names)), checked."""
    from sdfrender.render.image_files import read_exr

    if not path.is_file():
        raise ViewImagesError(f"{path}: missing")
    try:
        channels = read_exr(path)
    except Exception as error:  # OpenEXR raises plain exceptions for damaged files
        raise ViewImagesError(f"{path}: not a readable EXR ({error})") from None
    if len(names) == 3 and "RGB" in channels:
        image = channels["RGB"]
    elif all(name in channels for name in names):
        image = np.stack([channels[name] for name in names], axis=-1)
    else:
        raise ViewImagesError(f"{path}: needs channel{'s' if len(names) > 1 else ''} {', '.join(names)}, has {', '.join(sorted(channels))}")
    if image.shape[:2] != shape:
        raise ViewImagesError(f"{path}: {image.shape[1]} x {image.shape[0]} pixels, but its camera has {shape[1]} x {shape[0]}")
    if not np.isfinite(image).all():
        raise ViewImagesError(f"{path}: NaN or infinite values")
    return image.reshape(*shape, len(names))


def _mask(path: Path, shape: tuple[int, int]) -> np.ndarray:
    import imageio.v3 as iio

    try:
        image = np.asarray(iio.imread(path))
    except Exception as error:  # imageio raises plain exceptions for damaged files
        raise ViewImagesError(f"{path}: not a readable PNG ({error})") from None
    if image.shape[:2] != shape:
        raise ViewImagesError(f"{path}: {image.shape[1]} x {image.shape[0]} pixels, but its camera has {shape[1]} x {shape[0]}")
    return (image.reshape(*shape, -1) > 0).any(axis=-1)


def _finite_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
