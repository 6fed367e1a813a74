"""The streams component: the store, its metrics, and a tick's ingest step.

:meth:`StreamService.ingest` is a tick's decode step (run in the thread pool, in place of ``/plan``'s
four-frame decode): check the stream and the timestamp, decode and resize the one new frame exactly as
``/plan`` decodes each of its four (:meth:`service.plan.api.PlanAPI.decode_frame`), keep it, and
build the model's input from the four frames picked from the history. The rest of the tick is
``/plan``'s path (admission, the micro-batcher, the encoding), driven by the route.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass

from prometheus_client import CollectorRegistry

from model.types import EgoStatus
from service.plan.api import PlanAPI, PlanInput
from service.schemas.streams import FRAME_FIELD
from service.streams.metrics import StreamMetrics
from service.streams.store import StreamLimits, StreamStore, TickWindow
from worlddrive.settings import Settings


@dataclass(frozen=True)
class IngestedTick:
    """A tick's frame kept and its model input built."""

    item: PlanInput
    window: TickWindow


def limits_from(settings: Settings) -> StreamLimits:
    """The store's bounds from the ``WORLDDRIVE_STREAM_*`` settings."""
    return StreamLimits(
        ttl_s=settings.stream_ttl_s,
        max_streams=settings.stream_max_streams,
        max_bytes=settings.stream_max_bytes,
        max_frames=settings.stream_max_frames,
        max_stream_bytes=settings.stream_max_stream_bytes,
        tolerance_s=settings.stream_timestamp_tolerance_s,
    )


def new_stream_id() -> str:
    """A fresh stream id (random, 96 bits)."""
    return "str_" + secrets.token_hex(12)


class StreamService:
    """The per-vehicle streams of one process (``service.deps.StreamServiceDep``)."""

    def __init__(self, settings: Settings, registry: CollectorRegistry) -> None:
        self.metrics = StreamMetrics(registry)
        self.store = StreamStore(limits_from(settings), observer=self.metrics)

    def ingest(self, api: PlanAPI, tenant: str, stream_id: str, blob: bytes, timestamp: float) -> TickWindow:
        """Keep the tick's frame and return the four frames to plan on (blocking: the thread pool).
        Raises the store's errors (``WarmingUp`` after keeping the frame) or a 422 naming ``frame``."""
        info = self.store.check_timestamp(tenant, stream_id, timestamp)  # before the decoding work
        frame = api.decode_frame(blob, FRAME_FIELD, (info.height, info.width))
        return self.store.append(tenant, stream_id, timestamp, frame)

    def prepare(
        self, api: PlanAPI, tenant: str, stream_id: str, blob: bytes, timestamp: float, ego: EgoStatus, k: int
    ) -> IngestedTick:
        """:meth:`ingest`, then the model's input from the window (blocking: the thread pool)."""
        window = self.ingest(api, tenant, stream_id, blob, timestamp)
        return IngestedTick(api.input_from_frames(window.frames, ego, k), window)
