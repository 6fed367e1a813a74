"""The page's routes on the real app: the page and assets, scenes and frames, both pictures, bad input
(4xx naming the field) and the API-key rule (the page is public, the data is not)."""

from __future__ import annotations

import base64
import io
from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from service.app import create_app
from worlddrive.settings import Settings

KEY = "web-test-key-1234"
CANDIDATES = [[[2.0 * (i + 1), 0.2 * i * k, 0.01 * k] for i in range(8)] for k in range(3)]
REWARDS = [0.2, 0.9, 0.5]


def settings(tmp_path, **overrides) -> Settings:
    values = dict(checkpoint=None, warmup=False, data_dir=tmp_path, simulation_worker="off", max_batch_size=2)
    values["plan_runtime"] = "torch"  # auto's choice takes seconds (tests/service/test_plan_runtime.py)
    return Settings(_env_file=None, **(values | overrides))


@pytest.fixture(scope="module")
def client(tmp_path_factory) -> Iterator[TestClient]:
    from model.worlddrive import WorldDrive

    model = WorldDrive.from_preset("cpu", seed=0)
    with TestClient(create_app(settings(tmp_path_factory.mktemp("web")), model=model)) as test_client:
        yield test_client


def png_image(data: bytes) -> np.ndarray:
    assert data.startswith(b"\x89PNG")
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def test_page_and_assets(client: TestClient) -> None:
    page = client.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    for asset in ("/web/app.js", "/web/app.css"):
        assert asset in page.text
        response = client.get(asset)
        assert response.status_code == 200 and len(response.content) > 500
    assert client.get("/web/app.js").headers["content-type"].startswith("text/javascript")
    for element in ("scene-select", "plan-button", "camera-image", "bev-image", "sim-progress", "video"):
        assert f'id="{element}"' in page.text


def test_scenes_list_detail_and_frames(client: TestClient) -> None:
    scenes = client.get("/web/scenes").json()["scenes"]
    assert [scene["id"] for scene in scenes[:2]] == ["test-0000000", "test-0000001"]
    detail = client.get("/web/scenes/test-0000002").json()
    assert detail["frame_size"] == [256, 512] and len(detail["frames"]) == 4
    assert set(detail["ego_status"]) == {"velocity", "acceleration", "driving_command"}
    assert np.asarray(detail["expert_trajectory"]).shape == (8, 3)
    first, last = (png_image(client.get(url).content) for url in (detail["frames"][0], detail["frames"][3]))
    assert first.shape == (256, 512, 3) and not np.array_equal(first, last)  # the ego moved


@pytest.mark.parametrize(
    "path", ["/web/scenes/test-9999999", "/web/scenes/train-0000000", "/web/scenes/x/frames/0.png"]
)
def test_unknown_scenes_are_404_naming_the_scene(client: TestClient, path: str) -> None:
    response = client.get(path)
    assert response.status_code == 404 and response.json()["error"]["field"] == "scene"


def test_frame_index_out_of_range(client: TestClient) -> None:
    response = client.get("/web/scenes/test-0000000/frames/4.png")
    assert response.status_code == 404 and response.json()["error"]["field"] == "index"


def test_pictures_of_a_scene(client: TestClient) -> None:
    body = {"scene": "test-0000000", "candidates": CANDIDATES, "rewards": REWARDS, "selected": 1}
    camera = png_image(client.post("/web/render/camera.png", json=body).content)
    assert camera.shape == (256, 512, 3)
    plain = png_image(client.get("/web/scenes/test-0000000/frames/3.png").content)
    assert np.abs(camera.astype(int) - plain).sum(-1).astype(bool).sum() > 500  # candidates drawn
    bev = png_image(client.post("/web/render/bev.png", json=body).content)
    assert bev.shape[0] > 300 and bev.std() > 20
    green = (bev[..., 1] > 150) & (bev[..., 0] < 120) & (bev[..., 2] < 100)
    assert green.sum() > 50  # the best-rewarded (selected) candidate is green


def test_pictures_of_uploaded_frames(client: TestClient) -> None:
    frame = Image.fromarray(np.full((90, 160, 3), 100, np.uint8))
    buffer = io.BytesIO()
    frame.save(buffer, "PNG")
    encoded = base64.b64encode(buffer.getvalue()).decode()
    body = {"candidates": CANDIDATES, "rewards": REWARDS, "selected": 1}
    camera = png_image(client.post("/web/render/camera.png", json=body | {"frame": encoded}).content)
    assert camera.shape[1] >= 512 and camera.std() > 1
    assert png_image(client.post("/web/render/bev.png", json=body).content).std() > 10


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"rewards": [0.1, 0.2]}, "rewards"),
        ({"selected": 3}, "selected"),
        ({"candidates": [[[0.0, 0.0]] * 8]}, "candidates[0]"),
        ({"candidates": [[[1.0, 2.0, 0.0], [1.0]] + [[0.0, 0.0, 0.0]] * 6]}, "candidates[0]"),
        ({"candidates": [[[float("1e9"), 0.0, 0.0]] * 8]}, "candidates[0]"),
        ({"scene": None}, "frame"),
        ({"scene": None, "frame": "not base64!"}, "frame"),
        ({"colour": "red"}, "colour"),
    ],
)
def test_bad_render_requests_are_422_naming_the_field(client: TestClient, change: dict, field: str) -> None:
    body = {"scene": "test-0000000", "candidates": CANDIDATES[:1], "rewards": [0.5], "selected": 0} | change
    response = client.post("/web/render/camera.png", json=body)
    assert response.status_code == 422, response.text
    assert response.json()["error"]["field"] == field


def test_with_api_keys_the_page_is_public_and_the_data_is_not(tmp_path) -> None:
    from model.worlddrive import WorldDrive

    app = create_app(settings(tmp_path, api_keys=KEY), model=WorldDrive.from_preset("cpu", seed=0))
    with TestClient(app) as keyed:
        for path in ("/", "/web/app.js", "/web/app.css"):
            assert keyed.get(path).status_code == 200
        assert keyed.get("/web/scenes").status_code == 401
        assert keyed.get("/web/scenes", headers={"Authorization": f"Bearer {KEY}"}).status_code == 200
