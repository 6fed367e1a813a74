"""``POST /plan``: camera frames + ego status in, ranked candidate trajectories out.

Request path (each step labelled in :func:`plan`): Prepare (content type, form or JSON, ego status,
``k``, frame decoding and resizing in a worker thread) -> Submit (deadline, micro-batcher, client
disconnect) -> Process (slice, JSON or PNG). Every client mistake is a 4xx naming the field;
overload is a 503 with Retry-After, answered before any model work.
"""

from __future__ import annotations

import asyncio
import time
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Header, Query, Request
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from model.types import NUM_HISTORY_FRAMES, EgoStatus, InvalidInputError
from service.batcher import Rejected
from service.errors import ApiError, error_responses, invalid_input
from service.planner import PlanInput, PlanResult, PlanService
from service.render import render_candidates
from service.schemas import (
    MAX_K,
    MULTIPART_SCHEMA,
    SUB_SCORE_NAMES,
    EgoStatusIn,
    PlanJsonRequest,
    PlanResponse,
)
from service.uploads import (
    JSON,
    MULTIPART,
    decode_base64,
    decode_frames,
    form_files,
    read_form,
    require_media_type,
)

router = APIRouter(tags=["plan"])

FORM_FIELDS = frozenset({"frames", "ego_status", "k"})
DEADLINE_HEADER = "X-Deadline-Ms"

_OPENAPI_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            MULTIPART: {
                "schema": MULTIPART_SCHEMA,
                "encoding": {"frames": {"contentType": "image/jpeg, image/png"}},
            },
            JSON: {"schema": {"$ref": "#/components/schemas/PlanJsonRequest"}},
        },
    }
}


def _pydantic_field(prefix: str, error: ValidationError) -> ApiError:
    first = error.errors()[0]
    location = ".".join(str(part) for part in first.get("loc", ()))
    field = f"{prefix}.{location}" if prefix and location else (prefix or location or "body")
    return invalid_input(field, first.get("msg", "invalid value"))


def _parse_ego_status(text: object) -> EgoStatus:
    if not isinstance(text, str):
        raise invalid_input("ego_status", "must be a text field holding JSON, not a file")
    try:
        parsed = EgoStatusIn.model_validate_json(text)
    except ValidationError as error:
        raise _pydantic_field("ego_status", error) from error
    return parsed.to_ego_status()


def _parse_k(values: list[object], default: int) -> int:
    if not values:
        return default
    if len(values) > 1 or not isinstance(values[0], str):
        raise invalid_input("k", "send k once, as a text field")
    text = values[0].strip()
    if not text.lstrip("+-").isdigit():
        raise invalid_input("k", f"must be an integer in 1..{MAX_K}, got {text[:20]!r}")
    k = int(text)
    if not 1 <= k <= MAX_K:
        raise invalid_input("k", f"must be within 1..{MAX_K}, got {k}")
    return k


async def _read_request(request: Request, default_k: int) -> tuple[list[bytes], EgoStatus, int]:
    """The raw frame bytes, validated ego status and k, from either body variant."""
    kind = require_media_type(request, (MULTIPART, JSON))
    if kind == MULTIPART:
        form = await read_form(request, max_files=MAX_K)
        unknown = sorted(set(form.keys()) - FORM_FIELDS)
        if unknown:
            raise invalid_input(unknown[0], f"unknown form field; expected {sorted(FORM_FIELDS)}")
        if "ego_status" not in form:
            raise invalid_input("ego_status", "missing form field")
        if len(form.getlist("ego_status")) > 1:
            raise invalid_input("ego_status", "send ego_status once")
        ego = _parse_ego_status(form["ego_status"])
        k = _parse_k(form.getlist("k"), default_k)
        if "frames" not in form:
            raise invalid_input("frames", f"missing: send {NUM_HISTORY_FRAMES} files named 'frames'")
        blobs = await form_files(form, "frames")
        return blobs, ego, k
    body = await request.body()
    try:
        parsed = PlanJsonRequest.model_validate_json(body)
    except ValidationError as error:
        raise _pydantic_field("", error) from error
    ego = parsed.ego_status.to_ego_status()
    blobs = [decode_base64(text, f"frames[{i}]") for i, text in enumerate(parsed.frames)]
    return blobs, ego, parsed.k


async def _await_unless_disconnected(request: Request, work: asyncio.Future) -> object:
    """Await ``work``; if the client disconnects first, cancel it (dropped before its batch launches)."""

    async def disconnected() -> None:
        while (await request.receive())["type"] != "http.disconnect":
            pass

    watcher = asyncio.ensure_future(disconnected())
    try:
        done, _ = await asyncio.wait({work, watcher}, return_when=asyncio.FIRST_COMPLETED)
        if work not in done:
            work.cancel()
            raise ApiError(499, "client_closed", "the client disconnected before its batch launched")
        return work.result()
    finally:
        watcher.cancel()


