"""Tenants over HTTP, on both queue backends: every probe of one tenant at another's jobs answers 404
(or a fresh job of the prober's own), keys rotate, limits answer 429, keys never reach the log."""

from __future__ import annotations

import json
import logging
import re
import time
from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_testkit import frame_files, image_bytes, settings_for_tests

from service.app import create_app
from tools.testkit import delete_prefix, redis_test_url, unique_prefix
from worker.video import encode_mp4

TRAJECTORY = json.dumps([[2.0 * (i + 1), 0.0, 0.0] for i in range(8)])
ACME_KEYS = ("acme-key-000001", "acme-key-rotated")  # two keys of one tenant: a rotation
GLOBEX_KEY = "globex-key-00001"
BARE_KEY = "a-bare-key-000001"
KEYS = (f"acme:{ACME_KEYS[0]}", f"acme:{ACME_KEYS[1]}", f"globex:{GLOBEX_KEY}", BARE_KEY)


def auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


A, A2, B = auth(ACME_KEYS[0]), auth(ACME_KEYS[1]), auth(GLOBEX_KEY)


def frames() -> list[tuple[str, tuple[str, bytes, str]]]:
    return [("frames", (f"f{i}.png", image_bytes(i, fmt="PNG"), "image/png")) for i in range(4)]


@pytest.fixture(params=["sqlite", "redis"])
def store(request: pytest.FixtureRequest, tmp_path) -> Iterator[dict[str, object]]:
    """Settings overrides selecting the backend; a fresh store per test."""
    overrides: dict[str, object] = {"data_dir": tmp_path, "simulation_worker": "off", "warmup": False}
    if request.param == "redis":
        url, prefix = redis_test_url(), unique_prefix(hash_tag=True)
        overrides.update(queue_url=url, queue_key_prefix=prefix)
        yield overrides
        delete_prefix(url, prefix)
    else:
        yield overrides


def start(model, store: dict[str, object], **overrides: object) -> TestClient:
    return TestClient(create_app(settings_for_tests(**{"api_keys": KEYS, **store, **overrides}), model=model))


@pytest.fixture
def client(model, store) -> Iterator[TestClient]:
    with start(model, store) as test_client:
        yield test_client


def submit(client: TestClient, headers: dict[str, str], **fields: str) -> dict:
    response = client.post(
        "/simulate", files=frames(), data={"trajectory": TRAJECTORY, **fields}, headers=headers
    )
    assert response.status_code == 202, response.text
    return response.json()


def finish(client: TestClient, job_id: str) -> bytes:
    """Play the worker: claim the job through the app's queue and complete it with a real MP4."""
    queue = client.app.state.simulation.queue
    (lease,) = queue.claim("test-worker", "cpu", 1)
    assert lease.job_id == job_id
    video = encode_mp4(np.full((9, 64, 128, 3), 90, np.uint8), fps=lease.spec.fps)
    assert queue.complete(lease, video)
    return video


def assert_not_found(response, job_id: str) -> None:
    """The answer to another tenant's job: a 404 word for word an unknown id's (bar the id)."""
    assert response.status_code == 404, response.text
    error = response.json()["error"]
    assert (error["code"], error["field"], error["reason"]) == (
        "not_found",
        "id",
        f"no simulation job {job_id!r}",
    )


def test_another_tenants_job_is_404_on_every_route(client: TestClient) -> None:
    job = submit(client, A)
    urls = job["urls"]
    # Queued: read, video (409 for its owner), events, cancel.
    assert client.get(urls["self"], headers=A).status_code == 200
    assert client.get(urls["video"], headers=A).status_code == 409
    for response in (
        client.get(urls["self"], headers=B),
        client.get(urls["video"], headers=B),
        client.get(urls["events"], headers=B),
        client.post(urls["cancel"], headers=B),
    ):
        assert_not_found(response, job["id"])
    assert client.get(urls["self"], headers=A).json()["status"] == "queued"  # B's cancel did nothing
    assert_not_found(client.get("/simulate/sim_unknown", headers=B), "sim_unknown")
    # Succeeded: the video is its owner's only (either of its keys).
    video = finish(client, job["id"])
    assert client.get(urls["video"], headers=A2).content == video
    assert_not_found(client.get(urls["video"], headers=B), job["id"])
    assert_not_found(client.get(urls["video"], headers={**B, "Range": "bytes=0-1"}), job["id"])
    assert_not_found(client.post(urls["cancel"], headers=B), job["id"])
    assert client.get(urls["self"], headers=A).json()["status"] == "succeeded"


