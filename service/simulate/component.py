"""The ``/simulate`` lifespan component: the job queue, its health, its metrics, and the embedded worker.

``worlddrive serve`` needs no other server: by default the queue is SQLite in ``data_dir`` and this
component runs ``worlddrive worker`` as a child process (``simulation_worker="process"``). The child
starts as soon as the queue holds a job (checked every second, so jobs left from before a restart
are picked up too; a deployment that never simulates never loads a second model), is restarted with
backoff if it dies, and is stopped with SIGTERM (it finishes or releases its batch) on shutdown.

Routes reach the queue only through :meth:`SimulationJobs.for_tenant`, a view that passes the
caller's tenant as the owner to every call, so no route can read, list, cancel or replay another
tenant's job by forgetting to. The component also refreshes ``sim_tenant_queued_jobs{tenant}`` (for
the configured tenants only), removes stopped Redis workers (``JobQueue.prune_workers``) with the
retention purge, and runs the webhook dispatcher (:mod:`service.simulate.webhooks`) when webhooks
are on.

Why a child process rather than a thread: TA-DiT denoising is long, Python-heavy work. In the
service's process it would hold the GIL between ops and share torch's one intra-op thread pool with
``/plan``'s inference thread, so planning latency would swing with every simulation step. A child
has its own interpreter and its own ``torch.set_num_threads`` (``simulation_worker_threads``), a
crash or OOM there cannot take the API down, and it is the same program as a scale-out worker, so
one code path is tested. The cost is a second copy of the model in memory and a few seconds of start.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence

from prometheus_client import CollectorRegistry, Counter, Gauge

from model.presets import get_config
from service.plan.service import PlanService
from service.simulate.webhooks import WebhookDispatcher, WebhookMetrics, WebhookPolicy
from worker.jobs import ANONYMOUS, Job, JobSpec, SimulationInput
from worker.queue import JobQueue, QueueStats, QueueUnavailableError, open_queue_from_settings
from worlddrive.settings import Settings

log = logging.getLogger(__name__)

HEALTH_INTERVAL_S = 1.0
PURGE_INTERVAL_S = 60.0
RESTART_BACKOFF_S = (1.0, 2.0, 5.0, 10.0, 30.0)


class SimulationMetrics:
    def __init__(self, registry: CollectorRegistry) -> None:
        self.submitted = Counter("sim_jobs_submitted", "simulation jobs accepted", registry=registry)
        self.replayed = Counter(
            "sim_jobs_idempotent_replays", "POST /simulate answered with an existing job", registry=registry
        )
        self.canceled = Counter(
            "sim_cancel_requests", "cancel requests by job phase", ["phase"], registry=registry
        )
        self.queue_depth = Gauge("sim_queue_depth", "jobs by status", ["status"], registry=registry)
        self.oldest_queued = Gauge(
            "sim_oldest_queued_age_seconds", "age of the oldest queued job (0 when none)", registry=registry
        )
        self.queue_up = Gauge("sim_queue_up", "1 when the job queue's storage answers", registry=registry)
        self.worker_restarts = Counter(
            "sim_worker_restarts", "embedded worker processes restarted after exiting", registry=registry
        )
        self.worker_up = Gauge(
            "sim_embedded_worker_up", "1 while the embedded worker runs", registry=registry
        )
        self.tenant_queued = Gauge(
            "sim_tenant_queued_jobs", "queued jobs per configured tenant", ["tenant"], registry=registry
        )
        self.workers_pruned = Counter(
            "sim_workers_pruned", "stopped workers removed from the Redis consumer groups", registry=registry
        )


class TenantJobs:
    """The job queue as one tenant sees it: every call passes the tenant as the owner, so a job of
    another tenant is, to every route, a job that does not exist (404), and an Idempotency-Key is
    the tenant's own."""

    def __init__(self, queue: JobQueue, owner: str, max_queued: int | None) -> None:
        self.queue = queue
        self.owner = owner
        self.max_queued = max_queued

    def submit(
        self,
        spec: JobSpec,
        payload: SimulationInput,
        idempotency_key: str | None,
        fingerprint: str,
        request_id: str | None,
        webhook_url: str | None,
    ) -> tuple[Job, bool]:
        """Raises OwnerQueueFullError at the tenant's cap (``tenant_max_queued_jobs``)."""
        return self.queue.submit(
            spec,
            payload,
            idempotency_key,
            fingerprint,
            request_id,
            owner=self.owner,
            webhook_url=webhook_url,
            max_owner_queued=self.max_queued,
        )

    def get(self, job_id: str) -> Job | None:
        return self.queue.get(job_id, owner=self.owner)

    def list_jobs(self, limit: int, cursor: str | None) -> tuple[list[Job], str | None]:
        return self.queue.list_jobs(limit, cursor, owner=self.owner)

    def cancel(self, job_id: str) -> Job | None:
        return self.queue.cancel(job_id, owner=self.owner)

    def read_video(self, job_id: str) -> bytes | None:
        return self.queue.read_video(job_id, owner=self.owner)


