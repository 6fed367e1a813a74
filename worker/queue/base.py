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
  ``report_progress`` returns to the worker at the next denoising step;
- every job has an owner (``worker.jobs.ANONYMOUS`` unless given): ``get``, ``cancel`` and
  ``read_video`` with ``owner=`` answer only for that owner's jobs (None, as if unknown, for
  anyone else's), ``list_jobs`` lists one owner's jobs, an idempotency key is unique per owner, and
  ``submit`` refuses a new job of an owner who already has ``max_owner_queued`` jobs waiting
  (atomically, so concurrent requests cannot overshoot). ``owner=None`` means any owner: the
  workers' and operators' view, never the API's;
- a job submitted with a webhook URL has a pending delivery once it is terminal:
  ``claim_webhooks`` hands due deliveries to one dispatcher at a time and ``finish_webhook``
  records the outcome (delivered, retry at a time, or failed).
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from dataclasses import dataclass

from worker.jobs import ANONYMOUS, Job, JobSpec, Lease, SimulationInput


class QueueUnavailableError(RuntimeError):
    """The queue's storage cannot be reached (the API answers 503, readiness is false)."""


class IdempotencyConflictError(ValueError):
    """An Idempotency-Key was reused with a different request body (the API answers 422)."""

    def __init__(self, key: str, job_id: str) -> None:
        super().__init__(f"Idempotency-Key {key!r} was already used for job {job_id} with another request")
        self.key = key
        self.job_id = job_id


class OwnerQueueFullError(RuntimeError):
    """The owner already has its cap of queued jobs (the API answers 429)."""

    def __init__(self, owner: str, queued: int, limit: int) -> None:
        super().__init__(f"{queued} of this tenant's jobs are waiting (at most {limit}); retry later")
        self.owner = owner
        self.queued = queued
        self.limit = limit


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
        *,
        owner: str = ANONYMOUS,
        webhook_url: str | None = None,
        max_owner_queued: int | None = None,
    ) -> tuple[Job, bool]:
        """Enqueue a job of ``owner``; returns ``(job, created)``. A key the owner used before with an
        equal fingerprint returns the existing job with ``created=False`` (even at the owner's cap);
        with a different fingerprint raises IdempotencyConflictError. Keys of other owners never
        match. With ``max_owner_queued``, an owner with that many queued jobs gets
        OwnerQueueFullError instead of a new one. ``request_id`` (the creating request's
        X-Request-ID) and ``webhook_url`` (called once the job is terminal) are stored with the job."""

    @abc.abstractmethod
    def get(self, job_id: str, *, owner: str | None = None) -> Job | None:
        """The job (with ``queue_position`` while queued), or None if unknown, purged or, with
        ``owner``, another owner's."""

    @abc.abstractmethod
    def list_jobs(
        self, limit: int, cursor: str | None = None, *, owner: str = ANONYMOUS
    ) -> tuple[list[Job], str | None]:
        """``owner``'s jobs newest first; returns the page and the next page's cursor (None at the end)."""

    @abc.abstractmethod
    def cancel(self, job_id: str, *, owner: str | None = None) -> Job | None:
        """Cancel now if queued, request cancellation if running, no-op if terminal; None if unknown
        (or, with ``owner``, another owner's: then nothing changes)."""

    @abc.abstractmethod
    def read_video(self, job_id: str, *, owner: str | None = None) -> bytes | None:
        """The MP4 of a succeeded job, or None once it expired (or if there is none, or, with
        ``owner``, the job is another owner's)."""

    @abc.abstractmethod
    def queued_by_owner(self, owners: Sequence[str]) -> dict[str, int]:
        """Queued jobs of each of ``owners`` (for the per-tenant gauge; only the owners asked for,
        so the metric's labels stay the configured tenants)."""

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

    # --- webhooks -------------------------------------------------------------------------------

    @abc.abstractmethod
    def claim_webhooks(self, now: float, limit: int, hold_s: float) -> list[Job]:
        """Up to ``limit`` terminal jobs whose webhook is pending and due at ``now``, each held for
        ``hold_s`` (not due again until then), so that of several dispatchers (API replicas) only
        one sends a given delivery at a time. ``webhook_attempts`` counts the tries before this one."""

    @abc.abstractmethod
    def finish_webhook(self, job_id: str, delivered: bool, error: str | None, retry_at: float | None) -> None:
        """Record one delivery: delivered; or failed, tried again at ``retry_at``; or failed for good
        (``retry_at`` None). Every call counts one attempt."""

    # --- housekeeping ---------------------------------------------------------------------------

    @abc.abstractmethod
    def purge_expired(self) -> int:
        """Delete videos past retention (their jobs become ``expired``) and old records; returns the count."""

    def prune_workers(self) -> int:
        """Forget workers that stopped: those idle beyond the lease and owning no job. Returns how many
        were removed. Only a backend that keeps per-worker state (Redis consumers) has any."""
        return 0

    @abc.abstractmethod
    def stats(self, preset: str | None = None) -> QueueStats:
        """Jobs queued and running (of ``preset``, or all) and the oldest queued job's age."""

    @abc.abstractmethod
    def ping(self) -> None:
        """Raise QueueUnavailableError when the storage cannot be reached."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release connections."""