def test_the_list_holds_the_callers_jobs_only(client: TestClient) -> None:
    mine = [submit(client, A)["id"], submit(client, A2, seed="1")["id"]]  # acme, with both keys
    theirs = submit(client, B)["id"]
    bare = submit(client, auth(BARE_KEY))["id"]
    listed = {name: [job["id"] for job in client.get("/simulate", headers=headers).json()["data"]]
              for name, headers in (("acme", A), ("globex", B), ("bare", auth(BARE_KEY)))}  # fmt: skip
    assert listed == {"acme": mine[::-1], "globex": [theirs], "bare": [bare]}
    page = client.get("/simulate", params={"limit": 1}, headers=A).json()
    rest = client.get("/simulate", params={"limit": 1, "cursor": page["next_cursor"]}, headers=A).json()
    assert [j["id"] for j in page["data"] + rest["data"]] == mine[::-1] and rest["next_cursor"] is None
    # Globex's cursor into acme's range still yields globex's jobs only.
    assert client.get("/simulate", params={"cursor": page["next_cursor"]}, headers=B).json()["data"] == []


def test_an_idempotency_key_replays_only_the_callers_own_job(client: TestClient) -> None:
    key = {"Idempotency-Key": "order-42"}
    first = submit(client, {**A, **key})
    replayed = client.post(
        "/simulate", files=frames(), data={"trajectory": TRAJECTORY}, headers={**A2, **key}
    )
    assert replayed.status_code == 202 and replayed.json()["id"] == first["id"]
    assert replayed.headers["idempotent-replayed"] == "true"
    probe = client.post("/simulate", files=frames(), data={"trajectory": TRAJECTORY}, headers={**B, **key})
    assert probe.status_code == 202 and probe.json()["id"] != first["id"]  # a fresh job of globex's own
    assert "idempotent-replayed" not in probe.headers
    assert client.get(first["urls"]["self"], headers=B).status_code == 404
    different = client.post("/simulate", files=frames(), data={"trajectory": TRAJECTORY, "seed": "3"},
                            headers={**B, **key})  # fmt: skip
    assert different.status_code == 422 and different.json()["error"]["field"] == "Idempotency-Key"
    assert (
        f"job {probe.json()['id']}" in different.json()["error"]["reason"]
    )  # globex's own job, never acme's


def test_without_keys_everything_is_the_anonymous_tenants(model, store) -> None:
    with start(model, store, api_keys=()) as open_client:
        job = submit(open_client, {})
        assert open_client.get(job["urls"]["self"]).status_code == 200
        assert [j["id"] for j in open_client.get("/simulate").json()["data"]] == [job["id"]]
        queue = open_client.app.state.simulation.queue
        assert queue.get(job["id"]).owner == "anonymous"
    # The same store opened with keys: the anonymous jobs are nobody's but a key named anonymous.
    with start(model, store, api_keys=(f"anonymous:{BARE_KEY}", f"acme:{ACME_KEYS[0]}")) as keyed:
        assert keyed.get(job["urls"]["self"], headers=auth(BARE_KEY)).status_code == 200
        assert keyed.get(job["urls"]["self"], headers=A).status_code == 404


def test_the_access_log_and_metrics_name_tenants_and_never_keys(model, store, caplog) -> None:
    caplog.set_level(logging.DEBUG)
    with start(model, store) as client:
        wrong = client.get("/simulate", headers=auth("not-a-key-at-all"))
        assert wrong.status_code == 401
        assert client.get("/simulate", headers=A).status_code == 200
        job = submit(client, B)
        assert client.get(job["urls"]["self"], headers=A).status_code == 404
        assert (
            client.post("/plan", files=frame_files(), data={"ego_status": "{}"}, headers=B).status_code == 422
        )
        metrics = client.get("/metrics", headers=A).text
    lines = [record.getMessage() for record in caplog.records if record.name == "worlddrive.access"]
    assert any(re.fullmatch(r"GET /simulate 401 \S+ms tenant=-", line) for line in lines), lines
    assert any(re.fullmatch(r"GET /simulate 200 \S+ms tenant=acme", line) for line in lines), lines
    assert any(re.fullmatch(rf"GET /simulate/{job['id']} 404 \S+ms tenant=acme", line) for line in lines)
    assert any(re.fullmatch(r"POST /simulate 202 \S+ms tenant=globex", line) for line in lines)
    for secret in (*ACME_KEYS, GLOBEX_KEY, BARE_KEY, "not-a-key-at-all"):
        assert secret not in caplog.text
        assert secret not in metrics
    assert 'tenant_requests_total{route="GET /simulate",status="200",tenant="acme"} 1.0' in metrics
    assert (
        'tenant_requests_total{route="other",status="401",tenant="-"} 1.0' in metrics
    )  # refused before routing
    assert 'tenant_requests_total{route="POST /plan",status="422",tenant="globex"} 1.0' in metrics
    assert 'route="GET /simulate/{job_id}",status="404",tenant="acme"' in metrics


