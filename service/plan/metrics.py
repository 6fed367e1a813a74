"""The metrics of ``/plan``. Each request's outcome is recorded in one place, :meth:`PlanMetrics.track`,
around the whole request; the micro-batcher reports its own events (batch sizes, waits, drops) through
the :class:`service.plan.batcher.BatchObserver` methods.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator, Sequence

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from starlette.exceptions import HTTPException as StarletteHTTPException

from model.types import InvalidInputError
from service.errors import ApiError
from service.plan.batcher import (
    REJECT_DEADLINE,
    REJECT_EXPIRED,
    REJECT_NOT_ACCEPTING,
    REJECT_QUEUE_FULL,
    Rejected,
)

# Seconds, dense around the 53 ms budget.
LATENCY_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.02, 0.03, 0.04, 0.053, 0.075, 0.1, 0.2, 0.5, 1.0)
REJECTED_BUCKETS_S = (0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.02, 0.053, 0.1, 0.5)
BATCH_SIZE_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32)

# `plan_requests_total{outcome}` values.
OUTCOMES = (
    "ok",
    "invalid",  # 4xx on the request itself
    "rejected_queue_full",
    "rejected_deadline",  # admission: predicted finish past the deadline
    "shed_deadline",  # dropped before launch: can no longer finish in time
    "rejected_not_accepting",  # starting or draining
    "cancelled",  # the client left before its batch launched
    "error",  # 5xx
)
_REJECT_OUTCOME = {
    REJECT_QUEUE_FULL: "rejected_queue_full",
    REJECT_DEADLINE: "rejected_deadline",
    REJECT_EXPIRED: "shed_deadline",
    REJECT_NOT_ACCEPTING: "rejected_not_accepting",
}


class PlanMetrics:
    """Metrics of ``/plan``; also the batcher's :class:`service.plan.batcher.BatchObserver`."""

    def __init__(self, registry: CollectorRegistry) -> None:
        self.requests = Counter("plan_requests", "/plan requests by outcome", ["outcome"], registry=registry)
        for outcome in OUTCOMES:
            self.requests.labels(outcome)
        self.duration = Histogram(
            "plan_request_duration_seconds",
            "server-side /plan time, handler entry to response (successful requests)",
            buckets=LATENCY_BUCKETS_S,
            registry=registry,
        )
        self.rejected_duration = Histogram(
            "plan_rejected_duration_seconds",
            "server-side /plan time, handler entry to a 503 answer (overload, deadline, draining)",
            buckets=REJECTED_BUCKETS_S,
            registry=registry,
        )
        self.decode = Histogram(
            "plan_decode_seconds",
            "frame decoding and preprocessing per request",
            buckets=LATENCY_BUCKETS_S,
            registry=registry,
        )
        self.queue_wait = Histogram(
            "plan_queue_wait_seconds", "enqueue to batch launch", buckets=LATENCY_BUCKETS_S, registry=registry
        )
        self.batch_formation = Histogram(
            "plan_batch_wait_seconds",
            "oldest request's wait when its batch launched",
            buckets=LATENCY_BUCKETS_S,
            registry=registry,
        )
        self.compute = Histogram(
            "plan_batch_exec_seconds", "model time per batch", buckets=LATENCY_BUCKETS_S, registry=registry
        )
        self.batch_size = Histogram(
            "plan_batch_size", "requests per batch", buckets=BATCH_SIZE_BUCKETS, registry=registry
        )
        self.queue_depth = Gauge("plan_queue_depth", "requests waiting for a batch", registry=registry)
        self.inflight = Gauge("plan_inflight", "/plan requests being handled", registry=registry)
        self.loop_lag = Gauge(
            "plan_event_loop_lag_seconds",
            "worst event-loop lag of the last 50 ms, taken off each /plan deadline",
            registry=registry,
        )
        self.dropped_cancelled = Counter(
            "plan_dropped_cancelled",
            "queued requests dropped at launch because their client left",
            registry=registry,
        )
        self.model_ready = Gauge(
            "plan_model_ready", "1 once the model is loaded and warmed up", registry=registry
        )

    def count(self, outcome: str) -> None:
        self.requests.labels(outcome).inc()

    @contextlib.contextmanager
    def track(self, arrival: float) -> Iterator[None]:
        """Around one ``/plan`` request, handler entry (``arrival``, monotonic) to its answer: in flight
        while inside, then its outcome counted once and its duration observed."""
        self.inflight.inc()
        try:
            yield
        except Rejected as rejection:  # a 503, before any model work
            self.count(_REJECT_OUTCOME.get(rejection.code, "error"))
            self.rejected_duration.observe(time.monotonic() - arrival)
            raise
        except (ApiError, InvalidInputError, StarletteHTTPException) as error:
            status = getattr(error, "status_code", 422)
            self.count("cancelled" if status == 499 else "invalid" if status < 500 else "error")
            raise
        except Exception:
            self.count("error")
            raise
        else:
            self.count("ok")
            self.duration.observe(time.monotonic() - arrival)
        finally:
            self.inflight.dec()

    # --- BatchObserver ---
    def on_cancelled(self) -> None:
        self.dropped_cancelled.inc()  # the request's own outcome ("cancelled") is counted by track

    def on_batch(
        self, size: int, queue_waits_s: Sequence[float], formation_wait_s: float, exec_s: float
    ) -> None:
        self.batch_size.observe(size)
        self.compute.observe(exec_s)
        self.batch_formation.observe(formation_wait_s)
        for wait in queue_waits_s:
            self.queue_wait.observe(wait)

    def on_queue_depth(self, depth: int) -> None:
        self.queue_depth.set(depth)
