"""The micro-batcher as a generic component, driven by real functions on its real thread."""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time

import numpy as np
import pytest

from service.plan.batcher import (
    REJECT_DEADLINE,
    REJECT_EXPIRED,
    REJECT_NOT_ACCEPTING,
    REJECT_QUEUE_FULL,
    MicroBatcher,
    Rejected,
)
from service.plan.cost import BatchCostModel


class Recorder:
    """A real batched function (matrix products) that records the batches it ran, and can be held."""

    def __init__(self) -> None:
        self.batches: list[list[int]] = []
        self.release = threading.Event()
        self.release.set()
        self.entered = threading.Event()
        self.matrix = np.random.default_rng(0).normal(size=(64, 64))

    def __call__(self, payloads):
        self.entered.set()
        self.release.wait(timeout=10)
        self.batches.append(list(payloads))
        if any(p < 0 for p in payloads):
            raise ValueError("negative input")
        stacked = np.stack([self.matrix * p for p in payloads])
        return [float(x) for x in (stacked @ self.matrix).sum(axis=(1, 2))]

    def expected(self, p: int) -> float:
        return float((self.matrix * p @ self.matrix).sum())


class Observer:
    """The batcher's events; it counts no outcomes (a refusal reaches its caller as Rejected)."""

    def __init__(self) -> None:
        self.cancelled = 0
        self.batch_sizes: list[int] = []

    def on_cancelled(self):
        self.cancelled += 1

    def on_batch(self, size, queue_waits_s, formation_wait_s, exec_s):
        self.batch_sizes.append(size)

    def on_queue_depth(self, depth):
        pass


def far() -> float:
    return time.monotonic() + 30.0


def make(fn, **kwargs) -> MicroBatcher:
    options = {"max_batch_size": 4, "max_wait_s": 0.002, "max_queue_size": 64, "observer": Observer()}
    options.update(kwargs)
    batcher = MicroBatcher(fn, **options)
    batcher.start()
    return batcher


async def wait_until(predicate, timeout=5.0):
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError("condition not reached")
        await asyncio.sleep(0.001)


@pytest.mark.asyncio
async def test_concurrent_requests_share_batches_and_get_their_own_results():
    fn = Recorder()
    batcher = make(fn, max_wait_s=0.05)
    try:
        outs = await asyncio.gather(*(batcher.submit(p, far()) for p in range(1, 11)))
    finally:
        batcher.stop()
    assert [value for value, _ in outs] == pytest.approx([fn.expected(p) for p in range(1, 11)])
    sizes = [len(b) for b in fn.batches]
    assert sum(sizes) == 10 and max(sizes) == 4 and len(sizes) <= 4  # batched, never above the limit
    flattened = [p for b in fn.batches for p in b]
    assert flattened == list(range(1, 11))  # FIFO
    assert all(stats.batch_size in sizes for _, stats in outs)


@pytest.mark.asyncio
async def test_a_lone_request_launches_without_a_full_batch():
    fn = Recorder()
    batcher = make(fn, max_batch_size=8, max_wait_s=0.002)
    try:
        value, stats = await batcher.submit(3, far())
    finally:
        batcher.stop()
    assert value == pytest.approx(fn.expected(3))
    assert stats.batch_size == 1 and fn.batches == [[3]]


@pytest.mark.asyncio
async def test_full_queue_is_rejected_at_once():
    fn = Recorder()
    fn.release.clear()
    observer = Observer()
    batcher = make(fn, max_batch_size=1, max_queue_size=2, observer=observer)
    try:
        first = asyncio.ensure_future(batcher.submit(1, far()))
        await asyncio.to_thread(fn.entered.wait, 5)  # 1 is running, the queue is empty
        queued = [asyncio.ensure_future(batcher.submit(p, far())) for p in (2, 3)]
        await wait_until(lambda: batcher.queue_depth == 2)
        with pytest.raises(Rejected) as rejected:
            await batcher.submit(4, far())
        assert rejected.value.code == REJECT_QUEUE_FULL
        with pytest.raises(Rejected) as checked:
            batcher.check_admission(far())  # the same answer, before any work on the request
        assert checked.value.code == REJECT_QUEUE_FULL
        fn.release.set()
        results = await asyncio.gather(first, *queued)
    finally:
        fn.release.set()
        batcher.stop()
    assert len(results) == 3


