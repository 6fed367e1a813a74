"""Probes, metrics, API keys, overload and draining, on the real app and model."""

from __future__ import annotations

import contextlib
import logging
import re
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest
from fastapi.testclient import TestClient
from service_testkit import form, frame_files, make_client, settings_for_tests

from service.app import create_app
from service.plan.batcher import Rejected


def metric(text: str, name: str, labels: str = "") -> float:
    match = re.search(rf"^{re.escape(name)}{re.escape(labels)} (\S+)$", text, re.MULTILINE)
    assert match, f"{name}{labels} not exported"
    return float(match.group(1))


def test_health_and_readiness_of_a_started_app(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz")
    assert ready.status_code == 200
    body = ready.json()
    assert body["ready"] is True and body["components"]["plan"] == {"ready": True, "reason": "ok"}


def test_not_ready_before_the_lifespan_ran(model):
    app = create_app(settings_for_tests(), model=model)
    unstarted = TestClient(app)  # no context manager: the lifespan (model load, warm-up) never ran
    assert unstarted.get("/healthz").status_code == 200
    ready = unstarted.get("/readyz")
    assert ready.status_code == 503 and ready.json()["components"]["plan"]["reason"] == "model not loaded"
    response = unstarted.post("/plan", files=frame_files(), data=form())
    assert response.status_code == 503 and response.headers["Retry-After"] == "1"


def test_metrics_count_outcomes_and_export_histograms(client):
    before = client.get("/metrics").text
    assert client.post("/plan", files=frame_files(), data=form(k=2)).status_code == 200
    assert client.post("/plan", files=frame_files(), data=form(k=99)).status_code == 422
    text = client.get("/metrics").text
    for outcome, delta in (("ok", 1), ("invalid", 1)):
        labels = f'{{outcome="{outcome}"}}'
        assert (
            metric(text, "plan_requests_total", labels) - metric(before, "plan_requests_total", labels)
            == delta
        )
    for name in (
        "plan_request_duration_seconds",
        "plan_queue_wait_seconds",
        "plan_batch_exec_seconds",
        "plan_batch_size",
        "plan_decode_seconds",
        "plan_batch_wait_seconds",
    ):
        assert metric(text, f"{name}_count") >= 1
    assert metric(text, "plan_queue_depth") == 0
    assert metric(text, "plan_model_ready") == 1
    assert metric(text, "plan_batch_exec_seconds_bucket", '{le="0.053"}') >= 0


def test_openapi_documents_both_body_variants_and_docs_are_served(client):
    schema = client.get("/openapi.json").json()
    content = schema["paths"]["/plan"]["post"]["requestBody"]["content"]
    assert set(content) == {"multipart/form-data", "application/json"}
    assert "PlanRequest" in schema["components"]["schemas"]
    assert client.get("/docs").status_code == 200
    info = client.get("/info").json()
    assert info["model"]["image_size"] == [64, 128] and info["batching"]["max_batch_size"] == 2
    assert "api_keys" not in info["settings"]


def test_default_precision_and_torchscript_graphs_serve_the_eager_values(model):
    import gc

    import torch

    from model.worlddrive import fast_bf16

    with make_client(model, autocast_bf16="auto", plan_runtime="torchscript") as served:
        info = served.get("/info").json()["model"]
        assert info["torchscript_batch_sizes"] == [1, 2]  # every batch size the batcher runs
        assert info["plan_runtime"]["runtime"] == "torchscript"
        bf16 = fast_bf16(torch.device("cpu"))
        assert info["bf16"] == {"vae": bf16, "networks": bf16}
        response = served.post("/plan", files=frame_files(), data=form(k=3))
        assert response.status_code == 200, response.text
        assert len(response.json()["candidates"]) == 3
        api = served.app.state.plan_service.api
        batch = [api.example_input(seed, k=4) for seed in (7, 8)]
        traced = api.run_batch(batch)
        runtime, model.plan_runtime = model.plan_runtime, None
        eager = api.run_batch(batch)
        model.plan_runtime = runtime
        for a, b in zip(traced, eager, strict=True):
            assert (a.rewards == b.rewards).all() and (a.trajectories == b.trajectories).all()
        assert gc.get_freeze_count() > 0  # start-up objects are out of the collector's way


def test_admission_at_entry_counts_the_requests_still_being_prepared(client):
    # Idle, a request due in three batch-1 times is admitted; behind twenty requests whose bodies are
    # still being read or decoded (they queue first), it is refused before its own body is read.
    plans = client.app.state.plan_service
    due = 3 * plans.batcher.cost.estimate(1)
    plans.check_admission(time.monotonic() + due)
    with contextlib.ExitStack() as preparing:
        for _ in range(20):
            preparing.enter_context(plans.preparing(time.monotonic()))
        with pytest.raises(Rejected) as rejected:
            plans.check_admission(time.monotonic() + due)
    assert rejected.value.code == "deadline_unmeetable"
    plans.check_admission(time.monotonic() + due)  # they left: admitted again
    assert plans.prepare_time.estimate() > 0  # the twenty preparations were timed


def test_overload_answers_503_at_once_and_serves_the_admitted(model):
    # One request at a time and a queue of one: a burst of twelve must overflow it.
    with make_client(model, max_batch_size=1, max_queue_size=1, warmup=False) as tight:
        barrier = threading.Barrier(12)

        def call(_: int):
            barrier.wait()
            return tight.post("/plan", files=frame_files(), data=form(k=1))

        with ThreadPoolExecutor(12) as pool:
            responses = list(pool.map(call, range(12)))
        codes = [r.status_code for r in responses]
        assert set(codes) <= {200, 503} and 200 in codes and 503 in codes, codes
        for response in responses:
            if response.status_code == 503:
                assert response.headers["Retry-After"] == "1"
                assert response.json()["error"]["code"] == "queue_full"
        text = tight.get("/metrics").text
        assert metric(text, "plan_requests_total", '{outcome="rejected_queue_full"}') == codes.count(503)
        assert metric(text, "plan_requests_total", '{outcome="ok"}') == codes.count(200)
        assert metric(text, "plan_rejected_duration_seconds_count") == codes.count(503)


def test_draining_drops_readiness_and_refuses_new_work(model):
    with make_client(model, warmup=False) as draining:
        plans = draining.app.state.plan_service
        assert draining.post("/plan", files=frame_files(), data=form()).status_code == 200
        draining.portal.call(plans.stop)  # what the lifespan does on shutdown
        ready = draining.get("/readyz")
        assert ready.status_code == 503
        assert ready.json()["components"]["plan"]["reason"] == "batcher not running"
        refused = draining.post("/plan", files=frame_files(), data=form())
        assert refused.status_code == 503 and refused.json()["error"]["code"] == "not_accepting"


def test_shutdown_drains_queued_requests(model):
    results: list[int] = []
    # One worker, batch 1: requests run one at a time, so some are still queued when shutdown begins.
    with make_client(model, warmup=False, max_batch_size=1, plan_workers=1) as closing:
        plans = closing.app.state.plan_service

        def call(_: int) -> None:
            results.append(closing.post("/plan", files=frame_files(), data=form(k=1)).status_code)

        workers = [threading.Thread(target=call, args=(i,)) for i in range(6)]
        for worker in workers:
            worker.start()
        deadline = time.monotonic() + 30
        # Wait until every request is queued, running (one at a time) or done, and some still wait.
        while plans.batcher.queue_depth + len(results) < 5 and time.monotonic() < deadline:
            time.sleep(0.0005)
        assert plans.batcher.queue_depth >= 1, "the requests finished before shutdown began"
        closing.portal.call(plans.stop)  # the lifespan's shutdown step: refuse new work, finish the queue
        for worker in workers:
            worker.join()
    assert results == [200] * 6


KEY = "test-key-0123456789"


def test_api_keys_guard_every_route_but_the_probes(model, caplog):
    caplog.set_level(logging.DEBUG)
    with make_client(model, api_keys=(KEY, "second-key-abcdef"), warmup=False) as guarded:
        assert guarded.get("/healthz").status_code == 200
        assert guarded.get("/readyz").status_code == 200
        for path in ("/metrics", "/docs", "/openapi.json", "/info", "/nowhere"):
            refused = guarded.get(path)
            assert refused.status_code == 401, path
            assert refused.headers["WWW-Authenticate"] == "Bearer"
            assert refused.json()["error"]["field"] == "Authorization"
        missing = guarded.post("/plan", files=frame_files(), data=form())
        assert missing.status_code == 401 and "missing" in missing.json()["error"]["reason"]
        wrong = guarded.post(
            "/plan", files=frame_files(), data=form(), headers={"Authorization": "Bearer nope"}
        )
        assert wrong.status_code == 401 and wrong.json()["error"]["reason"] == "unknown API key"
        basic = guarded.get("/metrics", headers={"Authorization": f"Basic {KEY}"})
        assert basic.status_code == 401
        ok = guarded.post(
            "/plan", files=frame_files(), data=form(), headers={"Authorization": f"Bearer {KEY}"}
        )
        assert ok.status_code == 200, ok.text
        assert (
            guarded.get("/metrics", headers={"Authorization": "Bearer second-key-abcdef"}).status_code == 200
        )
        schema = guarded.get("/openapi.json", headers={"Authorization": f"Bearer {KEY}"}).json()
        assert schema["components"]["securitySchemes"]["bearer"]["scheme"] == "bearer"
        settings = guarded.app.state.settings
    assert KEY not in repr(settings) and KEY not in str(settings.public_view())
    assert KEY not in caplog.text


def test_api_keys_from_the_environment(monkeypatch):
    from worlddrive.settings import Settings

    monkeypatch.setenv("WORLDDRIVE_API_KEYS", f" {KEY} , second-key-abcdef ,")
    keys = [key.get_secret_value() for key in Settings(_env_file=None).api_keys]
    assert keys == [KEY, "second-key-abcdef"]


def test_a_default_k_above_the_largest_k_is_refused_at_start_up(model):
    from service.schemas.plan import MAX_K

    with pytest.raises(ValueError, match="WORLDDRIVE_DEFAULT_K"):
        create_app(settings_for_tests(default_k=MAX_K + 1), model=model)
