"""Per-vehicle streams over HTTP against the app: the lifecycle, warm-up 409s, every bad input a 4xx
naming its field, tenancy on every route, TTL and caps counted in /metrics, and a tick's plan equal
to stateless /plan's on the same four frames."""

from __future__ import annotations

import base64
import json
import re
import time
from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient
from service_testkit import EGO, frame_files, image_bytes, make_client

SIZE = (90, 160)  # the camera's (H, W): image_bytes' default
OPEN = {"width": SIZE[1], "height": SIZE[0]}
FRAME_BYTES = 64 * 128 * 3  # one frame at the cpu preset's planner resolution


def tick(
    client: TestClient,
    stream_id: str,
    timestamp: float,
    blob: bytes | None = None,
    headers: dict[str, str] | None = None,
    **fields: object,
):
    data = {"ego_status": json.dumps(EGO), "timestamp": json.dumps(timestamp)}
    data.update(
        {name: value if isinstance(value, str) else json.dumps(value) for name, value in fields.items()}
    )
    files = [
        ("frame", ("f.jpg", blob if blob is not None else image_bytes(abs(int(timestamp * 2))), "image/jpeg"))
    ]
    return client.post(f"/streams/{stream_id}/plan", files=files, data=data, headers=headers or {})


def open_stream(client: TestClient, headers: dict[str, str] | None = None, **body: object) -> dict:
    response = client.post("/streams", json={**OPEN, **body}, headers=headers or {})
    assert response.status_code == 201, response.text
    assert response.headers["Location"] == f"/streams/{response.json()['id']}"
    return response.json()


def warm(client: TestClient, stream_id: str, headers: dict[str, str] | None = None) -> None:
    for i in range(3):
        assert tick(client, stream_id, 0.5 * i, headers=headers).status_code == 409


def metric(client: TestClient, name: str, headers: dict[str, str] | None = None) -> float:
    text = client.get("/metrics", headers=headers or {}).text
    match = re.search(rf"^{re.escape(name)} (\S+)$", text, re.MULTILINE)
    assert match, name
    return float(match.group(1))


def field_of(response) -> str | None:
    return response.json()["error"]["field"]


# ----------------------------------------------------------------------------- lifecycle
def test_a_stream_warms_up_for_three_ticks_then_plans_until_it_is_deleted(client: TestClient) -> None:
    stream = open_stream(client)
    assert (stream["width"], stream["height"], stream["frames_needed"], stream["frames_held"]) == (
        160,
        90,
        4,
        0,
    )
    assert stream["id"].startswith("str_") and stream["ttl_s"] == 30.0
    for i, needed in enumerate((3, 2, 1)):
        response = tick(client, stream["id"], 0.5 * i)
        assert response.status_code == 409, response.text
        assert response.json()["error"]["code"] == "stream_warming_up"
        assert response.headers["X-Stream-Ticks-Needed"] == str(needed)
        assert f"{needed} more tick" in response.json()["error"]["reason"]
    for i in (3, 4):
        response = tick(client, stream["id"], 0.5 * i, k=3)
        assert response.status_code == 200, response.text
        body = response.json()
        assert len(body["candidates"]) == 3 and len(body["trajectory"]["poses"]) == 8
        assert body["stream"]["tick"] == i + 1 and body["stream"]["frames_held"] == 4
        assert body["stream"]["timestamps"] == [0.5 * j for j in range(i - 3, i + 1)]
        assert {"decode", "queue_wait", "model", "server_total"} <= set(body["timing_ms"])
    state = client.get(f"/streams/{stream['id']}").json()
    assert (state["ticks"], state["frames_held"], state["newest_timestamp"]) == (5, 4, 2.0)
    assert client.delete(f"/streams/{stream['id']}").status_code == 204
    for gone in (
        tick(client, stream["id"], 9.0),
        client.get(f"/streams/{stream['id']}"),
        client.delete(f"/streams/{stream['id']}"),
    ):
        assert gone.status_code == 404 and field_of(gone) == "id"


