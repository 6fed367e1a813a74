"""Open-loop arrival schedules: when each request is *meant* to be sent, fixed before the run starts."""

from __future__ import annotations

from typing import Literal

import numpy as np

ArrivalProcess = Literal["constant", "poisson"]
ARRIVAL_PROCESSES: tuple[str, ...] = ("constant", "poisson")


def arrival_offsets(
    rate_per_s: float, duration_s: float, process: ArrivalProcess, rng: np.random.Generator
) -> np.ndarray:
    """Send times (s from the start, ascending, all < ``duration_s``) of one stream.

    ``constant``: evenly spaced at ``1 / rate``, starting at a random phase so that two streams
    of the same rate do not collide; ``poisson``: exponential gaps of mean ``1 / rate``.
    A rate of 0 gives no arrivals.
    """
    if rate_per_s < 0 or duration_s <= 0:
        raise ValueError("need rate_per_s >= 0 and duration_s > 0")
    if rate_per_s == 0:
        return np.zeros(0)
    gap = 1.0 / rate_per_s
    if process == "constant":
        offsets = rng.uniform(0, gap) + gap * np.arange(int(np.ceil(duration_s * rate_per_s)) + 1)
    elif process == "poisson":
        expected = duration_s * rate_per_s
        count = int(expected + 6 * np.sqrt(expected) + 10)  # enough gaps to pass duration_s
        offsets = np.cumsum(rng.exponential(gap, size=count))
        while offsets[-1] < duration_s:  # astronomically rare: extend
            offsets = np.concatenate([offsets, offsets[-1] + np.cumsum(rng.exponential(gap, size=count))])
    else:
        raise ValueError(f"unknown arrival process {process!r}; expected one of {ARRIVAL_PROCESSES}")
    return offsets[offsets < duration_s]
