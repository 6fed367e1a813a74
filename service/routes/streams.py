"""Per-vehicle streams: open one for a camera, send **one** frame per tick, get ``/plan``'s answer.

* ``POST /streams`` (JSON ``{"width", "height", "id"?}``) -> 201 with ``Location`` and the stream;
* ``POST /streams/{id}/plan`` (one ``frame`` + ``ego_status`` + ``timestamp`` [+ ``k``], multipart or
  JSON): the frame is kept (decoded at the model's resolution) and the model plans on the four frames
  at t - 1.5, -1.0, -0.5, 0 s picked from the history; 409 while the history does not cover them yet,
  with the ticks still needed (``X-Stream-Ticks-Needed``);
* ``GET /streams/{id}``: the stream's state; ``DELETE /streams/{id}`` -> 204.

A tick takes ``/plan``'s path (:class:`service.plan.service.PlanService`): the tenant's rate limit,
admission before the body is read, the micro-batcher, the deadline, 499 for a client that left. The
one difference: a tick refused by admission still keeps its frame (a small decode), so a moment of
overload does not leave a hole in the history that would cost the next three ticks. Every stream
belongs to the tenant whose key opened it: another tenant's id answers 404 on every route, exactly
as an unknown one.
"""

from __future__ import annotations

import datetime as dt
import json
import time
from typing import Annotated

from fastapi import APIRouter, Depends, Header, Request
from fastapi.responses import JSONResponse, Response
from pydantic.json_schema import SkipJsonSchema
from starlette.concurrency import run_in_threadpool

from service.deps import PlanServiceDep, StreamServiceDep, TenantDep, limit_plan_rate
from service.errors import ApiError, invalid_input
from service.plan.batcher import REJECT_NOT_ACCEPTING, Rejected
from service.requests import (
    JSON,
    MULTIPART,
    form_files,
    form_value,
    read_body,
    read_form,
    require_body,
    require_media_type,
    validate_json,
)
from service.routes.plan import DEADLINE_HEADER, DeadlineMs, unless_disconnected
from service.schemas.errors import error_responses
from service.schemas.frames import FRAMES_FIELD, FRAMES_PART_ENCODING, form_schema
from service.schemas.streams import (
    FRAME_DESCRIPTION,
    FRAME_FIELD,
    STREAM_ID_PATTERN,
    StreamCreate,
    StreamId,
    StreamPlanResponse,
    StreamPublic,
    StreamTick,
    StreamTickFields,
    StreamTickRequest,
)
from service.streams.service import IngestedTick, StreamService, new_stream_id
from service.streams.store import (
    StreamError,
    StreamExists,
    StreamInfo,
    StreamNotFound,
    TimestampNotAfter,
    WarmingUp,
)
from service.uploads import decode_base64

router = APIRouter(tags=["streams"])

STREAM_ID_HEADER = "X-Stream-Id"  # what a sticky proxy hashes on (docs/serving.md#streams)
TICKS_NEEDED_HEADER = "X-Stream-Ticks-Needed"
REQUEST_MODELS = (StreamCreate, StreamTickRequest)  # create_app adds them to the OpenAPI components


def _tick_form_schema() -> dict[str, object]:
    form, _ = form_schema(StreamTickFields, "#/components/schemas/{model}")
    schema, encoding = form["schema"], form["encoding"]
    del schema["properties"][FRAMES_FIELD], encoding[FRAMES_FIELD]
    schema["properties"] = {
        FRAME_FIELD: {"type": "string", "format": "binary", "description": FRAME_DESCRIPTION},
        **schema["properties"],
    }
    schema["required"] = [FRAME_FIELD, *(name for name in schema["required"] if name != FRAMES_FIELD)]
    encoding[FRAME_FIELD] = FRAMES_PART_ENCODING
    return form


_TICK_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            MULTIPART: _tick_form_schema(),
            JSON: {"schema": {"$ref": "#/components/schemas/StreamTickRequest"}},
        },
    }
}
_CREATE_BODY = {
    "requestBody": {
        "required": True,
        "content": {JSON: {"schema": {"$ref": "#/components/schemas/StreamCreate"}}},
    }
}

# What a client (and a stateful fuzzer) does with a new stream's id.
_LINKS = {
    name: {"operationId": operation, "parameters": {"stream_id": "$response.body#/id"}}
    for name, operation in (("tick", "stream_plan"), ("read", "get_stream"), ("end", "delete_stream"))
}


# ----------------------------------------------------------------------------- conversions
def _public(info: StreamInfo) -> StreamPublic:
    return StreamPublic(
        id=info.id,
        width=info.width,
        height=info.height,
        frames_held=info.frames_held,
        ticks=info.ticks,
        newest_timestamp=info.newest_timestamp,
        ttl_s=info.ttl_s,
        expires_at=dt.datetime.fromtimestamp(info.expires_at, tz=dt.UTC),
    )


