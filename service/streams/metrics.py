"""The metrics of the per-vehicle streams: what the store holds and how each tick ended.

``stream_active`` and ``stream_bytes_held`` are set by the store after every change,
``stream_evictions_total{reason}`` counts every stream that left it (expired, either cap, deleted),
and :meth:`StreamMetrics.track` records each tick's outcome and duration once, around the whole
request (the model's batches are counted by the ``plan_*`` metrics, which ticks share with ``/plan``).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from starlette.exceptions import HTTPException as StarletteHTTPException

from model.types import InvalidInputError
from service.errors import ApiError
from service.plan.batcher import Rejected
from service.plan.metrics import LATENCY_BUCKETS_S
from service.streams.store import EVICTION_REASONS

# `stream_ticks_total{outcome}` values.
TICK_OUTCOMES = (
    "ok",
    "warming_up",  # 409: the frame was kept, the history does not cover t - 1.5 s yet
    "not_found",  # 404: unknown, expired, evicted or another tenant's stream
    "invalid",  # any other 4xx on the request itself
    "rejected",  # 503: overload, a deadline that cannot be met, not ready
    "cancelled",  # 499: the client left before its batch launched
    "error",  # 5xx
)


class StreamMetrics:
    """Metrics of the streams; also the store's :class:`service.streams.store.StreamObserver`."""

    def __init__(self, registry: CollectorRegistry) -> None:
        self.active = Gauge("stream_active", "live streams held by this process", registry=registry)
        self.bytes_held = Gauge(
            "stream_bytes_held", "bytes of decoded frames the streams hold", registry=registry
        )
        self.evictions = Counter(
            "stream_evictions", "streams that left the store, by reason", ["reason"], registry=registry
        )
        for reason in EVICTION_REASONS:
            self.evictions.labels(reason)
        self.ticks = Counter("stream_ticks", "stream ticks by outcome", ["outcome"], registry=registry)
        for outcome in TICK_OUTCOMES:
            self.ticks.labels(outcome)
        self.created = Counter("stream_created", "streams created", registry=registry)
        self.duration = Histogram(
            "stream_tick_duration_seconds",
            "server-side tick time, handler entry to response (ticks answered with a plan)",
            buckets=LATENCY_BUCKETS_S,
            registry=registry,
        )

    # --- StreamObserver ---
    def on_evicted(self, reason: str, count: int = 1) -> None:
        self.evictions.labels(reason).inc(count)

    def on_size(self, streams: int, held_bytes: int) -> None:
        self.active.set(streams)
        self.bytes_held.set(held_bytes)

    @contextlib.contextmanager
    def track(self, arrival: float) -> Iterator[None]:
        """Around one tick, handler entry (``arrival``, monotonic) to its answer: its outcome counted
        once, its duration observed when it was answered with a plan."""
        try:
            yield
        except Rejected:
            self.ticks.labels("rejected").inc()
            raise
        except (ApiError, InvalidInputError, StarletteHTTPException) as error:
            status = getattr(error, "status_code", 422)
            outcome = {409: "warming_up", 404: "not_found", 499: "cancelled"}.get(status)
            self.ticks.labels(outcome or ("invalid" if status < 500 else "error")).inc()
            raise
        except Exception:
            self.ticks.labels("error").inc()
            raise
        else:
            self.ticks.labels("ok").inc()
            self.duration.observe(time.monotonic() - arrival)
