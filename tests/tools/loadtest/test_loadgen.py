"""The load generator over real sockets: against a scripted HTTP server (every outcome class,
coordinated omission, job timeouts and cancels) and, end to end, `worlddrive loadtest` against the real
WorldDrive app with its embedded simulation worker."""

from __future__ import annotations

import asyncio
import datetime as dt
import json
from itertools import count

import pytest
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from live_server import live_server

from tools.loadtest.loadgen import LoadGenerator, LoadSpec, outcome_of
from tools.loadtest.workload import EncodedRequest, Workload

TINY = Workload(
    plan=(EncodedRequest(b"{}", "application/json", "scripted"),),
    simulate=(EncodedRequest(b"{}", "application/json", "scripted"),),
)


def scripted_app(stall_first_s: float = 0.0) -> FastAPI:
    """/plan answers 200, 422, 503, 500, then too late, in turn (or serially, the first one stalling);
    even-numbered simulation jobs succeed on their second poll, odd ones never finish."""
    app = FastAPI()
    plans, jobs = count(), count()
    polls: dict[str, int] = {}
    app.state.cancelled = []
    lock = asyncio.Lock()

    @app.get("/readyz")
    async def ready() -> dict:
        return {"ready": True}

    @app.post("/plan")
    async def plan() -> Response:
        number = next(plans)
        if stall_first_s:
            async with lock:  # one at a time, like a saturated model
                await asyncio.sleep(stall_first_s if number == 0 else 0.001)
            return JSONResponse({"n": number})
        status = (200, 422, 503, 500, None)[number % 5]
        if status is None:
            await asyncio.sleep(2.0)
            status = 200
        return JSONResponse({"n": number}, status_code=status)

    @app.post("/simulate", status_code=202)
    async def simulate() -> dict:
        return {"id": f"job{next(jobs)}"}

    @app.get("/simulate/{job_id}")
    async def job(job_id: str) -> dict:
        polls[job_id] = polls.get(job_id, 0) + 1
        now = dt.datetime.now(dt.UTC)
        if int(job_id[3:]) % 2 == 0 and polls[job_id] >= 2:
            return {
                "id": job_id,
                "status": "succeeded",
                "created_at": (now - dt.timedelta(seconds=0.3)).isoformat(),
                "started_at": (now - dt.timedelta(seconds=0.2)).isoformat(),
                "finished_at": now.isoformat(),
            }
        return {"id": job_id, "status": "queued"}

    @app.get("/simulate/{job_id}/video")
    async def video(job_id: str) -> Response:
        return Response(b"\x00" * 1000, media_type="video/mp4")

    @app.post("/simulate/{job_id}/cancel", status_code=202)
    async def cancel(job_id: str, request: Request) -> dict:
        request.app.state.cancelled.append(job_id)
        return {"id": job_id, "status": "canceled"}

    return app


def test_outcome_classes() -> None:
    assert [outcome_of(s) for s in (200, 202, 404, 422, 429, 503, 500, 504, 302)] == [
        "2xx", "2xx", "4xx", "4xx", "4xx", "503", "5xx", "5xx", "other",
    ]  # fmt: skip


def test_every_outcome_is_counted_and_jobs_are_followed_or_cancelled() -> None:
    app = scripted_app()
    spec = LoadSpec(
        plan_rate=10.0,
        simulate_rate=4.0,
        duration_s=1.0,
        arrivals="constant",
        timeout_s=0.5,
        job_timeout_s=1.5,
        poll_interval_s=0.1,
    )
    with live_server(app) as base:
        result = asyncio.run(LoadGenerator(base, TINY).run(spec))
    summary = result.summary()
    plan = summary["plan"]
    assert plan["sent"] == 10
    assert plan["outcomes"] == {
        "2xx": 2, "4xx": 2, "503": 2, "5xx": 2, "timeout": 2, "connection_error": 0, "other": 0,
    }  # fmt: skip
    assert plan["statuses"] == {"200": 2, "422": 2, "500": 2, "503": 2}
    assert plan["ok_fraction"] == 0.2
    # Timeouts stay in the all-requests distribution, at (at least) the timeout.
    assert plan["latency_ms"]["count"] == 10 and plan["latency_ms"]["max"] >= 500
    assert plan["ok_latency_ms"]["count"] == 2 and plan["ok_latency_ms"]["max"] < 500
    jobs = summary["simulate"]["jobs"]
    assert summary["simulate"]["sent"] == 4 and summary["simulate"]["outcomes"]["2xx"] == 4
    assert jobs["outcomes"] == {"succeeded": 2, "timeout": 2}
    assert jobs["videos_ok"] == 2 and jobs["video_bytes"] == 2000
    assert jobs["completion_s"]["count"] == 2 and 0.15 <= jobs["completion_s"]["p50"] < 1.5
    assert jobs["server_run_s"]["p50"] == pytest.approx(0.2, abs=0.01)
    assert jobs["server_queue_wait_s"]["p50"] == pytest.approx(0.1, abs=0.01)
    assert sorted(app.state.cancelled) == ["job1", "job3"]  # timed-out jobs do not load the next level


def test_latency_counts_from_the_intended_send_time() -> None:
    """A 1 s stall of a one-at-a-time server delays every request scheduled during it: open loop sees
    each one late (a closed-loop client would have waited and recorded a single slow request)."""
    spec = LoadSpec(plan_rate=20.0, simulate_rate=0.0, duration_s=1.5, arrivals="constant", timeout_s=5.0)
    with live_server(scripted_app(stall_first_s=1.0)) as base:
        result = asyncio.run(LoadGenerator(base, TINY).run(spec))
    plan = result.summary()["plan"]
    assert plan["outcomes"]["2xx"] == plan["sent"] == 30
    latency = result.plan.ok_latency
    assert latency.percentile(100) >= 1.0
    slow = sum(int(c) for i, c in enumerate(latency.counts) if latency._representative(i) > 0.3)
    assert slow >= 10  # the requests meant to go out during the first ~0.7 s
    assert latency.percentile(50) > 0.05


