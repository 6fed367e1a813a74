"""An open-loop HTTP load generator for ``/plan`` (serving-reference section 5).

Arrivals are Poisson at a fixed offered rate and scheduled independently of responses; each latency
is measured from the request's *intended* send time, so a slow server (or a lagging generator) shows
up in the numbers instead of being hidden by coordinated omission. The client is a minimal
HTTP/1.1 keep-alive connection pool on asyncio streams, with the request bytes built once, so the
generator spends as little of the shared CPU as possible.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import math
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from urllib.parse import urlsplit

import numpy as np

from model.types import NUM_HISTORY_FRAMES


def example_frames(height: int = 256, width: int = 512, seed: int = 0) -> list[bytes]:
    """Four JPEG frames of a synthetic road scene (sky, ground, lane marks), oldest first."""
    import cv2

    frames = []
    for index in range(NUM_HISTORY_FRAMES):
        rng = np.random.default_rng(seed + index)
        image = np.zeros((height, width, 3), dtype=np.uint8)
        image[: height // 2] = (135, 180, 235)
        image[height // 2 :] = (90, 90, 90)
        for offset in (-0.35, 0.35):
            x0 = int(width * (0.5 + offset * 0.1))
            x1 = int(width * (0.5 + offset))
            cv2.line(image, (x0, height // 2), (x1, height - 1), (240, 240, 240), max(2, width // 150))
        noise = rng.integers(0, 12, image.shape, dtype=np.uint8)
        ok, encoded = cv2.imencode(".jpg", np.ascontiguousarray((image + noise)[..., ::-1]))
        assert ok
        frames.append(encoded.tobytes())
    return frames


def multipart_body(frames: Sequence[bytes], fields: dict[str, str]) -> tuple[bytes, str]:
    """A multipart/form-data body of JPEG ``frames`` parts then plain ``fields``, and its Content-Type."""
    boundary = uuid.uuid4().hex
    out = io.BytesIO()
    for index, frame in enumerate(frames):
        out.write(
            f'--{boundary}\r\nContent-Disposition: form-data; name="frames"; filename="f{index}.jpg"\r\n'
            "Content-Type: image/jpeg\r\n\r\n".encode()
        )
        out.write(frame)
        out.write(b"\r\n")
    for name, value in fields.items():
        out.write(
            f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n{value}\r\n'.encode()
        )
    out.write(f"--{boundary}--\r\n".encode())
    return out.getvalue(), f"multipart/form-data; boundary={boundary}"


def multipart_plan_body(frames: Sequence[bytes], ego_status: dict, k: int) -> tuple[bytes, str]:
    """A multipart/form-data ``/plan`` body and its Content-Type."""
    return multipart_body(frames, {"ego_status": json.dumps(ego_status), "k": str(k)})


def http_request(url: str, body: bytes, content_type: str, headers: dict[str, str] | None = None) -> bytes:
    """The raw bytes of a POST to ``url``."""
    parts = urlsplit(url)
    lines = [
        f"POST {parts.path or '/'}{'?' + parts.query if parts.query else ''} HTTP/1.1",
        f"Host: {parts.netloc}",
        f"Content-Type: {content_type}",
        f"Content-Length: {len(body)}",
    ]
    lines += [f"{name}: {value}" for name, value in (headers or {}).items()]
    return ("\r\n".join(lines) + "\r\n\r\n").encode() + body


# 503 codes answered before any work (service.batcher): the "refused at once" answers.
ADMISSION_CODES = frozenset({"queue_full", "deadline_unmeetable"})


def _error_code(body: bytes) -> str:
    try:
        return str(json.loads(body)["error"]["code"])
    except (ValueError, KeyError, TypeError):
        return "unknown"


@dataclass
class Sample:
    scheduled: float  # intended send time (loop clock)
    finished: float
    status: int  # 0: connection error
    body: bytes = b""

    @property
    def latency_s(self) -> float:
        return self.finished - self.scheduled


class ConnectionPool:
    """Keep-alive HTTP/1.1 connections to one host; a new one opens whenever none is idle."""

    def __init__(self, host: str, port: int, limit: int = 512) -> None:
        self.host, self.port = host, port
        self.idle: list[tuple[asyncio.StreamReader, asyncio.StreamWriter]] = []
        self.open = 0
        self.limit = limit
        self._slots = asyncio.Semaphore(limit)

    async def send(self, request: bytes, keep_body: bool) -> tuple[int, bytes]:
        """One request/response exchange; a keep-alive connection the server closed is retried once."""
        async with self._slots:
            reused = bool(self.idle)
            try:
                return await self._exchange(request, keep_body)
            except (ConnectionError, asyncio.IncompleteReadError) as error:
                partial = getattr(error, "partial", b"")
                if not reused or partial:
                    raise
            # The server had timed out that idle connection: retry on a new one.
            return await self._exchange(request, keep_body, fresh=True)

    async def _exchange(self, request: bytes, keep_body: bool, fresh: bool = False) -> tuple[int, bytes]:
        if self.idle and not fresh:
            reader, writer = self.idle.pop()
        else:
            reader, writer = await asyncio.open_connection(self.host, self.port)
            self.open += 1
        try:
            writer.write(request)
            head = await reader.readuntil(b"\r\n\r\n")
            status = int(head.split(b" ", 2)[1])
            length = 0
            close = False
            for line in head.split(b"\r\n")[1:]:
                name, _, value = line.partition(b":")
                name = name.strip().lower()
                if name == b"content-length":
                    length = int(value)
                elif name == b"connection" and value.strip().lower() == b"close":
                    close = True
            body = await reader.readexactly(length) if length else b""
        except (OSError, asyncio.IncompleteReadError, ValueError):
            writer.close()
            self.open -= 1
            raise
        if close:
            writer.close()
            self.open -= 1
        else:
            self.idle.append((reader, writer))
        return status, body if keep_body or status != 200 else b""

    async def close(self) -> None:
        for _, writer in self.idle:
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()
        self.idle.clear()


@dataclass
class LevelResult:
    """One constant-rate run."""

    offered_rps: float
    duration_s: float
    samples: list[Sample] = field(repr=False)

    def statuses(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for sample in self.samples:
            key = str(sample.status) if sample.status else f"error {sample.body.decode()[:60]}"
            counts[key] = counts.get(key, 0) + 1
        return dict(sorted(counts.items()))

    def latencies_ms(self, status: int | None = None) -> np.ndarray:
        return np.array(
            [1000 * s.latency_s for s in self.samples if status is None or s.status == status],
            dtype=np.float64,
        )

    def slo_percentile_ms(self, q: float) -> float:
        """Percentile of latency with every non-200 answer counted as infinitely late (the SLO view)."""
        values = np.array([1000 * s.latency_s if s.status == 200 else np.inf for s in self.samples])
        return float(np.percentile(values, q, method="higher")) if len(values) else float("nan")

    def rejection_codes(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for sample in self.samples:
            if sample.status == 503:
                code = _error_code(sample.body)
                counts[code] = counts.get(code, 0) + 1
        return dict(sorted(counts.items()))

    def summary(self) -> dict[str, object]:
        ok = self.latencies_ms(200)
        rejected = self.latencies_ms(503)
        at_admission = np.array(
            [
                1000 * s.latency_s
                for s in self.samples
                if s.status == 503 and _error_code(s.body) in ADMISSION_CODES
            ]
        )
        finished = [s.finished for s in self.samples]
        span = (max(finished) - min(s.scheduled for s in self.samples)) if self.samples else 0.0

        def pct(values: np.ndarray, q: float) -> float | None:
            return round(float(np.percentile(values, q)), 2) if len(values) else None

        return {
            "offered_rps": round(self.offered_rps, 2),
            "achieved_ok_rps": round(len(ok) / max(span, self.duration_s), 2),
            "requests": len(self.samples),
            "outcomes": self.statuses(),
            "ok_fraction": round(len(ok) / len(self.samples), 4) if self.samples else 0.0,
            "ok_ms": {"p50": pct(ok, 50), "p90": pct(ok, 90), "p99": pct(ok, 99), "max": pct(ok, 100)},
            "rejected_503_ms": {
                "p50": pct(rejected, 50),
                "p99": pct(rejected, 99),
                "max": pct(rejected, 100),
            },
            "rejected_503_codes": self.rejection_codes(),
            "rejected_at_admission_ms": {
                "p50": pct(at_admission, 50),
                "p99": pct(at_admission, 99),
                "max": pct(at_admission, 100),
            },
            "slo_p99_ms": round(self.slo_percentile_ms(99), 2) if self.samples else None,
        }


def arrival_count(rate_rps: float, duration_s: float) -> int:
    """Requests in a level: ``rate_rps * duration_s``, rounded down, at least 1.

    A relative tolerance of 1e-9 keeps a product that is whole up to float rounding whole: a level
    sized as ``n / rate`` seconds sends ``n`` requests, not ``n - 1`` (10 / r * r is 9.999... for
    about 2 % of rates r)."""
    product = rate_rps * duration_s
    return max(1, math.floor(product * (1 + 1e-9)))


async def run_level(
    url: str, request: bytes, rate_rps: float, duration_s: float, seed: int = 0, keep_bodies: bool = False
) -> LevelResult:
    """Offer ``rate_rps`` Poisson arrivals for ``duration_s`` and record every answer."""
    parts = urlsplit(url)
    pool = ConnectionPool(parts.hostname or "127.0.0.1", parts.port or 80)
    rng = np.random.default_rng(seed)
    count = arrival_count(rate_rps, duration_s)
    gaps = rng.exponential(1.0 / rate_rps, size=count)
    loop = asyncio.get_running_loop()
    start = loop.time() + 0.05
    offsets = np.cumsum(gaps) - gaps[0]
    samples: list[Sample] = []

    async def one(scheduled: float) -> None:
        try:
            status, body = await pool.send(request, keep_bodies)
        except (OSError, asyncio.IncompleteReadError, ValueError) as error:
            status, body = 0, f"{type(error).__name__}: {error}".encode()
        samples.append(Sample(scheduled, loop.time(), status, body))

    tasks = []
    for offset in offsets:
        scheduled = start + float(offset)
        delay = scheduled - loop.time()
        if delay > 0:
            await asyncio.sleep(delay)
        tasks.append(asyncio.ensure_future(one(scheduled)))
    await asyncio.gather(*tasks)
    await pool.close()
    return LevelResult(rate_rps, duration_s, samples)


async def run_sequential(url: str, request: bytes, count: int, gap_s: float = 0.02) -> list[Sample]:
    """``count`` requests one at a time (batch 1 by construction), bodies kept."""
    parts = urlsplit(url)
    pool = ConnectionPool(parts.hostname or "127.0.0.1", parts.port or 80)
    loop = asyncio.get_running_loop()
    samples = []
    for _ in range(count):
        began = loop.time()
        status, body = await pool.send(request, keep_body=True)
        samples.append(Sample(began, loop.time(), status, body))
        await asyncio.sleep(gap_s)
    await pool.close()
    return samples


def wait_ready(base_url: str, timeout_s: float = 300.0) -> None:
    """Block until ``GET /readyz`` answers 200."""
    import httpx

    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(f"{base_url}/readyz", timeout=2.0).status_code == 200:
                return
        time.sleep(0.25)
    raise TimeoutError(f"{base_url} not ready after {timeout_s:.0f} s")
