"""``/simulate`` end to end with the embedded worker: `worlddrive serve`'s app starts a real
`worlddrive worker` child process on the first job, which runs the real CPU-preset model."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient
from service_testkit import image_bytes, settings_for_tests

from service.app import create_app
from tools.testkit import delete_prefix, redis_test_url, unique_prefix
from worker.video import decode_mp4

TRAJECTORY = json.dumps([[1.5 * (i + 1), 0.0, 0.0] for i in range(8)])


@pytest.fixture(params=["sqlite", "redis"])
def client(request: pytest.FixtureRequest, model, tmp_path) -> Iterator[TestClient]:
    overrides: dict[str, object] = {"data_dir": tmp_path, "simulation_worker": "process", "warmup": False}
    prefix = unique_prefix()
    if request.param == "redis":
        overrides.update(queue_url=redis_test_url(), queue_key_prefix=prefix)
    with TestClient(create_app(settings_for_tests(**overrides), model=model)) as test_client:
        yield test_client
    if request.param == "redis":
        delete_prefix(overrides["queue_url"], prefix)


def wait_for(client: TestClient, job_id: str, statuses: set[str], timeout_s: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = client.get(f"/simulate/{job_id}").json()
        if job["status"] in statuses:
            return job
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} still {job['status']} after {timeout_s} s")


def post(client: TestClient, **fields: str) -> dict:
    files = [("frames", (f"f{i}.jpg", image_bytes(i), "image/jpeg")) for i in range(4)]
    response = client.post("/simulate", files=files, data={"trajectory": TRAJECTORY, **fields})
    assert response.status_code == 202, response.text
    return response.json()


def test_jobs_run_in_the_embedded_worker_and_cancel_works(client: TestClient) -> None:
    jobs = [post(client, seed=str(seed)) for seed in (1, 2)]
    for job in jobs:
        done = wait_for(client, job["id"], {"succeeded", "failed"})
        assert done["status"] == "succeeded", done
        assert done["progress"]["step"] == done["progress"]["total"] == 10 and done["attempts"] == 1
        response = client.get(done["urls"]["video"])
        assert response.status_code == 200 and response.headers["content-type"] == "video/mp4"
        frames, fps, codec = decode_mp4(response.content)
        assert frames.shape == (9, 64, 128, 3) and codec == "h264" and fps == 2.0
    # A long job, canceled while it runs, stops at the next denoising step.
    long_job = post(client, steps="200")
    running = wait_for(client, long_job["id"], {"running", "succeeded"}, timeout_s=60)
    assert running["status"] == "running"
    assert client.post(long_job["urls"]["cancel"]).status_code == 202
    canceled = wait_for(client, long_job["id"], {"canceled", "succeeded"}, timeout_s=60)
    assert canceled["status"] == "canceled" and canceled["progress"]["step"] < 200
    assert client.get(long_job["urls"]["video"]).status_code == 409
    metrics = client.get("/metrics").text
    assert "sim_embedded_worker_up 1.0" in metrics