@pytest.mark.asyncio
async def test_predicted_deadline_miss_is_rejected_at_admission():
    fn = Recorder()
    fn.release.clear()
    cost = BatchCostModel()
    cost.observe(1, 0.5)  # the function is believed to take 500 ms
    batcher = make(fn, cost_model=cost, max_batch_size=1)
    try:
        blocker = asyncio.ensure_future(batcher.submit(1, far()))
        await asyncio.to_thread(fn.entered.wait, 5)
        with pytest.raises(Rejected) as rejected:
            await batcher.submit(2, time.monotonic() + 0.1)  # behind a 500 ms batch: hopeless
        assert rejected.value.code == REJECT_DEADLINE
        looser = asyncio.ensure_future(batcher.submit(3, time.monotonic() + 5.0))
        fn.release.set()
        await blocker
        value, _ = await looser
    finally:
        fn.release.set()
        batcher.stop()
    assert value == pytest.approx(fn.expected(3)) and fn.batches == [[1], [3]]


@pytest.mark.asyncio
async def test_an_idle_batcher_still_runs_requests_after_a_slow_spell():
    cost = BatchCostModel()
    cost.observe(1, 5.0)  # a stale estimate from a loaded machine: 5 s per batch
    fn = Recorder()
    batcher = make(fn, cost_model=cost, max_batch_size=1)
    try:
        for p in range(1, 20):  # each arrives to an idle batcher, runs, and corrects the estimate
            value, _ = await batcher.submit(p, time.monotonic() + 1.0)
            assert value == pytest.approx(fn.expected(p))
        with pytest.raises(Rejected) as rejected:
            await batcher.submit(99, time.monotonic() - 0.001)  # already past its deadline
    finally:
        batcher.stop()
    assert cost.estimate(1) < 1.0  # the running median forgot the spell
    assert rejected.value.code == REJECT_DEADLINE


@pytest.mark.asyncio
async def test_requests_past_their_deadline_are_shed_before_launch():
    fn = Recorder()
    fn.release.clear()
    batcher = make(fn, max_batch_size=1)
    try:
        blocker = asyncio.ensure_future(batcher.submit(1, far()))
        await asyncio.to_thread(fn.entered.wait, 5)
        doomed = asyncio.ensure_future(batcher.submit(2, time.monotonic() + 0.02))
        await asyncio.sleep(0.05)  # its deadline passes while 1 runs
        fn.release.set()
        await blocker
        with pytest.raises(Rejected) as rejected:
            await doomed
    finally:
        fn.release.set()
        batcher.stop()
    assert rejected.value.code == REJECT_EXPIRED
    assert fn.batches == [[1]]  # 2 never reached the model


@pytest.mark.asyncio
async def test_cancelled_requests_are_dropped_before_launch():
    fn = Recorder()
    fn.release.clear()
    observer = Observer()
    batcher = make(fn, max_batch_size=4, observer=observer)
    try:
        blocker = asyncio.ensure_future(batcher.submit(1, far()))
        await asyncio.to_thread(fn.entered.wait, 5)
        leaving = asyncio.ensure_future(batcher.submit(2, far()))
        staying = asyncio.ensure_future(batcher.submit(3, far()))
        await wait_until(lambda: batcher.queue_depth == 2)
        leaving.cancel()
        await asyncio.sleep(0)
        fn.release.set()
        await blocker
        value, _ = await staying
    finally:
        fn.release.set()
        batcher.stop()
    assert value == pytest.approx(fn.expected(3))
    assert fn.batches == [[1], [3]] and observer.cancelled == 1 and leaving.cancelled()


