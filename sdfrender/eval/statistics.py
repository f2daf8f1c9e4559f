"""How sure a metric over shapes is: bootstrap confidence intervals, and paired tests between two evaluations.

A split's metric is a mean (or median) over its shapes, and the shapes are a sample of what the model
will meet: the interval says how far that figure could move with another sample of as many shapes.
Two evaluations of the same shapes (two variants, or two inputs of one variant) are compared shape by
shape: the paired difference cancels what makes some shapes hard for every variant, so it is far more
sensitive than two separate intervals.

Conventions (stated in compare's tables and the report):
- intervals are 95% percentile bootstrap intervals, from :data:`RESAMPLES` resamples of the shapes with
  replacement, with a fixed seed so that a table is reproducible;
- the paired test is the two-sided Wilcoxon signed-rank test of the per-shape differences (scipy's, exact
  for small samples without ties), zero differences dropped; where every difference is zero there is no
  difference to test and its p-value is 1;
- "significant" is p < :data:`SIGNIFICANCE`, with no correction for the number of comparisons in a table.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CONFIDENCE = 0.95
RESAMPLES = 2000
SIGNIFICANCE = 0.05
SEED = 0
STATISTICS = {"mean": np.mean, "median": np.median}


def bootstrap_interval(values, statistic: str = "mean", confidence: float = CONFIDENCE, resamples: int = RESAMPLES,
                       seed: int = SEED) -> tuple[float, float] | None:
    """The percentile bootstrap interval of ``statistic`` ("mean" or "median") of ``values``; None for fewer
    than 2 values, where there is no spread to resample."""
    values = np.asarray(values, dtype=np.float64)
    if len(values) < 2:
        return None
    picks = np.random.default_rng(seed).integers(0, len(values), size=(resamples, len(values)))
    estimates = STATISTICS[statistic](values[picks], axis=1)
    tail = (1 - confidence) / 2 * 100
    low, high = np.percentile(estimates, [tail, 100 - tail])
    return float(low), float(high)


@dataclass(frozen=True)
class PairedDifference:
    """``a - b`` over the shapes both have: its mean, the mean's bootstrap interval and the signed-rank p-value."""

    shapes: int
    mean: float
    interval: tuple[float, float] | None
    p_value: float

    @property
    def significant(self) -> bool:
        return self.p_value < SIGNIFICANCE


def paired_difference(a: dict[str, float], b: dict[str, float]) -> PairedDifference | None:
    """``a`` against ``b`` (per-shape values by shape id) over the shapes with finite values in both; None
    where there are none."""
    from scipy.stats import wilcoxon

    shared = sorted(shape for shape in set(a) & set(b) if np.isfinite(a[shape]) and np.isfinite(b[shape]))
    if not shared:
        return None
    differences = np.array([a[shape] - b[shape] for shape in shared], dtype=np.float64)
    p_value = 1.0 if not differences.any() else float(wilcoxon(differences, zero_method="wilcox").pvalue)
    return PairedDifference(len(shared), float(differences.mean()), bootstrap_interval(differences), p_value)
