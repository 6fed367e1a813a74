"""The simulation worker: claim a batch of compatible jobs, denoise it as one, store the videos.

One iteration (``run_once``): claim up to ``max_batch`` jobs of the runner's preset -> load their
inputs -> run the batch, writing progress (which renews the leases) after every denoising step and
dropping rows whose cancellation was requested -> encode each video as MP4 -> complete each job with
its lease. A heartbeat thread renews the leases while the batch runs, including the VAE decode and the
encoding. A runner error sends the batch's jobs back to the queue (each then retries alone, until the
attempts cap fails it); a lost lease drops the job silently, since its new owner will finish it.

``request_stop`` (SIGTERM) stops claiming; the running batch is finished if that can be done before
``drain_timeout_s``, otherwise it is released back to the queue at the next denoising step.
"""

from __future__ import annotations

import contextlib
import logging
import os
import secrets
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from worker.jobs import ErrorCode, JobSpec, Lease, SimulationInput
from worker.queue import JobQueue, QueueUnavailableError
from worker.video import encode_mp4

log = logging.getLogger(__name__)

StepCallback = Callable[[int, int], None]


class BatchRunner(Protocol):
    """Turns a batch of compatible jobs into videos (:class:`worker.runner.ModelRunner` with the model).
    ``on_step(step, total)`` is called after every denoising step; an exception raised inside it
    aborts the batch."""

    preset: str

    def __call__(
        self, specs: Sequence[JobSpec], inputs: Sequence[SimulationInput], on_step: StepCallback
    ) -> np.ndarray:
        """Returns (B, T, H, W, 3) uint8 frames, one video per job, in order."""
        ...


def default_worker_id() -> str:
    """``host:pid:random``: unique per process, readable in logs and in the Redis consumer list."""
    return f"{socket.gethostname()}:{os.getpid()}:{secrets.token_hex(3)}"


@dataclass(frozen=True)
class WorkerOptions:
    max_batch: int = 4
    poll_interval_s: float = 0.25
    drain_timeout_s: float = 20.0
    purge_interval_s: float = 60.0
    heartbeat_interval_s: float | None = None  # None: a third of the lease

    def __post_init__(self) -> None:
        if self.max_batch < 1:
            raise ValueError(f"max_batch must be at least 1, got {self.max_batch}")


@dataclass
class BatchReport:
    """What one ``run_once`` did (for logs, tests and the benchmark)."""

    claimed: list[str] = field(default_factory=list)
    succeeded: list[str] = field(default_factory=list)
    canceled: list[str] = field(default_factory=list)
    released: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    lost: list[str] = field(default_factory=list)
    run_s: float = 0.0
    step_s: list[float] = field(default_factory=list)
    encode_s: float = 0.0


class _StopBatch(Exception):
    """Raised inside the step callback: every row was canceled or lost."""


class _ReleaseBatch(Exception):
    """Raised inside the step callback: shutting down, and the batch cannot finish in time."""


class _Heartbeat:
    """Renews the leases of the running batch every ``interval`` seconds, in a thread."""

    def __init__(self, queue: JobQueue, batch: _ActiveBatch, interval: float) -> None:
        self._queue = queue
        self._batch = batch
        self._interval = interval
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lease-heartbeat", daemon=True)

    def __enter__(self) -> _Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._done.set()
        self._thread.join()

    def _run(self) -> None:
        while not self._done.wait(self._interval):
            leases = self._batch.leases()
            try:
                held = self._queue.heartbeat(leases)
            except QueueUnavailableError as error:
                log.warning("heartbeat failed, retrying: %s", error)
                continue
            for lease in leases:
                if lease.job_id not in held:
                    self._batch.drop(lease.job_id, "lost")


class _ActiveBatch:
    """The leases of the batch that are still ours to finish (thread-safe)."""

    def __init__(self, leases: Sequence[Lease], report: BatchReport) -> None:
        self._leases = {lease.job_id: lease for lease in leases}
        self._lock = threading.Lock()
        self._report = report

    def leases(self) -> list[Lease]:
        with self._lock:
            return list(self._leases.values())

    def holds(self, job_id: str) -> bool:
        with self._lock:
            return job_id in self._leases

    def drop(self, job_id: str, outcome: str) -> Lease | None:
        with self._lock:
            lease = self._leases.pop(job_id, None)
        if lease is not None:
            getattr(self._report, outcome).append(job_id)
            if outcome == "lost":
                log.warning("job %s: lease lost (another worker owns it now)", job_id)
        return lease


