"""Completion webhooks: ``POST /simulate`` with a ``webhook`` URL gets a signed POST there once its job
is terminal (succeeded, failed or canceled), so a client need not poll.

* **Allowed hosts.** A webhook URL must be ``http`` or ``https``, carry no credentials, and name a
  host of ``WORLDDRIVE_WEBHOOK_HOSTS`` (``host``, or ``host:port`` for one port only); with none
  configured webhooks are off and a request with one is a 422 naming ``webhook``. The check runs
  when the job is created and again before every delivery (a host removed from the list meanwhile
  is not called). Redirects are not followed: the allow-list would not hold for their targets.
* **Signature.** Each tenant signs with its own key, ``whsec_`` + hex HMAC-SHA256 of its name under
  ``WORLDDRIVE_WEBHOOK_SECRET`` (a tenant reads it at ``GET /webhooks/secret``), so no tenant can
  forge another's deliveries. ``X-WorldDrive-Signature: v1=<hex>`` is HMAC-SHA256 under that key of
  ``<X-WorldDrive-Timestamp>.<body>``: the receiver recomputes it (:func:`verify`) and refuses
  timestamps older than a few minutes, so a captured delivery cannot be replayed later.
* **Delivery.** The queue keeps the delivery (an outbox: ``JobQueue.claim_webhooks`` /
  ``finish_webhook``), so it survives restarts and, of several API replicas, one sends it at a
  time. A 2xx answer delivers; anything else (another status, a timeout, a refused connection) is
  retried 1 s later, then 2, 4 ... (at most 10 minutes apart), up to ``WORLDDRIVE_WEBHOOK_MAX_ATTEMPTS``
  tries. Deliveries are at least once: ``X-WorldDrive-Delivery`` (and the body's ``id``) is the same
  on every try of one event, for the receiver to drop duplicates.

The body is ``{"id", "type": "simulation.<status>", "created_at", "data": <the job object>}``.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import hashlib
import hmac
import json
import logging
import time
import urllib.parse
from collections.abc import Callable

import httpx
from prometheus_client import CollectorRegistry, Counter

from service.schemas.simulate import job_public
from worker.jobs import Job
from worker.queue import JobQueue, QueueUnavailableError
from worlddrive.settings import Settings

log = logging.getLogger(__name__)

SIGNATURE_HEADER = "X-WorldDrive-Signature"
TIMESTAMP_HEADER = "X-WorldDrive-Timestamp"
EVENT_HEADER = "X-WorldDrive-Event"
DELIVERY_HEADER = "X-WorldDrive-Delivery"
MAX_URL_LENGTH = 2048
BACKOFF_FIRST_S = 1.0
BACKOFF_MAX_S = 600.0
POLL_S = 0.5
BATCH = 16
SIGNATURE_TOLERANCE_S = 300.0
_SECRET_CONTEXT = b"worlddrive webhook signing key v1\x00"


class InvalidWebhookError(ValueError):
    """A webhook URL the service will not call; the message says why (the API's 422 reason)."""


def sign(secret: str, timestamp: int, body: bytes) -> str:
    """The ``X-WorldDrive-Signature`` of ``body`` sent at ``timestamp`` (Unix seconds)."""
    mac = hmac.new(secret.encode(), f"{timestamp}.".encode() + body, hashlib.sha256)
    return "v1=" + mac.hexdigest()


def verify(
    secret: str,
    timestamp: str,
    body: bytes,
    signature: str,
    now: float | None = None,
    tolerance_s: float = SIGNATURE_TOLERANCE_S,
) -> bool:
    """What a receiver checks: the signature matches (constant time) and the timestamp is recent."""
    try:
        sent = int(timestamp)
    except ValueError:
        return False
    if abs((time.time() if now is None else now) - sent) > tolerance_s:
        return False
    return hmac.compare_digest(sign(secret, sent, body), signature)


def retry_delay_s(attempt: int) -> float:
    """Seconds before the try after failed try number ``attempt`` (1-based): 1, 2, 4 ... <= 10 min."""
    return min(BACKOFF_FIRST_S * 2 ** (attempt - 1), BACKOFF_MAX_S)


class WebhookPolicy:
    """Which URLs may be called, and each tenant's signing key (see the module docstring)."""

    def __init__(self, settings: Settings) -> None:
        self.hosts = frozenset(host.strip().lower() for host in settings.webhook_hosts if host.strip())
        secret = settings.webhook_secret
        self._secret = secret.get_secret_value().encode() if secret is not None else b""

    @property
    def enabled(self) -> bool:
        return bool(self.hosts)

    def check(self, url: str) -> str:
        """``url`` if it may be called, else InvalidWebhookError saying why."""
        if not self.enabled:
            raise InvalidWebhookError("webhooks are off on this service (WORLDDRIVE_WEBHOOK_HOSTS is empty)")
        if len(url) > MAX_URL_LENGTH:
            raise InvalidWebhookError(f"a webhook URL has at most {MAX_URL_LENGTH} characters")
        try:
            parts = urllib.parse.urlsplit(url)
            port = parts.port
        except ValueError as error:
            raise InvalidWebhookError(f"not a valid URL ({error})") from error
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise InvalidWebhookError("must be an http:// or https:// URL with a host")
        if parts.username is not None or parts.password is not None:
            raise InvalidWebhookError("must not carry credentials (user:password@)")
        host = parts.hostname.lower()
        port = port or (443 if parts.scheme == "https" else 80)
        if not {host, f"{host}:{port}", f"[{host}]:{port}"} & self.hosts:
            raise InvalidWebhookError(f"host {host!r} is not in WORLDDRIVE_WEBHOOK_HOSTS")
        return url

    def allowed(self, url: str) -> bool:
        try:
            self.check(url)
        except InvalidWebhookError:
            return False
        return True

    def tenant_secret(self, tenant: str) -> str:
        """The key ``tenant``'s deliveries are signed with."""
        mac = hmac.new(self._secret, _SECRET_CONTEXT + tenant.encode(), hashlib.sha256)
        return "whsec_" + mac.hexdigest()


def event_body(job: Job) -> tuple[str, bytes]:
    """(event type, JSON body) of the delivery announcing ``job``'s terminal status."""
    kind = f"simulation.{job.status.value}"
    payload = {
        "id": f"{job.id}.{job.status.value}",
        "type": kind,
        "created_at": dt.datetime.fromtimestamp(job.finished_at or time.time(), tz=dt.UTC).isoformat(),
        "data": job_public(job).model_dump(mode="json"),
    }
    return kind, json.dumps(payload, separators=(",", ":")).encode()


class WebhookMetrics:
    def __init__(self, registry: CollectorRegistry) -> None:
        self.deliveries = Counter(
            "webhook_deliveries",
            "webhook delivery attempts by result (delivered, retry, failed)",
            ["result"],
            registry=registry,
        )


class WebhookDispatcher:
    """Sends due deliveries from the queue every POLL_S (an asyncio task of the simulate component)."""

    def __init__(
        self,
        queue: Callable[[], JobQueue],
        policy: WebhookPolicy,
        settings: Settings,
        metrics: WebhookMetrics,
    ) -> None:
        self._queue = queue
        self.policy = policy
        self.max_attempts = settings.webhook_max_attempts
        self.timeout_s = settings.webhook_timeout_s
        self.metrics = metrics
        self._client: httpx.AsyncClient | None = None

    async def run(self) -> None:
        self._client = httpx.AsyncClient(timeout=self.timeout_s, follow_redirects=False)
        try:
            while True:
                try:
                    await self.dispatch_due()
                except QueueUnavailableError as error:
                    log.warning("webhooks: queue unavailable, retrying: %s", error)
                await asyncio.sleep(POLL_S)
        finally:
            with contextlib.suppress(Exception):
                await self._client.aclose()

    async def dispatch_due(self) -> int:
        """Deliver every due webhook (a batch at a time, concurrently); returns how many were tried."""
        hold_s = self.timeout_s + 30.0  # past one try's longest wait: no second dispatcher meanwhile
        jobs = await asyncio.to_thread(self._queue().claim_webhooks, time.time(), BATCH, hold_s)
        await asyncio.gather(*(self._deliver(job) for job in jobs))
        return len(jobs)

    async def _deliver(self, job: Job) -> None:
        assert self._client is not None and job.webhook_url is not None
        attempt = job.webhook_attempts + 1
        url = job.webhook_url
        delivered, error = False, ""
        if not self.policy.allowed(url):
            error, attempt = "the host is no longer in WORLDDRIVE_WEBHOOK_HOSTS", self.max_attempts
        else:
            kind, body = event_body(job)
            timestamp = int(time.time())
            headers = {
                "Content-Type": "application/json",
                "User-Agent": "worlddrive-webhooks/1",
                EVENT_HEADER: kind,
                DELIVERY_HEADER: f"{job.id}.{job.status.value}",
                TIMESTAMP_HEADER: str(timestamp),
                SIGNATURE_HEADER: sign(self.policy.tenant_secret(job.owner), timestamp, body),
            }
            try:
                response = await self._client.post(url, content=body, headers=headers)
                delivered = 200 <= response.status_code < 300
                error = "" if delivered else f"HTTP {response.status_code}"
            except httpx.HTTPError as failure:
                error = f"{type(failure).__name__}: {failure}"[:300]
        retry_at = None if delivered or attempt >= self.max_attempts else time.time() + retry_delay_s(attempt)
        result = "delivered" if delivered else "retry" if retry_at is not None else "failed"
        self.metrics.deliveries.labels(result).inc()
        if not delivered:
            log.warning("webhook of job %s, try %d: %s (%s)", job.id, attempt, error, result)
        await asyncio.to_thread(self._queue().finish_webhook, job.id, delivered, error or None, retry_at)
