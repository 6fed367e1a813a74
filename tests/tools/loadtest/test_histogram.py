"""The latency histogram: percentiles within its relative precision of the exact ones, merging, edges."""

from __future__ import annotations

import numpy as np
import pytest

from tools.loadtest.histogram import LatencyHistogram


@pytest.mark.parametrize("q", [1.0, 50.0, 90.0, 99.0, 99.9])
def test_percentiles_are_within_the_relative_precision(q: float) -> None:
    values = np.random.default_rng(3).lognormal(mean=np.log(0.05), sigma=1.2, size=20_000)
    histogram = LatencyHistogram()
    for value in values:
        histogram.record(value)
    exact = float(np.percentile(values, q, method="inverted_cdf"))
    assert histogram.percentile(q) == pytest.approx(exact, rel=2 * histogram.relative_precision)


def test_max_min_mean_and_count_are_exact() -> None:
    histogram = LatencyHistogram()
    for value in (0.010, 0.020, 0.5, 3.25):
        histogram.record(value)
    assert histogram.total == 4
    assert histogram.percentile(100) == 3.25
    assert histogram.percentile(0) == pytest.approx(0.010, rel=0.02)
    assert histogram.mean() == pytest.approx((0.010 + 0.020 + 0.5 + 3.25) / 4)
    summary = histogram.summary_ms()
    assert summary["count"] == 4 and summary["max"] == 3250.0
    assert list(summary) == ["count", "p50", "p90", "p99", "p99.9", "max", "mean"]


def test_a_single_slow_request_is_the_tail() -> None:
    histogram = LatencyHistogram()
    for _ in range(999):
        histogram.record(0.010)
    histogram.record(2.0)
    assert histogram.percentile(99) == pytest.approx(0.010, rel=0.02)
    assert histogram.percentile(99.95) == 2.0


def test_merge_equals_recording_everything_in_one() -> None:
    rng = np.random.default_rng(0)
    first, second, both = LatencyHistogram(), LatencyHistogram(), LatencyHistogram()
    for index, value in enumerate(rng.exponential(0.1, 500)):
        (first if index % 2 else second).record(value)
        both.record(value)
    first.merge(second)
    assert first.total == both.total and np.array_equal(first.counts, both.counts)
    assert first.max_s == both.max_s and first.percentile(99) == both.percentile(99)
    with pytest.raises(ValueError):
        first.merge(LatencyHistogram(relative_precision=0.05))


def test_empty_histogram_and_out_of_range_values() -> None:
    histogram = LatencyHistogram()
    assert histogram.percentile(50) is None and histogram.mean() is None
    assert histogram.summary_ms()["p99"] is None
    histogram.record(-0.001)  # clock noise counts as 0
    histogram.record(5000.0)  # beyond highest_s: clamped bucket, exact max
    assert histogram.total == 2 and histogram.percentile(100) == 5000.0
    with pytest.raises(ValueError):
        histogram.percentile(101)
