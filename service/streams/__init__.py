"""Per-vehicle frame streams: ``POST /streams``, one frame per tick, the history kept server-side.

``store`` holds each stream's last frames at the model's resolution (bounded, TTL, LRU); ``metrics``
its Prometheus metrics; ``service`` the component the routes hold and a tick's ingest step.
"""

from service.streams.service import StreamService

__all__ = ["StreamService"]
