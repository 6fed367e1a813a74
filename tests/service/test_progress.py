"""Progress without polling, on both queue backends: completion webhooks against a real HTTP receiver
in the test (signature, retries with backoff, the allow-list), and ``GET /simulate/{id}/events`` as
Server-Sent Events over real HTTP (a live uvicorn server)."""

from __future__ import annotations

import http.server
import json
import queue as queues
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_testkit import image_bytes, settings_for_tests

from service.app import create_app
from service.simulate.webhooks import verify
from tests.live_server import live_server
from tools.testkit import delete_prefix, redis_test_url, unique_prefix
from worker.video import encode_mp4

TRAJECTORY = json.dumps([[2.0 * (i + 1), 0.0, 0.0] for i in range(8)])
KEYS = ("acme:acme-key-000001", "globex:globex-key-00001")
A = {"Authorization": "Bearer acme-key-000001"}
B = {"Authorization": "Bearer globex-key-00001"}
SECRET = "webhook-master-secret-0123456789"


def frames() -> list[tuple[str, tuple[str, bytes, str]]]:
    return [("frames", (f"f{i}.png", image_bytes(i, fmt="PNG"), "image/png")) for i in range(4)]


@dataclass
class Delivery:
    path: str
    headers: dict[str, str]
    body: bytes
    at: float


@dataclass
class Receiver:
    """A real HTTP server on 127.0.0.1 that records every POST and answers the statuses it is given
    (then 200)."""

    statuses: list[int] = field(default_factory=list)
    deliveries: queues.Queue[Delivery] = field(default_factory=queues.Queue)
    url: str = ""

    def next(self, timeout_s: float = 15.0) -> Delivery:
        return self.deliveries.get(timeout=timeout_s)


@pytest.fixture
def receiver() -> Iterator[Receiver]:
    state = Receiver()

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_POST(self) -> None:  # noqa: N802 (the http.server API)
            body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
            state.deliveries.put(Delivery(self.path, dict(self.headers.items()), body, time.monotonic()))
            status = state.statuses.pop(0) if state.statuses else 200
            self.send_response(status)
            self.send_header("Content-Length", "0")
            self.end_headers()

        def log_message(self, *_: object) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    state.url = f"http://127.0.0.1:{server.server_address[1]}"
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield state
    server.shutdown()
    server.server_close()


@pytest.fixture(params=["sqlite", "redis"])
def store(request: pytest.FixtureRequest, tmp_path) -> Iterator[dict[str, object]]:
    overrides: dict[str, object] = {
        "data_dir": tmp_path, "simulation_worker": "off", "warmup": False, "api_keys": KEYS,
    }  # fmt: skip
    if request.param == "redis":
        url, prefix = redis_test_url(), unique_prefix(hash_tag=True)
        overrides.update(queue_url=url, queue_key_prefix=prefix)
        yield overrides
        delete_prefix(url, prefix)
    else:
        yield overrides


def webhook_app(model, store: dict[str, object], **overrides: object) -> TestClient:
    settings = {"webhook_hosts": ("127.0.0.1",), "webhook_secret": SECRET, **store, **overrides}
    return TestClient(create_app(settings_for_tests(**settings), model=model))


def submit(client: TestClient, headers: dict[str, str], **fields: str) -> dict:
    response = client.post(
        "/simulate", files=frames(), data={"trajectory": TRAJECTORY, **fields}, headers=headers
    )
    assert response.status_code == 202, response.text
    return response.json()


def run_job(app, job_id: str, steps: int = 0, pause_s: float = 0.0) -> bytes:
    """Play the worker on the app's queue: claim, report ``steps`` steps ``pause_s`` apart, complete."""
    queue = app.state.simulation.queue
    (lease,) = queue.claim("test-worker", "cpu", 1)
    assert lease.job_id == job_id
    for step in range(1, steps + 1):
        time.sleep(pause_s)
        queue.report_progress([lease], step, steps)
    time.sleep(pause_s)
    video = encode_mp4(np.full((9, 64, 128, 3), 90, np.uint8), fps=lease.spec.fps)
    assert queue.complete(lease, video)
    return video


