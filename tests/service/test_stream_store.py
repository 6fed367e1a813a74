"""The stream store on its own: frame picking by timestamp, warm-up counts, trimming, TTL and caps."""

from __future__ import annotations

import numpy as np
import pytest

from service.streams.store import (
    EVICT_BYTES_CAP,
    EVICT_DELETED,
    EVICT_EXPIRED,
    EVICT_STREAM_CAP,
    StreamExists,
    StreamLimits,
    StreamNotFound,
    StreamStore,
    TimestampNotAfter,
    WarmingUp,
)

FRAME = (8, 16, 3)
FRAME_BYTES = int(np.prod(FRAME))


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class Recorder:
    def __init__(self) -> None:
        self.evicted: list[str] = []
        self.size = (0, 0)

    def on_evicted(self, reason: str, count: int = 1) -> None:
        self.evicted += [reason] * count

    def on_size(self, streams: int, held_bytes: int) -> None:
        self.size = (streams, held_bytes)


def frame(value: int) -> np.ndarray:
    return np.full(FRAME, value % 256, np.uint8)


def store(**limits: object) -> tuple[StreamStore, Clock, Recorder]:
    clock, recorder = Clock(), Recorder()
    return StreamStore(StreamLimits(**limits), observer=recorder, clock=clock), clock, recorder  # type: ignore[arg-type]


def warm_up_counts(s: StreamStore, stamps: list[float]) -> list[int | None]:
    counts: list[int | None] = []
    for i, stamp in enumerate(stamps):
        try:
            s.append("t", "a", stamp, frame(i))
            counts.append(None)
        except WarmingUp as warming:
            counts.append(warming.ticks_needed)
    return counts


def test_at_2_hz_the_first_three_ticks_warm_up_and_the_fourth_plans_on_all_four():
    s, _, _ = store()
    s.create("t", "a", 16, 8)
    assert warm_up_counts(s, [10.0, 10.5, 11.0]) == [3, 2, 1]
    window = s.append("t", "a", 11.5, frame(3))
    assert window.timestamps == (10.0, 10.5, 11.0, 11.5)
    assert [int(f[0, 0, 0]) for f in window.frames] == [0, 1, 2, 3]
    window = s.append("t", "a", 12.0, frame(4))  # the oldest slid out
    assert window.timestamps == (10.5, 11.0, 11.5, 12.0) and window.info.frames_held == 4


def test_at_10_hz_the_warm_up_counts_down_once_the_rate_is_known_and_frames_are_picked_by_time():
    s, _, _ = store(tolerance_s=0.1)
    s.create("t", "a", 16, 8)
    stamps = [round(0.1 * i, 3) for i in range(15)]
    counts = warm_up_counts(s, stamps)  # the first tick cannot know the rate: it assumes 2 Hz
    assert counts == [3, *range(13, 0, -1), None]  # t = 1.4 s: t - 1.5 s is 0.0 s within the tolerance
    assert s.append("t", "a", 1.5, frame(16)).timestamps == (0.0, 0.5, 1.0, 1.5)
    window = s.append("t", "a", 1.6, frame(16))
    assert window.timestamps == (0.1, 0.6, 1.1, 1.6)
    assert window.info.frames_held <= 17  # nothing older than t - 1.5 s - tolerance is kept


def test_jittered_timestamps_within_the_tolerance_are_used_and_a_gap_costs_ticks():
    s, _, _ = store(tolerance_s=0.1)
    s.create("t", "a", 16, 8)
    assert warm_up_counts(s, [0.0, 0.55, 0.96])[-1] == 1
    assert s.append("t", "a", 1.52, frame(3)).timestamps == (0.0, 0.55, 0.96, 1.52)
    # A missed tick (no frame near 2.0) leaves a hole: the next ticks wait until it slides out.
    with pytest.raises(WarmingUp) as hole:
        s.append("t", "a", 2.5, frame(4))
    assert hole.value.missing_offsets_s == (-0.5,) and hole.value.ticks_needed == 3


def test_timestamps_must_increase_and_the_refused_frame_is_not_kept():
    s, _, _ = store()
    s.create("t", "a", 16, 8)
    warm_up_counts(s, [1.0])
    for stamp in (1.0, 0.5):
        with pytest.raises(TimestampNotAfter):
            s.append("t", "a", stamp, frame(9))
        with pytest.raises(TimestampNotAfter):
            s.check_timestamp("t", "a", stamp)
    assert s.get("t", "a").frames_held == 1


def test_per_stream_frame_and_byte_caps_drop_the_oldest_frames():
    s, _, _ = store(max_frames=5, max_stream_bytes=4 * FRAME_BYTES + 1)
    s.create("t", "a", 16, 8)
    warm_up_counts(s, [0.01 * i for i in range(10)])
    assert s.get("t", "a").frames_held == 4 and s.held_bytes == 4 * FRAME_BYTES


def test_ttl_is_refreshed_on_use_and_an_idle_stream_expires():
    s, clock, recorder = store(ttl_s=10.0)
    s.create("t", "a", 16, 8)
    clock.now += 9.0
    s.get("t", "a")  # refreshed
    clock.now += 9.0
    warm_up_counts(s, [0.0])
    clock.now += 10.0
    with pytest.raises(StreamNotFound):
        s.get("t", "a")
    assert recorder.evicted == [EVICT_EXPIRED] and recorder.size == (0, 0) and s.held_bytes == 0


def test_caps_on_streams_and_bytes_evict_the_least_recently_used():
    s, _, recorder = store(max_streams=2, max_bytes=2 * FRAME_BYTES)
    s.create("t", "a", 16, 8)
    s.create("t", "b", 16, 8)
    s.get("t", "a")  # b is now the least recently used
    s.create("t", "c", 16, 8)
    with pytest.raises(StreamNotFound):
        s.get("t", "b")
    assert recorder.evicted == [EVICT_STREAM_CAP]
    for name, stamp in (("a", 0.0), ("c", 0.0), ("a", 0.5)):  # the third frame is over the bytes cap
        with pytest.raises(WarmingUp):
            s.append("t", name, stamp, frame(1))
    assert recorder.evicted == [EVICT_STREAM_CAP, EVICT_BYTES_CAP]
    with pytest.raises(StreamNotFound):
        s.get("t", "c")
    assert s.held_bytes == 2 * FRAME_BYTES and len(s) == 1


def test_tenants_have_separate_ids_and_delete_ends_only_the_callers_stream():
    s, _, recorder = store()
    s.create("acme", "v1", 16, 8)
    s.create("globex", "v1", 32, 8)  # the same id, another tenant: another stream
    with pytest.raises(StreamExists):
        s.create("acme", "v1", 16, 8)
    with pytest.raises(StreamNotFound):
        s.delete("initech", "v1")
    s.delete("acme", "v1")
    assert s.get("globex", "v1").width == 32 and recorder.evicted == [EVICT_DELETED]
    with pytest.raises(StreamNotFound):
        s.get("acme", "v1")
