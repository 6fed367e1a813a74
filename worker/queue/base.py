"""The job queue interface that the API and the worker share: :class:`JobQueue`, its policy and errors.

Semantics both backends implement (tests/worker/test_queue.py runs the same suite over both):

- at-least-once delivery: a job stays owned by its lease until completed, failed or released; a
  lease that is not renewed by heartbeats expires and the next ``claim`` hands the job to another
  worker with a new lease token (the old token's writes are then refused: fencing);
- ``claim`` returns up to ``max_jobs`` compatible jobs (equal ``JobSpec.batch_key``), oldest first;
  a job on its second or later attempt is claimed alone, so a poison job cannot take its batch
  mates down with it more than once;
- after ``max_attempts`` claims the job fails with ``attempts_exhausted`` instead of running again;
- cancellation of a queued job is immediate; of a running job it sets ``cancel_requested``, which
  ``report_progress`` returns to the worker at the next denoising step.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from dataclasses import dataclass

from worker.jobs import Job, JobSpec, Lease, SimulationInput


class QueueUnavailableError(RuntimeError):
    """The queue's storage cannot be reached (the API answers 503, readiness is false)."""


class IdempotencyConflictError(ValueError):
    """An Idempotency-Key was reused with a different request body (the API answers 422)."""

    def __init__(self, key: str, job_id: str) -> None:
        super().__init__(f"Idempotency-Key {key!r} was already used for job {job_id} with another request")
        self.key = key
        self.job_id = job_id


@dataclass(frozen=True)
class QueueConfig:
    """Timing and retention policy, shared by every backend."""

    lease_s: float = 30.0  # a worker that misses heartbeats this long loses its jobs
    max_attempts: int = 3
    retention_s: float = 24 * 3600.0  # videos are kept this long after the job finished
    record_retention_s: float = 7 * 24 * 3600.0  # job records are kept this much longer than videos
    idempotency_ttl_s: float = 24 * 3600.0

    def __post_init__(self) -> None:
        if self.lease_s <= 0:
            raise ValueError(f"lease_s must be positive, got {self.lease_s}")
        if self.max_attempts < 1:
            raise ValueError(f"max_attempts must be at least 1, got {self.max_attempts}")
        if self.retention_s <= 0:
            raise ValueError(f"retention_s must be positive, got {self.retention_s}")


@dataclass(frozen=True)
class QueueStats:
    """Jobs waiting and running now, and the age of the oldest waiting one (for metrics)."""

    queued: int
    running: int
    oldest_queued_age_s: float | None


class JobQueue(abc.ABC):
    """A durable queue of simulation jobs. Methods are synchronous and thread-safe."""

    config: QueueConfig

    # --- API side -------------------------------------------------------------------------------

    @abc.abstractmethod
    def submit(
        self,
        spec: JobSpec,
        payload: SimulationInput,
        idempotency_key: str | None = None,
        fingerprint: str = "",
        request_id: str | None = None,
    ) -> tuple[Job, bool]:
        """Enqueue a job; returns ``(job, created)``. A known key with an equal fingerprint returns the
        existing job with ``created=False``; with a different fingerprint raises IdempotencyConflictError.
        ``request_id`` (the creating request's X-Request-ID) is stored with the job."""

    @abc.abstractmethod
    def get(self, job_id: str) -> Job | None:
        """The job (with ``queue_position`` while queued), or None if unknown or purged."""

    @abc.abstractmethod
    def list_jobs(self, limit: int, cursor: str | None = None) -> tuple[list[Job], str | None]:
        """Jobs newest first; returns the page and the cursor of the next page (None at the end)."""

    @abc.abstractmethod
    def cancel(self, job_id: str) -> Job | None:
        """Cancel now if queued, request cancellation if running, no-op if terminal; None if unknown."""

    @abc.abstractmethod
    def read_video(self, job_id: str) -> bytes | None:
        """The MP4 of a succeeded job, or None once it expired (or if there is none)."""

    # --- worker side ----------------------------------------------------------------------------

    @abc.abstractmethod
    def claim(self, worker_id: str, preset: str, max_jobs: int) -> list[Lease]:
        """Lease up to ``max_jobs`` compatible jobs of ``preset`` (queued ones, or running ones whose
        lease expired). Jobs past ``max_attempts`` are failed here instead of returned."""

    @abc.abstractmethod
    def load_input(self, lease: Lease) -> SimulationInput:
        """The job's frames and trajectory. Raises ValueError if the stored payload is corrupt."""

    @abc.abstractmethod
    def heartbeat(self, leases: Sequence[Lease]) -> set[str]:
        """Extend the leases; returns the ids still held (a missing id means its lease was lost)."""

    @abc.abstractmethod
    def report_progress(self, leases: Sequence[Lease], step: int, total: int) -> set[str]:
        """Record progress (this also renews the leases); returns the ids the worker must stop:
        cancellation requested, or lease lost."""

    @abc.abstractmethod
    def complete(self, lease: Lease, video: bytes) -> bool:
        """Store the video and mark the job succeeded, only if ``lease`` is still current."""

    @abc.abstractmethod
    def fail(self, lease: Lease, code: str, message: str, retry: bool) -> bool:
        """Record a failure. With ``retry`` the job goes back to the queue while attempts remain."""

    @abc.abstractmethod
    def release(self, lease: Lease) -> bool:
        """Give the job back to the queue without counting the attempt (graceful shutdown)."""

    @abc.abstractmethod
    def mark_canceled(self, lease: Lease) -> bool:
        """Finish a running job whose cancellation was requested."""

    # --- housekeeping ---------------------------------------------------------------------------

    @abc.abstractmethod
    def purge_expired(self) -> int:
        """Delete videos past retention (their jobs become ``expired``) and old records; returns the count."""

    @abc.abstractmethod
    def stats(self, preset: str | None = None) -> QueueStats:
        """Jobs queued and running (of ``preset``, or all) and the oldest queued job's age."""

    @abc.abstractmethod
    def ping(self) -> None:
        """Raise QueueUnavailableError when the storage cannot be reached."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release connections."""