def _not_found(stream_id: str) -> ApiError:
    return ApiError(404, "not_found", f"no stream {stream_id!r} (unknown, expired or ended)", "id")


def stream_error(error: StreamError, stream_id: str) -> ApiError:
    """A store error as its answer: 404 unknown, 409 exists or warming up, 422 ``timestamp``."""
    if isinstance(error, StreamNotFound):
        return _not_found(stream_id)
    if isinstance(error, StreamExists):
        return ApiError(409, "stream_exists", f"a live stream {stream_id!r} exists; DELETE it first", "id")
    if isinstance(error, TimestampNotAfter):
        return invalid_input("timestamp", str(error))
    if isinstance(error, WarmingUp):
        needed = error.ticks_needed
        missing = ", ".join(f"t{offset:+.1f} s" for offset in error.missing_offsets_s)
        return ApiError(
            409,
            "stream_warming_up",
            f"frame kept; {needed} more tick(s) needed before the history covers the model's frames "
            f"(missing {missing})",
            None,
            headers={TICKS_NEEDED_HEADER: str(needed)},
        )
    raise error


async def read_tick(request: Request, kind: str) -> tuple[bytes, StreamTickFields]:
    """A tick's body (either variant): the frame's bytes and the validated fields."""
    if kind == MULTIPART:
        form = await read_form(request)
        expected = {FRAME_FIELD, *StreamTickFields.model_fields}
        unknown = sorted(set(form.keys()) - expected)
        if unknown:
            raise invalid_input(unknown[0], f"unknown form field; expected {sorted(expected)}")
        values = {name: form_value(form, name) for name in StreamTickFields.model_fields if name in form}
        fields = validate_json(StreamTickFields, json.dumps(values))
        if FRAME_FIELD not in form:
            raise invalid_input(FRAME_FIELD, "missing: send one file named 'frame'")
        blobs = await form_files(form, FRAME_FIELD)
        if len(blobs) != 1:
            raise invalid_input(FRAME_FIELD, f"send exactly one frame per tick, got {len(blobs)}")
        return blobs[0], fields
    body = validate_json(StreamTickRequest, await read_body(request))
    return decode_base64(body.frame, FRAME_FIELD), body


# ----------------------------------------------------------------------------- routes
@router.post(
    "/streams",
    status_code=201,
    summary="Open a per-vehicle stream for a camera of the given size",
    description=(
        "A stream keeps the last frames of one camera, decoded at the model's resolution, so each tick "
        "sends one new frame instead of four. `width` and `height`: the size every tick's frame will "
        "have. `id` (or the `X-Stream-Id` header, which a sticky proxy routes on): the stream's name, "
        "unique among the caller's live streams (409 if taken); absent, one is made up. Answers 201 "
        "with `Location`. A stream unused for `ttl_s` expires; beyond the service's caps the least "
        "recently used streams are evicted."
    ),
    response_model=StreamPublic,
    responses={201: {"links": _LINKS}, **error_responses(400, 401, 409, 413, 415, 422)},
    openapi_extra=_CREATE_BODY,
    operation_id="create_stream",
)
async def create_stream(
    request: Request,
    streams: StreamServiceDep,
    plans: PlanServiceDep,
    tenant: TenantDep,
    stream_id_header: Annotated[
        StreamId | SkipJsonSchema[None],
        Header(alias=STREAM_ID_HEADER, description="the stream's id, for a proxy that routes on it"),
    ] = None,
) -> JSONResponse:
    require_media_type(request, (JSON,))
    body = validate_json(StreamCreate, await read_body(request))
    if body.id is not None and stream_id_header is not None and body.id != stream_id_header:
        raise invalid_input(
            "id", f"the body's id and the {STREAM_ID_HEADER} header differ; send one, or the same in both"
        )
    max_pixels = plans.settings.max_image_pixels
    if body.width * body.height > max_pixels:
        raise invalid_input(
            "width", f"{body.width}x{body.height} is over the {max_pixels} pixels a frame may have"
        )
    stream_id = body.id or stream_id_header or new_stream_id()
    try:
        info = streams.store.create(tenant.name, stream_id, body.width, body.height)
    except StreamError as error:
        raise stream_error(error, stream_id) from error
    streams.metrics.created.inc()
    return JSONResponse(
        _public(info).model_dump(mode="json"), status_code=201, headers={"Location": f"/streams/{stream_id}"}
    )


@router.get(
    "/streams/{stream_id}",
    summary="A stream's state (frames held, ticks, expiry)",
    response_model=StreamPublic,
    responses=error_responses(401, 404),
    operation_id="get_stream",
)
async def get_stream(stream_id: str, streams: StreamServiceDep, tenant: TenantDep) -> StreamPublic:
    try:
        return _public(streams.store.get(tenant.name, stream_id))
    except StreamError as error:
        raise stream_error(error, stream_id) from error


