"""The per-vehicle stream store: each stream's last frames, decoded at the model's resolution.

A stream belongs to one tenant and holds its most recent frames (RGB ``uint8`` arrays already
resized to the planner's input) with their timestamps. A tick appends one frame and asks for the
model's four (t - 1.5, -1.0, -0.5, 0 s, :data:`HISTORY_OFFSETS_S`), each the held frame nearest its
target within a tolerance; until the history covers them, :class:`WarmingUp` says how many more
ticks are needed.

Bounds, all enforced here under one lock (the store is called from the event loop and from worker
threads):

* per stream: at most ``max_frames`` frames and ``max_stream_bytes`` bytes; frames older than the
  oldest target (less the tolerance) are dropped on every append, since no tick can use them again;
* a TTL refreshed on every use: an idle stream expires (checked lazily on access and on every
  create, so no background task is needed);
* at most ``max_streams`` streams and ``max_bytes`` bytes in all: a create or an append over a cap
  evicts the least recently used streams (an ``OrderedDict`` in use order).

Another tenant's stream is indistinguishable from an unknown one (:class:`StreamNotFound`).
Evictions and the held bytes are reported through :class:`StreamObserver` (the metrics).
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from model.types import NUM_HISTORY_FRAMES

# The model's history, relative to the newest frame (oldest first), and its frame step.
FRAME_STEP_S = 0.5
HISTORY_OFFSETS_S = tuple(-FRAME_STEP_S * (NUM_HISTORY_FRAMES - 1 - i) for i in range(NUM_HISTORY_FRAMES))

# `stream_evictions_total{reason}` values.
EVICT_EXPIRED = "expired"  # its TTL ran out
EVICT_STREAM_CAP = "stream_cap"  # the least recently used beyond max_streams
EVICT_BYTES_CAP = "bytes_cap"  # the least recently used beyond max_bytes
EVICT_DELETED = "deleted"  # DELETE by its owner
EVICTION_REASONS = (EVICT_EXPIRED, EVICT_STREAM_CAP, EVICT_BYTES_CAP, EVICT_DELETED)


class StreamError(Exception):
    """A stream operation that cannot be done; the route turns each kind into its 4xx."""


class StreamNotFound(StreamError):
    """Unknown, expired, evicted or another tenant's stream (all the same to the caller)."""


class StreamExists(StreamError):
    """A create with an id already live for this tenant."""


class TimestampNotAfter(StreamError):
    """A frame whose timestamp is not after the stream's newest."""

    def __init__(self, timestamp: float, newest: float) -> None:
        super().__init__(f"timestamp {timestamp!r} is not after the stream's previous frame at {newest!r}")
        self.timestamp = timestamp
        self.newest = newest


class WarmingUp(StreamError):
    """The frame was kept, but the history does not cover the model's four frames yet."""

    def __init__(self, ticks_needed: int, missing_offsets_s: tuple[float, ...]) -> None:
        super().__init__(f"{ticks_needed} more tick(s) needed before the history covers t - 1.5 s")
        self.ticks_needed = ticks_needed
        self.missing_offsets_s = missing_offsets_s


class StreamObserver(Protocol):
    """What the store reports (``service.streams.metrics.StreamMetrics``)."""

    def on_evicted(self, reason: str, count: int = 1) -> None: ...
    def on_size(self, streams: int, held_bytes: int) -> None: ...


class _NullObserver:
    def on_evicted(self, reason: str, count: int = 1) -> None:
        pass

    def on_size(self, streams: int, held_bytes: int) -> None:
        pass


@dataclass(frozen=True)
class StreamLimits:
    """The store's bounds (``WORLDDRIVE_STREAM_*``)."""

    ttl_s: float = 30.0
    max_streams: int = 1024
    max_bytes: int = 256 * 1024 * 1024
    max_frames: int = 32
    max_stream_bytes: int | None = None  # None: max_frames frames are the only bound
    tolerance_s: float = 0.1


@dataclass
class Stream:
    """One stream's state (guarded by the store's lock)."""

    id: str
    tenant: str
    width: int
    height: int
    created_wall: float  # time.time() of the create
    expires: float  # monotonic
    frames: deque[tuple[float, np.ndarray]] = field(default_factory=deque)
    bytes: int = 0
    ticks: int = 0

    @property
    def newest(self) -> float | None:
        return self.frames[-1][0] if self.frames else None