def wait_for(client: TestClient, url: str, headers: dict[str, str], done, timeout_s: float = 15.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        job = client.get(url, headers=headers).json()
        if done(job) or time.monotonic() > deadline:
            return job
        time.sleep(0.1)


# --- webhooks -------------------------------------------------------------------------------------


def test_a_signed_webhook_is_posted_once_the_job_succeeds(model, store, receiver: Receiver) -> None:
    with webhook_app(model, store) as client:
        url = f"{receiver.url}/hooks/acme?source=worlddrive"
        job = submit(client, A, webhook=url)
        assert job["webhook"] == {"url": url, "status": "pending", "attempts": 0, "error": None}
        time.sleep(1.0)
        assert receiver.deliveries.empty()  # queued: nothing to announce yet
        run_job(client.app, job["id"])
        delivery = receiver.next()
        secret = client.get("/webhooks/secret", headers=A).json()
        other_secret = client.get("/webhooks/secret", headers=B).json()["secret"]
        done = wait_for(client, job["urls"]["self"], A, lambda j: j["webhook"]["status"] != "pending")
    assert delivery.path == "/hooks/acme?source=worlddrive"
    headers = {name.lower(): value for name, value in delivery.headers.items()}
    assert headers["content-type"] == "application/json"
    assert headers["x-worlddrive-event"] == "simulation.succeeded"
    assert headers["x-worlddrive-delivery"] == f"{job['id']}.succeeded"
    timestamp, signature = headers["x-worlddrive-timestamp"], headers["x-worlddrive-signature"]
    assert secret["signature_header"] == "X-WorldDrive-Signature" and secret["secret"].startswith("whsec_")
    assert verify(secret["secret"], timestamp, delivery.body, signature)
    assert not verify(other_secret, timestamp, delivery.body, signature)  # globex cannot forge acme's
    assert not verify(secret["secret"], timestamp, delivery.body + b" ", signature)
    assert not verify(secret["secret"], timestamp, delivery.body, signature, now=int(timestamp) + 600)
    event = json.loads(delivery.body)
    assert event["type"] == "simulation.succeeded" and event["id"] == f"{job['id']}.succeeded"
    assert event["data"]["id"] == job["id"] and event["data"]["status"] == "succeeded"
    assert event["data"]["video"]["frames"] == 9
    assert done["webhook"] == {**job["webhook"], "status": "delivered", "attempts": 1}
    assert receiver.deliveries.empty()  # delivered once


def test_a_failing_receiver_is_retried_with_backoff_until_it_answers(
    model, store, receiver: Receiver
) -> None:
    receiver.statuses = [500, 503]
    with webhook_app(model, store) as client:
        job = submit(client, B, webhook=f"{receiver.url}/hook")
        client.post(job["urls"]["cancel"], headers=B)  # canceled while queued: terminal at once
        tries = [receiver.next() for _ in range(3)]
        done = wait_for(client, job["urls"]["self"], B, lambda j: j["webhook"]["status"] != "pending")
        metrics = client.get("/metrics", headers=B).text
    assert {t.headers["X-WorldDrive-Delivery"] for t in tries} == {f"{job['id']}.canceled"}  # one event
    assert all(json.loads(t.body)["type"] == "simulation.canceled" for t in tries)
    gaps = [later.at - earlier.at for earlier, later in zip(tries, tries[1:], strict=False)]
    assert gaps[0] >= 0.9 and gaps[1] >= 1.9, gaps  # 1 s, then 2 s
    assert done["webhook"]["status"] == "delivered" and done["webhook"]["attempts"] == 3
    assert done["webhook"]["error"] is None
    assert 'webhook_deliveries_total{result="retry"} 2.0' in metrics
    assert 'webhook_deliveries_total{result="delivered"} 1.0' in metrics


def test_a_webhook_gives_up_after_the_last_attempt(model, store, receiver: Receiver) -> None:
    receiver.statuses = [500] * 10
    with webhook_app(model, store, webhook_max_attempts=2) as client:
        job = submit(client, A, webhook=f"{receiver.url}/hook")
        run_job(client.app, job["id"])
        receiver.next(), receiver.next()
        done = wait_for(client, job["urls"]["self"], A, lambda j: j["webhook"]["status"] != "pending")
        time.sleep(1.5)
    assert done["webhook"] == {
        "url": f"{receiver.url}/hook",
        "status": "failed",
        "attempts": 2,
        "error": "HTTP 500",
    }
    assert receiver.deliveries.empty()


@pytest.mark.parametrize(
    ("url", "reason"),
    [
        ("ftp://127.0.0.1/hook", "http:// or https://"),
        ("http://evil.example/hook", "not in WORLDDRIVE_WEBHOOK_HOSTS"),
        ("http://169.254.169.254/latest/meta-data", "not in WORLDDRIVE_WEBHOOK_HOSTS"),
        ("http://user:pw@127.0.0.1/hook", "credentials"),
        ("not a url", "http:// or https://"),
        ("http://127.0.0.1:99999/hook", "not a valid URL"),
        ("http://127.0.0.1/" + "x" * 2100, "at most 2048"),
    ],
)
def test_webhook_urls_outside_the_allow_list_are_422(model, store, url: str, reason: str) -> None:
    with webhook_app(model, store) as client:
        response = client.post(
            "/simulate", files=frames(), data={"trajectory": TRAJECTORY, "webhook": url}, headers=A
        )
        assert response.status_code == 422, response.text
        assert response.json()["error"]["field"] == "webhook" and reason in response.json()["error"]["reason"]
        assert client.get("/simulate", headers=A).json()["data"] == []  # nothing was queued


def test_webhooks_are_off_by_default(model, store, receiver: Receiver) -> None:
    with TestClient(create_app(settings_for_tests(**store), model=model)) as client:
        response = client.post(
            "/simulate",
            files=frames(),
            data={"trajectory": TRAJECTORY, "webhook": f"{receiver.url}/h"},
            headers=A,
        )
        assert response.status_code == 422 and "webhooks are off" in response.json()["error"]["reason"]
        secret = client.get("/webhooks/secret", headers=A)
        assert secret.status_code == 404 and secret.json()["error"]["code"] == "webhooks_off"
        assert submit(client, A)["webhook"] is None


def test_webhook_hosts_need_a_secret() -> None:
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="WORLDDRIVE_WEBHOOK_SECRET"):
        settings_for_tests(webhook_hosts=("hooks.example.com",))
    with pytest.raises(ValidationError, match="WORLDDRIVE_WEBHOOK_SECRET"):
        settings_for_tests(webhook_hosts=("hooks.example.com",), webhook_secret="short")