@pytest.mark.asyncio
async def test_one_bad_input_does_not_fail_its_batch_mates(caplog):
    fn = Recorder()
    fn.release.clear()
    batcher = make(fn, max_batch_size=4, max_wait_s=0.05)
    try:
        blocker = asyncio.ensure_future(batcher.submit(1, far()))
        await asyncio.to_thread(fn.entered.wait, 5)
        mates = [asyncio.ensure_future(batcher.submit(p, far(), label=f"req-{p}")) for p in (2, -1, 3)]
        await wait_until(lambda: batcher.queue_depth == 3)
        fn.release.set()
        await blocker
        outcomes = await asyncio.gather(*mates, return_exceptions=True)
    finally:
        fn.release.set()
        batcher.stop()
    assert outcomes[0][0] == pytest.approx(fn.expected(2))
    assert isinstance(outcomes[1], ValueError)
    assert outcomes[2][0] == pytest.approx(fn.expected(3))
    assert [2, -1, 3] in fn.batches  # tried together first, then alone
    assert [2] in fn.batches and [-1] in fn.batches and [3] in fn.batches
    # The log names the requests: the batch's members, then the one that failed alone.
    assert "requests req-2, req--1, req-3" in caplog.text
    assert "a request failed (request req--1)" in caplog.text


@pytest.mark.asyncio
async def test_per_item_exceptions_reach_only_their_request():
    def half_fails(payloads):
        return [ValueError(f"bad {p}") if p % 2 else p * 10 for p in payloads]

    batcher = make(half_fails, max_wait_s=0.05)
    try:
        outcomes = await asyncio.gather(*(batcher.submit(p, far()) for p in range(4)), return_exceptions=True)
    finally:
        batcher.stop()
    assert outcomes[0][0] == 0 and outcomes[2][0] == 20
    assert isinstance(outcomes[1], ValueError) and isinstance(outcomes[3], ValueError)


@pytest.mark.asyncio
async def test_stop_drains_queued_work_then_refuses():
    fn = Recorder()
    fn.release.clear()
    batcher = make(fn, max_batch_size=2)
    tasks = [asyncio.ensure_future(batcher.submit(p, far())) for p in range(1, 6)]
    await asyncio.to_thread(fn.entered.wait, 5)
    stopper = asyncio.ensure_future(asyncio.to_thread(batcher.stop, 10.0))
    await wait_until(lambda: not batcher.accepting)
    with pytest.raises(Rejected) as rejected:
        await batcher.submit(9, far())
    assert rejected.value.code == REJECT_NOT_ACCEPTING
    fn.release.set()
    results = await asyncio.gather(*tasks)
    await stopper
    assert [value for value, _ in results] == pytest.approx([fn.expected(p) for p in range(1, 6)])
    assert not batcher.alive


@pytest.mark.asyncio
async def test_calibrate_warms_every_batch_size_and_seeds_the_cost_model():
    fn = Recorder()
    batcher = MicroBatcher(fn, max_batch_size=3, max_wait_s=0.001, max_queue_size=4)
    costs = batcher.calibrate(lambda i: i + 1, repeats=2)
    assert sorted(costs) == [1, 2, 3] and all(seconds > 0 for seconds in costs.values())
    assert [len(b) for b in fn.batches] == [1, 1, 1, 2, 2, 2, 3, 3, 3]


def test_cost_model_interpolates_between_and_beyond_observed_sizes():
    cost = BatchCostModel()
    assert cost.estimate(4) == 0.0
    cost.observe(1, 0.010)
    assert cost.estimate(1) == pytest.approx(0.010) and cost.estimate(2) == pytest.approx(0.020)
    cost.observe(4, 0.016)
    assert cost.estimate(2) == pytest.approx(0.012) and cost.estimate(8) == pytest.approx(0.024)
    for _ in range(10):
        cost.observe(1, 0.030)
    cost.observe(1, 5.0)  # one spike of a shared CPU in eleven runs: the 90th percentile ignores it
    assert cost.estimate(1) == pytest.approx(0.030)
    cost.observe(1, 0.040)
    assert cost.estimate(1) == pytest.approx(0.040)  # ... but follows the upper side of the jitter


def test_cost_model_uses_the_median_of_a_few_warm_up_runs():
    cost = BatchCostModel()
    for seconds in (0.010, 0.500, 0.012):  # one warm-up run hit a busy moment of the machine
        cost.observe(2, seconds)
    assert cost.estimate(2) == pytest.approx(0.012)


