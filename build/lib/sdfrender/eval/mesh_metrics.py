"""Mesh metrics between a prediction A and a ground truth B, as point samples with normals.

Conventions (DESIGN.md §4; all in the unit-sphere frame, 30k points a side by default):

- ``chamfer_deepsdf``: DeepSDF's Chamfer distance, mean squared nearest-neighbour
  distance A->B plus the same B->A (a sum, not an average), times 1000.
- ``chamfer_l1``: occupancy networks' Chamfer-L1, 0.5 * (mean distance A->B +
  mean distance B->A), unsquared, in unit-sphere units.
- ``normal_consistency``: 0.5 * (mean |n_a . n_nn(a)| + the same B->A), in [0, 1].
- ``fscore@t``: harmonic mean of precision (share of A within t of B) and
  recall (share of B within t of A), for t = 0.01 and 0.02.
"""

from __future__ import annotations

import numpy as np

FSCORE_THRESHOLDS = (0.01, 0.02)
METRIC_NAMES = ("chamfer_deepsdf", "chamfer_l1", "normal_consistency", *(f"fscore@{t}" for t in FSCORE_THRESHOLDS))


def mesh_metrics(predicted: np.ndarray, predicted_normals: np.ndarray, truth: np.ndarray, truth_normals: np.ndarray) -> dict[str, float]:
    """Every metric of the module docstring, from (N, 3) points and unit normals on each side."""
    from scipy.spatial import cKDTree

    to_truth, nearest_truth = cKDTree(truth).query(predicted)
    to_predicted, nearest_predicted = cKDTree(predicted).query(truth)
    metrics = {
        "chamfer_deepsdf": 1000.0 * float(np.mean(to_truth**2) + np.mean(to_predicted**2)),
        "chamfer_l1": 0.5 * float(np.mean(to_truth) + np.mean(to_predicted)),
        "normal_consistency": 0.5 * float(
            np.mean(np.abs((predicted_normals * truth_normals[nearest_truth]).sum(axis=1)))
            + np.mean(np.abs((truth_normals * predicted_normals[nearest_predicted]).sum(axis=1)))
        ),
    }
    for threshold in FSCORE_THRESHOLDS:
        precision, recall = np.mean(to_truth < threshold), np.mean(to_predicted < threshold)
        metrics[f"fscore@{threshold}"] = float(2 * precision * recall / (precision + recall)) if precision + recall else 0.0
    return metrics


def largest_vertex_gap(vertices: np.ndarray, other: np.ndarray) -> float:
    """The largest distance from a vertex of either set to the other set's nearest vertex (0: the same vertices)."""
    from scipy.spatial import cKDTree

    return float(max(cKDTree(other).query(vertices)[0].max(), cKDTree(vertices).query(other)[0].max()))