def _response_body(
    result: PlanResult, planner: PlanService, timing_ms: dict[str, float], batch_size: int
) -> dict:
    trajectories = np.round(result.trajectories.astype(np.float64), 4).tolist()
    sub_scores = {
        name: result.sub_scores[name].astype(np.float64).round(5).tolist() for name in SUB_SCORE_NAMES
    }
    rewards = result.rewards.astype(np.float64).round(5).tolist()
    planner_scores = result.planner_scores.astype(np.float64).round(5).tolist()
    candidates = [
        {
            "poses": trajectories[i],
            "reward": rewards[i],
            "planner_score": planner_scores[i],
            "scores": {name: sub_scores[name][i] for name in SUB_SCORE_NAMES},
        }
        for i in range(len(trajectories))
    ]
    engine = planner.engine
    assert engine is not None
    return {
        "trajectory": {"poses": trajectories[result.selected]},
        "selected": result.selected,
        "candidates": candidates,
        "timing_ms": timing_ms,
        "batch_size": batch_size,
        "model": {
            "preset": engine.preset,
            "checkpoint": str(engine.checkpoint) if engine.checkpoint is not None else None,
        },
    }


@router.post(
    "/plan",
    summary="Plan: ranked candidate trajectories from four camera frames and the ego status",
    description=(
        "Send four front-camera frames (JPEG or PNG, oldest first: t = -1.5, -1.0, -0.5, 0 s) and the ego "
        "status as multipart/form-data (`frames` files, `ego_status` JSON text, optional `k`) or as JSON "
        "with base64 frames. Frames of any size are resized to the model's resolution. Poses are "
        "[x, y, heading] in metres/radians, ego frame, at 0.5 s steps. `?render=png` returns the current "
        "frame with the candidates drawn instead of JSON. The request's deadline is the service's latency "
        f"budget; a `{DEADLINE_HEADER}` header may only shorten it. Overload answers 503 with Retry-After."
    ),
    response_model=None,
    responses={
        200: {"model": PlanResponse, "content": {"image/png": {}}, "description": "the plan (JSON or PNG)"},
        **error_responses(400, 401, 413, 415, 422, 503),
    },
    openapi_extra=_OPENAPI_BODY,
)
async def plan(
    request: Request,
    render: Annotated[
        Literal["png"] | None, Query(description="png: draw the candidates on the frame")
    ] = None,
    deadline_ms: Annotated[
        float | None,
        Header(alias=DEADLINE_HEADER, gt=0, le=60_000, description="shorter deadline than the budget, in ms"),
    ] = None,
) -> Response:
    arrival = time.monotonic()
    planner: PlanService = request.app.state.planner
    settings = planner.settings
    metrics = planner.metrics
    metrics.inflight.inc()
    try:
        # 0. Shed load first: an overloaded (or not yet ready) service answers 503 before reading the body.
        budget_ms = (
            settings.latency_budget_ms
            if deadline_ms is None
            else min(deadline_ms, settings.latency_budget_ms)
        )
        # On a saturated CPU the handler starts late: that wait counts against the budget too.
        lag = planner.loop_lag.current()
        deadline = arrival + (budget_ms - settings.response_margin_ms) / 1000 - lag
        planner.check_admission(deadline)
        engine = planner.engine
        assert engine is not None

        # 1. Prepare: parse and validate everything before queueing anything.
        with planner.preparing(arrival):
            blobs, ego, k = await _read_request(request, settings.default_k)

            def decode() -> tuple[list[np.ndarray], object]:
                images = decode_frames(
                    blobs,
                    "frames",
                    NUM_HISTORY_FRAMES,
                    settings.max_image_pixels,
                    engine.image_size,
                    planner.decode_helper,
                )
                return images, engine.prepare(images)

            decode_began = time.monotonic()
            images, frames = await run_in_threadpool(decode)
            decode_s = time.monotonic() - decode_began
            metrics.decode.observe(decode_s)

        # 2. Submit: the deadline is the budget from arrival; the client may only shorten it.
        work = asyncio.ensure_future(planner.submit(PlanInput(frames, ego.to_vector(), k), deadline))
        result, stats = await _await_unless_disconnected(request, work)

        # 3. Process.
        timing_ms = {
            "decode": round(1000 * decode_s, 3),
            "queue_wait": round(1000 * stats.queue_wait_s, 3),
            **{f"{name}": round(value, 3) for name, value in result.timing_ms.items() if name != "total"},
            "model": round(1000 * stats.exec_s, 3),
        }
        if render == "png":
            png = await run_in_threadpool(render_candidates, images[-1], result.trajectories, result.selected)
            metrics.count("ok")
            metrics.duration.observe(time.monotonic() - arrival)
            return Response(
                png, media_type="image/png", headers={"X-Selected-Candidate": str(result.selected)}
            )
        timing_ms["server_total"] = round(1000 * (time.monotonic() - arrival), 3)
        body = _response_body(result, planner, timing_ms, stats.batch_size)
        metrics.count("ok")
        metrics.duration.observe(time.monotonic() - arrival)
        return JSONResponse(body)
    except Rejected as rejection:
        # Outcome already counted by the batcher.
        metrics.rejected_duration.observe(time.monotonic() - arrival)
        retry = str(settings.retry_after_s)
        raise ApiError(503, rejection.code, rejection.reason, headers={"Retry-After": retry}) from rejection
    except (ApiError, InvalidInputError, StarletteHTTPException) as error:
        status = getattr(error, "status_code", 422)
        if status == 499:
            metrics.count("cancelled")
        elif status < 500 and status != 503:
            metrics.count("invalid")
        raise
    except Exception:
        metrics.count("error")
        raise
    finally:
        metrics.inflight.dec()
