"""How long things take, learnt online: the micro-batcher's cost model and the admission's lead time.

Both are running quantiles over recent observations, so one slow spell of a shared CPU moves them
only as long as it lasts, and the warm-up's few first runs cannot set them alone.
"""

from __future__ import annotations

import collections
import math
import threading


class RecentTimes:
    """A running quantile of the last ``window`` durations (the median while fewer than 10 are known,
    so one spike among the warm-up's few runs cannot set it). Thread-safe."""

    def __init__(self, window: int = 31, quantile: float = 0.5) -> None:
        if not 0.0 <= quantile <= 1.0:
            raise ValueError("quantile must be within [0, 1]")
        self.quantile = quantile
        self._samples: collections.deque[float] = collections.deque(maxlen=window)
        self._estimate: float | None = None
        self._lock = threading.Lock()

    def observe(self, seconds: float) -> float:
        """Record one duration; returns the new estimate."""
        with self._lock:
            self._samples.append(seconds)
            ordered = sorted(self._samples)
            quantile = self.quantile if len(ordered) >= 10 else 0.5
            self._estimate = ordered[math.ceil(quantile * (len(ordered) - 1))]
            return self._estimate

    def estimate(self, default: float = 0.0) -> float:
        """The current quantile, or ``default`` before any observation."""
        with self._lock:
            return default if self._estimate is None else self._estimate


class BatchCostModel:
    """Expected execution time of a batch of ``n``: a running quantile per size over the last
    ``window`` runs (robust to the spikes of a shared CPU, yet on the safe side of its jitter; see
    :class:`RecentTimes`), and a least-squares line through the sizes seen for the others."""

    def __init__(self, window: int = 31, quantile: float = 0.9) -> None:
        if not 0.0 <= quantile <= 1.0:
            raise ValueError("quantile must be within [0, 1]")
        self.window = window
        self.quantile = quantile
        self._samples: dict[int, RecentTimes] = {}
        self._estimate: dict[int, float] = {}
        self._lock = threading.Lock()

    def observe(self, size: int, seconds: float) -> None:
        with self._lock:
            samples = self._samples.setdefault(size, RecentTimes(self.window, self.quantile))
            self._estimate[size] = samples.observe(seconds)

    def estimate(self, size: int) -> float:
        """Seconds for a batch of ``size``; 0 before any observation (admission is then optimistic)."""
        with self._lock:
            if size in self._estimate:
                return self._estimate[size]
            points = sorted(self._estimate.items())
        if not points:
            return 0.0
        if len(points) == 1:
            ((known, seconds),) = points
            return seconds * max(size, 1) / known if size > known else seconds
        sizes = [float(n) for n, _ in points]
        times = [t for _, t in points]
        mean_n, mean_t = sum(sizes) / len(sizes), sum(times) / len(times)
        var = sum((n - mean_n) ** 2 for n in sizes)
        slope = sum((n - mean_n) * (t - mean_t) for n, t in zip(sizes, times, strict=True)) / var
        return max(mean_t + slope * (size - mean_n), min(times))

    def snapshot(self) -> dict[int, float]:
        with self._lock:
            return dict(sorted(self._estimate.items()))