def test_unmatched_paths_do_not_grow_the_metric(client: TestClient) -> None:
    for path in ("/nowhere", "/simulate/a/b/c", "/../etc"):
        client.get(path, headers=A)
    client.request("BREW", "/simulate", headers=A)
    metrics = client.get("/metrics", headers=A).text
    routes = set(re.findall(r'tenant_requests_total\{route="([^"]+)"', metrics))
    assert routes == {"other"}, routes  # (this GET /metrics is counted once answered)


def test_the_per_tenant_queued_gauge(model, store) -> None:
    with start(model, store) as client:
        submit(client, A)
        submit(client, A, seed="1")
        submit(client, B)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:  # the component refreshes it every second
            metrics = client.get("/metrics", headers=A).text
            if 'sim_tenant_queued_jobs{tenant="acme"} 2.0' in metrics:
                break
            time.sleep(0.2)
        assert 'sim_tenant_queued_jobs{tenant="acme"} 2.0' in metrics
        assert 'sim_tenant_queued_jobs{tenant="globex"} 1.0' in metrics
        assert re.search(r'sim_tenant_queued_jobs\{tenant="key-[0-9a-f]{12}"\} 0\.0', metrics)
        assert 'tenant="anonymous"' not in metrics  # not a tenant of this configuration


# --- limits ---------------------------------------------------------------------------------------


def assert_429(response, code: str) -> None:
    assert response.status_code == 429, response.text
    assert int(response.headers["retry-after"]) >= 1
    error = response.json()["error"]
    assert error["code"] == code and error["request_id"] == response.headers["x-request-id"]
    assert set(error) == {"code", "field", "reason", "request_id"}


def test_a_tenant_over_its_plan_rate_gets_429_and_the_others_do_not(model, store) -> None:
    form = {
        "ego_status": json.dumps({"velocity": [5, 0], "acceleration": [0, 0], "driving_command": "straight"})
    }
    with start(model, store, tenant_plan_rate=0.5, tenant_plan_burst=2) as client:
        codes = [
            client.post("/plan", files=frame_files(), data=form, headers=A).status_code for _ in range(2)
        ]
        assert codes == [200, 200]
        limited = client.post("/plan", files=frame_files(), data=form, headers=A2)  # the tenant, not the key
        assert_429(limited, "rate_limited")
        assert "per second" in limited.json()["error"]["reason"]
        assert client.post("/plan", files=frame_files(), data=form, headers=B).status_code == 200
        metrics = client.get("/metrics", headers=B).text
        assert 'tenant_limited_total{limit="plan_rate",tenant="acme"} 1.0' in metrics
        schema = client.get("/openapi.json", headers=B).json()
        assert "429" in schema["paths"]["/plan"]["post"]["responses"]
        assert "429" in schema["paths"]["/simulate"]["post"]["responses"]


def test_a_tenant_over_its_simulate_rate_gets_429(model, store) -> None:
    with start(model, store, tenant_simulate_rate=0.2, tenant_simulate_burst=1) as client:
        submit(client, A)
        assert_429(client.post("/simulate", files=frames(), data={"trajectory": TRAJECTORY}, headers=A),
                   "rate_limited")  # fmt: skip
        submit(client, B)


def test_a_tenant_at_its_queued_jobs_cap_gets_429_and_cannot_fill_the_queue(model, store) -> None:
    with start(model, store, tenant_max_queued_jobs=2) as client:
        first = submit(client, {**A, "Idempotency-Key": "k1"})
        submit(client, A, seed="1")
        full = client.post(
            "/simulate", files=frames(), data={"trajectory": TRAJECTORY, "seed": "2"}, headers=A
        )
        assert_429(full, "tenant_queue_full")
        assert "2 of this tenant's simulation jobs are waiting" in full.json()["error"]["reason"]
        replay = client.post("/simulate", files=frames(), data={"trajectory": TRAJECTORY},
                             headers={**A, "Idempotency-Key": "k1"})  # fmt: skip
        assert replay.status_code == 202 and replay.json()["id"] == first["id"]
        submit(client, B)  # others are not held up
        finish(client, first["id"])  # one of acme's jobs left the queue: room again
        submit(client, A, seed="3")
        metrics = client.get("/metrics", headers=B).text
        assert 'tenant_limited_total{limit="queued_jobs",tenant="acme"} 1.0' in metrics


# --- key formats ----------------------------------------------------------------------------------


