"""``/simulate`` over HTTP, against both queue backends: the job API, bad input, idempotency, expiry,
restarts and an unreachable Redis. The workers here are driven through the queue (the embedded worker
is off), so states are deterministic; test_simulate_worker.py runs the real embedded worker."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_testkit import image_bytes, settings_for_tests

from service.app import create_app
from tools.testkit import delete_prefix, redis_test_url, unique_prefix
from worker.jobs import JobStatus
from worker.video import encode_mp4

TRAJECTORY = [[2.0 * (i + 1), 0.1 * i, 0.01 * i] for i in range(8)]


def frames(count: int = 4) -> list[tuple[str, tuple[str, bytes, str]]]:
    return [("frames", (f"f{i}.png", image_bytes(i, fmt="PNG"), "image/png")) for i in range(count)]


def body(**fields: object) -> dict[str, str]:
    data: dict[str, object] = {"trajectory": json.dumps(TRAJECTORY), **fields}
    return {name: value if isinstance(value, str) else json.dumps(value) for name, value in data.items()}


@pytest.fixture(params=["sqlite", "redis"])
def app_settings(request: pytest.FixtureRequest, tmp_path) -> Iterator[dict[str, object]]:
    """Settings overrides selecting the backend; a fresh store per test."""
    overrides: dict[str, object] = {"data_dir": tmp_path, "simulation_worker": "off", "warmup": False}
    if request.param == "redis":
        url, prefix = redis_test_url(), unique_prefix()
        overrides.update(queue_url=url, queue_key_prefix=prefix)
        yield overrides
        delete_prefix(url, prefix)
    else:
        yield overrides


def start(model, **overrides: object) -> TestClient:
    return TestClient(create_app(settings_for_tests(**overrides), model=model))


@pytest.fixture
def client(model, app_settings) -> Iterator[TestClient]:
    with start(model, **app_settings) as test_client:
        yield test_client


def submit(client: TestClient, headers: dict[str, str] | None = None, **fields: object) -> dict:
    response = client.post("/simulate", files=frames(), data=body(**fields), headers=headers or {})
    assert response.status_code == 202, response.text
    return response.json()


def finish_with_video(client: TestClient, job_id: str) -> bytes:
    """Play the worker: claim the job through the app's queue and complete it with a real MP4."""
    queue = client.app.state.simulation.queue
    (lease,) = queue.claim("test-worker", "cpu", 1)
    assert lease.job_id == job_id
    video = encode_mp4(np.full((9, 64, 128, 3), 90, np.uint8), fps=lease.spec.fps)
    assert queue.complete(lease, video)
    return video


def test_create_answers_202_with_location_and_the_job(client: TestClient) -> None:
    response = client.post("/simulate", files=frames(), data=body(steps=7, seed=11, fps=4))
    assert response.status_code == 202
    job = response.json()
    assert response.headers["location"] == f"/simulate/{job['id']}"
    assert job["status"] == "queued" and job["queue_position"] == 0 and job["object"] == "simulation"
    assert job["progress"] == {"step": 0, "total": 7, "fraction": 0.0}
    assert job["input"] == {"preset": "cpu", "height": 64, "width": 128, "steps": 7, "seed": 11, "fps": 4.0}
    assert job["error"] is None and job["video"] is None and job["started_at"] is None
    assert job["created_at"].endswith("Z") or "+00:00" in job["created_at"]
    assert job["urls"] == {
        "self": f"/simulate/{job['id']}",
        "video": f"/simulate/{job['id']}/video",
        "cancel": f"/simulate/{job['id']}/cancel",
        "events": f"/simulate/{job['id']}/events",
    }
    assert job["webhook"] is None
    assert client.get(job["urls"]["self"]).json() == job
    stored = client.app.state.simulation.queue.load_input(
        client.app.state.simulation.queue.claim("w", "cpu", 1)[0]
    )
    assert stored.frames.shape == (4, 64, 128, 3) and stored.frames.dtype == np.uint8
    np.testing.assert_allclose(stored.trajectory, np.array(TRAJECTORY), atol=1e-6)


def test_the_job_keeps_the_creating_requests_id(client: TestClient) -> None:
    job = submit(client, headers={"X-Request-ID": "trace-sim-1"})
    assert job["request_id"] == "trace-sim-1"
    assert client.get(job["urls"]["self"]).json()["request_id"] == "trace-sim-1"
    (lease,) = client.app.state.simulation.queue.claim("w", "cpu", 1)
    assert lease.request_id == "trace-sim-1"  # the worker's log lines name it
    generated = client.post("/simulate", files=frames(), data=body())
    assert generated.json()["request_id"] == generated.headers["X-Request-ID"]


def test_defaults_and_json_variant(client: TestClient) -> None:
    import base64

    job = submit(client)
    assert job["input"]["steps"] == 10 and job["input"]["fps"] == 2.0  # the cpu preset's default steps
    payload = {
        "frames": [base64.b64encode(image_bytes(i)).decode() for i in range(4)],
        "trajectory": TRAJECTORY,
        "steps": 3,
        "seed": 5,
    }
    response = client.post("/simulate", json=payload)
    assert response.status_code == 202, response.text
    assert response.json()["input"]["steps"] == 3 and response.json()["queue_position"] == 1


