"""The open-loop load generator behind ``worlddrive bench plan`` and ``worlddrive loadtest``.

A level (``LoadSpec``) offers ``/plan`` and ``/simulate`` arrivals at fixed rates for a fixed time.
Every send time is fixed before the level starts (``arrivals``) and each request goes out at its time
whether or not the earlier ones have been answered. Its latency is counted from that *intended* send
time, so a stalled server, or a generator that fell behind, shows up in the latencies instead of being
hidden by coordinated omission (Gil Tene, "How NOT to Measure Latency"; the correction wrk2 makes).
How late the generator itself sent each request is recorded too (``send_lag``). Each ``/simulate``
job accepted with 202 is polled until it is terminal, or cancelled ``job_timeout_s`` after its
intended send time so that it cannot load the next level, and its video is fetched.

Requests go over ``client.HttpClient`` (pre-serialized bytes on keep-alive connections). A level's
answers are kept as ``Sample`` records per endpoint (``EndpointStats``) in one ``LevelResult``, which
has two views: ``LevelResult.summary()``, the load test's (log-bucketed histograms, outcome classes,
jobs, send lag), and ``EndpointStats.slo_summary()``, the ``/plan`` benchmark's (exact percentiles,
and the SLO percentile that counts every non-200 answer as a miss).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

import numpy as np

from tools.loadtest.arrivals import ArrivalProcess, arrival_offsets
from tools.loadtest.client import CONNECTION_ERRORS, HttpClient
from tools.loadtest.client import http_request as http_request  # also imported by tests/service
from tools.loadtest.histogram import LatencyHistogram
from tools.loadtest.workload import Workload

TERMINAL_JOB_STATES = frozenset({"succeeded", "failed", "canceled", "expired"})
GENERATOR_LAG_WARNING_S = 0.010  # a p99 send lag above this: the generator, not the server, is slow
OUTCOME_NAMES: tuple[str, ...] = ("2xx", "4xx", "503", "5xx", "timeout", "connection_error", "other")
# 503 codes answered before any work (service.batcher): the "refused at once" answers.
ADMISSION_CODES = frozenset({"queue_full", "deadline_unmeetable"})
START_DELAY_S = 0.05  # from the level's set-up to its clock's zero


@dataclass(frozen=True)
class LoadSpec:
    """One load level."""

    plan_rate: float  # /plan arrivals per second
    simulate_rate: float  # /simulate arrivals per second
    duration_s: float
    arrivals: ArrivalProcess = "poisson"
    timeout_s: float | None = 10.0  # per HTTP request, from its intended send time; None: no limit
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


@dataclass(frozen=True)
class Sample:
    """One request, its times in seconds from the level's start."""

    intended_s: float  # when it was meant to be sent
    answered_s: float  # when its answer, or its failure, came
    status: int  # the HTTP status; 0 when no answer came (see failure)
    body: bytes = b""  # non-2xx answers' bodies (2xx when kept); the error when status is 0
    failure: str = ""  # "timeout" or "connection_error" when status is 0

    @property
    def latency_s(self) -> float:
        return self.answered_s - self.intended_s

    @property
    def outcome(self) -> str:
        return self.failure or outcome_of(self.status)

    @property
    def error_code(self) -> str:
        """The ``error.code`` of a JSON error answer, or ``unknown``."""
        try:
            return str(json.loads(self.body)["error"]["code"])
        except (ValueError, KeyError, TypeError):
            return "unknown"


def _ms_percentiles(values: list[float], keys: Mapping[str, float]) -> dict[str, float | None]:
    """Exact (linearly interpolated) percentiles, in ms rounded to 0.01, None when empty."""
    if not values:
        return dict.fromkeys(keys)
    array = 1000 * np.asarray(values, dtype=np.float64)
    return {key: round(float(np.percentile(array, q)), 2) for key, q in keys.items()}


