"""A dynamic micro-batcher: ``workers`` inference threads fed by one bounded FIFO queue.

Semantics (after Triton's dynamic batcher, with a queue delay bound and per-request deadlines):

* ``submit`` is called on the event loop. Admission control happens there, at once: a full queue or a
  predicted finish past the request's deadline raises :class:`Rejected` (the route answers 503 with
  Retry-After) instead of queueing work that cannot be served in time.
* The inference thread launches a batch as soon as ``max_batch_size`` requests are queued, else when
  the oldest queued request has waited ``max_wait_s`` (or earlier, when waiting longer would make that
  request miss its deadline). While a batch runs, the next one keeps growing in the queue.
* Before launch, requests whose client left (their future was cancelled) are dropped, and requests
  that can no longer finish by their deadline are shed with :class:`Rejected`.
* An idle batcher (empty queue, nothing running) admits a request even when the cost model predicts
  a miss, and runs it unless its deadline has passed: otherwise a slow spell of a shared CPU could
  leave a stale estimate refusing all traffic for ever, with no new measurement to correct it.
* ``run_batch`` returns one result (or exception) per input. If it raises for the whole batch, every
  request is retried alone so one bad input never fails its batch-mates.
* Batch execution time is learnt per batch size (:class:`BatchCostModel`), seeded by :meth:`calibrate`
  which doubles as the warm-up of every batch size.
* ``workers`` > 1 runs that many inference threads on the same queue and the same ``run_batch``
  (Triton's instance count): small batches use one core each better than one batch uses several, and
  a request that arrives while one batch runs starts at once on another worker instead of waiting
  for it. Admission predicts the finish over all workers.
* The batcher decides and reports; it counts no request outcomes. Every refusal reaches its caller
  as :class:`Rejected`, and the caller (``service.plan.service``) records each request's outcome once.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Generic, Protocol, TypeVar

from service.plan.cost import BatchCostModel

log = logging.getLogger(__name__)

PayloadT = TypeVar("PayloadT")
ResultT = TypeVar("ResultT")


class Rejected(Exception):
    """A request the batcher will not run. ``code`` is one of the ``REJECT_*`` constants."""

    def __init__(self, code: str, reason: str) -> None:
        super().__init__(f"{code}: {reason}")
        self.code = code
        self.reason = reason


REJECT_QUEUE_FULL = "queue_full"
REJECT_DEADLINE = "deadline_unmeetable"  # admission: the predicted finish is past the deadline
REJECT_EXPIRED = "deadline_expired"  # at launch: it can no longer finish in time
REJECT_NOT_ACCEPTING = "not_accepting"  # stopped or draining


class BatchObserver(Protocol):
    """Receives the batcher's events (the Prometheus metrics implement it)."""

    def on_cancelled(self) -> None: ...

    def on_batch(
        self, size: int, queue_waits_s: Sequence[float], formation_wait_s: float, exec_s: float
    ) -> None: ...

    def on_queue_depth(self, depth: int) -> None: ...


@dataclass(frozen=True)
class BatchStats:
    """How a request was served, returned beside its result."""

    queue_wait_s: float  # enqueue to launch of its batch
    exec_s: float  # its batch's run_batch call
    batch_size: int


@dataclass(eq=False)
class _Pending(Generic[PayloadT, ResultT]):
    payload: PayloadT
    future: asyncio.Future[tuple[ResultT, BatchStats]]
    loop: asyncio.AbstractEventLoop
    arrival: float
    deadline: float
    launched_at: float = field(default=0.0)
    probe: bool = False  # admitted to an idle batcher despite a pessimistic prediction
    label: str | None = None  # names the request in log lines (the service: its X-Request-ID)


def _send(item: _Pending, value: object, error: BaseException | None) -> None:
    # A closed event loop (RuntimeError) means nobody is waiting any more.
    with contextlib.suppress(RuntimeError):
        item.loop.call_soon_threadsafe(_deliver, item.future, value, error)


def _deliver(future: asyncio.Future, value: object, error: BaseException | None) -> None:
    # Runs on the event loop. Never touch a future whose client left (Ray Serve #41057).
    if future.done():
        return
    if error is not None:
        future.set_exception(error)
    else:
        future.set_result(value)