def test_idempotency_key_returns_the_same_job(client: TestClient) -> None:
    first = client.post(
        "/simulate", files=frames(), data=body(seed=1), headers={"Idempotency-Key": "abc-123"}
    )
    again = client.post(
        "/simulate", files=frames(), data=body(seed=1), headers={"Idempotency-Key": "abc-123"}
    )
    assert first.status_code == again.status_code == 202
    assert again.json()["id"] == first.json()["id"] and again.headers["idempotent-replayed"] == "true"
    other = client.post(
        "/simulate", files=frames(), data=body(seed=2), headers={"Idempotency-Key": "abc-123"}
    )
    assert other.status_code == 422 and other.json()["error"]["field"] == "Idempotency-Key"
    assert len(client.get("/simulate").json()["data"]) == 1


BAD_REQUESTS = [
    (lambda: (frames(3), body()), "frames"),
    (lambda: ([("frames", ("a.png", b"not an image", "image/png"))] + frames(3), body()), "frames[0]"),
    (lambda: (frames(), {}), "trajectory"),
    (lambda: (frames(), {"trajectory": "[[1, 2]]"}), "trajectory"),
    (lambda: (frames(), {"trajectory": "[[1, 2, 3]] * 8"}), "trajectory"),
    (lambda: (frames(), {"trajectory": json.dumps([[1, 2]] * 8)}), "trajectory"),
    (lambda: (frames(), {"trajectory": json.dumps([[1, 2, 0]] * 7 + [[1, [2], 0]])}), "trajectory"),
    (lambda: (frames(), {"trajectory": json.dumps(TRAJECTORY).replace("2.0", "NaN", 1)}), "trajectory"),
    (lambda: (frames(), {"trajectory": json.dumps([[1e4, 0, 0]] * 8)}), "trajectory"),
    (lambda: (frames(), body(steps=0)), "steps"),
    (lambda: (frames(), body(steps=10_000)), "steps"),
    (lambda: (frames(), body(steps="ten")), "steps"),
    (lambda: (frames(), body(seed=-1)), "seed"),
    (lambda: (frames(), body(fps=0)), "fps"),
    (lambda: (frames(), body(fps="fast")), "fps"),
    (lambda: (frames(), body(colour="red")), "colour"),
]


@pytest.mark.parametrize(("make", "field"), BAD_REQUESTS)
def test_bad_input_is_a_4xx_naming_the_field(client: TestClient, make, field: str) -> None:
    files, data = make()
    response = client.post("/simulate", files=files, data=data)
    assert response.status_code == 422, response.text
    assert response.json()["error"]["field"] == field


def test_bad_json_bodies_and_content_types(client: TestClient) -> None:
    response = client.post("/simulate", json={"frames": ["x"] * 4, "trajectory": TRAJECTORY})
    assert response.status_code == 422 and response.json()["error"]["field"] == "frames[0]"
    response = client.post("/simulate", json={"frames": [], "trajectory": TRAJECTORY})
    assert response.status_code == 422 and response.json()["error"]["field"] == "frames"
    response = client.post("/simulate", content=b"x", headers={"content-type": "text/plain"})
    assert response.status_code == 415
    response = client.post("/simulate", files=frames(), data=body(), headers={"Idempotency-Key": "k" * 300})
    assert response.status_code == 422 and response.json()["error"]["field"] == "Idempotency-Key"


def test_unknown_jobs_are_404(client: TestClient) -> None:
    for response in (
        client.get("/simulate/sim_nope"),
        client.get("/simulate/sim_nope/video"),
        client.post("/simulate/sim_nope/cancel"),
    ):
        assert response.status_code == 404 and response.json()["error"]["code"] == "not_found"


def test_video_is_409_until_ready_then_an_mp4(client: TestClient) -> None:
    job = submit(client)
    response = client.get(job["urls"]["video"])
    assert response.status_code == 409 and response.json()["error"]["code"] == "not_ready"
    video = finish_with_video(client, job["id"])
    done = client.get(job["urls"]["self"]).json()
    assert done["status"] == "succeeded" and done["finished_at"] and done["expires_at"]
    assert done["video"]["bytes"] == len(video) and done["video"]["frames"] == 9
    response = client.get(job["urls"]["video"])
    assert response.status_code == 200 and response.headers["content-type"] == "video/mp4"
    assert response.content == video and response.headers["accept-ranges"] == "bytes"
    assert client.post(job["urls"]["cancel"]).status_code == 409  # already finished
    # Byte ranges, as Safari asks for them before playing.
    part = client.get(job["urls"]["video"], headers={"Range": "bytes=0-1"})
    assert part.status_code == 206 and part.content == video[:2]
    assert part.headers["content-range"] == f"bytes 0-1/{len(video)}"
    tail = client.get(job["urls"]["video"], headers={"Range": "bytes=-10"})
    assert tail.status_code == 206 and tail.content == video[-10:]
    rest = client.get(job["urls"]["video"], headers={"Range": f"bytes={len(video) - 5}-"})
    assert rest.status_code == 206 and rest.content == video[-5:]
    outside = client.get(job["urls"]["video"], headers={"Range": f"bytes={len(video)}-"})
    assert outside.status_code == 416 and outside.json()["error"]["field"] == "Range"


