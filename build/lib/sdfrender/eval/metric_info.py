"""Units and directions of every metric ``evaluate`` reports, for tables and plots (conventions: docs/metrics.md)."""

from __future__ import annotations

from dataclasses import dataclass

from sdfrender.eval.mesh_metrics import METRIC_NAMES
from sdfrender.render.image_metrics import IMAGE_METRIC_NAMES


@dataclass(frozen=True)
class MetricInfo:
    unit: str
    higher_is_better: bool

    @property
    def axis_label(self) -> str:
        """The unit without its qualifiers, for a plot axis."""
        return self.unit.split(",")[0].replace("0..1", "0 to 1")

    @property
    def arrow(self) -> str:
        return "\u2191" if self.higher_is_better else "\u2193"


METRICS = {
    "chamfer_deepsdf": MetricInfo("x1000, sum of mean squared distances both ways", False),
    "chamfer_l1": MetricInfo("unit-sphere units, mean of both directions", False),
    "normal_consistency": MetricInfo("0..1", True),
    "fscore@0.01": MetricInfo("0..1, threshold 0.01", True),
    "fscore@0.02": MetricInfo("0..1, threshold 0.02", True),
    "silhouette_iou": MetricInfo("0..1", True),
    "depth_abs_mean": MetricInfo("unit-sphere units, pixels hit in both", False),
    "depth_rmse": MetricInfo("unit-sphere units, pixels hit in both", False),
    "normal_angle_mean_deg": MetricInfo("degrees", False),
    "normal_angle_median_deg": MetricInfo("degrees", False),
    "normal_within_11.25": MetricInfo("fraction of pixels hit in both", True),
    "normal_within_22.5": MetricInfo("fraction of pixels hit in both", True),
    "normal_within_30": MetricInfo("fraction of pixels hit in both", True),
}
assert set(METRICS) == {*METRIC_NAMES, *IMAGE_METRIC_NAMES}, "every reported metric needs a unit and a direction"