def test_loadtest_command_against_the_real_service(tmp_path) -> None:
    """`worlddrive loadtest --sweep` with benchmark inputs against the real app and worker: report + plot."""
    from service.app import create_app
    from worlddrive.cli import main
    from worlddrive.settings import Settings

    settings = Settings(
        _env_file=None,
        checkpoint=None,
        latency_budget_ms=60_000.0,
        max_batch_size=2,
        warmup=False,
        data_dir=tmp_path / "data",
        simulation_worker="process",
        simulation_max_steps=4,
        # The runtime choices (auto, the default) take seconds; test_plan_runtime.py covers them.
        plan_runtime="torch",
        simulation_decode_runtime="torch",
    )
    out = tmp_path / "report"
    with live_server(create_app(settings)) as base:
        code = main(
            ["loadtest", "--url", base, "--sweep", "1,2", "--simulate-rate", "0.5", "--duration", "3",
             "--warmup", "0", "--steps", "2", "--scenes", "1", "--arrivals", "constant",
             "--job-timeout", "90", "--out", str(out), "--note", "test"]
        )  # fmt: skip
    assert code == 0
    report = json.loads((out / "loadtest.json").read_text())
    assert report["kind"] == "worlddrive-loadtest" and report["options"]["plan_rates"] == [1.0, 2.0]
    assert len(report["levels"]) == 2
    for level, rate in zip(report["levels"], (1.0, 2.0), strict=True):
        plan = level["plan"]
        assert plan["nominal_rps"] == rate and plan["sent"] == int(3 * rate)
        assert plan["outcomes"]["2xx"] == plan["sent"], plan  # benchmark bodies are valid requests
        assert plan["ok_latency_ms"]["p50"] > 0
        jobs = level["simulate"]["jobs"]
        assert level["simulate"]["outcomes"]["2xx"] == level["simulate"]["sent"] >= 1
        assert jobs["outcomes"] == {"succeeded": level["simulate"]["sent"]}
        assert jobs["videos_ok"] == level["simulate"]["sent"] and jobs["completion_s"]["max"] > 0
    assert (out / "loadtest.png").read_bytes().startswith(b"\x89PNG")


def bench_view_app() -> FastAPI:
    """/plan answers 200 (with a body), then 503 queue_full, 503 deadline_unmeetable, 503 draining."""
    app = FastAPI()
    plans = count()

    @app.post("/plan")
    async def plan() -> Response:
        number = next(plans)
        code = (None, "queue_full", "deadline_unmeetable", "draining")[number % 4]
        if code is None:
            return JSONResponse({"timing_ms": {"model": 1.0}, "n": number})
        return JSONResponse({"error": {"code": code, "message": "no"}}, status_code=503)

    @app.get("/readyz")
    async def ready() -> dict:
        return {"ready": True}

    return app


def test_the_plan_benchmark_view_of_a_level() -> None:
    """bench plan's numbers from the same generator: answers by status, 503 codes, those refused at
    admission, and the SLO p99 that counts every non-200 as a miss; exactly n requests in n / rate s."""
    rate = 19.635095590260786
    spec = LoadSpec(plan_rate=rate, simulate_rate=0.0, duration_s=40 / rate, timeout_s=None, seed=4)
    with live_server(bench_view_app()) as base:
        load = LoadGenerator(base, TINY, headers={"Authorization": "Bearer none"})
        result = asyncio.run(load.run(spec))
        sequential = asyncio.run(load.run_sequential(4, gap_s=0.0))
    view = result.plan.slo_summary(spec.duration_s)
    assert view["requests"] == result.plan.sent == 40
    assert view["outcomes"] == {"200": 10, "503": 30}
    assert view["rejected_503_codes"] == {"deadline_unmeetable": 10, "draining": 10, "queue_full": 10}
    assert view["ok_fraction"] == 0.25 and view["offered_rps"] == round(rate, 2)
    assert view["slo_p99_ms"] == float("inf") and result.plan.slo_percentile_ms(20) < 1000
    assert 0 < view["rejected_at_admission_ms"]["p50"] <= view["rejected_at_admission_ms"]["max"]
    assert all(s.body == b"" for s in result.plan.samples if s.status == 200)  # 2xx bodies dropped
    assert all(s.error_code != "unknown" for s in result.plan.samples if s.status == 503)
    assert [s.status for s in sequential] == [200, 503, 503, 503]  # one at a time, bodies kept
    assert json.loads(sequential[0].body)["timing_ms"] == {"model": 1.0}
    assert all(0 < s.latency_s < 5 for s in sequential)
    assert result.summary()["plan"]["statuses"] == {"200": 10, "503": 30}  # the load test's view


def test_requests_that_cannot_connect_are_recorded_as_connection_errors() -> None:
    from live_server import free_port

    spec = LoadSpec(plan_rate=20.0, simulate_rate=0.0, duration_s=0.25, arrivals="constant")
    result = asyncio.run(LoadGenerator(f"http://127.0.0.1:{free_port()}", TINY).run(spec))
    assert result.summary()["plan"]["outcomes"]["connection_error"] == result.plan.sent == 5
    (answer,) = result.plan.slo_summary(spec.duration_s)["outcomes"]
    assert answer.startswith("error ConnectionRefusedError")
    assert result.plan.slo_percentile_ms(0) == float("inf")
