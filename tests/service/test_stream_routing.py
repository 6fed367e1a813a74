"""The shipped nginx config (deploy/nginx/worlddrive-streams.conf) in front of two live replicas:
every request of a stream reaches the replica that holds it, and streams spread over both."""

from __future__ import annotations

import contextlib
import json
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from service_testkit import EGO, image_bytes, settings_for_tests

from service.app import create_app
from tests.live_server import free_port, live_server

CONFIG = Path(__file__).parents[2] / "deploy" / "nginx" / "worlddrive-streams.conf"
NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
pytestmark = pytest.mark.skipif(NGINX is None, reason="nginx is not installed")


@contextlib.contextmanager
def nginx(upstreams: list[str], workdir: Path) -> Iterator[str]:
    """nginx running the shipped config with ``upstreams`` (host:port) instead of ``api:8000``."""
    port = free_port()
    site = CONFIG.read_text()
    assert "    server api:8000;\n" in site and "listen 8000;" in site
    servers = "".join(f"    server {upstream};\n" for upstream in upstreams)
    site = site.replace("    server api:8000;\n", servers)
    site = site.replace("listen 8000;", f"listen 127.0.0.1:{port};")
    (workdir / "site.conf").write_text(site)
    (workdir / "nginx.conf").write_text(
        f"daemon off;\nworker_processes 1;\npid {workdir}/nginx.pid;\nerror_log {workdir}/error.log;\n"
        "events { worker_connections 256; }\n"
        f"http {{\n  access_log off;\n  client_body_temp_path {workdir}/body;\n"
        f"  proxy_temp_path {workdir}/proxy;\n  include {workdir}/site.conf;\n}}\n"
    )
    process = subprocess.Popen([str(NGINX), "-p", str(workdir), "-c", str(workdir / "nginx.conf")])
    base = f"http://127.0.0.1:{port}"
    try:
        for _ in range(100):
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                    break
            time.sleep(0.05)
        yield base
    finally:
        process.terminate()
        process.wait(timeout=10)


def tick(client: httpx.Client, stream_id: str, timestamp: float) -> httpx.Response:
    files = {"frame": ("f.jpg", image_bytes(int(2 * timestamp)), "image/jpeg")}
    data = {"ego_status": json.dumps(EGO), "timestamp": str(timestamp), "k": "1"}
    return client.post(f"/streams/{stream_id}/plan", files=files, data=data)


def test_every_request_of_a_stream_reaches_the_replica_that_holds_it(model, tmp_path) -> None:
    settings = [settings_for_tests(data_dir=tmp_path / f"r{i}", warmup=False) for i in range(2)]
    apps = [create_app(s, model=model) for s in settings]
    with live_server(apps[0]) as first, live_server(apps[1]) as second:
        replicas = [first.removeprefix("http://"), second.removeprefix("http://")]
        with nginx(replicas, tmp_path) as base, httpx.Client(base_url=base, timeout=60) as client:
            streams = []
            for i in range(12):  # half named by the client (header), half made up by the proxy
                headers = {"X-Stream-Id": f"vehicle-{i}"} if i % 2 else {}
                response = client.post("/streams", json={"width": 160, "height": 90}, headers=headers)
                assert response.status_code == 201, response.text
                streams.append(response.json()["id"])
            for index, stream_id in enumerate(streams):
                for step in range(4):
                    assert tick(client, stream_id, 0.5 * step).status_code == (200 if step == 3 else 409)
                if index < 6:
                    assert client.get(f"/streams/{stream_id}").json()["ticks"] == 4
                    assert client.delete(f"/streams/{stream_id}").status_code == 204
            in_body = client.post("/streams", json={"width": 160, "height": 90, "id": "body-only"})
            assert in_body.status_code == 422 and in_body.json()["error"]["field"] == "id"
    held = [len(app.state.streams.store) for app in apps]
    assert sum(held) == 6 and min(held) >= 1, held  # both replicas hold streams
