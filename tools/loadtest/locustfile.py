"""A Locust file for teams that already run Locust: the same mixed /plan + /simulate workload.

    pip install locust
    locust -f tools/loadtest/locustfile.py --host http://127.0.0.1:8000 --headless -u 20 -r 5 -t 2m

Environment: ``WORLDDRIVE_LOCUST_SCENES`` (benchmark scenes to cycle, 4), ``WORLDDRIVE_LOCUST_STEPS``
(denoising steps per job; default the server's), ``WORLDDRIVE_LOCUST_API_KEY`` (sent as a Bearer token).

Locust users are a CLOSED loop: each user waits for an answer before its next request, so when the
server slows down the offered load drops and the slow period is under-sampled (coordinated omission;
``constant_throughput`` pacing does not change that). Use it for functional soak tests and dashboards;
quote latency percentiles at a given load from ``worlddrive loadtest`` (open loop, latency from the
intended send time) instead.
"""

from __future__ import annotations

import os
import time

from locust import HttpUser, between, constant_throughput, task

from tools.loadtest.loadgen import TERMINAL_JOB_STATES as TERMINAL
from tools.loadtest.workload import benchmark_workload

_steps = os.environ.get("WORLDDRIVE_LOCUST_STEPS")
WORKLOAD = benchmark_workload(
    scenes=int(os.environ.get("WORLDDRIVE_LOCUST_SCENES", "4")),
    simulate_steps=int(_steps) if _steps else None,
)
_API_KEY = os.environ.get("WORLDDRIVE_LOCUST_API_KEY")
HEADERS = {"Authorization": f"Bearer {_API_KEY}"} if _API_KEY else {}


class Planner(HttpUser):
    """Sends ``POST /plan`` with benchmark frames, about two requests a second per user."""

    weight = 10
    wait_time = constant_throughput(2.0)

    def on_start(self) -> None:
        self.number = 0

    @task
    def plan(self) -> None:
        request = WORKLOAD.plan_request(self.number)
        self.number += 1
        with self.client.post(
            "/plan",
            data=request.body,
            headers={**HEADERS, "Content-Type": request.content_type},
            name="POST /plan",
            catch_response=True,
        ) as response:
            if response.status_code == 503:
                response.failure("503 shed (overload or deadline)")
            elif response.status_code != 200:
                response.failure(f"HTTP {response.status_code}")


class Simulator(HttpUser):
    """Submits ``POST /simulate``, polls the job until it is terminal and downloads the video."""

    weight = 1
    wait_time = between(5.0, 10.0)
    poll_interval_s = 1.0
    job_timeout_s = 600.0

    def on_start(self) -> None:
        self.number = 0

    @task
    def simulate(self) -> None:
        request = WORKLOAD.simulate_request(self.number)
        self.number += 1
        began = time.perf_counter()
        response = self.client.post(
            "/simulate", data=request.body, headers={**HEADERS, "Content-Type": request.content_type}
        )
        if response.status_code != 202:
            return
        job_id = response.json()["id"]
        status = "queued"
        while status not in TERMINAL and time.perf_counter() - began < self.job_timeout_s:
            time.sleep(self.poll_interval_s)
            poll = self.client.get(f"/simulate/{job_id}", headers=HEADERS, name="GET /simulate/{id}")
            if poll.status_code == 200:
                status = poll.json()["status"]
        elapsed_ms = 1000 * (time.perf_counter() - began)
        # The whole job as one Locust entry: its "response time" is the completion time.
        self.environment.events.request.fire(
            request_type="JOB",
            name=f"simulation {status if status in TERMINAL else 'timeout'}",
            response_time=elapsed_ms,
            response_length=0,
            exception=None if status == "succeeded" else RuntimeError(status),
            context={},
        )
        if status == "succeeded":
            self.client.get(f"/simulate/{job_id}/video", headers=HEADERS, name="GET /simulate/{id}/video")
