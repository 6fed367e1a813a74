"""POST /plan over the real app and the real CPU-preset model: valid requests and every bad input."""

from __future__ import annotations

import base64
import json
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import pytest
from service_testkit import EGO, form, frame_files, image_bytes

from model.types import NUM_POSES, InvalidInputError
from service.plan.api import PlanInput
from service.schemas.plan import SUB_SCORE_NAMES, PlanResponse


def check_plan(body: dict, k: int) -> PlanResponse:
    plan = PlanResponse.model_validate(body)
    assert len(plan.candidates) == k
    assert 0 <= plan.selected < k
    assert plan.trajectory.poses == plan.candidates[plan.selected].poses
    rewards = [c.reward for c in plan.candidates]
    assert plan.selected == int(np.argmax(rewards))
    scores = [c.planner_score for c in plan.candidates]
    assert scores == sorted(scores, reverse=True)  # ranked by the planner
    for candidate in plan.candidates:
        assert len(candidate.poses) == NUM_POSES
        assert np.all(np.isfinite(candidate.poses))
        assert all(0.0 <= getattr(candidate.scores, name) <= 1.0 for name in SUB_SCORE_NAMES)
    assert plan.model.preset == "cpu" and plan.model.checkpoint is None
    for stage in ("decode", "queue_wait", "encoders", "planner", "rewarder", "model", "server_total"):
        assert plan.timing_ms[stage] >= 0
    assert plan.batch_size >= 1
    return plan


def test_multipart_plan(client):
    response = client.post("/plan", files=frame_files(), data=form(k=3))
    assert response.status_code == 200, response.text
    check_plan(response.json(), 3)


def test_json_plan_with_base64_frames_matches_multipart(client):
    blobs = [image_bytes(i) for i in range(4)]
    body = {"frames": [base64.b64encode(b).decode() for b in blobs], "ego_status": EGO, "k": 4}
    by_json = client.post("/plan", json=body)
    by_form = client.post("/plan", files=frame_files(blobs), data=form(k=4))
    assert by_json.status_code == 200, by_json.text
    a, b = check_plan(by_json.json(), 4), check_plan(by_form.json(), 4)
    np.testing.assert_allclose([c.poses for c in a.candidates], [c.poses for c in b.candidates], atol=1e-3)


def test_default_k_and_the_largest_k(client):
    assert len(client.post("/plan", files=frame_files(), data=form()).json()["candidates"]) == 5
    response = client.post("/plan", files=frame_files(), data=form(k=16))
    assert response.status_code == 200, response.text
    check_plan(response.json(), 16)


def test_png_and_other_sizes_are_resized(client):
    blobs = [
        image_bytes(0, (300, 200), "PNG"),
        image_bytes(1, (64, 128)),
        image_bytes(2, (720, 1280)),
        image_bytes(3, (33, 47), "PNG"),
    ]
    response = client.post("/plan", files=frame_files(blobs), data=form(k=2))
    assert response.status_code == 200, response.text
    check_plan(response.json(), 2)


def test_grayscale_and_rgba_pngs_are_accepted(client):
    gray = cv2.imencode(".png", np.full((40, 80), 128, np.uint8))[1].tobytes()
    rgba = cv2.imencode(".png", np.full((40, 80, 4), 200, np.uint8))[1].tobytes()
    response = client.post("/plan", files=frame_files([gray, rgba, gray, rgba]), data=form(k=1))
    assert response.status_code == 200, response.text


def test_the_plan_depends_on_the_input(client):
    slow = client.post("/plan", files=frame_files(), data=form(ego={**EGO, "velocity": [1.0, 0.0]}))
    fast = client.post("/plan", files=frame_files(), data=form(ego={**EGO, "velocity": [25.0, 0.0]}))
    assert slow.json()["candidates"] != fast.json()["candidates"]


