"""Prometheus metrics. Each app owns one :class:`prometheus_client.CollectorRegistry`
(``app.state.metrics_registry``) so several apps (tests) never collide; every part of the service
registers its metrics there and ``GET /metrics`` exports it.
"""

from __future__ import annotations

from collections.abc import Sequence

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    PlatformCollector,
    ProcessCollector,
    generate_latest,
)

# Seconds, around the 53 ms budget (serving-reference section 4).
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
    "queue_full": "rejected_queue_full",
    "deadline_unmeetable": "rejected_deadline",
    "deadline_expired": "shed_deadline",
    "not_accepting": "rejected_not_accepting",
}


def new_registry() -> CollectorRegistry:
    """A registry with the process and platform collectors."""
    registry = CollectorRegistry()
    ProcessCollector(registry=registry)
    PlatformCollector(registry=registry)
    return registry


def export(registry: CollectorRegistry) -> tuple[bytes, str]:
    """The registry in the Prometheus text format, and its content type."""
    return generate_latest(registry), CONTENT_TYPE_LATEST


class PlanMetrics:
    """Metrics of ``/plan``; also the batcher's :class:`service.batcher.BatchObserver`."""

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

    # --- BatchObserver ---
    def on_rejected(self, code: str) -> None:
        self.count(_REJECT_OUTCOME.get(code, "error"))

    def on_cancelled(self) -> None:
        self.dropped_cancelled.inc()  # the route counts the request's outcome itself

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
