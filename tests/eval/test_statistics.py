"""Bootstrap intervals and paired tests (sdfrender.eval.statistics), checked against scipy on synthetic data."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from sdfrender.eval.statistics import bootstrap_interval, paired_difference


@pytest.mark.parametrize("statistic", ["mean", "median"])
def test_bootstrap_intervals_agree_with_scipys_percentile_bootstrap(statistic):
    values = np.random.default_rng(3).lognormal(size=60)  # skewed, as Chamfer distances are
    ours = bootstrap_interval(values, statistic, resamples=20000)
    theirs = stats.bootstrap((values,), getattr(np, statistic), n_resamples=20000, method="percentile",
                             random_state=np.random.default_rng(4)).confidence_interval
    spread = values.std() / np.sqrt(len(values))
    assert ours == pytest.approx((theirs.low, theirs.high), abs=0.1 * spread)  # Monte Carlo error of either run
    assert ours[0] < getattr(np, statistic)(values) < ours[1]


def test_an_interval_needs_two_shapes_and_is_reproducible():
    assert bootstrap_interval([1.0]) is None
    assert bootstrap_interval([1.0, 2.0, 4.0]) == bootstrap_interval([1.0, 2.0, 4.0])


def test_a_known_shift_is_detected_with_scipys_p_value():
    rng = np.random.default_rng(0)
    base = rng.lognormal(size=24)
    shifted = base + 0.3 + rng.normal(scale=0.1, size=24)
    ids = [f"airplane/{index}" for index in range(24)]
    difference = paired_difference(dict(zip(ids, shifted)), dict(zip(ids, base)))
    assert difference.shapes == 24 and difference.mean == pytest.approx(np.mean(shifted - base))
    assert difference.p_value == pytest.approx(stats.wilcoxon(shifted - base).pvalue) and difference.significant
    low, high = difference.interval
    assert 0 < low < 0.3 < high  # the interval excludes no difference and holds the shift


def test_copies_differ_by_nothing_and_unshared_shapes_are_left_out():
    values = {"a/1": 1.0, "a/2": 2.0, "a/3": 5.0}
    same = paired_difference(values, dict(values))
    assert (same.mean, same.interval, same.p_value, same.significant) == (0.0, (0.0, 0.0), 1.0, False)
    partial = paired_difference({**values, "a/4": 9.0, "a/5": float("nan")}, {**values, "a/5": 1.0, "a/6": 3.0})
    assert partial.shapes == 3 and partial.mean == 0.0
    assert paired_difference({"a/1": 1.0}, {"b/1": 1.0}) is None
