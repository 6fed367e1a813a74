"""Over a real uvicorn server and sockets: a client that leaves is dropped before its batch launches."""

from __future__ import annotations

import re
import socket
import threading
import time

import httpx
import uvicorn
from service_testkit import form, frame_files, make_client

from tools.loadtest.loadgen import http_request


def raw_plan_request(base: str) -> bytes:
    request = httpx.Request("POST", f"{base}/plan", files=frame_files(), data=form(k=1))
    body = request.read()
    return http_request(f"{base}/plan", body, request.headers["content-type"])


def scalar(text: str, name: str) -> float:
    return float(re.search(rf"^{re.escape(name)} (\S+)$", text, re.M).group(1))


def handled(metrics: str) -> float:
    """/plan requests whose handler has started: those in flight plus those answered."""
    answered = sum(
        float(value) for value in re.findall(r"^plan_requests_total\{[^}]*\} (\S+)$", metrics, re.M)
    )
    return scalar(metrics, "plan_inflight") + answered


def test_requests_of_clients_that_left_are_not_run(model):
    app = make_client(model, max_batch_size=1, warmup=False).app
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    server = uvicorn.Server(
        uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{base}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        request = raw_plan_request(base)
        kept = socket.create_connection(("127.0.0.1", port))
        kept.sendall(request)  # runs first
        leaving = []
        for _ in range(8):  # queued behind it, one model run each
            sock = socket.create_connection(("127.0.0.1", port))
            sock.sendall(request)
            leaving.append(sock)
        # The clients leave once the server handles all nine (a request still unread when its client
        # leaves never reaches the app, and would be counted nowhere).
        handling = time.monotonic() + 30
        while handled(httpx.get(f"{base}/metrics").text) < 9 and time.monotonic() < handling:
            time.sleep(0.01)
        for sock in leaving:
            sock.close()  # the clients leave while their requests wait
        kept.settimeout(30)
        assert kept.recv(64).startswith(b"HTTP/1.1 200")
        kept.close()
        time.sleep(0.5)
        text = httpx.get(f"{base}/metrics").text
        dropped = float(re.search(r"^plan_dropped_cancelled_total (\S+)$", text, re.M).group(1))
        cancelled = float(
            re.search(r'^plan_requests_total\{outcome="cancelled"\} (\S+)$', text, re.M).group(1)
        )
        ok = float(re.search(r'^plan_requests_total\{outcome="ok"\} (\S+)$', text, re.M).group(1))
        assert dropped >= 1 and cancelled >= dropped
        assert ok + cancelled == 9  # every request either ran for a client that stayed or was dropped
    finally:
        server.should_exit = True
        thread.join(timeout=30)
