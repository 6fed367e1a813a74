"""How late the event loop runs its callbacks: a request's handler starts about that much after its
bytes arrived.

A ticker sleeps ``interval_s`` at a time and records by how much each wake-up overshoots. On a
saturated CPU (inference threads, decoding, other requests' parsing) the overshoot grows, and so
does the unseen wait between a request's arrival on the socket and its handler's first line. The
``/plan`` handler takes the recent worst overshoot off the request's deadline, so that admission
and shedding count the time the request has already waited.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
from collections.abc import Callable


class LoopLagMonitor:
    """Recent event-loop lag; start it on the loop it measures."""

    def __init__(
        self,
        interval_s: float = 0.005,
        window: int = 10,
        on_change: Callable[[float], None] | None = None,
    ) -> None:
        if interval_s <= 0 or window < 1:
            raise ValueError("interval_s must be > 0 and window >= 1")
        self.interval_s = interval_s
        self.on_change = on_change  # called with current() after each tick (a metrics gauge)
        self._recent: collections.deque[float] = collections.deque(maxlen=window)
        self._task: asyncio.Task[None] | None = None

    def start(self) -> None:
        """Start ticking on the running loop (idempotent)."""
        if self._task is None or self._task.done():
            self._task = asyncio.get_running_loop().create_task(self._tick(), name="loop-lag")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    def current(self) -> float:
        """The worst overshoot of the last ``window`` ticks, in seconds (0 before the first)."""
        return max(self._recent, default=0.0)

    async def _tick(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            began = loop.time()
            await asyncio.sleep(self.interval_s)
            self._recent.append(max(0.0, loop.time() - began - self.interval_s))
            if self.on_change is not None:
                self.on_change(self.current())