@dataclass(frozen=True)
class StreamInfo:
    """A stream as the API shows it (a copy, safe outside the lock)."""

    id: str
    width: int
    height: int
    frames_held: int
    bytes_held: int
    ticks: int
    newest_timestamp: float | None
    ttl_s: float
    expires_at: float  # wall clock (time.time())


@dataclass(frozen=True)
class TickWindow:
    """The four frames a tick plans on, oldest first, and what the stream holds after it."""

    frames: list[np.ndarray]
    timestamps: tuple[float, ...]
    info: StreamInfo


class StreamStore:
    """Every stream of one process (see the module docstring)."""

    def __init__(
        self,
        limits: StreamLimits,
        observer: StreamObserver | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.limits = limits
        self._observer: StreamObserver = observer or _NullObserver()
        self._clock = clock
        self._wall = wall_clock
        self._streams: OrderedDict[tuple[str, str], Stream] = OrderedDict()  # least recently used first
        self._bytes = 0
        self._lock = threading.Lock()

    # ----------------------------------------------------------------- reading
    def __len__(self) -> int:
        with self._lock:
            return len(self._streams)

    @property
    def held_bytes(self) -> int:
        with self._lock:
            return self._bytes

    def get(self, tenant: str, stream_id: str) -> StreamInfo:
        """The stream's info (refreshes its TTL), or :class:`StreamNotFound`."""
        with self._lock:
            return self._info(self._use(tenant, stream_id))

    # ----------------------------------------------------------------- changing
    def create(self, tenant: str, stream_id: str, width: int, height: int) -> StreamInfo:
        """A new empty stream; :class:`StreamExists` if ``stream_id`` is live for ``tenant``. Expired
        streams go first, then the least recently used beyond ``max_streams``."""
        with self._lock:
            self._expire_all()
            key = (tenant, stream_id)
            if key in self._streams:
                raise StreamExists(stream_id)
            now = self._clock()
            stream = Stream(stream_id, tenant, width, height, self._wall(), now + self.limits.ttl_s)
            self._streams[key] = stream
            while len(self._streams) > self.limits.max_streams:
                self._evict_oldest(EVICT_STREAM_CAP)
            self._report()
            return self._info(stream)

    def delete(self, tenant: str, stream_id: str) -> None:
        """End the stream; :class:`StreamNotFound` if it is not live."""
        with self._lock:
            stream = self._use(tenant, stream_id)
            self._drop((tenant, stream_id), stream, EVICT_DELETED)
            self._report()

    def check_timestamp(self, tenant: str, stream_id: str, timestamp: float) -> StreamInfo:
        """Fail early (before decoding) on an unknown stream or a timestamp that is not after its newest
        frame; :meth:`append` checks again under the same lock."""
        with self._lock:
            stream = self._use(tenant, stream_id)
            newest = stream.newest
            if newest is not None and not timestamp > newest:
                raise TimestampNotAfter(timestamp, newest)
            return self._info(stream)

    def append(self, tenant: str, stream_id: str, timestamp: float, frame: np.ndarray) -> TickWindow:
        """Keep ``frame`` (at the model's resolution) as the stream's newest and pick the tick's four
        frames; raises :class:`WarmingUp` (the frame is kept) while the history does not cover them."""
        size = int(frame.nbytes)
        with self._lock:
            key = (tenant, stream_id)
            stream = self._use(tenant, stream_id)
            newest = stream.newest
            if newest is not None and not timestamp > newest:
                raise TimestampNotAfter(timestamp, newest)
            stream.frames.append((timestamp, frame))
            stream.bytes += size
            self._bytes += size
            stream.ticks += 1
            self._trim(stream)
            while self._bytes > self.limits.max_bytes and len(self._streams) > 1:
                oldest_key = next(iter(self._streams))
                if oldest_key == key:  # this stream is the most recently used: never the oldest
                    break
                self._evict_oldest(EVICT_BYTES_CAP)
            self._report()
            picked = self._pick(stream, timestamp)
            if isinstance(picked, WarmingUp):
                raise picked
            frames, stamps = picked
            return TickWindow(frames, stamps, self._info(stream))

    # ----------------------------------------------------------------- internals (lock held)
    def _use(self, tenant: str, stream_id: str) -> Stream:
        key = (tenant, stream_id)
        stream = self._streams.get(key)
        if stream is None:
            raise StreamNotFound(stream_id)
        now = self._clock()
        if now >= stream.expires:
            self._drop(key, stream, EVICT_EXPIRED)
            self._report()
            raise StreamNotFound(stream_id)
        stream.expires = now + self.limits.ttl_s
        self._streams.move_to_end(key)
        return stream

    def _expire_all(self) -> None:
        now = self._clock()
        expired = [(key, s) for key, s in self._streams.items() if now >= s.expires]
        for key, stream in expired:
            self._drop(key, stream, EVICT_EXPIRED)

    def _evict_oldest(self, reason: str) -> None:
        key, stream = next(iter(self._streams.items()))
        self._drop(key, stream, reason)

    def _drop(self, key: tuple[str, str], stream: Stream, reason: str) -> None:
        del self._streams[key]
        self._bytes -= stream.bytes
        self._observer.on_evicted(reason)

    def _trim(self, stream: Stream) -> None:
        """Drop frames no tick can use again, then the oldest beyond the per-stream caps."""
        limits = self.limits
        newest = stream.frames[-1][0]
        horizon = newest + HISTORY_OFFSETS_S[0] - limits.tolerance_s
        while len(stream.frames) > 1 and (
            stream.frames[0][0] < horizon  # older than any target of this tick or a later one
            or len(stream.frames) > limits.max_frames
            or (limits.max_stream_bytes is not None and stream.bytes > limits.max_stream_bytes)
        ):
            _, dropped = stream.frames.popleft()
            stream.bytes -= int(dropped.nbytes)
            self._bytes -= int(dropped.nbytes)

    def _pick(self, stream: Stream, now: float) -> tuple[list[np.ndarray], tuple[float, ...]] | WarmingUp:
        stamps = [t for t, _ in stream.frames]
        chosen = [_nearest(stamps, now + offset, self.limits.tolerance_s) for offset in HISTORY_OFFSETS_S]
        if all(index is not None for index in chosen):
            indices = [index for index in chosen if index is not None]
            return [stream.frames[i][1] for i in indices], tuple(stamps[i] for i in indices)
        missing = tuple(off for off, index in zip(HISTORY_OFFSETS_S, chosen, strict=True) if index is None)
        return WarmingUp(_ticks_needed(stamps, _assumed_step(stamps), self.limits.tolerance_s), missing)

    def _info(self, stream: Stream) -> StreamInfo:
        remaining = max(0.0, stream.expires - self._clock())
        return StreamInfo(
            id=stream.id,
            width=stream.width,
            height=stream.height,
            frames_held=len(stream.frames),
            bytes_held=stream.bytes,
            ticks=stream.ticks,
            newest_timestamp=stream.newest,
            ttl_s=self.limits.ttl_s,
            expires_at=self._wall() + remaining,
        )

    def _report(self) -> None:
        self._observer.on_size(len(self._streams), self._bytes)


def _nearest(stamps: list[float], target: float, tolerance: float) -> int | None:
    """Index of the timestamp nearest ``target`` within ``tolerance`` (the newer one on a tie)."""
    best, best_gap = None, math.inf
    for index, stamp in enumerate(stamps):
        gap = abs(stamp - target)
        if gap <= tolerance + 1e-9 and gap <= best_gap:
            best, best_gap = index, gap
    return best


def _assumed_step(stamps: list[float]) -> float:
    """The tick period to count future ticks with: the model's frame step divided by the whole number
    nearest the observed rate's multiple of it (2 Hz when unknown), so jittered ticks still count."""
    if len(stamps) < 2:
        return FRAME_STEP_S
    observed = stamps[-1] - stamps[-2]
    return FRAME_STEP_S / max(1, round(FRAME_STEP_S / observed))


def _ticks_needed(stamps: list[float], step: float, tolerance: float) -> int:
    """How many more frames, arriving every ``step`` seconds, until every target is covered (at most
    one history's length: by then every target is a new frame)."""
    future = list(stamps)
    limit = math.ceil(-HISTORY_OFFSETS_S[0] / step) + 1
    for count in range(1, limit + 1):
        future.append(stamps[-1] + count * step)
        now = future[-1]
        if all(_nearest(future, now + offset, tolerance) is not None for offset in HISTORY_OFFSETS_S):
            return count
    return limit