@router.delete(
    "/streams/{stream_id}",
    status_code=204,
    summary="End a stream (its frames are dropped)",
    response_class=Response,
    responses=error_responses(401, 404),
    operation_id="delete_stream",
)
async def delete_stream(stream_id: str, streams: StreamServiceDep, tenant: TenantDep) -> Response:
    try:
        streams.store.delete(tenant.name, stream_id)
    except StreamError as error:
        raise stream_error(error, stream_id) from error
    return Response(status_code=204)


@router.post(
    "/streams/{stream_id}/plan",
    summary="A stream's tick: one new frame and the ego status in, /plan's answer out",
    description=(
        "Send the tick's one new frame (JPEG or PNG, the stream's size), the ego status and the tick's "
        "`timestamp` (seconds, after the previous tick's) as multipart/form-data (`frame` file, "
        "`ego_status` JSON text, `timestamp`, optional `k`) or as JSON with a base64 `frame`. The frame "
        "is kept; the model plans on the four frames nearest t - 1.5, -1.0, -0.5 and 0 s in the "
        "stream's history. Until the history covers them (the first three ticks at 2 Hz) the answer "
        f"is 409 with the ticks still needed in `{TICKS_NEEDED_HEADER}`. The answer is /plan's plus "
        "`stream`; deadlines, overload (503), the per-tenant rate (429) and the "
        f"`{DEADLINE_HEADER}` header work as on /plan. Unknown, expired or ended stream: 404; a "
        "timestamp not after the previous one: 422 naming `timestamp`."
    ),
    response_model=StreamPlanResponse,
    responses=error_responses(400, 401, 404, 409, 413, 415, 422, 429, 499, 503),
    dependencies=[Depends(limit_plan_rate)],  # the tenant's /plan rate: a tick is a plan request
    openapi_extra=_TICK_BODY,
    operation_id="stream_plan",
)
async def stream_plan(
    request: Request,
    stream_id: str,
    streams: StreamServiceDep,
    plans: PlanServiceDep,
    tenant: TenantDep,
    deadline_ms: Annotated[
        DeadlineMs | SkipJsonSchema[None],
        Header(alias=DEADLINE_HEADER, description="a deadline shorter than the service's budget, in ms"),
    ] = None,
) -> Response:
    arrival = time.monotonic()
    try:
        with streams.metrics.track(arrival):
            # 0. Headers, then the stream itself: cheap 4xx before any admission decision.
            kind = require_body(request)
            try:
                streams.store.get(tenant.name, stream_id)
            except StreamError as error:
                raise stream_error(error, stream_id) from error
            # 1. Admit: refused ticks still keep their frame, so the history has no hole.
            try:
                deadline = plans.admit(arrival, deadline_ms)
            except Rejected:
                if plans.api is not None:
                    await _ingest(request, kind, streams, plans, tenant.name, stream_id)
                raise
            # 2. Decode one frame, keep it, pick the four to plan on.
            with plans.preparing(arrival):
                tick, decode_s = await _ingest(request, kind, streams, plans, tenant.name, stream_id)
            # 3. Submit: the micro-batcher, with /plan's requests.
            result, stats = await unless_disconnected(request, plans.submit(tick.item, deadline))
            # 4. Encode: /plan's answer and the stream's state.
            body = plans.encode(result, stats, decode_s, arrival)
            info = tick.window.info
            response = StreamPlanResponse.model_construct(
                **dict(body),
                stream=StreamTick(
                    id=stream_id,
                    tick=info.ticks,
                    timestamps=list(tick.window.timestamps),
                    frames_held=info.frames_held,
                    expires_at=dt.datetime.fromtimestamp(info.expires_at, tz=dt.UTC),
                ),
            )
            return Response(response.model_dump_json(), media_type=JSON)
    except Rejected as rejection:
        retry = str(plans.settings.retry_after_s)
        raise ApiError(503, rejection.code, rejection.reason, headers={"Retry-After": retry}) from rejection


async def _ingest(
    request: Request, kind: str, streams: StreamService, plans: PlanServiceDep, tenant: str, stream_id: str
) -> tuple[IngestedTick, float]:
    """Read the tick's body, then keep its frame and build the model input in the thread pool."""
    blob, fields = await read_tick(request, kind)
    ego = fields.ego_status.to_ego_status()
    k = fields.k_or(plans.settings.default_k)
    api = plans.api
    if api is None:
        raise Rejected(REJECT_NOT_ACCEPTING, "the model is still loading")
    began = time.monotonic()
    try:
        tick = await run_in_threadpool(
            streams.prepare, api, tenant, stream_id, blob, fields.timestamp, ego, k
        )
    except StreamError as error:
        raise stream_error(error, stream_id) from error
    return tick, time.monotonic() - began


__all__ = ["STREAM_ID_PATTERN", "router"]