def test_a_tick_plans_exactly_as_stateless_plan_on_the_same_four_frames(client: TestClient) -> None:
    blobs = [image_bytes(10 + i) for i in range(4)]
    stream = open_stream(client, id="vehicle-equal")
    for i, blob in enumerate(blobs[:3]):
        assert tick(client, stream["id"], 0.5 * i, blob).status_code == 409
    streamed = tick(client, stream["id"], 1.5, blobs[3], k=5)
    stateless = client.post("/plan", files=frame_files(blobs), data={"ego_status": json.dumps(EGO), "k": "5"})
    assert streamed.status_code == stateless.status_code == 200
    assert streamed.json()["candidates"] == stateless.json()["candidates"]
    assert streamed.json()["selected"] == stateless.json()["selected"]


def test_the_json_variant_and_a_client_id_given_in_the_header(client: TestClient) -> None:
    response = client.post("/streams", json=OPEN, headers={"X-Stream-Id": "veh.json:1"})
    assert response.status_code == 201 and response.json()["id"] == "veh.json:1"
    for i in range(4):
        frame = base64.b64encode(image_bytes(i)).decode()
        body = {"frame": frame, "ego_status": EGO, "timestamp": 0.5 * i, "k": 2}
        answer = client.post("/streams/veh.json:1/plan", json=body)
        assert answer.status_code == (409 if i < 3 else 200), answer.text
    assert len(answer.json()["candidates"]) == 2
    taken = client.post("/streams", json={**OPEN, "id": "veh.json:1"})
    assert taken.status_code == 409 and taken.json()["error"]["code"] == "stream_exists"
    mismatch = client.post("/streams", json={**OPEN, "id": "a"}, headers={"X-Stream-Id": "b"})
    assert mismatch.status_code == 422 and field_of(mismatch) == "id"
    client.delete("/streams/veh.json:1")


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"width": 0, "height": 90}, "width"),
        ({"width": 160, "height": 90.5}, "height"),
        ({"width": 160}, "height"),
        ({"width": 160, "height": 90, "id": "no spaces"}, "id"),
        ({"width": 160, "height": 90, "colour": "red"}, "colour"),
        ({"width": 4000, "height": 4000}, "width"),  # over max_image_pixels (1000 x 1000 in tests)
    ],
)
def test_a_bad_create_is_a_422_naming_the_field(client: TestClient, body: dict, field: str) -> None:
    response = client.post("/streams", json=body)
    assert response.status_code == 422 and field_of(response) == field, response.text


def test_every_bad_tick_is_a_4xx_naming_the_field(client: TestClient) -> None:
    stream_id = open_stream(client)["id"]
    url = f"/streams/{stream_id}/plan"
    ego = {"ego_status": json.dumps(EGO), "timestamp": "1.0"}
    one = [("frame", ("f.jpg", image_bytes(0), "image/jpeg"))]
    cases = {
        "missing frame": client.post(url, files=[("other", ("x", b"x", "image/jpeg"))], data=ego),
        "no frame at all": client.post(
            url,
            content=b'--b\r\nContent-Disposition: form-data; name="timestamp"\r\n\r\n1.0\r\n--b--\r\n',
            headers={"Content-Type": "multipart/form-data; boundary=b"},
        ),
        "two frames": client.post(url, files=one * 2, data=ego),
        "frames, not frame": client.post(url, files=frame_files(), data=ego),
        "not an image": client.post(url, files=[("frame", ("f.jpg", b"GIF89a....", "image/jpeg"))], data=ego),
        "size mismatch": client.post(
            url, files=[("frame", ("f.jpg", image_bytes(0, (90, 161)), "image/jpeg"))], data=ego
        ),
        "no timestamp": client.post(url, files=one, data={"ego_status": json.dumps(EGO)}),
        "text timestamp": client.post(url, files=one, data={**ego, "timestamp": "soon"}),
        "bad ego": client.post(url, files=one, data={**ego, "ego_status": "{}"}),
        "bad k": client.post(url, files=one, data={**ego, "k": "99"}),
    }
    expected = {
        "missing frame": "other",
        "no frame at all": "ego_status",  # the fields are checked first, then the frame
        "two frames": "frame",
        "frames, not frame": "frames",
        "not an image": "frame",
        "size mismatch": "frame",
        "no timestamp": "timestamp",
        "text timestamp": "timestamp",
        "bad ego": "ego_status.velocity",
        "bad k": "k",
    }
    for name, response in cases.items():
        assert response.status_code in (400, 422), (name, response.text)
        if response.status_code == 422:
            assert field_of(response) == expected[name], (name, response.text)
    assert "161x90" in cases["size mismatch"].json()["error"]["reason"]
    assert client.get(f"/streams/{stream_id}").json()["frames_held"] == 0  # none of them was kept
    assert client.post(url, content=b"x", headers={"Content-Type": "text/plain"}).status_code == 415
    json_nan = client.post(
        url,
        content=b'{"frame": "AAAA", "ego_status": {}, "timestamp": NaN}',
        headers={"Content-Type": "application/json"},
    )
    assert json_nan.status_code == 422


