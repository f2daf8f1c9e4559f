"""Image files: float EXR for data, PNG previews (depth colour map, normal map, shaded view, error maps), GIF turntables.

EXR layout: ``*_depth.exr`` holds one float32 channel ``Z`` (ray distance,
0 on a miss); ``*_normal.exr`` holds float32 ``R, G, B`` = world-space normal
x, y, z (0 on a miss). Every file is written to a temporary and renamed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sdfrender.utils.atomic_io import atomic_open, temporary_path

BACKGROUND = np.array([255, 255, 255], np.uint8)


def write_exr(path: Path, channels: dict[str, np.ndarray]) -> None:
    """``{"Z": (H, W)}`` or ``{"RGB": (H, W, 3)}``, float32, ZIP-compressed."""
    import os

    import OpenEXR

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = temporary_path(path)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    try:
        with OpenEXR.File(header, {name: np.ascontiguousarray(data, np.float32) for name, data in channels.items()}) as image:
            image.write(str(temporary))
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


def read_exr(path: Path) -> dict[str, np.ndarray]:
    import OpenEXR

    with OpenEXR.File(str(path)) as image:
        return {name: np.array(channel.pixels, np.float32) for name, channel in image.channels().items()}


def write_png(path: Path, image: np.ndarray) -> None:
    import imageio.v3 as iio

    with atomic_open(path, "wb") as handle:
        handle.write(iio.imwrite("<bytes>", image, extension=".png"))


def write_gif(path: Path, frames: list[np.ndarray], seconds_per_frame: float = 0.12) -> None:
    import imageio.v3 as iio

    with atomic_open(path, "wb") as handle:
        handle.write(iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=seconds_per_frame * 1000, loop=0))


def turbo(values: np.ndarray) -> np.ndarray:
    """Google's Turbo colour map (polynomial fit) of values in [0, 1] -> uint8 RGB."""
    x = np.clip(values, 0.0, 1.0)[..., None]
    coefficients = np.array([
        [0.13572138, 0.09140261, 0.10667330], [4.61539260, 2.19418839, 12.64194608],
        [-42.66032258, 4.84296658, -60.58204836], [132.13108234, -14.18503333, 110.36276771],
        [-152.94239396, 4.27729857, -89.90310912], [59.28637943, 2.82956604, 27.34824973],
    ])
    rgb = sum(c * x**power for power, c in enumerate(coefficients))
    return (np.clip(rgb, 0, 1) * 255).astype(np.uint8)


def _on_background(rgb: np.ndarray, hit: np.ndarray) -> np.ndarray:
    return np.where(hit[..., None], rgb, BACKGROUND).astype(np.uint8)


def depth_preview(depth: np.ndarray, near: float, far: float) -> np.ndarray:
    """Turbo from near (blue) to far (red), white where nothing was hit."""
    return _on_background(turbo((depth - near) / max(far - near, 1e-6)), depth > 0)


def normal_preview(normals: np.ndarray, hit: np.ndarray) -> np.ndarray:
    """The usual normal map: (n + 1) / 2 as RGB."""
    return _on_background(((normals * 0.5 + 0.5) * 255).clip(0, 255), hit)


def shaded_preview(normals: np.ndarray, hit: np.ndarray, view_directions: np.ndarray) -> np.ndarray:
    """A clay look: Lambert from a light fixed to the camera's upper right, plus ambient."""
    right = np.cross(view_directions, [0.0, 1.0, 0.0])
    right /= np.maximum(np.linalg.norm(right, axis=-1, keepdims=True), 1e-9)
    up = np.cross(right, view_directions)
    light = -view_directions * 0.8 + right * 0.35 + up * 0.5
    light /= np.linalg.norm(light, axis=-1, keepdims=True)
    lambert = np.clip(np.sum(normals * light, axis=-1), 0, 1)
    grey = 0.18 + 0.77 * lambert
    clay = np.stack([grey * 0.93, grey * 0.88, grey * 0.80], axis=-1)
    return _on_background(clay * 255, hit)


def error_maps(reference, result, depth_scale: float, angle_scale_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Depth and normal-angle error previews of two :class:`DepthNormals` over pixels hit in both;
    magenta where only one is hit."""
    from sdfrender.render.image_metrics import normal_angles_deg

    both, mismatch = reference.hit & result.hit, reference.hit ^ result.hit
    angles = np.zeros(both.shape)
    angles[both] = normal_angles_deg(reference.normals[both], result.normals[both])
    return depth_error_map(reference, result, depth_scale), error_preview(angles, both, angle_scale_deg, mismatch)


def depth_error_map(reference, result, scale: float) -> np.ndarray:
    """The depth error preview of two :class:`DepthNormals` over pixels hit in both; magenta where only
    one is hit (for images without normals, such as a view fit's)."""
    return error_preview(np.abs(reference.depth - result.depth), reference.hit & result.hit, scale, reference.hit ^ result.hit)


def error_preview(error: np.ndarray, valid: np.ndarray, scale: float, mismatch: np.ndarray | None = None) -> np.ndarray:
    """Turbo of error / scale on ``valid`` pixels; magenta where only one image has a hit."""
    image = _on_background(turbo(error / scale), valid)
    if mismatch is not None:
        image[mismatch] = (255, 0, 255)
    return image