def test_keys_from_a_file_with_hashes_comments_and_reloads(model, store, tmp_path, caplog) -> None:
    import hashlib

    from service import tenants

    keys = tmp_path / "keys.txt"
    hashed = hashlib.sha256(b"file-key-acme-01").hexdigest()
    keys.write_text(f"# operators' keys\n\nacme:sha256:{hashed}\ninitech:initech-key-001\n")
    with start(model, store, api_keys=(), api_keys_file=keys) as client:
        assert client.get("/simulate", headers=auth("file-key-acme-01")).status_code == 200
        job = submit(client, auth("initech-key-001"))
        assert client.get(job["urls"]["self"], headers=auth("file-key-acme-01")).status_code == 404
        assert client.get("/simulate", headers=A).status_code == 401  # not in the file
        # Rotate: add a key for initech, and revoke the old one, without a restart.
        keys.write_text(f"acme:sha256:{hashed}\ninitech:initech-key-002\n")
        time.sleep(tenants.RELOAD_CHECK_S + 0.1)  # the file is looked at once a second
        assert client.get(job["urls"]["self"], headers=auth("initech-key-002")).status_code == 200
        assert client.get(job["urls"]["self"], headers=auth("initech-key-001")).status_code == 401
        # A broken file is ignored, loudly; the keys in force stay.
        keys.write_text("initech:tiny-k\n")
        time.sleep(tenants.RELOAD_CHECK_S + 0.1)
        assert client.get(job["urls"]["self"], headers=auth("initech-key-002")).status_code == 200
    assert "API keys not reloaded" in caplog.text and "keys.txt line 1" in caplog.text
    assert "tiny-k" not in caplog.text


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ("acme:short", "at least 8 characters"),
        ("bad name:long-enough-key", "tenant name before ':'"),
        ("acme:sha256:abc", "64 hex digits"),
        ("sha256:" + "g" * 64, "64 hex digits"),
        ("shortkey", None),  # 8 characters: fine
        ("tiny", "at least 8 characters"),
    ],
)
def test_key_entries_are_checked_without_quoting_them(entry: str, message: str | None) -> None:
    from service.tenants import KeyConfigError, parse_entry

    if message is None:
        assert parse_entry(entry, "WORLDDRIVE_API_KEYS entry 1").tenant.startswith("key-")
        return
    with pytest.raises(KeyConfigError, match=re.escape(message)) as error:
        parse_entry(entry, "WORLDDRIVE_API_KEYS entry 1")
    assert str(error.value).startswith("WORLDDRIVE_API_KEYS entry 1: ")
    secret = entry.rpartition(":")[2]
    assert secret not in str(error.value)


def test_bare_keys_get_a_stable_keyed_name_and_one_key_cannot_serve_two_tenants() -> None:
    import hashlib

    from service.tenants import KeyConfigError, KeyRing, parse_entry

    plain, hashed = (
        parse_entry(BARE_KEY, "a"),
        parse_entry("sha256:" + hashlib.sha256(BARE_KEY.encode()).hexdigest(), "b"),
    )
    assert plain == hashed and re.fullmatch(r"key-[0-9a-f]{12}", plain.tenant)
    assert (
        BARE_KEY not in plain.tenant
        and hashlib.sha256(BARE_KEY.encode()).hexdigest()[:12] not in plain.tenant
    )
    assert parse_entry(BARE_KEY, "a", name_key=b"another secret").tenant != plain.tenant
    ring = KeyRing(
        [parse_entry(f"acme:{ACME_KEYS[0]}", "a"), parse_entry(f"acme:{ACME_KEYS[1]}", "b"), plain]
    )
    assert ring.tenants == ("acme", plain.tenant)
    assert ring.match(ACME_KEYS[1]).name == "acme" and ring.match("acme") is None and ring.match("") is None
    with pytest.raises(KeyConfigError, match="two tenants"):
        KeyRing([parse_entry(f"acme:{GLOBEX_KEY}", "a"), parse_entry(f"globex:{GLOBEX_KEY}", "b")])


def test_a_bad_key_stops_the_start_saying_where(model, store) -> None:
    from service.tenants import KeyConfigError

    with pytest.raises(KeyConfigError, match="WORLDDRIVE_API_KEYS entry 2"):
        create_app(
            settings_for_tests(**store, api_keys=(f"acme:{ACME_KEYS[0]}", "acme:sha256:00")), model=model
        )


def test_named_keys_from_the_environment(monkeypatch) -> None:
    from worlddrive.settings import Settings

    monkeypatch.setenv("WORLDDRIVE_API_KEYS", f" acme:{ACME_KEYS[0]} , {BARE_KEY} ,")
    settings = Settings(_env_file=None)
    assert [key.get_secret_value() for key in settings.api_keys] == [f"acme:{ACME_KEYS[0]}", BARE_KEY]
    assert ACME_KEYS[0] not in repr(settings) and ACME_KEYS[0] not in str(settings.public_view())
    assert settings.public_view()["api_keys_enabled"] is True
