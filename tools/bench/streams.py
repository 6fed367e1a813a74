"""``worlddrive bench stream-history``: what a stream tick's history costs, held in the process
(the service's :class:`service.streams.store.StreamStore`) or in Redis.

Both variants do one tick's history work on frames at the model's resolution: keep the new frame,
drop what the history no longer needs, and hand back the four frames the model takes. In Redis that is
one transaction (``RPUSH`` the timestamped frame, ``LTRIM`` to the last four, ``LRANGE`` them,
``PEXPIRE`` the TTL), the least a replica-independent history needs per tick. The difference is the
per-tick latency a Redis-backed history would add to every tick (sticky routing adds none); the
table also gives the bytes each tick moves to and from Redis. Prints a table and the JSON report.
"""

from __future__ import annotations

import argparse
import json
import statistics
import struct
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from tools.bench.machine import cpu_info, flags_line


def _quantiles(samples_s: list[float]) -> dict[str, float]:
    ordered = sorted(samples_s)

    def at(q: float) -> float:
        return 1e6 * ordered[min(len(ordered) - 1, int(q * len(ordered)))]

    return {
        "p50_us": round(at(0.5), 1),
        "p99_us": round(at(0.99), 1),
        "max_us": round(1e6 * ordered[-1], 1),
        "mean_us": round(1e6 * statistics.fmean(ordered), 1),
    }


def bench_memory(frames: list[np.ndarray], ticks: int) -> dict[str, Any]:
    from service.streams.store import StreamLimits, StreamStore, WarmingUp

    store = StreamStore(StreamLimits())
    store.create("bench", "s", 128, 64)
    samples = []
    for i in range(ticks):
        began = time.perf_counter()
        try:
            window = store.append("bench", "s", 0.5 * i, frames[i % len(frames)])
            assert len(window.frames) == 4
        except WarmingUp:
            pass
        samples.append(time.perf_counter() - began)
    return {"variant": "in-process store", **_quantiles(samples[4:]), "bytes_per_tick": 0}


def bench_redis(frames: list[np.ndarray], ticks: int, url: str) -> dict[str, Any]:
    import redis

    client = redis.Redis.from_url(url)
    key = f"bench:stream:{uuid.uuid4().hex}"
    samples, moved = [], 0
    try:
        for i in range(ticks):
            payload = struct.pack("<d", 0.5 * i) + frames[i % len(frames)].tobytes()
            began = time.perf_counter()
            pipe = client.pipeline(transaction=True)
            pipe.rpush(key, payload)
            pipe.ltrim(key, -4, -1)
            pipe.lrange(key, 0, -1)
            pipe.pexpire(key, 30_000)
            _, _, held, _ = pipe.execute()
            window = [np.frombuffer(item[8:], np.uint8).reshape(frames[0].shape) for item in held]
            samples.append(time.perf_counter() - began)
            assert len(window) == min(i + 1, 4)
            moved = len(payload) + sum(len(item) for item in held)
    finally:
        client.delete(key)
    return {"variant": f"Redis ({url})", **_quantiles(samples[4:]), "bytes_per_tick": moved}


def run(args: argparse.Namespace) -> int:
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (64, 128, 3), dtype=np.uint8) for _ in range(8)]
    rows = [bench_memory(frames, args.ticks), bench_redis(frames, args.ticks, args.redis_url)]
    machine = cpu_info()
    print(flags_line(machine))
    print(f"{args.ticks} ticks, frames 64x128x3 uint8 (the cpu preset's planner input), 4 per window\n")
    print("| history | p50 (us) | p99 (us) | max (us) | bytes to+from the store per tick |")
    print("|---|---|---|---|---|")
    for row in rows:
        cells = [row[name] for name in ("variant", "p50_us", "p99_us", "max_us", "bytes_per_tick")]
        print("| " + " | ".join(str(cell) for cell in cells) + " |")
    report = {"machine": machine, "ticks": args.ticks, "frame_shape": [64, 128, 3], "results": rows}
    print(json.dumps(report, indent=2))
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(report, indent=2) + "\n")
    return 0


def register(cli: Any) -> None:
    """Add ``worlddrive bench stream-history``."""
    parser = cli.add_command(
        "stream-history",
        "per-tick cost of a stream's frame history: in the process vs in Redis",
        run,
        group="bench",
    )
    parser.add_argument("--ticks", type=int, default=2000)
    parser.add_argument("--redis-url", default="redis://127.0.0.1:6379/15")
    parser.add_argument("--json", dest="json_path", help="also write the report here")