def test_a_timestamp_not_after_the_previous_is_a_422_naming_timestamp(client: TestClient) -> None:
    stream_id = open_stream(client)["id"]
    assert tick(client, stream_id, 5.0).status_code == 409
    for stamp in (5.0, 4.5, -1.0):
        response = tick(client, stream_id, stamp)
        assert response.status_code == 422 and field_of(response) == "timestamp", response.text
    assert client.get(f"/streams/{stream_id}").json()["frames_held"] == 1
    assert tick(client, stream_id, 5.5).status_code == 409  # the stream goes on


def test_an_unknown_stream_is_a_404_on_every_route(client: TestClient) -> None:
    for response in (
        tick(client, "nope", 0.0),
        client.get("/streams/nope"),
        client.delete("/streams/nope"),
    ):
        assert response.status_code == 404 and response.json()["error"]["code"] == "not_found"


def test_a_tick_refused_by_admission_keeps_its_frame_so_the_history_has_no_hole(client: TestClient) -> None:
    stream_id = open_stream(client)["id"]
    impossible = {"X-Deadline-Ms": "5e-324"}
    assert tick(client, stream_id, 0.0, headers=impossible).status_code == 409  # warming up says more
    for i in (1, 2):
        assert tick(client, stream_id, 0.5 * i).status_code == 409
    response = tick(client, stream_id, 1.5, headers=impossible)
    assert response.status_code == 503 and response.headers["Retry-After"]
    assert response.json()["error"]["code"] == "deadline_unmeetable"
    assert client.get(f"/streams/{stream_id}").json()["frames_held"] == 4
    assert tick(client, stream_id, 2.0).json()["stream"]["timestamps"] == [0.5, 1.0, 1.5, 2.0]


# ----------------------------------------------------------------------------- tenancy, limits, caps
KEYS = ("acme:acme-key-000001", "globex:globex-key-00001")
A, B = ({"Authorization": f"Bearer {key.split(':')[1]}"} for key in KEYS)


@pytest.fixture(scope="module")
def keyed(model) -> Iterator[TestClient]:
    with make_client(model, api_keys=KEYS, warmup=False, tenant_plan_rate=1000.0) as test_client:
        yield test_client


def test_another_tenants_stream_is_a_404_on_every_route(keyed: TestClient) -> None:
    stream_id = open_stream(keyed, A, id="shared-name")["id"]
    warm(keyed, stream_id, A)
    unknown = keyed.get("/streams/never-made", headers=B).json()["error"]
    for response in (
        tick(keyed, stream_id, 1.5, headers=B),
        keyed.get(f"/streams/{stream_id}", headers=B),
        keyed.delete(f"/streams/{stream_id}", headers=B),
    ):
        assert response.status_code == 404, response.text
        error = response.json()["error"]
        assert (error["code"], error["field"]) == (unknown["code"], unknown["field"])
    assert keyed.post("/streams", json=OPEN).status_code == 401  # no key
    # The same id is free for the other tenant, and neither sees the other's frames.
    assert open_stream(keyed, B, id="shared-name")["frames_held"] == 0
    assert keyed.get(f"/streams/{stream_id}", headers=A).json()["frames_held"] == 3
    assert tick(keyed, stream_id, 1.5, headers=A).status_code == 200
    assert tick(keyed, stream_id, 0.0, headers=B).status_code == 409  # B's own stream warms up
    assert keyed.delete(f"/streams/{stream_id}", headers=A).status_code == 204
    assert keyed.get(f"/streams/{stream_id}", headers=B).status_code == 200  # B's is untouched


