"""Open-loop arrival schedules: when each request of a level is *meant* to be sent, fixed before it starts.

A level of rate ``r`` and duration ``T`` sends exactly ``arrival_count(r, T)`` requests, at times in
``[0, T)``:

- ``constant``: evenly spaced ``1 / r`` apart, from a random phase (two streams of the same rate
  do not collide);
- ``poisson``: the arrival times of a Poisson process of rate ``r`` given that it has that many
  arrivals in ``[0, T)``, i.e. that many sorted uniform times. The gaps are exponential of mean
  ``1 / r`` (up to the fixed count), and every level offers exactly its nominal rate, so a level
  sized as ``n / r`` seconds sends ``n`` requests and its p99 is always the same order statistic.

The schedule never depends on the answers: that is what makes the load open-loop.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

ArrivalProcess = Literal["constant", "poisson"]
ARRIVAL_PROCESSES: tuple[str, ...] = ("constant", "poisson")


def arrival_count(rate_rps: float, duration_s: float) -> int:
    """Requests in a level: ``rate_rps * duration_s``, rounded down, at least 1 (0 at rate 0).

    A relative tolerance of 1e-9 keeps a product that is whole up to float rounding whole: a level
    sized as ``n / rate`` seconds sends ``n`` requests, not ``n - 1`` (10 / r * r is 9.999... for
    about 2 % of rates r)."""
    if rate_rps < 0 or duration_s <= 0:
        raise ValueError("need rate_rps >= 0 and duration_s > 0")
    if rate_rps == 0:
        return 0
    return max(1, math.floor(rate_rps * duration_s * (1 + 1e-9)))


def arrival_offsets(
    rate_per_s: float, duration_s: float, process: ArrivalProcess, rng: np.random.Generator
) -> np.ndarray:
    """Send times (s from the level's start, ascending, all in ``[0, duration_s)``) of one stream:
    ``arrival_count(rate_per_s, duration_s)`` of them (see the module docstring)."""
    if process not in ARRIVAL_PROCESSES:
        raise ValueError(f"unknown arrival process {process!r}; expected one of {ARRIVAL_PROCESSES}")
    count = arrival_count(rate_per_s, duration_s)
    if count == 0:
        return np.zeros(0)
    if process == "constant":
        gap = 1.0 / rate_per_s
        room = min(gap, duration_s - (count - 1) * gap)  # the last one still within duration_s
        offsets = rng.uniform(0.0, max(room, 0.0)) + gap * np.arange(count)
    else:
        offsets = np.sort(rng.uniform(0.0, duration_s, size=count))
    return np.minimum(offsets, np.nextafter(duration_s, 0.0))
