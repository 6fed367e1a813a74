"""Per-tenant limits, so that one tenant cannot take the service from the others.

* :class:`RateLimiter`: a token bucket per tenant (``rate`` tokens a second, at most ``burst``
  saved up) in front of ``/plan`` (``WORLDDRIVE_TENANT_PLAN_RATE``) and ``POST /simulate``
  (``WORLDDRIVE_TENANT_SIMULATE_RATE``). A request takes a token or is answered 429 with the
  seconds until the next token in ``Retry-After``. The check runs before the body is read, so a
  tenant over its rate costs almost nothing.
* The cap on one tenant's queued jobs (``WORLDDRIVE_TENANT_MAX_QUEUED_JOBS``) is the queue's own
  (``JobQueue.submit(max_owner_queued=...)``, atomic): the route turns it into the same 429.

Buckets live in each API process: with N replicas behind a load balancer a tenant gets up to N
times the rate. That keeps the check free of a round trip on ``/plan``'s 53 ms path; the queued-jobs
cap, which guards the shared queue, is exact across replicas. Buckets are per configured tenant (a
bounded set), created on first use.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

from prometheus_client import CollectorRegistry, Counter

from service.errors import ApiError

# `tenant_limited_total{limit}` values.
PLAN_RATE = "plan_rate"
SIMULATE_RATE = "simulate_rate"
QUEUED_JOBS = "queued_jobs"


class TokenBucket:
    """``rate`` tokens a second up to ``burst``; starts full."""

    def __init__(self, rate: float, burst: int, clock: Callable[[], float] = time.monotonic) -> None:
        if rate <= 0 or burst < 1:
            raise ValueError(f"a token bucket needs rate > 0 and burst >= 1, got {rate} and {burst}")
        self.rate = rate
        self.burst = float(burst)
        self._clock = clock
        self._tokens = self.burst
        self._stamp = clock()

    def take(self) -> float:
        """Take a token: 0.0 if there was one, else the seconds until there is (nothing taken)."""
        now = self._clock()
        self._tokens = min(self.burst, self._tokens + (now - self._stamp) * self.rate)
        self._stamp = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return 0.0
        return (1.0 - self._tokens) / self.rate


class RateLimiter:
    """One :class:`TokenBucket` per tenant name; ``rate`` None means no limit."""

    def __init__(
        self, limit: str, rate: float | None, burst: int, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.limit = limit
        self.rate = rate
        self.burst = burst
        self._clock = clock
        self._buckets: dict[str, TokenBucket] = {}
        self._lock = threading.Lock()

    def wait_s(self, tenant: str) -> float:
        """0.0 if ``tenant`` may go now (a token is taken), else the seconds until it may."""
        if self.rate is None:
            return 0.0
        with self._lock:
            bucket = self._buckets.get(tenant)
            if bucket is None:
                bucket = self._buckets[tenant] = TokenBucket(self.rate, self.burst, self._clock)
            return bucket.take()


def too_many(limit: str, reason: str, retry_after_s: float) -> ApiError:
    """The 429 of a per-tenant limit, in the service's error format, with a whole-second Retry-After."""
    retry = max(1, math.ceil(retry_after_s))
    return ApiError(429, "rate_limited" if limit != QUEUED_JOBS else "tenant_queue_full", reason,
                    headers={"Retry-After": str(retry)})  # fmt: skip


class TenantLimits:
    """The limits of one app (``service.deps.TenantLimitsDep``) and their counter,
    ``tenant_limited_total{tenant, limit}``."""

    def __init__(
        self,
        registry: CollectorRegistry,
        plan: RateLimiter,
        simulate: RateLimiter,
        max_queued_jobs: int | None,
    ) -> None:
        self.plan = plan
        self.simulate = simulate
        self.max_queued_jobs = max_queued_jobs
        self.limited = Counter(
            "tenant_limited",
            "requests answered 429 by a per-tenant limit",
            ["tenant", "limit"],
            registry=registry,
        )

    def check_rate(self, limiter: RateLimiter, tenant: str, what: str) -> None:
        """Take a token of ``limiter`` for ``tenant`` or raise the 429."""
        wait = limiter.wait_s(tenant)
        if wait > 0:
            self.limited.labels(tenant, limiter.limit).inc()
            raise too_many(
                limiter.limit,
                f"more than {limiter.rate:g} {what} per second (burst {limiter.burst}) from this tenant",
                wait,
            )

    def queue_full(self, tenant: str, queued: int, limit: int) -> ApiError:
        """The 429 of a tenant at its queued-jobs cap (counted)."""
        self.limited.labels(tenant, QUEUED_JOBS).inc()
        return too_many(
            QUEUED_JOBS, f"{queued} of this tenant's simulation jobs are waiting (at most {limit})", 30.0
        )