@pytest.mark.asyncio
async def test_batches_shrink_to_what_still_meets_the_deadlines():
    cost = BatchCostModel()
    for size, seconds in ((1, 0.01), (2, 0.02), (4, 1.0)):  # a batch of 4 would take a second
        cost.observe(size, seconds)
    fn = Recorder()
    fn.release.clear()
    observer = Observer()
    batcher = make(fn, cost_model=cost, max_batch_size=4, observer=observer)
    try:
        blocker = asyncio.ensure_future(batcher.submit(1, far()))
        await asyncio.to_thread(fn.entered.wait, 5)
        deadline = time.monotonic() + 0.5
        waiting = [asyncio.ensure_future(batcher.submit(p, deadline)) for p in (2, 3, 4, 5)]
        await wait_until(lambda: batcher.queue_depth == 4)
        fn.release.set()
        await blocker
        values = [value for value, _ in await asyncio.gather(*waiting)]
    finally:
        fn.release.set()
        batcher.stop()
    assert values == pytest.approx([fn.expected(p) for p in (2, 3, 4, 5)])
    assert fn.batches == [[1], [2, 3], [4, 5]]  # none shed (gather raised otherwise), none too slow


class Concurrency:
    """A real batched function that counts how many of its calls run at once; calls wait on ``release``."""

    def __init__(self) -> None:
        self.active = 0
        self.peak = 0
        self.lock = threading.Lock()
        self.release = threading.Event()
        self.batches: list[list[int]] = []

    def __call__(self, payloads):
        with self.lock:
            self.active += 1
            self.peak = max(self.peak, self.active)
        try:
            self.release.wait(timeout=10)
            with self.lock:
                self.batches.append(list(payloads))
            return [p * p for p in payloads]
        finally:
            with self.lock:
                self.active -= 1


@pytest.mark.asyncio
async def test_two_workers_run_batches_at_the_same_time():
    fn = Concurrency()
    batcher = make(fn, max_batch_size=1, workers=2)
    try:
        first = asyncio.ensure_future(batcher.submit(2, far()))
        second = asyncio.ensure_future(batcher.submit(3, far()))
        await wait_until(lambda: fn.active == 2)  # both started before either finished
        fn.release.set()
        results = await asyncio.gather(first, second)
    finally:
        fn.release.set()
        batcher.stop()
    assert [value for value, _ in results] == [4, 9] and fn.peak == 2


@pytest.mark.asyncio
async def test_admission_counts_a_free_second_worker():
    # One worker is held inside a batch believed to take 500 ms. A request due in 300 ms is hopeless
    # behind it with one worker, and starts at once on the idle one with two.
    for workers, admitted in ((1, False), (2, True)):
        fn = Concurrency()
        cost = BatchCostModel()
        cost.observe(1, 0.25)
        batcher = make(fn, max_batch_size=1, workers=workers, cost_model=cost)
        try:
            blocker = asyncio.ensure_future(batcher.submit(1, far()))
            await wait_until(lambda fn=fn: fn.active == 1)
            try:
                batcher.check_admission(time.monotonic() + 0.3)
                verdict = True
            except Rejected as rejection:
                assert rejection.code == REJECT_DEADLINE
                verdict = False
            fn.release.set()
            await blocker
        finally:
            fn.release.set()
            batcher.stop()
        assert verdict is admitted, f"workers={workers}"


def admitted(batcher: MicroBatcher, deadline: float, **kwargs) -> bool:
    try:
        batcher.check_admission(deadline, **kwargs)
    except Rejected as rejection:
        assert rejection.code == REJECT_DEADLINE
        return False
    return True


def one_worker(batch_s: float) -> tuple[Concurrency, MicroBatcher]:
    """A started one-worker batcher (batch 1) whose batches are believed to take ``batch_s``."""
    fn = Concurrency()
    cost = BatchCostModel()
    cost.observe(1, batch_s)
    return fn, make(fn, max_batch_size=1, cost_model=cost)


@contextlib.asynccontextmanager
async def one_batch_running(batch_s: float):
    """``one_worker(batch_s)`` with one batch held running on it; yields the batcher."""
    fn, batcher = one_worker(batch_s)
    try:
        blocker = asyncio.ensure_future(batcher.submit(1, far()))
        await wait_until(lambda: fn.active == 1)
        yield batcher
        fn.release.set()
        await blocker
    finally:
        fn.release.set()
        batcher.stop()