@dataclass
class EndpointStats:
    """Every request to one endpoint in a level."""

    nominal_rps: float
    samples: list[Sample] = field(default_factory=list)

    def record(self, sample: Sample) -> None:
        self.samples.append(sample)

    @property
    def sent(self) -> int:
        return len(self.samples)

    @property
    def outcomes(self) -> Counter[str]:
        return Counter(sample.outcome for sample in self.samples)

    @property
    def statuses(self) -> Counter[str]:
        """Answers by HTTP status (requests with no answer left out)."""
        return Counter(str(sample.status) for sample in self.samples if sample.status)

    @property
    def latency(self) -> LatencyHistogram:
        """Latency from the intended send time of every request (timeouts at their timeout)."""
        return self._histogram(self.samples)

    @property
    def ok_latency(self) -> LatencyHistogram:
        """Latency from the intended send time of the 2xx answers."""
        return self._histogram([sample for sample in self.samples if sample.outcome == "2xx"])

    @property
    def last_answer_s(self) -> float:
        return max((sample.answered_s for sample in self.samples), default=0.0)

    @staticmethod
    def _histogram(samples: list[Sample]) -> LatencyHistogram:
        histogram = LatencyHistogram()
        for sample in samples:
            histogram.record(sample.latency_s)
        return histogram

    def summary(self, duration_s: float) -> dict[str, Any]:
        """The load test's view: outcome classes and histogram percentiles (``worlddrive loadtest``)."""
        ok = self.outcomes.get("2xx", 0)
        span = max(duration_s, self.last_answer_s)
        outcomes = self.outcomes
        return {
            "nominal_rps": self.nominal_rps,
            "offered_rps": round(self.sent / duration_s, 3),
            "achieved_ok_rps": round(ok / span, 3) if span else 0.0,
            "sent": self.sent,
            "ok_fraction": round(ok / self.sent, 4) if self.sent else None,
            "outcomes": {name: outcomes.get(name, 0) for name in OUTCOME_NAMES},
            "statuses": dict(sorted(self.statuses.items())),
            "ok_latency_ms": self.ok_latency.summary_ms(),
            "latency_ms": self.latency.summary_ms(),
        }

    def slo_percentile_ms(self, q: float) -> float:
        """Percentile of latency with every non-200 answer counted as infinitely late (the SLO view):
        the ``method="higher"`` order statistic, so the p99 of 200 answers is their second-worst."""
        values = [1000 * s.latency_s if s.status == 200 else np.inf for s in self.samples]
        return float(np.percentile(values, q, method="higher")) if values else float("nan")

    def slo_summary(self, duration_s: float) -> dict[str, Any]:
        """The ``/plan`` benchmark's view (``worlddrive bench plan``): exact percentiles of the 200s,
        of the 503s and of the 503s refused at admission, answers by status, and the SLO p99."""
        ok = [s.latency_s for s in self.samples if s.status == 200]
        rejected = [s for s in self.samples if s.status == 503]
        at_admission = [s.latency_s for s in rejected if s.error_code in ADMISSION_CODES]
        answers = Counter(
            str(s.status) if s.status else f"error {s.body.decode(errors='replace')[:60]}"
            for s in self.samples
        )
        codes = Counter(s.error_code for s in rejected)
        span = (
            max(s.answered_s for s in self.samples) - min(s.intended_s for s in self.samples)
            if self.samples
            else 0.0
        )
        tail = {"p50": 50, "p99": 99, "max": 100}
        return {
            "offered_rps": round(self.nominal_rps, 2),
            "achieved_ok_rps": round(len(ok) / max(span, duration_s), 2),
            "requests": self.sent,
            "outcomes": dict(sorted(answers.items())),
            "ok_fraction": round(len(ok) / self.sent, 4) if self.samples else 0.0,
            "ok_ms": _ms_percentiles(ok, {"p50": 50, "p90": 90, "p99": 99, "max": 100}),
            "rejected_503_ms": _ms_percentiles([s.latency_s for s in rejected], tail),
            "rejected_503_codes": dict(sorted(codes.items())),
            "rejected_at_admission_ms": _ms_percentiles(at_admission, tail),
            "slo_p99_ms": round(self.slo_percentile_ms(99), 2) if self.samples else None,
        }


