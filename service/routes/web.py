"""Routes of the browser page: the page itself, benchmark scenes, and the two pictures of a plan.

``GET /`` serves ``static/index.html`` (plain HTML + JavaScript, no build step). The page calls the
public API (``POST /plan``, ``POST /simulate``, ``GET /simulate/{id}``, ``GET /simulate/{id}/video``)
and these helpers:

* ``GET /web/scenes``: the offered procedural-benchmark test scenes;
* ``GET /web/scenes/{id}``: one scene's ego status and frame URLs;
* ``GET /web/scenes/{id}/frames/{i}.png``: its history frame ``i`` (0: t = -1.5 s .. 3: t = 0);
* ``POST /web/render/camera.png`` and ``POST /web/render/bev.png``: candidates drawn on the current
  frame and in a bird's-eye view, coloured by reward.

The page and its two assets are public (``PUBLIC_PATHS``); everything else follows the API-key rule.
"""

from __future__ import annotations

import math
from importlib import resources

import numpy as np
from fastapi import APIRouter
from fastapi.responses import HTMLResponse, Response
from starlette.concurrency import run_in_threadpool

from model.data.sample import DrivingSample
from model.evaluation.pictures import to_png
from model.types import NUM_HISTORY_FRAMES, NUM_POSES, validate_trajectory
from service.deps import SettingsDep
from service.errors import ApiError, invalid_input
from service.schemas.errors import error_responses
from service.schemas.web import RenderRequest, SceneDetail, SceneEgoStatus, ScenesResponse, SceneSummary
from service.uploads import decode_base64, decode_image
from service.web import plots
from service.web.scenes import FRAME_HEIGHT, FRAME_WIDTH, load_scene, scene_ids, scene_index

router = APIRouter(tags=["web page"])

STATIC_FILES = {"app.js": "text/javascript; charset=utf-8", "app.css": "text/css; charset=utf-8"}
PUBLIC_PATHS = frozenset({"/", *(f"/web/{name}" for name in STATIC_FILES)})
PNG = {"content": {"image/png": {}}, "description": "PNG image"}


def _static(name: str) -> bytes:
    return resources.files("service.web").joinpath("static", name).read_bytes()


@router.get("/", include_in_schema=False)
async def index() -> HTMLResponse:
    return HTMLResponse(_static("index.html"), headers={"Cache-Control": "no-cache"})


def _asset_route(name: str, media_type: str) -> None:
    async def asset() -> Response:
        return Response(_static(name), media_type=media_type, headers={"Cache-Control": "no-cache"})

    router.add_api_route(f"/web/{name}", asset, methods=["GET"], include_in_schema=False)


for _name, _media_type in STATIC_FILES.items():
    _asset_route(_name, _media_type)


async def _scene(scene_id: str) -> DrivingSample:
    index = scene_index(scene_id)
    if index is None:
        raise ApiError(404, "not_found", f"no scene {scene_id!r}; see GET /web/scenes", "scene")
    return await run_in_threadpool(load_scene, index)


@router.get("/web/scenes", summary="Procedural-benchmark test scenes the page offers")
async def list_scenes() -> ScenesResponse:
    return ScenesResponse(scenes=[SceneSummary(id=sid, index=i) for i, sid in enumerate(scene_ids())])


@router.get(
    "/web/scenes/{scene_id}", summary="One scene: ego status and frame URLs", responses=error_responses(404)
)
async def get_scene(scene_id: str) -> SceneDetail:
    sample = await _scene(scene_id)
    status = sample.ego_status
    return SceneDetail(
        id=scene_id,
        kind=sample.kind,
        ego_status=SceneEgoStatus(
            velocity=[round(float(v), 4) for v in status.velocity],
            acceleration=[round(float(a), 4) for a in status.acceleration],
            driving_command=status.driving_command,
        ),
        frames=[f"/web/scenes/{scene_id}/frames/{i}.png" for i in range(NUM_HISTORY_FRAMES)],
        frame_size=[FRAME_HEIGHT, FRAME_WIDTH],
        expert_trajectory=np.round(sample.expert_trajectory, 4).tolist(),
    )


@router.get(
    "/web/scenes/{scene_id}/frames/{index}.png",
    summary="History frame `index` (0: t = -1.5 s, 3: t = 0 s) of a scene",
    response_class=Response,
    responses={200: PNG, **error_responses(404)},
)
async def get_scene_frame(scene_id: str, index: int) -> Response:
    if not 0 <= index < NUM_HISTORY_FRAMES:
        raise ApiError(404, "not_found", f"frame index must be 0..{NUM_HISTORY_FRAMES - 1}", "index")
    sample = await _scene(scene_id)

    def render() -> bytes:
        return to_png(sample.history_frames(FRAME_HEIGHT, FRAME_WIDTH)[index])

    png = await run_in_threadpool(render)
    return Response(png, media_type="image/png", headers={"Cache-Control": "max-age=3600"})


def _poses(poses: list[list[float]], field: str) -> np.ndarray:
    try:
        array = np.asarray(poses, dtype=np.float64)
    except ValueError as error:  # ragged lists
        raise invalid_input(field, f"expected {NUM_POSES} poses of [x, y, heading] numbers") from error
    return validate_trajectory(array, field)


def _check_render(body: RenderRequest) -> tuple[np.ndarray, np.ndarray]:
    candidates = np.stack([_poses(poses, f"candidates[{i}]") for i, poses in enumerate(body.candidates)])
    if len(body.rewards) != len(candidates):
        raise invalid_input("rewards", f"got {len(body.rewards)} rewards for {len(candidates)} candidates")
    if not all(math.isfinite(reward) for reward in body.rewards):
        raise invalid_input("rewards", "rewards must be finite numbers")
    if body.selected >= len(candidates):
        raise invalid_input("selected", f"must be below the number of candidates ({len(candidates)})")
    return candidates, np.asarray(body.rewards, dtype=np.float64)


def _png(data: bytes) -> Response:
    return Response(data, media_type="image/png", headers={"Cache-Control": "no-store"})


@router.post(
    "/web/render/camera.png",
    summary="The current camera frame with the candidates drawn, coloured by reward",
    response_class=Response,
    responses={200: PNG, **error_responses(400, 404, 422)},
)
async def render_camera(body: RenderRequest, settings: SettingsDep) -> Response:
    candidates, rewards = _check_render(body)
    scene = await _scene(body.scene) if body.scene is not None else None
    frame = None
    if scene is None:
        if body.frame is None:
            raise invalid_input("frame", "send the current frame (base64) when no scene is given")
        data = decode_base64(body.frame, "frame")
        frame = await run_in_threadpool(decode_image, data, "frame", settings.max_image_pixels)
    png = await run_in_threadpool(plots.camera_png, candidates, rewards, body.selected, scene, frame)
    return _png(png)


@router.post(
    "/web/render/bev.png",
    summary="A bird's-eye-view plot of the candidates with their rewards (road and agents for a scene)",
    response_class=Response,
    responses={200: PNG, **error_responses(400, 404, 422)},
)
async def render_bev(body: RenderRequest) -> Response:
    candidates, rewards = _check_render(body)
    scene = await _scene(body.scene) if body.scene is not None else None
    png = await run_in_threadpool(plots.bev_png, candidates, rewards, body.selected, scene)
    return _png(png)