# --- Server-Sent Events ---------------------------------------------------------------------------


def read_events(response: httpx.Response) -> Iterator[tuple[str, dict]]:
    """(event, data) of a text/event-stream, as they arrive."""
    kind, data = "message", []
    for line in response.iter_lines():
        if line.startswith(":"):
            continue
        if not line:
            if data:
                yield kind, json.loads("\n".join(data))
            kind, data = "message", []
        elif line.startswith("event: "):
            kind = line.removeprefix("event: ")
        elif line.startswith("data: "):
            data.append(line.removeprefix("data: "))


@pytest.fixture
def served(model, store) -> Iterator[tuple[str, object]]:
    """A live server (real HTTP) and its app."""
    app = create_app(settings_for_tests(**store), model=model)
    with live_server(app) as base:
        yield base, app


def test_events_follow_a_job_from_queued_to_succeeded(served) -> None:
    base, app = served
    with httpx.Client(base_url=base, timeout=30) as client:
        job = client.post("/simulate", files=frames(), data={"trajectory": TRAJECTORY}, headers=A).json()
        events = []
        with client.stream("GET", job["urls"]["events"], headers=A) as response:
            assert response.status_code == 200
            assert response.headers["content-type"].startswith("text/event-stream")
            assert response.headers["cache-control"] == "no-cache"
            worker = None
            for kind, data in read_events(response):
                events.append((kind, data["status"], data["progress"]["step"]))
                if worker is None:  # the first event is there: now let the job run
                    worker = threading.Thread(target=run_job, args=(app, job["id"], 3, 0.4))
                    worker.start()
            worker.join()
    assert events[0] == ("status", "queued", 0)
    assert ("status", "running", 0) in events
    steps = [step for kind, status, step in events if kind == "progress"]
    assert steps == sorted(steps) and {1, 2, 3} <= set(steps), events
    assert events[-1] == ("status", "succeeded", 3)  # and then the stream ended


def test_events_of_a_finished_job_are_one_event(served) -> None:
    base, app = served
    with httpx.Client(base_url=base, timeout=30) as client:
        job = client.post("/simulate", files=frames(), data={"trajectory": TRAJECTORY}, headers=B).json()
        assert client.post(job["urls"]["cancel"], headers=B).status_code == 202
        with client.stream("GET", job["urls"]["events"], headers=B) as response:
            events = list(read_events(response))
    assert [(kind, data["status"]) for kind, data in events] == [("status", "canceled")]


def test_events_of_another_tenants_job_are_404(served) -> None:
    base, _ = served
    with httpx.Client(base_url=base, timeout=30) as client:
        job = client.post("/simulate", files=frames(), data={"trajectory": TRAJECTORY}, headers=A).json()
        for headers, path in ((B, job["urls"]["events"]), (A, "/simulate/sim_unknown/events")):
            response = client.get(path, headers=headers)
            assert response.status_code == 404 and response.json()["error"]["code"] == "not_found"
        assert client.get(job["urls"]["events"]).status_code == 401


def test_a_cancel_ends_the_stream(served) -> None:
    base, app = served
    with httpx.Client(base_url=base, timeout=30) as client:
        job = client.post("/simulate", files=frames(), data={"trajectory": TRAJECTORY}, headers=A).json()
        queue = app.state.simulation.queue
        (lease,) = queue.claim("test-worker", "cpu", 1)
        kinds = []
        with client.stream("GET", job["urls"]["events"], headers=A) as response:
            for kind, data in read_events(response):
                kinds.append((kind, data["status"], data["cancel_requested"]))
                if len(kinds) == 1:
                    assert client.post(job["urls"]["cancel"], headers=A).status_code == 202
                elif data["cancel_requested"] and data["status"] == "running":
                    assert queue.report_progress([lease], 1, 10) == {job["id"]}
                    assert queue.mark_canceled(lease)
    assert kinds[0] == ("status", "running", False)
    assert ("progress", "running", True) in kinds and kinds[-1] == ("status", "canceled", True)