def test_ticks_share_the_tenants_plan_rate(model) -> None:
    with make_client(model, warmup=False, tenant_plan_rate=0.01, tenant_plan_burst=2) as limited:
        stream_id = open_stream(limited)["id"]
        assert tick(limited, stream_id, 0.0).status_code == 409
        assert (
            limited.post("/plan", files=frame_files(), data={"ego_status": json.dumps(EGO)}).status_code
            == 200
        )
        response = tick(limited, stream_id, 0.5)
        assert response.status_code == 429 and response.headers["Retry-After"]


def test_an_idle_stream_expires_and_is_counted(model) -> None:
    with make_client(model, warmup=False, stream_ttl_s=0.3) as short:
        stream_id = open_stream(short)["id"]
        assert tick(short, stream_id, 0.0).status_code == 409
        time.sleep(0.4)
        assert tick(short, stream_id, 0.5).status_code == 404
        assert short.get(f"/streams/{stream_id}").status_code == 404
        assert metric(short, 'stream_evictions_total{reason="expired"}') == 1
        assert metric(short, "stream_active") == 0 and metric(short, "stream_bytes_held") == 0


def test_the_stream_and_byte_caps_evict_the_least_recently_used(model) -> None:
    with make_client(model, warmup=False, stream_max_streams=2, stream_max_bytes=2 * FRAME_BYTES) as capped:
        first, second = open_stream(capped)["id"], open_stream(capped)["id"]
        assert tick(capped, first, 0.0).status_code == 409
        assert tick(capped, second, 0.0).status_code == 409
        assert metric(capped, "stream_bytes_held") == 2 * FRAME_BYTES
        third = open_stream(capped)["id"]  # over 2 streams: the least recently used (first) goes
        assert capped.get(f"/streams/{first}").status_code == 404
        assert tick(capped, third, 0.0).status_code == 409
        assert tick(capped, third, 0.5).status_code == 409  # over the bytes: second goes
        assert capped.get(f"/streams/{second}").status_code == 404
        assert metric(capped, 'stream_evictions_total{reason="stream_cap"}') == 1
        assert metric(capped, 'stream_evictions_total{reason="bytes_cap"}') == 1
        assert metric(capped, "stream_active") == 1 and metric(capped, "stream_bytes_held") == 2 * FRAME_BYTES
        assert metric(capped, 'stream_ticks_total{outcome="warming_up"}') == 4
        assert metric(capped, 'stream_ticks_total{outcome="not_found"}') == 0
        assert metric(capped, "stream_created_total") == 3


def test_the_openapi_document_has_the_stream_routes(client: TestClient) -> None:
    schema = client.get("/openapi.json").json()
    paths = schema["paths"]
    assert set(paths["/streams/{stream_id}"]) == {"get", "delete"}
    assert "post" in paths["/streams"] and "post" in paths["/streams/{stream_id}/plan"]
    tick_body = paths["/streams/{stream_id}/plan"]["post"]["requestBody"]["content"]
    form = tick_body["multipart/form-data"]["schema"]
    assert form["required"] == ["frame", "ego_status", "timestamp"]
    assert form["properties"]["frame"]["format"] == "binary"
    assert {"StreamCreate", "StreamTickRequest", "StreamPlanResponse"} <= set(schema["components"]["schemas"])
    responses = paths["/streams/{stream_id}/plan"]["post"]["responses"]
    assert {"200", "404", "409", "422", "429", "503"} <= set(responses)