class SimulationWorker:
    """Claims and runs batches from ``queue`` with ``runner`` until ``request_stop``."""

    def __init__(
        self,
        queue: JobQueue,
        runner: BatchRunner,
        worker_id: str | None = None,
        options: WorkerOptions | None = None,
    ) -> None:
        self.queue = queue
        self.runner = runner
        self.worker_id = worker_id or default_worker_id()
        self.options = options or WorkerOptions()
        self._stop = threading.Event()
        self._drain_deadline: float | None = None
        self._last_purge = 0.0
        self._post_steps_estimate_s = 0.0  # decode + encode time of the last batch

    # --- lifecycle ------------------------------------------------------------------------------

    def request_stop(self) -> None:
        """Stop claiming; finish the running batch if it can end within the drain timeout."""
        if not self._stop.is_set():
            self._drain_deadline = time.monotonic() + self.options.drain_timeout_s
            self._stop.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def run(self) -> None:
        """Work until ``request_stop``; storage outages are waited out, never fatal."""
        log.info(
            "worker %s: preset %s, batches up to %d",
            self.worker_id,
            self.runner.preset,
            self.options.max_batch,
        )
        while not self._stop.is_set():
            try:
                report = self.run_once()
                if not report.claimed:
                    self._purge_now_and_then()
                    self._stop.wait(self.options.poll_interval_s)
            except QueueUnavailableError as error:
                log.warning("queue unavailable, retrying in 1 s: %s", error)
                self._stop.wait(1.0)
        log.info("worker %s stopped", self.worker_id)

    def _purge_now_and_then(self) -> None:
        now = time.monotonic()
        if now - self._last_purge >= self.options.purge_interval_s:
            self._last_purge = now
            purged = self.queue.purge_expired()
            if purged:
                log.info("expired %d videos past retention", purged)
            self.queue.prune_workers()  # stopped workers' consumers (Redis), logged by the queue

    # --- one batch ------------------------------------------------------------------------------

    def run_once(self) -> BatchReport:
        """Claim one batch and run it to the end; returns what happened (nothing claimed: empty)."""
        report = BatchReport()
        leases = self.queue.claim(self.worker_id, self.runner.preset, self.options.max_batch)
        report.claimed = [lease.job_id for lease in leases]
        if not leases:
            return report
        batch = _ActiveBatch(leases, report)
        interval = self.options.heartbeat_interval_s or self.queue.config.lease_s / 3
        with _Heartbeat(self.queue, batch, interval):
            inputs = self._load_inputs(leases, batch)
            rows = [lease for lease in leases if batch.holds(lease.job_id)]
            if rows:
                self._run_rows(rows, [inputs[lease.job_id] for lease in rows], batch, report)
        return report

    def _load_inputs(self, leases: Sequence[Lease], batch: _ActiveBatch) -> dict[str, SimulationInput]:
        inputs = {}
        for lease in leases:
            try:
                inputs[lease.job_id] = self.queue.load_input(lease)
            except ValueError as error:
                self.queue.fail(
                    lease, ErrorCode.BAD_PAYLOAD.value, f"stored input unreadable: {error}", False
                )
                batch.drop(lease.job_id, "failed")
        return inputs

    def _run_rows(
        self, rows: list[Lease], inputs: list[SimulationInput], batch: _ActiveBatch, report: BatchReport
    ) -> None:
        specs = [lease.spec for lease in rows]
        began = last = time.monotonic()

        def on_step(step: int, total: int) -> None:
            nonlocal last
            now = time.monotonic()
            report.step_s.append(now - last)
            last = now
            try:
                stop = self.queue.report_progress(batch.leases(), step, total)
            except QueueUnavailableError as error:
                log.warning("progress not recorded: %s", error)
                stop = set()
            for job_id in stop:
                lease = batch.drop(job_id, "canceled")
                if lease is not None and not self.queue.mark_canceled(lease):
                    report.canceled.remove(job_id)
                    report.lost.append(job_id)
            if not batch.leases():
                raise _StopBatch
            if self._stop.is_set() and self._cannot_finish_in_time(report.step_s, total - step):
                raise _ReleaseBatch

        try:
            videos = self.runner(specs, inputs, on_step)
        except _StopBatch:
            return
        except _ReleaseBatch:
            for lease in batch.leases():
                with contextlib.suppress(QueueUnavailableError):
                    self.queue.release(lease)
                batch.drop(lease.job_id, "released")
            log.info("shutting down: released %d jobs", len(report.released))
            return
        except Exception as error:  # a runner error: retry each job alone, up to the attempts cap
            requests = ", ".join(lease.request_id or "-" for lease in rows)
            log.exception("batch of %d failed (requests %s)", len(rows), requests)
            message = f"{type(error).__name__}: {error}"
            for lease in batch.leases():
                with contextlib.suppress(QueueUnavailableError):
                    self.queue.fail(lease, ErrorCode.RUNNER_ERROR.value, message, retry=True)
                batch.drop(lease.job_id, "failed")
            return
        finally:
            report.run_s = time.monotonic() - began
        if len(videos) != len(rows):
            raise RuntimeError(f"runner returned {len(videos)} videos for {len(rows)} jobs")
        self._store(rows, specs, videos, batch, report)
        self._post_steps_estimate_s = max(0.0, time.monotonic() - began - sum(report.step_s))
        log.info(
            "batch of %d (%s): %.2f s, %.1f ms/step, %d succeeded",
            len(rows),
            _describe(specs[0]),
            time.monotonic() - began,
            1000 * sum(report.step_s) / max(1, len(report.step_s)),
            len(report.succeeded),
        )

    def _store(
        self,
        rows: Sequence[Lease],
        specs: Sequence[JobSpec],
        videos: np.ndarray,
        batch: _ActiveBatch,
        report: BatchReport,
    ) -> None:
        """Encode each row that is still ours and complete its job with its lease."""
        encode_began = time.monotonic()
        for lease, spec, video in zip(rows, specs, videos, strict=True):
            if not batch.holds(lease.job_id):
                continue
            data = encode_mp4(video, spec.fps)
            if self.queue.complete(lease, data):
                log.info(
                    "job %s succeeded (attempt %d, request %s)", lease.job_id, lease.attempt, lease.request_id
                )
                batch.drop(lease.job_id, "succeeded")
            else:
                batch.drop(lease.job_id, "lost")
        report.encode_s = time.monotonic() - encode_began

    def _cannot_finish_in_time(self, step_s: list[float], remaining_steps: int) -> bool:
        assert self._drain_deadline is not None
        mean_step = sum(step_s) / max(1, len(step_s))
        finish = time.monotonic() + remaining_steps * mean_step + self._post_steps_estimate_s
        return finish > self._drain_deadline


def _describe(spec: JobSpec) -> str:
    return f"{spec.preset} {spec.height}x{spec.width}, {spec.steps} steps"
