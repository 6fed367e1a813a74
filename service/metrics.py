"""Prometheus metrics: one :class:`prometheus_client.CollectorRegistry` per app (built in
``create_app``), so several apps (tests) never collide. Every part of the service registers its
metrics there (``service.plan.metrics``, ``service.simulate``) and ``GET /metrics`` exports it. The
metric names are part of the service's contract.
"""

from __future__ import annotations

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    PlatformCollector,
    ProcessCollector,
    generate_latest,
)


def new_registry() -> CollectorRegistry:
    """A registry with the process and platform collectors."""
    registry = CollectorRegistry()
    ProcessCollector(registry=registry)
    PlatformCollector(registry=registry)
    return registry


def export(registry: CollectorRegistry) -> tuple[bytes, str]:
    """The registry in the Prometheus text format, and its content type."""
    return generate_latest(registry), CONTENT_TYPE_LATEST