@dataclass
class JobStats:
    """Simulation jobs accepted with 202: terminal states and completion times."""

    outcomes: Counter[str] = field(default_factory=Counter)
    completion: LatencyHistogram = field(default_factory=LatencyHistogram)  # intended send -> seen succeeded
    server_queue_wait: LatencyHistogram = field(default_factory=LatencyHistogram)  # created -> started
    server_run: LatencyHistogram = field(default_factory=LatencyHistogram)  # started -> finished
    polls: int = 0
    poll_errors: int = 0
    videos_ok: int = 0
    video_errors: int = 0
    video_bytes: int = 0

    def summary(self) -> dict[str, Any]:
        def seconds(histogram: LatencyHistogram) -> dict[str, Any]:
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
    simulate: EndpointStats = field(default_factory=lambda: EndpointStats(0.0))
    jobs: JobStats = field(default_factory=JobStats)
    send_lag: LatencyHistogram = field(default_factory=LatencyHistogram)  # actual - intended send time
    wall_s: float = 0.0

    @property
    def generator_saturated(self) -> bool:
        """The generator sent late (p99 send lag above ``GENERATOR_LAG_WARNING_S``): the latencies
        include its own delay."""
        lag_p99 = self.send_lag.percentile(99)
        return bool(lag_p99 is not None and lag_p99 > GENERATOR_LAG_WARNING_S)

    def summary(self) -> dict[str, Any]:
        """The load test's JSON of this level (``worlddrive loadtest``)."""
        return {
            "arrivals": self.spec.arrivals,
            "duration_s": self.spec.duration_s,
            "wall_s": round(self.wall_s, 2),
            "plan": self.plan.summary(self.spec.duration_s),
            "simulate": {**self.simulate.summary(self.spec.duration_s), "jobs": self.jobs.summary()},
            "generator": {"send_lag_ms": self.send_lag.summary_ms(), "saturated": self.generator_saturated},
        }


def _server_seconds(job: Mapping[str, Any], start_key: str, end_key: str) -> float | None:
    start, end = job.get(start_key), job.get(end_key)
    if not start or not end:
        return None
    return (datetime.fromisoformat(end) - datetime.fromisoformat(start)).total_seconds()