class SimulationJobs:
    """Lifespan component for the simulation jobs (see the module docstring)."""

    name = "simulation"

    def __init__(
        self,
        settings: Settings,
        registry: CollectorRegistry,
        plan_service: PlanService | None = None,
        tenant_names: Callable[[], Sequence[str]] = lambda: (ANONYMOUS,),
    ) -> None:
        self.settings = settings
        self.metrics = SimulationMetrics(registry)
        self.tenant_names = tenant_names  # the configured tenants, for the per-tenant gauge
        self.webhooks = WebhookPolicy(settings)
        self.dispatcher = WebhookDispatcher(self.job_queue, self.webhooks, settings, WebhookMetrics(registry))
        self._gauged_tenants: set[str] = set()
        self.plan_service = plan_service  # its loaded model tells the jobs' shape
        self.queue: JobQueue | None = None
        self._queue_ok = False
        self._queue_reason = "not started"
        self._tasks: list[asyncio.Task] = []
        self._worker: subprocess.Popen | None = None
        self._stopping = False
        self.last_stats: QueueStats | None = None  # refreshed every HEALTH_INTERVAL_S

    # --- what the routes need -------------------------------------------------------------------

    def job_shape(self) -> tuple[str, tuple[int, int], int]:
        """(preset, world-model image size, default steps) of the model the workers run: the served
        model's, or the configured preset's before it is loaded."""
        api = self.plan_service.api if self.plan_service is not None else None
        config = api.model.config if api is not None else get_config(self.settings.preset)
        height, width = config.world_model_image_size
        return str(config.preset), (int(height), int(width)), int(config.default_simulation_steps)

    def job_queue(self) -> JobQueue:
        """The open queue; before the lifespan opened it, QueueUnavailableError (a 503)."""
        if self.queue is None:
            raise QueueUnavailableError("the job queue is not open yet")
        return self.queue

    def for_tenant(self, tenant: str) -> TenantJobs:
        """The queue as ``tenant`` sees it (the only view routes use)."""
        return TenantJobs(self.job_queue(), tenant, self.settings.tenant_max_queued_jobs)

    def queue_full(self) -> bool:
        """Whether the queue held ``simulation_max_queued`` jobs at the last check (at most 1 s ago)."""
        stats = self.last_stats
        return stats is not None and stats.queued >= self.settings.simulation_max_queued

    # --- lifecycle ------------------------------------------------------------------------------

    async def start(self) -> None:
        self.queue = await asyncio.to_thread(open_queue_from_settings, self.settings)
        await self._check_queue()
        self._tasks.append(asyncio.create_task(self._monitor(), name="simulation-queue-monitor"))
        if self.webhooks.enabled:
            self._tasks.append(asyncio.create_task(self.dispatcher.run(), name="simulation-webhooks"))

    async def stop(self) -> None:
        self._stopping = True
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._tasks.clear()
        if self._worker is not None:
            await asyncio.to_thread(self._stop_worker, self._worker)
            self._worker = None
        if self.queue is not None:
            self.queue.close()

    def readiness(self) -> tuple[bool, str]:
        return (True, "ok") if self._queue_ok else (False, self._queue_reason)

    # --- queue health and gauges ----------------------------------------------------------------

    async def _check_queue(self) -> QueueStats | None:
        assert self.queue is not None
        try:
            stats = await asyncio.to_thread(self.queue.stats)
        except QueueUnavailableError as error:
            self._queue_ok, self._queue_reason = False, f"job queue unreachable: {error}"
            self.metrics.queue_up.set(0)
            return None
        self._queue_ok, self._queue_reason = True, "ok"
        self.last_stats = stats
        self.metrics.queue_up.set(1)
        self.metrics.queue_depth.labels("queued").set(stats.queued)
        self.metrics.queue_depth.labels("running").set(stats.running)
        self.metrics.oldest_queued.set(stats.oldest_queued_age_s or 0.0)
        await self._gauge_tenants()
        return stats

    async def _gauge_tenants(self) -> None:
        """``sim_tenant_queued_jobs`` for the tenants configured now; a removed tenant's series goes."""
        assert self.queue is not None
        names = list(self.tenant_names())
        try:
            counts = await asyncio.to_thread(self.queue.queued_by_owner, names)
        except QueueUnavailableError:
            return
        for name, count in counts.items():
            self.metrics.tenant_queued.labels(name).set(count)
        for gone in self._gauged_tenants - set(names):
            self.metrics.tenant_queued.remove(gone)
        self._gauged_tenants = set(names)

    async def _purge(self) -> None:
        """Delete videos past retention and forget stopped Redis workers, also when no worker runs here
        (workers do both too)."""
        assert self.queue is not None
        try:
            purged = await asyncio.to_thread(self.queue.purge_expired)
            pruned = await asyncio.to_thread(self.queue.prune_workers)
        except QueueUnavailableError:
            return
        if purged:
            log.info("expired %d simulation videos past retention", purged)
        self.metrics.workers_pruned.inc(pruned)

    async def _monitor(self) -> None:
        restarts = 0
        last_purge = -math.inf
        while True:
            stats = await self._check_queue()
            if stats is not None and time.monotonic() - last_purge >= PURGE_INTERVAL_S:
                last_purge = time.monotonic()
                await self._purge()
            if self.settings.simulation_worker == "process" and not self._stopping:
                if self._worker is None and stats is not None and (stats.queued or stats.running):
                    self._spawn_worker()
                elif self._worker is not None and self._worker.poll() is not None:
                    self.metrics.worker_up.set(0)
                    delay = RESTART_BACKOFF_S[min(restarts, len(RESTART_BACKOFF_S) - 1)]
                    log.error(
                        "embedded simulation worker exited with %s; restarting in %.0f s",
                        self._worker.returncode,
                        delay,
                    )
                    await asyncio.sleep(delay)
                    restarts += 1
                    self.metrics.worker_restarts.inc()
                    self._spawn_worker()
            await asyncio.sleep(HEALTH_INTERVAL_S)

    # --- the embedded worker --------------------------------------------------------------------

    def _worker_command(self) -> list[str]:
        settings = self.settings
        command = [
            sys.executable, "-m", "worlddrive.cli", "worker",
            "--data-dir", str(settings.data_dir),
            "--queue-key-prefix", settings.queue_key_prefix,
            "--lease-s", str(settings.simulation_lease_s),
            "--max-attempts", str(settings.simulation_max_attempts),
            "--retention-s", str(settings.simulation_retention_s),
            "--max-batch", str(settings.simulation_max_batch),
            "--threads", str(settings.simulation_worker_threads),
            "--drain-timeout-s", str(settings.simulation_drain_timeout_s),
            "--preset", settings.preset,
            "--seed", str(settings.seed),
            "--decode-runtime", settings.simulation_decode_runtime,
            "--device", settings.device,
            "--exit-with-parent",
        ]  # fmt: skip
        if settings.export_dir is not None:
            command += ["--export-dir", str(settings.export_dir)]
        if settings.queue_url:
            command += ["--queue-url", settings.queue_url]
        checkpoint = settings.resolved_checkpoint()
        if checkpoint is not None:
            command += ["--checkpoint", str(checkpoint)]
        return command

    def _spawn_worker(self) -> None:
        self._worker = subprocess.Popen(self._worker_command(), env=dict(os.environ))
        self.metrics.worker_up.set(1)
        log.info("embedded simulation worker started (pid %d)", self._worker.pid)

    def _stop_worker(self, process: subprocess.Popen) -> None:
        """SIGTERM (the worker finishes or releases its batch), then SIGKILL after the drain timeout."""
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=self.settings.simulation_drain_timeout_s + 10)
            except subprocess.TimeoutExpired:
                log.warning("embedded simulation worker did not stop; killing it")
                process.kill()
                process.wait()
        self.metrics.worker_up.set(0)