def test_render_png_draws_on_the_current_frame(client):
    response = client.post("/plan?render=png", files=frame_files(), data=form(k=3))
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "image/png"
    image = cv2.imdecode(np.frombuffer(response.content, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape[1] >= 512 and image.shape[0] == round(90 * image.shape[1] / 160)
    plain = cv2.resize(
        cv2.imdecode(np.frombuffer(image_bytes(3), np.uint8), cv2.IMREAD_COLOR), image.shape[1::-1]
    )
    assert np.abs(image.astype(int) - plain.astype(int)).max() > 100  # something was drawn
    assert 0 <= int(response.headers["X-Selected-Candidate"]) < 3


def test_concurrent_requests_with_different_k(client):
    def call(k: int):
        return k, client.post("/plan", files=frame_files(), data=form(k=k))

    with ThreadPoolExecutor(6) as pool:
        results = list(pool.map(call, [1, 7, 3, 16, 2, 5]))
    for k, response in results:
        assert response.status_code == 200, response.text
        check_plan(response.json(), k)


def test_mixed_k_batch_equals_separate_runs(client):
    api = client.app.state.plan_service.api
    small = api.example_input(1, k=2)
    large = api.example_input(2, k=7)
    together = api.run_batch([small, large])
    alone_small = api.run_batch([PlanInput(small.frames, small.ego_status, 2, small.current_frame)])[0]
    alone_large = api.run_batch([large])[0]
    for batched, alone in ((together[0], alone_small), (together[1], alone_large)):
        assert batched.trajectories.shape == alone.trajectories.shape
        np.testing.assert_allclose(batched.trajectories, alone.trajectories, atol=1e-3)
        np.testing.assert_allclose(batched.rewards, alone.rewards, atol=1e-3)
        assert batched.selected == alone.selected


def test_the_models_per_row_k_selects_within_each_rows_own_candidates(model):
    """WorldDrive.plan with one k per row: each row's candidates and selection equal a run with its k."""
    import torch

    height, width = model.planner_image_size
    generator = torch.Generator().manual_seed(0)
    frames = torch.rand(3, 4, 3, height, width, generator=generator) * 2 - 1
    ego = torch.zeros(3, 8)
    ego[:, 1], ego[:, 4] = 1.0, torch.tensor([2.0, 9.0, 16.0])
    ks = [1, 16, 3]
    together = model.plan(frames, ego, ks)
    assert together.trajectories.shape[:2] == (3, 16)
    for row, k in enumerate(ks):
        alone = model.plan(frames[row : row + 1], ego[row : row + 1], k)
        torch.testing.assert_close(together.trajectories[row, :k], alone.trajectories[0], atol=1e-4, rtol=0)
        torch.testing.assert_close(together.rewards[row, :k], alone.rewards[0], atol=1e-4, rtol=0)
        assert int(together.selected[row]) == int(alone.selected[0]) < k
    with pytest.raises(InvalidInputError, match="one per row"):
        model.plan(frames, ego, [1, 2])
    with pytest.raises(InvalidInputError, match="within 1..16"):
        model.plan(frames, ego, [1, 17, 3])


# ------------------------------------------------------------------------------------ bad input
TRUNCATED_JPEG = image_bytes(7)[:300]
JPEG_HEADER_THEN_GARBAGE = b"\xff\xd8\xff\xe0" + bytes(range(256)) * 4
HUGE_FLAT_PNG = cv2.imencode(".png", np.zeros((1001, 1000, 3), np.uint8))[
    1
].tobytes()  # small file, many pixels


def with_frame(index: int, blob: bytes) -> list[bytes]:
    blobs = [image_bytes(i) for i in range(4)]
    blobs[index] = blob
    return blobs


MULTIPART_CASES = {
    "three frames": (dict(files=frame_files([image_bytes(i) for i in range(3)]), data=form()), 422, "frames"),
    "five frames": (dict(files=frame_files([image_bytes(i) for i in range(5)]), data=form()), 422, "frames"),
    "no frames": (dict(data=form(), files=[("other", ("x.txt", b"x", "text/plain"))]), 422, "other"),
    "empty file": (dict(files=frame_files(with_frame(1, b"")), data=form()), 422, "frames[1]"),
    "text file": (
        dict(files=frame_files(with_frame(2, b"hello, not an image")), data=form()),
        422,
        "frames[2]",
    ),
    "truncated jpeg": (dict(files=frame_files(with_frame(0, TRUNCATED_JPEG)), data=form()), 422, "frames[0]"),
    "garbage jpeg": (
        dict(files=frame_files(with_frame(3, JPEG_HEADER_THEN_GARBAGE)), data=form()),
        422,
        "frames[3]",
    ),
    "gif": (dict(files=frame_files(with_frame(0, image_bytes(0, fmt="GIF"))), data=form()), 422, "frames[0]"),
    "too many pixels": (dict(files=frame_files(with_frame(1, HUGE_FLAT_PNG)), data=form()), 422, "frames[1]"),
    "missing ego_status": (dict(files=frame_files(), data={"k": "3"}), 422, "ego_status"),
    "ego_status not json": (dict(files=frame_files(), data=form(ego="{velocity: 1")), 422, "ego_status"),
    "ego_status a list": (dict(files=frame_files(), data=form(ego="[1, 2]")), 422, "ego_status"),
    "nan velocity": (
        dict(files=frame_files(), data=form(ego=json.dumps(EGO).replace("8.0", "NaN"))),
        422,
        "ego_status.velocity",
    ),
    "inf acceleration": (
        dict(files=frame_files(), data=form(ego=json.dumps(EGO).replace("0.3", "Infinity"))),
        422,
        "ego_status.acceleration",
    ),
    "absurd speed": (
        dict(files=frame_files(), data=form(ego={**EGO, "velocity": [500.0, 0.0]})),
        422,
        "ego_status.velocity",
    ),
    "absurd acceleration": (
        dict(files=frame_files(), data=form(ego={**EGO, "acceleration": [0.0, -1e9]})),
        422,
        "ego_status.acceleration",
    ),
    "velocity of 3": (
        dict(files=frame_files(), data=form(ego={**EGO, "velocity": [1.0, 2.0, 3.0]})),
        422,
        "ego_status.velocity",
    ),
    "velocity strings": (
        dict(files=frame_files(), data=form(ego={**EGO, "velocity": ["a", "b"]})),
        422,
        "ego_status.velocity.0",
    ),
    "unknown command": (
        dict(files=frame_files(), data=form(ego={**EGO, "driving_command": "up"})),
        422,
        "ego_status.driving_command",
    ),
    "extra ego key": (
        dict(files=frame_files(), data=form(ego={**EGO, "yaw_rate": 0.1})),
        422,
        "ego_status.yaw_rate",
    ),
    "k zero": (dict(files=frame_files(), data=form(k=0)), 422, "k"),
    "k seventeen": (dict(files=frame_files(), data=form(k=17)), 422, "k"),
    "k text": (dict(files=frame_files(), data=form(k="five")), 422, "k"),
    "k float": (dict(files=frame_files(), data=form(k="2.5")), 422, "k"),
    "unknown field": (dict(files=frame_files(), data={**form(), "speed": "3"}), 422, "speed"),
    "frames as text": (dict(data=form(), files=[("frames", (None, "a"))] * 4), 422, "frames[0]"),
    "ego_status as file": (
        dict(
            files=[*frame_files(), ("ego_status", ("e.json", json.dumps(EGO).encode(), "application/json"))]
        ),
        422,
        "ego_status",
    ),
}


@pytest.mark.parametrize("case", sorted(MULTIPART_CASES))
def test_bad_multipart_input_is_a_4xx_naming_the_field(client, case):
    kwargs, status, field = MULTIPART_CASES[case]
    response = client.post("/plan", **kwargs)
    assert response.status_code == status, response.text
    error = response.json()["error"]
    assert error["field"] == field and error["reason"] and error["code"] == "invalid_input"


def valid_json_body() -> dict:
    return {"frames": [base64.b64encode(image_bytes(i)).decode() for i in range(4)], "ego_status": EGO}


JSON_CASES = {
    "not base64": ({**valid_json_body(), "frames": ["%%%"] * 4}, "frames[0]"),
    "base64 of text": (
        {**valid_json_body(), "frames": [base64.b64encode(b"plain text").decode()] * 4},
        "frames[0]",
    ),
    "three frames": ({**valid_json_body(), "frames": valid_json_body()["frames"][:3]}, "frames"),
    "frames not strings": ({**valid_json_body(), "frames": [1, 2, 3, 4]}, "frames.0"),
    "missing ego_status": ({"frames": valid_json_body()["frames"]}, "ego_status"),
    "bad command": (
        {**valid_json_body(), "ego_status": {**EGO, "driving_command": 3}},
        "ego_status.driving_command",
    ),
    "k too big": ({**valid_json_body(), "k": 99}, "k"),
    "k bool-ish string": ({**valid_json_body(), "k": "many"}, "k"),
    "extra field": ({**valid_json_body(), "camera": "front"}, "camera"),
    "speed too high": (
        {**valid_json_body(), "ego_status": {**EGO, "velocity": [0.0, 61.0]}},
        "ego_status.velocity",
    ),
}


@pytest.mark.parametrize("case", sorted(JSON_CASES))
def test_bad_json_input_is_a_422_naming_the_field(client, case):
    body, field = JSON_CASES[case]
    response = client.post("/plan", json=body)
    assert response.status_code == 422, response.text
    assert response.json()["error"]["field"] == field


@pytest.mark.parametrize(
    ("content", "headers", "status", "field"),
    [
        (b"{not json", {"content-type": "application/json"}, 422, "body"),
        (b"[]", {"content-type": "application/json"}, 422, "body"),
        (b"", {"content-type": "application/json"}, 422, "body"),
        (b"frames=1", {"content-type": "application/x-www-form-urlencoded"}, 415, "Content-Type"),
        (b"hello", {"content-type": "text/plain"}, 415, "Content-Type"),
        (b"hello", {}, 415, "Content-Type"),
        (b"--x\r\nbroken", {"content-type": "multipart/form-data"}, 400, "body"),
        (
            b"--x\r\nContent-Disposition: form-data\r\n\r\n",
            {"content-type": "multipart/form-data; boundary=x"},
            400,
            "body",
        ),
    ],
)
def test_malformed_bodies_and_wrong_content_types(client, content, headers, status, field):
    response = client.post("/plan", content=content, headers=headers)
    assert response.status_code == status, response.text
    assert response.json()["error"]["field"] == field


def test_body_over_the_limit_is_a_413(client):
    big = image_bytes(0, (600, 1000), "PNG")  # ~1.8 MB of noise; four exceed the 2 MiB test limit
    response = client.post("/plan", files=frame_files([big] * 4), data=form())
    assert response.status_code == 413, response.text
    assert response.json()["error"]["code"] == "body_too_large"


@pytest.mark.parametrize(
    ("query", "headers", "field"),
    [
        ("?render=jpg", {}, "render"),
        ("", {"X-Deadline-Ms": "soon"}, "X-Deadline-Ms"),
        ("", {"X-Deadline-Ms": "0"}, "X-Deadline-Ms"),
        ("", {"X-Deadline-Ms": "-5"}, "X-Deadline-Ms"),
        ("", {"X-Deadline-Ms": "nan"}, "X-Deadline-Ms"),
    ],
)
def test_bad_query_and_header_values(client, query, headers, field):
    response = client.post(f"/plan{query}", files=frame_files(), data=form(), headers=headers)
    assert response.status_code == 422, response.text
    assert response.json()["error"]["field"] == field


def test_a_shorter_client_deadline_that_cannot_be_met_is_a_503_at_once(client):
    response = client.post("/plan", files=frame_files(), data=form(), headers={"X-Deadline-Ms": "1"})
    assert response.status_code == 503, response.text
    assert response.headers["Retry-After"] == "1"
    assert response.json()["error"]["code"] == "deadline_unmeetable"


def test_a_longer_client_deadline_does_not_extend_the_budget(model):
    from service_testkit import make_client

    # A 1 us budget has passed before the request is even parsed: a longer header must not revive it.
    with make_client(model, latency_budget_ms=0.001, response_margin_ms=0.0, warmup=False) as tight:
        response = tight.post("/plan", files=frame_files(), data=form(), headers={"X-Deadline-Ms": "60000"})
    assert response.status_code == 503
    assert response.json()["error"]["code"] == "deadline_unmeetable"


def test_wrong_method_and_unknown_path_use_the_error_format(client):
    assert client.get("/plan").json()["error"]["code"] == "method_not_allowed"
    assert client.get("/nope").json()["error"]["code"] == "not_found"


def test_chunked_body_over_the_limit_is_a_413(client):
    def chunks():
        for _ in range(40):
            yield b"x" * 65536  # 2.5 MiB without a Content-Length

    response = client.post("/plan", content=chunks(), headers={"content-type": "application/json"})
    assert response.status_code == 413, response.text
    assert response.json()["error"]["field"] == "body"