def test_cancel_a_queued_job(client: TestClient) -> None:
    job, other = submit(client), submit(client, seed=3)
    response = client.post(job["urls"]["cancel"])
    assert response.status_code == 202 and response.json()["status"] == "canceled"
    assert client.post(job["urls"]["cancel"]).status_code == 202  # idempotent
    assert client.get(job["urls"]["video"]).status_code == 409
    assert client.get(other["urls"]["self"]).json()["queue_position"] == 0


def test_cancel_a_running_job_is_requested(client: TestClient) -> None:
    job = submit(client)
    queue = client.app.state.simulation.queue
    (lease,) = queue.claim("w", "cpu", 1)
    response = client.post(job["urls"]["cancel"])
    assert response.status_code == 202
    assert response.json()["status"] == "running" and response.json()["cancel_requested"] is True
    assert queue.report_progress([lease], 1, 10) == {job["id"]}


def test_list_paginates_newest_first(client: TestClient) -> None:
    ids = [submit(client, seed=i)["id"] for i in range(5)]
    page = client.get("/simulate", params={"limit": 2}).json()
    assert [job["id"] for job in page["data"]] == ids[:2:-1]
    page2 = client.get("/simulate", params={"limit": 2, "cursor": page["next_cursor"]}).json()
    page3 = client.get("/simulate", params={"limit": 2, "cursor": page2["next_cursor"]}).json()
    assert [job["id"] for job in page2["data"] + page3["data"]] == [ids[2], ids[1], ids[0]]
    assert page3["next_cursor"] is None
    assert client.get("/simulate", params={"limit": 0}).status_code == 422
    assert client.get("/simulate", params={"cursor": "x"}).json()["error"]["field"] == "cursor"


def test_video_is_410_after_retention(model, app_settings) -> None:
    with start(model, **app_settings, simulation_retention_s=0.5) as client:
        job = submit(client)
        finish_with_video(client, job["id"])
        assert client.get(job["urls"]["video"]).status_code == 200
        time.sleep(0.7)
        response = client.get(job["urls"]["video"])
        assert response.status_code == 410 and response.json()["error"]["code"] == "expired"
        assert client.get(job["urls"]["self"]).json()["status"] == "expired"


def test_a_restart_keeps_queued_and_finished_jobs(model, app_settings) -> None:
    with start(model, **app_settings) as client:
        finished, waiting = submit(client), submit(client, seed=1)
        video = finish_with_video(client, finished["id"])
    with start(model, **app_settings) as client:
        assert client.get(waiting["urls"]["self"]).json()["status"] == "queued"
        assert client.get(finished["urls"]["self"]).json()["status"] == "succeeded"
        assert client.get(finished["urls"]["video"]).content == video
        queue = client.app.state.simulation.queue
        assert queue.get(waiting["id"]).status is JobStatus.QUEUED


def test_unreachable_redis_is_not_ready_and_503(model, tmp_path) -> None:
    overrides = {"data_dir": tmp_path, "simulation_worker": "off", "warmup": False}
    with start(model, **overrides, queue_url="redis://127.0.0.1:1/0") as client:
        ready = client.get("/readyz")
        assert ready.status_code == 503
        component = ready.json()["components"]["simulation"]
        assert component["ready"] is False and "unreachable" in component["reason"]
        for response in (
            client.post("/simulate", files=frames(), data=body()),
            client.get("/simulate/sim_x"),
            client.get("/simulate"),
        ):
            assert response.status_code == 503, response.text
            assert response.json()["error"]["code"] == "queue_unavailable"
            assert response.headers["retry-after"]
        assert client.post("/simulate", files=frames(3), data=body()).status_code == 422  # input first


def test_metrics_and_readiness(client: TestClient) -> None:
    submit(client)
    assert client.get("/readyz").json()["components"]["simulation"] == {"ready": True, "reason": "ok"}
    text = client.get("/metrics").text
    assert "sim_jobs_submitted_total 1.0" in text and "sim_queue_up 1.0" in text


def test_a_full_queue_answers_503_with_retry_after(model, app_settings) -> None:
    with start(model, **app_settings, simulation_max_queued=2) as client:
        submit(client)
        submit(client, seed=1)
        deadline = time.monotonic() + 10
        while not client.app.state.simulation.queue_full() and time.monotonic() < deadline:
            time.sleep(0.1)  # the component refreshes its queue stats every second
        response = client.post("/simulate", files=frames(), data=body())
        assert response.status_code == 503 and response.json()["error"]["code"] == "queue_full"
        assert response.headers["retry-after"] == "30"
