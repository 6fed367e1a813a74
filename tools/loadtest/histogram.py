"""A log-bucketed latency histogram in the manner of Gil Tene's HdrHistogram: fixed memory, bounded
relative error.

Values land in buckets whose width grows geometrically, so a percentile is exact to within
``relative_precision`` of the value at any scale (10 us .. 1000 s), however many values are
recorded. Histograms of the same shape merge by adding counts. The load test reports its
percentiles from these; ``worlddrive bench plan`` takes exact order statistics of its (fewer) samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

DEFAULT_PERCENTILES: tuple[float, ...] = (50.0, 90.0, 99.0, 99.9)


@dataclass
class LatencyHistogram:
    """Counts of latencies (seconds) in geometric buckets from ``lowest_s`` to ``highest_s``."""

    lowest_s: float = 1e-5
    highest_s: float = 1e3
    relative_precision: float = 0.01
    counts: np.ndarray = field(init=False, repr=False)
    total: int = field(default=0, init=False)
    max_s: float = field(default=0.0, init=False)
    min_s: float = field(default=math.inf, init=False)
    sum_s: float = field(default=0.0, init=False)

    def __post_init__(self) -> None:
        if not 0 < self.lowest_s < self.highest_s:
            raise ValueError("need 0 < lowest_s < highest_s")
        if not 0 < self.relative_precision < 1:
            raise ValueError("relative_precision must be in (0, 1)")
        self._log_growth = math.log1p(2 * self.relative_precision)
        buckets = math.ceil(math.log(self.highest_s / self.lowest_s) / self._log_growth) + 1
        self.counts = np.zeros(buckets, dtype=np.int64)

    def _index(self, value_s: float) -> int:
        if value_s <= self.lowest_s:
            return 0
        index = int(math.log(value_s / self.lowest_s) / self._log_growth) + 1
        return min(index, len(self.counts) - 1)

    def _representative(self, index: int) -> float:
        """The middle of bucket ``index`` (its value is within relative_precision of any member)."""
        if index == 0:
            return self.lowest_s
        low = self.lowest_s * math.exp((index - 1) * self._log_growth)
        return low * (1 + self.relative_precision)

    def record(self, value_s: float) -> None:
        """Add one latency; negative values (clock noise) count as 0, values above highest_s clamp."""
        value_s = max(0.0, float(value_s))
        self.counts[self._index(value_s)] += 1
        self.total += 1
        self.sum_s += value_s
        self.max_s = max(self.max_s, value_s)
        self.min_s = min(self.min_s, value_s)

    def merge(self, other: LatencyHistogram) -> None:
        """Add ``other``'s counts (it must have the same shape)."""
        if (other.lowest_s, other.highest_s, other.relative_precision) != (
            self.lowest_s,
            self.highest_s,
            self.relative_precision,
        ):
            raise ValueError("histograms of different shapes cannot merge")
        self.counts += other.counts
        self.total += other.total
        self.sum_s += other.sum_s
        self.max_s = max(self.max_s, other.max_s)
        self.min_s = min(self.min_s, other.min_s)

    def percentile(self, q: float) -> float | None:
        """The latency (s) below which ``q`` % of the recorded values lie; None when empty.

        100 gives the exact maximum; other values are bucket middles clamped to [min, max].
        """
        if not 0 <= q <= 100:
            raise ValueError("q must be within 0..100")
        if self.total == 0:
            return None
        if q >= 100:
            return self.max_s
        rank = max(1, math.ceil(q / 100 * self.total))
        index = int(np.searchsorted(np.cumsum(self.counts), rank))
        return min(max(self._representative(index), self.min_s), self.max_s)

    def mean(self) -> float | None:
        return self.sum_s / self.total if self.total else None

    def summary_ms(
        self, percentiles: tuple[float, ...] = DEFAULT_PERCENTILES
    ) -> dict[str, float | int | None]:
        """``{"count", "p50", "p90", "p99", "p99.9", "max", "mean"}`` in milliseconds (None when empty)."""

        def ms(value: float | None) -> float | None:
            return None if value is None else round(1000 * value, 2)

        out: dict[str, float | int | None] = {"count": self.total}
        for q in percentiles:
            out[f"p{q:g}"] = ms(self.percentile(q))
        out["max"] = ms(self.max_s if self.total else None)
        out["mean"] = ms(self.mean())
        return out