class LoadGenerator:
    """Runs levels against ``base_url``: the workload's bodies are serialized into requests once, and
    each level opens its own keep-alive connections (at most ``max_connections``)."""

    def __init__(
        self,
        base_url: str,
        workload: Workload,
        headers: Mapping[str, str] | None = None,
        max_connections: int = 512,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.headers = dict(headers or {})
        self.max_connections = max_connections
        client = self._client()  # (checks the URL)
        self._plan = [client.prepare("POST", "/plan", r.body, r.content_type) for r in workload.plan]
        self._simulate = [
            client.prepare("POST", "/simulate", r.body, r.content_type) for r in workload.simulate
        ]

    def _client(self) -> HttpClient:
        return HttpClient(self.base_url, self.headers, self.max_connections)

    async def run(self, spec: LoadSpec) -> LevelResult:
        """Offer one level and wait for its answers and jobs."""
        if (spec.plan_rate > 0 and not self._plan) or (spec.simulate_rate > 0 and not self._simulate):
            raise ValueError("the workload has no body for an endpoint this level loads")
        rng = np.random.default_rng(spec.seed)
        schedule = sorted(
            [(float(t), "plan") for t in arrival_offsets(spec.plan_rate, spec.duration_s, spec.arrivals, rng)]
            + [
                (float(t), "simulate")
                for t in arrival_offsets(spec.simulate_rate, spec.duration_s, spec.arrivals, rng)
            ]
        )
        result = LevelResult(spec, EndpointStats(spec.plan_rate), EndpointStats(spec.simulate_rate))
        client = self._client()
        loop = asyncio.get_running_loop()
        start = loop.time() + START_DELAY_S
        began_wall = time.perf_counter()
        tasks: list[asyncio.Future[None]] = []
        sent = {"plan": 0, "simulate": 0}
        try:
            for offset, kind in schedule:
                delay = start + offset - loop.time()
                if delay > 0:
                    await asyncio.sleep(delay)
                result.send_lag.record(loop.time() - start - offset)
                if kind == "plan":
                    request = self._plan[sent["plan"] % len(self._plan)]
                    coroutine = self._plan_one(client, spec, result, start, offset, request)
                else:
                    request = self._simulate[sent["simulate"] % len(self._simulate)]
                    coroutine = self._simulate_one(client, spec, result, start, offset, request)
                sent[kind] += 1
                tasks.append(asyncio.ensure_future(coroutine))
            await asyncio.gather(*tasks)
        except BaseException:  # an error or a cancellation: stop the requests still out
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            raise
        finally:
            await client.close()
        result.wall_s = time.perf_counter() - began_wall
        return result

    async def run_sequential(self, count: int, gap_s: float = 0.02) -> list[Sample]:
        """``count`` requests of the first ``/plan`` body one at a time (batch 1 by construction),
        ``gap_s`` apart, bodies kept; an error is raised, not recorded."""
        client = self._client()
        loop = asyncio.get_running_loop()
        start = loop.time()
        samples = []
        try:
            for _ in range(count):
                began = loop.time() - start
                response = await client.send(self._plan[0], keep_body=True)
                samples.append(Sample(began, loop.time() - start, response.status, response.body))
                await asyncio.sleep(gap_s)
        finally:
            await client.close()
        return samples

    @staticmethod
    async def _exchange(
        client: HttpClient,
        request: bytes,
        start: float,
        offset: float,
        timeout_s: float | None,
        keep_body: bool,
    ) -> Sample:
        """Send ``request`` (meant to leave at ``start + offset``); its answer or failure as a Sample."""
        loop = asyncio.get_running_loop()
        status, body, failure = 0, b"", ""
        try:
            if timeout_s is None:
                response = await client.send(request, keep_body)
            else:
                deadline = max(start + offset + timeout_s, loop.time() + 0.001)
                async with asyncio.timeout_at(deadline):
                    response = await client.send(request, keep_body)
            status, body = response.status, response.body
        except TimeoutError as error:  # the deadline, or the system's connect timeout
            failure = "timeout"
            body = (
                f"TimeoutError: {error}" if str(error) else f"TimeoutError: no answer within {timeout_s} s"
            ).encode()
        except CONNECTION_ERRORS as error:
            body, failure = f"{type(error).__name__}: {error}".encode(), "connection_error"
        return Sample(offset, loop.time() - start, status, body, failure)

    async def _plan_one(
        self,
        client: HttpClient,
        spec: LoadSpec,
        result: LevelResult,
        start: float,
        offset: float,
        request: bytes,
    ) -> None:
        result.plan.record(await self._exchange(client, request, start, offset, spec.timeout_s, False))

    async def _simulate_one(
        self,
        client: HttpClient,
        spec: LoadSpec,
        result: LevelResult,
        start: float,
        offset: float,
        request: bytes,
    ) -> None:
        sample = await self._exchange(client, request, start, offset, spec.timeout_s, True)
        result.simulate.record(sample)
        if sample.status != 202:
            return
        try:
            job_id = str(json.loads(sample.body)["id"])
        except (ValueError, KeyError, TypeError):
            result.jobs.outcomes["bad_response"] += 1
            return
        await self._follow_job(client, spec, result.jobs, start + offset, job_id)

    async def _follow_job(
        self, client: HttpClient, spec: LoadSpec, jobs: JobStats, intended: float, job_id: str
    ) -> None:
        loop = asyncio.get_running_loop()
        deadline = intended + spec.job_timeout_s
        while True:
            await asyncio.sleep(max(0.0, min(spec.poll_interval_s, deadline - loop.time())))
            if loop.time() >= deadline:
                jobs.outcomes["timeout"] += 1
                with contextlib.suppress(TimeoutError, *CONNECTION_ERRORS):
                    async with asyncio.timeout(spec.timeout_s):
                        await client.request("POST", f"/simulate/{job_id}/cancel")
                return
            jobs.polls += 1
            job = None
            with contextlib.suppress(TimeoutError, *CONNECTION_ERRORS):
                async with asyncio.timeout(spec.timeout_s):
                    response = await client.request("GET", f"/simulate/{job_id}")
                job = response.json() if response.status == 200 else None
            if not isinstance(job, dict):
                jobs.poll_errors += 1
                continue
            status = job.get("status")
            if status in TERMINAL_JOB_STATES:
                break
        jobs.outcomes[str(status)] += 1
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
        if not spec.fetch_video:
            return
        video = None
        with contextlib.suppress(TimeoutError, *CONNECTION_ERRORS):
            async with asyncio.timeout(spec.timeout_s):
                video = await client.request("GET", f"/simulate/{job_id}/video")
        if (
            video is not None
            and video.status == 200
            and video.headers.get("content-type", "").startswith("video/mp4")
        ):
            jobs.videos_ok += 1
            jobs.video_bytes += len(video.body)
        else:
            jobs.video_errors += 1
