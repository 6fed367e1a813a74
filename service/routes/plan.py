"""``POST /plan``: camera frames + ego status in, ranked candidate trajectories out.

The handler reads as the request's steps: admit -> decode -> submit -> encode (the work is
:class:`service.plan.service.PlanService` and its :class:`service.plan.api.PlanAPI`; this module only
speaks HTTP). Every client mistake is a 4xx naming the field; the headers are checked first, before
any admission decision; overload is a 503 with Retry-After, answered before the body is read.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable
from typing import Annotated, Literal, TypeVar

from fastapi import APIRouter, Depends, Header, Query, Request
from fastapi.responses import Response
from pydantic import Field
from pydantic.json_schema import SkipJsonSchema

from service.deps import PlanServiceDep, limit_plan_rate
from service.errors import ApiError, client_closed
from service.plan.api import PlanUpload
from service.plan.batcher import Rejected
from service.requests import JSON, MULTIPART, read_frames_upload, require_body
from service.schemas.errors import error_responses
from service.schemas.frames import form_schema
from service.schemas.plan import PlanFields, PlanRequest, PlanResponse

router = APIRouter(tags=["plan"])

DEADLINE_HEADER = "X-Deadline-Ms"
MAX_DEADLINE_MS = 60_000
DeadlineMs = Annotated[float, Field(gt=0, le=MAX_DEADLINE_MS)]
REQUEST_MODELS = (PlanRequest,)  # JSON request bodies; create_app adds them to the OpenAPI components
_FORM, _ = form_schema(PlanFields, "#/components/schemas/{model}")
_OPENAPI_BODY = {
    "requestBody": {
        "required": True,
        "content": {MULTIPART: _FORM, JSON: {"schema": {"$ref": "#/components/schemas/PlanRequest"}}},
    }
}

T = TypeVar("T")


async def read_plan_request(request: Request, kind: str, default_k: int) -> PlanUpload:
    """The body (either variant) as the frames' bytes and the validated ego status and k."""
    upload = await read_frames_upload(request, kind, PlanFields, PlanRequest)
    fields = upload.fields
    return PlanUpload(upload.frames, fields.ego_status.to_ego_status(), fields.k_or(default_k))


async def unless_disconnected(request: Request, work: Awaitable[T]) -> T:
    """Await ``work``; if the client disconnects first, cancel it (it is dropped before its batch
    launches) and answer 499."""

    async def disconnected() -> None:
        while (await request.receive())["type"] != "http.disconnect":
            pass

    task = asyncio.ensure_future(work)
    watcher = asyncio.ensure_future(disconnected())
    try:
        done, _ = await asyncio.wait({task, watcher}, return_when=asyncio.FIRST_COMPLETED)
        if task not in done:
            task.cancel()
            raise client_closed()
        return task.result()
    finally:
        watcher.cancel()


@router.post(
    "/plan",
    summary="Plan: ranked candidate trajectories from four camera frames and the ego status",
    description=(
        "Send four front-camera frames (JPEG or PNG, oldest first: t = -1.5, -1.0, -0.5, 0 s) and the ego "
        "status as multipart/form-data (`frames` files, `ego_status` JSON text, optional `k`) or as JSON "
        "with base64 frames. Frames of any size are resized to the model's resolution. Poses are "
        "[x, y, heading] in metres/radians, ego frame, at 0.5 s steps. `?render=png` returns the current "
        "frame with the candidates drawn instead of JSON. The request's deadline is the service's latency "
        f"budget; a `{DEADLINE_HEADER}` header may only shorten it. Overload answers 503 with Retry-After; "
        "a caller over its per-tenant rate, 429 with Retry-After."
    ),
    response_model=PlanResponse,
    responses={
        200: {"content": {"image/png": {}}, "description": "the plan (JSON, or PNG with ?render=png)"},
        **error_responses(400, 401, 413, 415, 422, 429, 499, 503),
    },
    dependencies=[Depends(limit_plan_rate)],  # a tenant over its rate: 429 before admission
    openapi_extra=_OPENAPI_BODY,
)
async def plan(
    request: Request,
    plans: PlanServiceDep,
    render: Annotated[
        Literal["png"] | SkipJsonSchema[None], Query(description="png: draw the candidates on the frame")
    ] = None,
    deadline_ms: Annotated[
        DeadlineMs | SkipJsonSchema[None],
        Header(alias=DEADLINE_HEADER, description="a deadline shorter than the service's budget, in ms"),
    ] = None,
) -> Response:
    arrival = time.monotonic()
    try:
        with plans.metrics.track(arrival):
            # 0. Headers: a wrong Content-Type or an empty body is a 4xx before any admission decision.
            kind = require_body(request)
            # 1. Admit: an overloaded (or not yet ready) service answers 503 before reading the body.
            deadline = plans.admit(arrival, deadline_ms)
            # 2. Decode: parse and validate the body, then decode the frames in the thread pool.
            with plans.preparing(arrival):
                upload = await read_plan_request(request, kind, plans.settings.default_k)
                item, decode_s = await plans.decode(upload)
            # 3. Submit: the micro-batcher runs the batch; a client that leaves is dropped before it.
            result, stats = await unless_disconnected(request, plans.submit(item, deadline))
            # 4. Encode: the PlanResponse as JSON, or the frame with the candidates drawn.
            if render == "png":
                png = await plans.render_png(item, result)
                return Response(
                    png, media_type="image/png", headers={"X-Selected-Candidate": str(result.selected)}
                )
            body = plans.encode(result, stats, decode_s, arrival)
            return Response(body.model_dump_json(), media_type=JSON)
    except Rejected as rejection:
        retry = str(plans.settings.retry_after_s)
        raise ApiError(503, rejection.code, rejection.reason, headers={"Retry-After": retry}) from rejection
