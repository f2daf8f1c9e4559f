"""Image-space metrics between a neural render and the ground truth seen through the same pixel-centre rays.

Per view (DESIGN §4):
- ``silhouette_iou``: |hit in both| / |hit in either| (1 when neither image hits anything);
- on pixels hit in both images: ``depth_abs_mean`` and ``depth_rmse`` (ray
  distance, unit-sphere units), ``normal_angle_mean_deg`` and
  ``normal_angle_median_deg`` (degrees, computed as atan2(|a x b|, a . b),
  which stays accurate for tiny angles where arccos(a . b) does not), and
  ``normal_within_11.25``, ``_22.5``, ``_30`` (fractions of those pixels).
Per shape: the mean of each metric over the views where it is defined.
"""

from __future__ import annotations

import numpy as np

from sdfrender.render.depth_normals import DepthNormals

IMAGE_METRIC_NAMES = (
    "silhouette_iou", "depth_abs_mean", "depth_rmse", "normal_angle_mean_deg", "normal_angle_median_deg",
    "normal_within_11.25", "normal_within_22.5", "normal_within_30",
)


def normal_angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles in degrees between unit vectors (..., 3), accurate near 0."""
    a, b = a.astype(np.float64), b.astype(np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


def view_metrics(predicted: DepthNormals, truth: DepthNormals) -> dict[str, float]:
    either, both = predicted.hit | truth.hit, predicted.hit & truth.hit
    metrics = {"silhouette_iou": float(both.sum() / either.sum()) if either.any() else 1.0}
    if not both.any():
        return {**metrics, **{name: float("nan") for name in IMAGE_METRIC_NAMES[1:]}}
    depth_error = predicted.depth[both].astype(np.float64) - truth.depth[both]
    angles = normal_angles_deg(predicted.normals[both], truth.normals[both])
    return {
        **metrics,
        "depth_abs_mean": float(np.abs(depth_error).mean()),
        "depth_rmse": float(np.sqrt(np.mean(depth_error**2))),
        "normal_angle_mean_deg": float(angles.mean()),
        "normal_angle_median_deg": float(np.median(angles)),
        "normal_within_11.25": float((angles < 11.25).mean()),
        "normal_within_22.5": float((angles < 22.5).mean()),
        "normal_within_30": float((angles < 30).mean()),
    }


def shape_metrics(views: list[dict[str, float]]) -> dict[str, float]:
    """The mean of each metric over the views where it is defined (NaN where none is)."""
    result = {}
    for name in IMAGE_METRIC_NAMES:
        values = [view[name] for view in views if np.isfinite(view[name])]
        result[name] = float(np.mean(values)) if values else float("nan")
    return result