class MicroBatcher(Generic[PayloadT, ResultT]):
    """Batches ``submit`` calls into ``run_batch`` calls on ``workers`` dedicated inference threads."""

    def __init__(
        self,
        run_batch: Callable[[Sequence[PayloadT]], Sequence[ResultT | BaseException]],
        *,
        max_batch_size: int,
        max_wait_s: float,
        max_queue_size: int,
        observer: BatchObserver | None = None,
        cost_model: BatchCostModel | None = None,
        name: str = "batcher",
        workers: int = 1,
        worker_nice: int = 0,
    ) -> None:
        if max_batch_size < 1 or max_queue_size < 1 or max_wait_s < 0 or workers < 1:
            raise ValueError("max_batch_size, max_queue_size and workers must be >= 1 and max_wait_s >= 0")
        if not 0 <= worker_nice <= 19:
            raise ValueError("worker_nice must be within 0..19")
        self.run_batch = run_batch
        self.max_batch_size = max_batch_size
        self.max_wait_s = max_wait_s
        self.max_queue_size = max_queue_size
        self.observer = observer
        self.cost = cost_model or BatchCostModel()
        self.name = name
        self.workers = workers
        self.worker_nice = worker_nice
        self._queue: collections.deque[_Pending[PayloadT, ResultT]] = collections.deque()
        self._cond = threading.Condition()
        self._threads: list[threading.Thread] = []
        self._accepting = False
        self._stopping = False
        # Per worker: predicted end of its running batch (monotonic), 0 while it is idle.
        self._busy_until = [0.0] * workers

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Start the inference threads and accept requests."""
        if self._threads:
            raise RuntimeError(f"{self.name} already started")
        self._stopping = False
        self._threads = [
            threading.Thread(target=self._loop, args=(index,), name=f"{self.name}-{index}", daemon=True)
            for index in range(self.workers)
        ]
        for thread in self._threads:
            thread.start()
        self._accepting = True

    def stop(self, drain_timeout_s: float = 10.0) -> None:
        """Refuse new requests, finish the queued ones (up to ``drain_timeout_s``), then end the threads.

        Blocking: call it from a thread (``asyncio.to_thread``) when the event loop must keep running
        to deliver the drained results.
        """
        self._accepting = False
        deadline = time.monotonic() + drain_timeout_s
        with self._cond:
            while (self._queue or self._in_flight) and time.monotonic() < deadline:
                self._cond.wait(min(0.05, max(deadline - time.monotonic(), 0.0)))
            self._stopping = True
            leftovers = list(self._queue)
            self._queue.clear()
            self._cond.notify_all()
        for item in leftovers:
            self._reject(item, REJECT_NOT_ACCEPTING, "the service is shutting down")
        for thread in self._threads:
            thread.join(timeout=max(deadline - time.monotonic(), 1.0))
        self._threads = []

    @property
    def _in_flight(self) -> bool:
        return any(self._busy_until)

    @property
    def alive(self) -> bool:
        return bool(self._threads) and all(t.is_alive() for t in self._threads) and not self._stopping

    @property
    def accepting(self) -> bool:
        return self._accepting and self.alive

    @property
    def queue_depth(self) -> int:
        return len(self._queue)

    # ----------------------------------------------------------------- requests
    def check_admission(self, deadline: float, lead_s: float = 0.0, ahead: int = 0) -> None:
        """Raise :class:`Rejected` now if a request with ``deadline``, queued ``lead_s`` from now
        behind ``ahead`` requests that are not queued yet, would be refused.

        Lets a caller shed load before it spends time parsing and decoding the request; ``submit``
        decides again when the request is actually queued.
        """
        with self._cond:
            code, reason = self._refusal(time.monotonic(), deadline, lead_s, ahead)
        if code:
            raise Rejected(code, reason)

    def _refusal(self, now: float, deadline: float, lead_s: float = 0.0, ahead: int = 0) -> tuple[str, str]:
        # Holding self._cond. An idle batcher always takes a request (it starts at once): the cost
        # model keeps learning, so one slow spell cannot leave it refusing everything on a stale estimate.
        if not self.accepting:
            return REJECT_NOT_ACCEPTING, "not accepting requests (starting or draining)"
        if len(self._queue) >= self.max_queue_size:
            return REJECT_QUEUE_FULL, f"{len(self._queue)} requests already queued"
        finish = self._predicted_finish(now + lead_s, len(self._queue) + ahead, deadline)
        idle = not self._queue and not ahead and 0.0 in self._busy_until
        if finish > deadline and (not idle or now >= deadline):
            return REJECT_DEADLINE, f"predicted to finish {1000 * (finish - deadline):.1f} ms late"
        return "", ""

    async def submit(
        self, payload: PayloadT, deadline: float, label: str | None = None
    ) -> tuple[ResultT, BatchStats]:
        """Run ``payload`` in a batch and return its result, or raise :class:`Rejected`.

        ``deadline`` is a ``time.monotonic()`` instant; ``label`` names the request if its batch
        fails. Cancelling the awaiting task (client left) removes the request from its batch if it
        has not launched yet.
        """
        loop = asyncio.get_running_loop()
        now = time.monotonic()
        item = _Pending(
            payload=payload,
            future=loop.create_future(),
            loop=loop,
            arrival=now,
            deadline=deadline,
            label=label,
        )
        with self._cond:
            code, reason = self._refusal(now, deadline)
            if not code:
                item.probe = self._predicted_finish(now, len(self._queue), deadline) > deadline
                self._queue.append(item)
                depth = len(self._queue)
                self._cond.notify()
        if code:
            raise Rejected(code, reason)
        if self.observer:
            self.observer.on_queue_depth(depth)
        try:
            return await item.future
        except asyncio.CancelledError:
            if not item.future.done():
                item.future.cancel()
            raise

    def _predicted_finish(self, now: float, position: int, deadline: float) -> float:
        # Holding self._cond. The requests ahead go out in batches as large as still fit before the
        # deadline (as _next_batch forms them), each to the worker that frees up first.
        free_at = sorted(self._expected_free(now, busy) for busy in self._busy_until)
        start = free_at[0]
        size = self.max_batch_size
        while size > 1 and self.cost.estimate(size) > deadline - start:
            size -= 1
        ahead = position
        while ahead >= size:  # a full batch of those ahead takes the earliest free worker
            free_at[0] += self.cost.estimate(size)
            free_at.sort()
            ahead -= size
        return free_at[0] + self.cost.estimate(ahead + 1)

    @staticmethod
    def _expected_free(now: float, busy_until: float) -> float:
        # An idle worker is free now, a busy one at its batch's predicted end. One whose batch has
        # already overrun that end is not free now: expect it to overrun as much again (a stalled
        # worker is then counted on later and later, instead of at once).
        if busy_until == 0.0:
            return now
        return busy_until if busy_until > now else now + (now - busy_until)

    # ----------------------------------------------------------------- warm-up
    def calibrate(self, make_payload: Callable[[int], PayloadT], repeats: int = 3) -> dict[int, float]:
        """Run every batch size 1..max_batch_size ``repeats`` times (warm-up) and seed the cost model.

        Call before :meth:`start`. The first run of each size is discarded as warm-up.
        """
        for size in range(1, self.max_batch_size + 1):
            batch = [make_payload(i) for i in range(size)]
            for attempt in range(repeats + 1):
                began = time.perf_counter()
                results = self.run_batch(batch)
                elapsed = time.perf_counter() - began
                errors = [r for r in results if isinstance(r, BaseException)]
                if errors:
                    raise RuntimeError(f"warm-up batch of {size} failed") from errors[0]
                if attempt > 0:
                    self.cost.observe(size, elapsed)
        return self.cost.snapshot()

    # ----------------------------------------------------------------- inference thread
    def _loop(self, worker: int) -> None:
        if self.worker_nice and hasattr(os, "setpriority"):
            # Linux: a thread id names one thread, so only this inference thread yields to the rest.
            thread = threading.get_native_id()
            with contextlib.suppress(OSError):
                current = os.getpriority(os.PRIO_PROCESS, thread)
                os.setpriority(os.PRIO_PROCESS, thread, min(current + self.worker_nice, 19))
        while True:
            batch = self._next_batch(worker)
            if batch is None:
                return
            if batch:
                self._execute(worker, batch)

    def _next_batch(self, worker: int) -> list[_Pending[PayloadT, ResultT]] | None:
        with self._cond:
            while not self._queue:
                if self._stopping:
                    return None
                self._cond.wait()
            while (
                self._queue
                and len(self._queue) < self.max_batch_size
                and not self._stopping
                and not self._other_worker_idle(worker)
            ):
                # Wait for more from the oldest arrival, never past the oldest request's slack. Only the
                # last free worker waits: while another is idle, a request that arrives meanwhile runs
                # there at once. (Another worker may take the queue meanwhile: then this one gets [].)
                oldest = self._queue[0]
                planned = min(len(self._queue) + 1, self.max_batch_size)
                launch_by = min(
                    oldest.arrival + self.max_wait_s, oldest.deadline - self.cost.estimate(planned)
                )
                remaining = launch_by - time.monotonic()
                if remaining <= 0:
                    break
                self._cond.wait(remaining)
            now = time.monotonic()
            # Up to max_batch_size live requests, oldest first; drop those whose client left and
            # shed those that could not finish in time even alone.
            live: list[_Pending[PayloadT, ResultT]] = []
            dropped: list[tuple[_Pending[PayloadT, ResultT], str]] = []
            while self._queue and len(live) < self.max_batch_size:
                item = self._queue.popleft()
                if item.future.cancelled():
                    dropped.append((item, "cancelled"))
                elif now > item.deadline or (now + self.cost.estimate(1) > item.deadline and not item.probe):
                    dropped.append((item, REJECT_EXPIRED))
                else:
                    live.append(item)
            # The largest batch that every member can still finish in; the rest wait for the next one.
            size = len(live)
            while size > 1 and now + self.cost.estimate(size) > min(
                (item.deadline for item in live[:size] if not item.probe), default=math.inf
            ):
                size -= 1
            batch = live[:size]
            self._queue.extendleft(reversed(live[size:]))
            for item in batch:
                item.launched_at = now
            if batch:
                self._busy_until[worker] = now + self.cost.estimate(len(batch))  # > 0: monotonic
            depth = len(self._queue)
        for item, why in dropped:
            if why == "cancelled":
                if self.observer:
                    self.observer.on_cancelled()
            else:
                self._reject(item, why, "its deadline passed while queued")
        if self.observer:
            self.observer.on_queue_depth(depth)
        return batch

    def _other_worker_idle(self, worker: int) -> bool:
        # Holding self._cond.
        return any(busy == 0.0 for index, busy in enumerate(self._busy_until) if index != worker)

    def _execute(self, worker: int, batch: list[_Pending[PayloadT, ResultT]]) -> None:
        began = time.perf_counter()
        results = self._run_isolated(batch)
        exec_s = time.perf_counter() - began
        self.cost.observe(len(batch), exec_s)
        with self._cond:
            self._busy_until[worker] = 0.0
            self._cond.notify_all()
        waits = [item.launched_at - item.arrival for item in batch]
        for item, result, wait in zip(batch, results, waits, strict=True):
            stats = BatchStats(queue_wait_s=wait, exec_s=exec_s, batch_size=len(batch))
            if isinstance(result, BaseException):
                _send(item, None, result)
            else:
                _send(item, (result, stats), None)
        if self.observer:
            formation = max(waits) if waits else 0.0
            self.observer.on_batch(len(batch), waits, formation, exec_s)

    def _run_isolated(self, items: list[_Pending[PayloadT, ResultT]]) -> list[ResultT | BaseException]:
        try:
            results = list(self.run_batch([item.payload for item in items]))
            if len(results) != len(items):
                raise RuntimeError(f"run_batch returned {len(results)} results for {len(items)} inputs")
            return results
        except Exception as error:
            labels = ", ".join(item.label or "-" for item in items)
            if len(items) == 1:
                log.exception("%s: a request failed (request %s)", self.name, labels)
                return [error]
            log.warning(
                "%s: batch of %d failed (%s; requests %s); running its requests alone",
                self.name,
                len(items),
                error,
                labels,
            )
            return [result for item in items for result in self._run_isolated([item])]

    def _reject(self, item: _Pending[PayloadT, ResultT], code: str, reason: str) -> None:
        _send(item, None, Rejected(code, reason))