@pytest.mark.asyncio
async def test_admission_counts_requests_still_being_prepared_and_the_preparation_time():
    # One worker, batches believed to take 250 ms. Idle, a request due in 300 ms is admitted; behind
    # one request still being prepared (it will take the worker first) it is hopeless.
    _, idle = one_worker(0.25)
    try:
        assert admitted(idle, time.monotonic() + 0.3)
        assert not admitted(idle, time.monotonic() + 0.3, ahead=1)
        assert admitted(idle, time.monotonic() + 0.3, lead_s=0.2)  # idle: always admitted
    finally:
        idle.stop()
    async with one_batch_running(0.25) as busy:
        # Busy until ~250 ms from now: queued at once it finishes at ~500 ms, queued 400 ms from now
        # (a slow preparation) at ~650 ms.
        assert admitted(busy, time.monotonic() + 0.6)
        assert not admitted(busy, time.monotonic() + 0.6, lead_s=0.4)


@pytest.mark.asyncio
async def test_a_worker_past_its_predicted_end_is_not_counted_as_free():
    # Batches believed to take 50 ms; the running one is held for 150 ms. Overrunning by 100 ms, the
    # worker is expected to need about as long again: a request due in 100 ms is hopeless, one due
    # in 300 ms is admitted. (Counted as free at once, the first would have been admitted too.)
    async with one_batch_running(0.05) as busy:
        await asyncio.sleep(0.15)
        assert not admitted(busy, time.monotonic() + 0.1)
        assert admitted(busy, time.monotonic() + 0.3)


@pytest.mark.asyncio
async def test_many_requests_over_two_workers_each_get_their_own_result():
    fn = Recorder()
    batcher = make(fn, max_batch_size=3, workers=2, max_wait_s=0.001)
    try:
        outs = await asyncio.gather(*(batcher.submit(p, far()) for p in range(1, 31)))
    finally:
        batcher.stop()
    assert [value for value, _ in outs] == pytest.approx([fn.expected(p) for p in range(1, 31)])
    assert sorted(p for b in fn.batches for p in b) == list(range(1, 31))
    assert max(len(b) for b in fn.batches) <= 3
    assert not batcher.alive


def test_workers_must_be_positive():
    with pytest.raises(ValueError):
        MicroBatcher(lambda payloads: payloads, max_batch_size=1, max_wait_s=0.0, max_queue_size=1, workers=0)


@pytest.mark.asyncio
async def test_only_the_last_free_worker_waits_for_batch_mates():
    # A 5 s batch wait. With one worker a lone request waits for company (here a second request, which
    # fills the batch of 2); with two idle workers it launches at once, as a request arriving meanwhile
    # would start on the other worker anyway.
    for workers in (1, 2):
        fn = Recorder()
        batcher = make(fn, max_batch_size=2, workers=workers, max_wait_s=5.0)
        try:
            first = asyncio.ensure_future(batcher.submit(3, far()))
            await asyncio.sleep(0.3)
            launched_alone = list(fn.batches)
            second = asyncio.ensure_future(batcher.submit(4, far()))
            outs = await asyncio.wait_for(asyncio.gather(first, second), timeout=2.0)
        finally:
            batcher.stop()
        assert [value for value, _ in outs] == pytest.approx([fn.expected(3), fn.expected(4)])
        if workers == 1:
            assert launched_alone == [] and fn.batches == [[3, 4]]
        else:
            assert launched_alone == [[3]] and outs[0][1].batch_size == 1


@pytest.mark.asyncio
async def test_worker_threads_run_at_the_configured_niceness():
    import os

    seen: list[int] = []

    def run(payloads):
        seen.append(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))
        return list(payloads)

    base = os.getpriority(os.PRIO_PROCESS, 0)
    batcher = make(run, workers=2, worker_nice=3)
    try:
        await asyncio.gather(*(batcher.submit(p, far()) for p in range(4)))
    finally:
        batcher.stop()
    assert seen and all(nice == min(base + 3, 19) for nice in seen)
    assert os.getpriority(os.PRIO_PROCESS, 0) == base  # the caller's thread is untouched


def test_worker_nice_must_be_within_0_and_19():
    for nice in (-1, 20):
        with pytest.raises(ValueError):
            MicroBatcher(
                lambda payloads: payloads,
                max_batch_size=1,
                max_wait_s=0.0,
                max_queue_size=1,
                worker_nice=nice,
            )
