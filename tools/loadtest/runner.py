"""The open-loop mixed-workload runner: one load level of ``/plan`` and ``/simulate`` arrivals.

Every request has an intended send time fixed before the run (``arrivals.arrival_offsets``); its
latency is ``answer time - intended send time``, so a stalled server or a lagging generator shows up
in the percentiles instead of being hidden (coordinated omission). Each ``/simulate`` job accepted
with 202 is then polled until it is terminal (or ``job_timeout_s`` after its intended send time, when
it is cancelled so it cannot load the next level), and its video is fetched.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import Counter
from dataclasses import dataclass, field

import httpx
import numpy as np

from tools.loadtest.arrivals import ArrivalProcess, arrival_offsets
from tools.loadtest.histogram import LatencyHistogram
from tools.loadtest.workload import Workload

TERMINAL_JOB_STATES = frozenset({"succeeded", "failed", "canceled", "expired"})
GENERATOR_LAG_WARNING_S = 0.010  # a p99 send lag above this: the generator, not the server, is slow


@dataclass(frozen=True)
class LoadSpec:
    """One load level."""

    plan_rate: float  # /plan arrivals per second
    simulate_rate: float  # /simulate arrivals per second
    duration_s: float
    arrivals: ArrivalProcess = "poisson"
    timeout_s: float = 10.0  # per HTTP request, from its intended send time
    job_timeout_s: float = 300.0  # per simulation job, from its intended send time
    poll_interval_s: float = 0.5
    fetch_video: bool = True
    seed: int = 0


def outcome_of(status: int) -> str:
    """The outcome class of an HTTP status: 2xx, 4xx, 503, 5xx or other."""
    if 200 <= status < 300:
        return "2xx"
    if status == 503:
        return "503"
    if 400 <= status < 500:
        return "4xx"
    if status >= 500:
        return "5xx"
    return "other"


@dataclass
class EndpointStats:
    """Answers to one endpoint: outcome counts and latency from the intended send time."""

    nominal_rps: float
    sent: int = 0
    outcomes: Counter = field(default_factory=Counter)
    statuses: Counter = field(default_factory=Counter)
    latency: LatencyHistogram = field(default_factory=LatencyHistogram)  # every request
    ok_latency: LatencyHistogram = field(default_factory=LatencyHistogram)  # 2xx only
    last_answer_s: float = 0.0  # from the level's start

    def record(self, outcome: str, latency_s: float, answered_at_s: float, status: int | None = None) -> None:
        self.outcomes[outcome] += 1
        if status is not None:
            self.statuses[str(status)] += 1
        self.latency.record(latency_s)
        if outcome == "2xx":
            self.ok_latency.record(latency_s)
        self.last_answer_s = max(self.last_answer_s, answered_at_s)

    def summary(self, duration_s: float) -> dict[str, object]:
        ok = self.outcomes.get("2xx", 0)
        span = max(duration_s, self.last_answer_s)
        return {
            "nominal_rps": self.nominal_rps,
            "offered_rps": round(self.sent / duration_s, 3),
            "achieved_ok_rps": round(ok / span, 3) if span else 0.0,
            "sent": self.sent,
            "ok_fraction": round(ok / self.sent, 4) if self.sent else None,
            "outcomes": {name: self.outcomes.get(name, 0) for name in OUTCOME_NAMES},
            "statuses": dict(sorted(self.statuses.items())),
            "ok_latency_ms": self.ok_latency.summary_ms(),
            "latency_ms": self.latency.summary_ms(),
        }


OUTCOME_NAMES: tuple[str, ...] = ("2xx", "4xx", "503", "5xx", "timeout", "connection_error", "other")


@dataclass
class JobStats:
    """Simulation jobs accepted with 202: terminal states and completion times."""

    outcomes: Counter = field(default_factory=Counter)
    completion: LatencyHistogram = field(default_factory=LatencyHistogram)  # intended send -> seen succeeded
    server_queue_wait: LatencyHistogram = field(default_factory=LatencyHistogram)  # created -> started
    server_run: LatencyHistogram = field(default_factory=LatencyHistogram)  # started -> finished
    polls: int = 0
    poll_errors: int = 0
    videos_ok: int = 0
    video_errors: int = 0
    video_bytes: int = 0

    def summary(self) -> dict[str, object]:
        def seconds(histogram: LatencyHistogram) -> dict[str, object]:
            ms = histogram.summary_ms()
            return {
                key: (value if key == "count" or value is None else round(value / 1000, 3))
                for key, value in ms.items()
            }

        return {
            "outcomes": dict(sorted(self.outcomes.items())),
            "completion_s": seconds(self.completion),
            "server_queue_wait_s": seconds(self.server_queue_wait),
            "server_run_s": seconds(self.server_run),
            "polls": self.polls,
            "poll_errors": self.poll_errors,
            "videos_ok": self.videos_ok,
            "video_errors": self.video_errors,
            "video_bytes": self.video_bytes,
        }


@dataclass
class LevelResult:
    """Everything one level measured."""

    spec: LoadSpec
    plan: EndpointStats
    simulate: EndpointStats
    jobs: JobStats
    send_lag: LatencyHistogram
    wall_s: float

    def summary(self) -> dict[str, object]:
        lag = self.send_lag.summary_ms()
        lag_p99 = self.send_lag.percentile(99)
        return {
            "arrivals": self.spec.arrivals,
            "duration_s": self.spec.duration_s,
            "wall_s": round(self.wall_s, 2),
            "plan": self.plan.summary(self.spec.duration_s),
            "simulate": {**self.simulate.summary(self.spec.duration_s), "jobs": self.jobs.summary()},
            "generator": {
                "send_lag_ms": lag,
                "saturated": bool(lag_p99 is not None and lag_p99 > GENERATOR_LAG_WARNING_S),
            },
        }


def _server_seconds(job: dict, start_key: str, end_key: str) -> float | None:
    from datetime import datetime

    start, end = job.get(start_key), job.get(end_key)
    if not start or not end:
        return None
    return (datetime.fromisoformat(end) - datetime.fromisoformat(start)).total_seconds()


class MixedLoad:
    """Runs levels against ``base_url`` with one shared HTTP client (keep-alive connections)."""

    def __init__(
        self,
        base_url: str,
        workload: Workload,
        api_key: str | None = None,
        max_connections: int = 512,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.workload = workload
        self.headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.max_connections = max_connections

    def _client(self, timeout_s: float) -> httpx.AsyncClient:
        limits = httpx.Limits(
            max_connections=self.max_connections, max_keepalive_connections=self.max_connections
        )
        return httpx.AsyncClient(
            base_url=self.base_url, headers=self.headers, limits=limits, timeout=httpx.Timeout(timeout_s)
        )

    async def run(self, spec: LoadSpec) -> LevelResult:
        """Offer one level and wait for its answers and jobs."""
        rng = np.random.default_rng(spec.seed)
        schedule = sorted(
            [(float(t), "plan") for t in arrival_offsets(spec.plan_rate, spec.duration_s, spec.arrivals, rng)]
            + [
                (float(t), "simulate")
                for t in arrival_offsets(spec.simulate_rate, spec.duration_s, spec.arrivals, rng)
            ]
        )
        plan = EndpointStats(spec.plan_rate)
        simulate = EndpointStats(spec.simulate_rate)
        jobs = JobStats()
        send_lag = LatencyHistogram()
        async with self._client(spec.timeout_s) as client:
            loop = asyncio.get_running_loop()
            start = loop.time() + 0.05
            began_wall = time.perf_counter()
            tasks: list[asyncio.Task] = []
            for offset, kind in schedule:
                intended = start + offset
                delay = intended - loop.time()
                if delay > 0:
                    await asyncio.sleep(delay)
                send_lag.record(loop.time() - intended)
                if kind == "plan":
                    plan.sent += 1
                    coroutine = self._plan(client, spec, plan, start, intended, plan.sent)
                else:
                    simulate.sent += 1
                    coroutine = self._simulate(client, spec, simulate, jobs, start, intended, simulate.sent)
                tasks.append(asyncio.ensure_future(coroutine))
            await asyncio.gather(*tasks)
            wall = time.perf_counter() - began_wall
        return LevelResult(spec, plan, simulate, jobs, send_lag, wall)

    async def _post(
        self, client: httpx.AsyncClient, path: str, body: bytes, content_type: str, timeout_s: float
    ) -> tuple[str, httpx.Response | None]:
        try:
            async with asyncio.timeout(timeout_s):
                response = await client.post(path, content=body, headers={"Content-Type": content_type})
        except (TimeoutError, httpx.TimeoutException):
            return "timeout", None
        except httpx.HTTPError:
            return "connection_error", None
        return outcome_of(response.status_code), response

    async def _plan(
        self,
        client: httpx.AsyncClient,
        spec: LoadSpec,
        stats: EndpointStats,
        start: float,
        intended: float,
        n: int,
    ) -> None:
        request = self.workload.plan_request(n)
        loop = asyncio.get_running_loop()
        remaining = spec.timeout_s - (loop.time() - intended)
        outcome, response = await self._post(
            client, "/plan", request.body, request.content_type, max(remaining, 0.001)
        )
        now = loop.time()
        stats.record(outcome, now - intended, now - start, None if response is None else response.status_code)

    async def _simulate(
        self,
        client: httpx.AsyncClient,
        spec: LoadSpec,
        stats: EndpointStats,
        jobs: JobStats,
        start: float,
        intended: float,
        n: int,
    ) -> None:
        request = self.workload.simulate_request(n)
        loop = asyncio.get_running_loop()
        remaining = spec.timeout_s - (loop.time() - intended)
        outcome, response = await self._post(
            client, "/simulate", request.body, request.content_type, max(remaining, 0.001)
        )
        now = loop.time()
        stats.record(outcome, now - intended, now - start, None if response is None else response.status_code)
        if response is None or response.status_code != 202:
            return
        try:
            job_id = response.json()["id"]
        except (ValueError, KeyError, TypeError):
            jobs.outcomes["bad_response"] += 1
            return
        await self._follow_job(client, spec, jobs, intended, job_id)

    async def _follow_job(
        self, client: httpx.AsyncClient, spec: LoadSpec, jobs: JobStats, intended: float, job_id: str
    ) -> None:
        loop = asyncio.get_running_loop()
        deadline = intended + spec.job_timeout_s
        while True:
            await asyncio.sleep(max(0.0, min(spec.poll_interval_s, deadline - loop.time())))
            if loop.time() >= deadline:
                jobs.outcomes["timeout"] += 1
                await self._cancel(client, job_id, spec.timeout_s)
                return
            jobs.polls += 1
            try:
                response = await client.get(f"/simulate/{job_id}")
                job = response.json() if response.status_code == 200 else None
            except (httpx.HTTPError, ValueError):
                job = None
            if job is None:
                jobs.poll_errors += 1
                continue
            status = job.get("status")
            if status in TERMINAL_JOB_STATES:
                break
        jobs.outcomes[status] += 1
        if status != "succeeded":
            return
        jobs.completion.record(loop.time() - intended)
        for histogram, keys in (
            (jobs.server_queue_wait, ("created_at", "started_at")),
            (jobs.server_run, ("started_at", "finished_at")),
        ):
            seconds = _server_seconds(job, *keys)
            if seconds is not None:
                histogram.record(seconds)
        if spec.fetch_video:
            try:
                video = await client.get(f"/simulate/{job_id}/video")
                ok = video.status_code == 200 and video.headers.get("content-type", "").startswith(
                    "video/mp4"
                )
            except httpx.HTTPError:
                ok, video = False, None
            if ok and video is not None:
                jobs.videos_ok += 1
                jobs.video_bytes += len(video.content)
            else:
                jobs.video_errors += 1

    async def _cancel(self, client: httpx.AsyncClient, job_id: str, timeout_s: float) -> None:
        with contextlib.suppress(httpx.HTTPError):
            await client.post(f"/simulate/{job_id}/cancel", timeout=timeout_s)
