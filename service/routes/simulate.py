"""The ``/simulate`` job API: create, read, list, follow (Server-Sent Events), download the video,
cancel; and ``GET /webhooks/secret``, the caller's webhook signing key.

``POST /simulate`` answers 202 with ``Location`` and the job object; the video is made later by a
worker (the embedded one of ``worlddrive serve``, or standalone ``worlddrive worker`` processes on a
shared Redis). The body is read by the same code as ``/plan``'s (:mod:`service.requests`); every
client mistake is a 4xx naming the field; an unreachable queue is a 503.

Every job belongs to the tenant whose key created it, and every route here sees the queue through
``SimulationJobs.for_tenant`` (the caller's jobs only): another tenant's job answers 404, exactly as
an unknown id, so a probe cannot even learn that the id exists; the list holds the caller's jobs;
an ``Idempotency-Key`` replays only the caller's own job. A tenant over its request rate or its cap
of queued jobs gets 429 with ``Retry-After`` (``service.quotas``).
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import secrets
import time
from collections.abc import AsyncIterator
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Depends, Header, Query, Request
from fastapi.responses import JSONResponse, Response, StreamingResponse
from pydantic import BaseModel, Field
from pydantic.json_schema import SkipJsonSchema
from starlette.concurrency import run_in_threadpool

from service.deps import SettingsDep, SimulationJobsDep, TenantDep, TenantLimitsDep, limit_simulate_rate
from service.errors import ApiError, invalid_input
from service.request_ids import current_request_id
from service.requests import JSON, MULTIPART, FramesUpload, read_frames_upload, require_body
from service.schemas.errors import error_responses
from service.schemas.frames import form_schema
from service.schemas.simulate import (
    DEFAULT_FPS,
    MAX_IDEMPOTENCY_KEY,
    MAX_SEED,
    SimulateFields,
    SimulateRequest,
    SimulationJobPublic,
    SimulationJobsPublic,
    job_public,
)
from service.simulate.component import SimulationJobs, TenantJobs
from service.simulate.webhooks import SIGNATURE_HEADER, TIMESTAMP_HEADER, InvalidWebhookError
from service.tenants import Tenant
from service.uploads import decode_frames, resize_frames
from worker.jobs import Job, JobSpec, JobStatus, SimulationInput
from worker.queue import IdempotencyConflictError, OwnerQueueFullError, QueueUnavailableError

router = APIRouter(tags=["simulate"])

# A job's sequence number (next_cursor), within SQLite's INTEGER; empty, like absent, is the first page.
Cursor = Annotated[str, Field(pattern=r"^[0-9]{0,18}$")]
IdempotencyKey = Annotated[str, Field(min_length=1, max_length=MAX_IDEMPOTENCY_KEY)]
REQUEST_MODELS = (SimulateRequest,)  # JSON request bodies; create_app adds them to the OpenAPI components
_FORM, _ = form_schema(SimulateFields, "#/components/schemas/{model}")


# Server-Sent Events of a job: how often the store is read, and a comment line that keeps proxies
# from closing an idle stream.
EVENTS_POLL_S = 0.25
EVENTS_KEEPALIVE_S = 15.0


def fingerprint(upload: FramesUpload[SimulateFields]) -> str:
    """What an Idempotency-Key is bound to: the frames' bytes and every field."""
    digest = hashlib.sha256()
    for blob in upload.frames:
        digest.update(hashlib.sha256(blob).digest())
    fields = upload.fields
    trajectory = np.asarray(fields.trajectory, dtype=np.float32).tolist()
    parts: list[object] = [trajectory, fields.steps, fields.seed, fields.fps]
    if fields.webhook is not None:  # absent: the fingerprint of a request made before webhooks
        parts.append(fields.webhook)
    digest.update(json.dumps(parts).encode())
    return digest.hexdigest()


def _unavailable(error: QueueUnavailableError) -> ApiError:
    return ApiError(503, "queue_unavailable", str(error), headers={"Retry-After": "5"})


def _frames_at(blobs: list[bytes], size: tuple[int, int], max_pixels: int) -> np.ndarray:
    """Decode and resize to the world model's size (bilinear, as ``WorldDrive.prepare_frames``)."""
    return resize_frames(decode_frames(blobs, "frames", max_pixels, size), size)


def _job_response(job: Job, status_code: int, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(job_public(job).model_dump(mode="json"), status_code=status_code, headers=headers)


def _view(jobs: SimulationJobs, tenant: Tenant) -> TenantJobs:
    """The queue as the caller sees it (its own jobs only)."""
    try:
        return jobs.for_tenant(tenant.name)
    except QueueUnavailableError as error:
        raise _unavailable(error) from error


def _not_found(job_id: str) -> ApiError:
    """The answer for an unknown id and for another tenant's job alike: nothing says which."""
    return ApiError(404, "not_found", f"no simulation job {job_id!r}", "id")


async def _get_job(view: TenantJobs, job_id: str) -> Job:
    try:
        job = await run_in_threadpool(view.get, job_id)
    except QueueUnavailableError as error:
        raise _unavailable(error) from error
    if job is None:
        raise _not_found(job_id)
    return job


@router.post(
    "/simulate",
    status_code=202,
    summary="Simulate: queue a future-video job for four frames and a trajectory",
    description=(
        "Send four front-camera frames (JPEG or PNG, oldest first) and a trajectory of 8 poses "
        "[x, y, heading] as multipart/form-data (`frames` files, `trajectory` JSON text, optional `steps`, "
        "`seed`, `fps`) or as JSON with base64 frames. Answers 202 with `Location` and the job; poll "
        "`GET /simulate/{id}` and fetch `GET /simulate/{id}/video` (H.264 MP4, 9 frames 0.5 s apart) once "
        "`succeeded`, or follow `GET /simulate/{id}/events` (Server-Sent Events), or give a `webhook` "
        "URL to be called once it is done. An `Idempotency-Key` header makes a retry return the same job "
        "(422 if reused with a different request); keys, like jobs, are the caller's own. 429: the "
        "caller's request rate or queued-jobs cap."
    ),
    response_model=SimulationJobPublic,
    responses=error_responses(400, 401, 413, 415, 422, 429, 503),
    dependencies=[Depends(limit_simulate_rate)],
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                MULTIPART: _FORM,
                JSON: {"schema": {"$ref": "#/components/schemas/SimulateRequest"}},
            },
        }
    },
)
async def create_simulation(
    request: Request,
    jobs: SimulationJobsDep,
    settings: SettingsDep,
    tenant: TenantDep,
    limits: TenantLimitsDep,
    idempotency_key: Annotated[
        IdempotencyKey | SkipJsonSchema[None],
        Header(alias="Idempotency-Key", description="a retry with the same key returns the same job"),
    ] = None,
) -> JSONResponse:
    kind = require_body(request)
    # 1. Prepare: parse and validate everything, decode and resize the frames.
    upload = await read_frames_upload(request, kind, SimulateFields, SimulateRequest)
    fields = upload.fields
    trajectory = np.asarray(fields.trajectory, dtype=np.float32)
    if fields.steps is not None and fields.steps > settings.simulation_max_steps:
        raise invalid_input("steps", f"must be within 1..{settings.simulation_max_steps}, got {fields.steps}")
    if fields.webhook is not None:
        try:
            jobs.webhooks.check(fields.webhook)
        except InvalidWebhookError as error:
            raise invalid_input("webhook", str(error)) from error
    preset, size, default_steps = jobs.job_shape()
    frames = await run_in_threadpool(_frames_at, upload.frames, size, settings.max_image_pixels)
    spec = JobSpec(
        preset=preset,
        height=size[0],
        width=size[1],
        steps=fields.steps or default_steps,
        seed=fields.seed if fields.seed is not None else secrets.randbelow(MAX_SEED + 1),
        fps=fields.fps or DEFAULT_FPS,
    )
    # 2. Submit, unless too many jobs wait already.
    if jobs.queue_full():
        raise ApiError(
            503,
            "queue_full",
            f"{settings.simulation_max_queued} simulation jobs are waiting; retry later",
            headers={"Retry-After": "30"},
        )
    try:
        job, created = await run_in_threadpool(
            _view(jobs, tenant).submit,
            spec,
            SimulationInput(frames=frames, trajectory=trajectory),
            idempotency_key,
            fingerprint(upload),
            current_request_id(),
            fields.webhook,
        )
    except QueueUnavailableError as error:
        raise _unavailable(error) from error
    except IdempotencyConflictError as error:
        raise invalid_input("Idempotency-Key", str(error)) from error
    except OwnerQueueFullError as error:
        raise limits.queue_full(tenant.name, error.queued, error.limit) from error
    (jobs.metrics.submitted if created else jobs.metrics.replayed).inc()
    headers = {"Location": f"/simulate/{job.id}"}
    if not created:
        headers["Idempotent-Replayed"] = "true"
    return _job_response(job, 202, headers)


@router.get(
    "/simulate",
    summary="The caller's recent simulation jobs, newest first",
    response_model=SimulationJobsPublic,
    responses=error_responses(401, 422, 503),
)
async def list_simulations(
    jobs: SimulationJobsDep,
    tenant: TenantDep,
    limit: Annotated[int, Query(ge=1, le=100, description="jobs per page")] = 20,
    cursor: Annotated[
        Cursor | SkipJsonSchema[None],
        Query(description="next_cursor of the previous page; absent or empty: the newest jobs"),
    ] = None,
) -> SimulationJobsPublic:
    try:
        found, next_cursor = await run_in_threadpool(_view(jobs, tenant).list_jobs, limit, cursor or None)
    except QueueUnavailableError as error:
        raise _unavailable(error) from error
    return SimulationJobsPublic(data=[job_public(job) for job in found], next_cursor=next_cursor)


@router.get(
    "/simulate/{job_id}",
    summary="A simulation job: status, progress, queue position, error",
    response_model=SimulationJobPublic,
    responses=error_responses(401, 404, 503),
)
async def get_simulation(jobs: SimulationJobsDep, tenant: TenantDep, job_id: str) -> JSONResponse:
    return _job_response(await _get_job(_view(jobs, tenant), job_id), 200)


@router.get(
    "/simulate/{job_id}/video",
    summary="The simulated future video (H.264 MP4)",
    response_class=Response,
    responses={
        200: {"content": {"video/mp4": {}}, "description": "9 frames, 0.5 s of driving apart"},
        206: {"content": {"video/mp4": {}}, "description": "the requested byte range"},
        409: {"description": "the job has not succeeded (yet)"},
        410: {"description": "the video was deleted after the retention period"},
        416: {"description": "the Range header is outside the file"},
        **error_responses(401, 404, 503),
    },
)
async def get_simulation_video(
    request: Request, jobs: SimulationJobsDep, tenant: TenantDep, job_id: str
) -> Response:
    view = _view(jobs, tenant)
    job = await _get_job(view, job_id)
    if job.status is JobStatus.EXPIRED:
        raise ApiError(410, "expired", f"the video of {job_id} was deleted after the retention period", "id")
    if job.status is not JobStatus.SUCCEEDED:
        waiting = "is not ready yet" if not job.status.terminal else "has no video"
        raise ApiError(409, "not_ready", f"job {job_id} is {job.status.value} and {waiting}", "id")
    try:
        video = await run_in_threadpool(view.read_video, job_id)
    except QueueUnavailableError as error:
        raise _unavailable(error) from error
    if video is None:  # expired between the two reads
        raise ApiError(410, "expired", f"the video of {job_id} was deleted after the retention period", "id")
    headers = {
        "Content-Disposition": f'inline; filename="{job_id}.mp4"',
        "Cache-Control": "private, max-age=3600",
        "Accept-Ranges": "bytes",
    }
    byte_range = _byte_range(request.headers.get("range"), len(video))
    if byte_range is None:
        return Response(video, media_type="video/mp4", headers=headers)
    start, end = byte_range
    headers["Content-Range"] = f"bytes {start}-{end}/{len(video)}"
    return Response(video[start : end + 1], status_code=206, media_type="video/mp4", headers=headers)


def _byte_range(header: str | None, size: int) -> tuple[int, int] | None:
    """The (first, last) byte of a single ``Range: bytes=...`` request (Safari plays video only with
    ranges); None for no or a multi-range header (the whole file is sent). Unsatisfiable: 416."""
    if not header or not header.startswith("bytes=") or "," in header:
        return None
    first, _, last = header.removeprefix("bytes=").strip().partition("-")
    try:
        if first == "":  # the last N bytes
            start, end = max(0, size - int(last)), size - 1
        else:
            start, end = int(first), min(int(last), size - 1) if last else size - 1
    except ValueError:
        return None
    if start > end or start >= size:
        raise ApiError(
            416, "range_not_satisfiable", f"{header} is outside 0..{size - 1}", "Range",
            headers={"Content-Range": f"bytes */{size}"},
        )  # fmt: skip
    return start, end


@router.post(
    "/simulate/{job_id}/cancel",
    status_code=202,
    summary="Cancel a job: at once if queued, at the next denoising step if running",
    response_model=SimulationJobPublic,
    responses={409: {"description": "the job already finished"}, **error_responses(401, 404, 503)},
)
async def cancel_simulation(jobs: SimulationJobsDep, tenant: TenantDep, job_id: str) -> JSONResponse:
    view = _view(jobs, tenant)
    before = await _get_job(view, job_id)
    if before.status.terminal and before.status is not JobStatus.CANCELED:
        raise ApiError(409, "already_finished", f"job {job_id} is already {before.status.value}", "id")
    try:
        job = await run_in_threadpool(view.cancel, job_id)
    except QueueUnavailableError as error:
        raise _unavailable(error) from error
    if job is None:
        raise _not_found(job_id)
    jobs.metrics.canceled.labels(before.status.value).inc()
    return _job_response(job, 202)


# One event of the stream (OpenAPI 3.1 documents an event stream by the schema of one event): its
# data is the job object, or for `gone` the job's id, or for `error` the service's error body.
EVENT_SCHEMA = {
    "type": "object",
    "required": ["event", "data"],
    "properties": {
        "event": {"type": "string", "enum": ["status", "progress", "gone", "error"]},
        "id": {"type": "string", "pattern": "^[0-9]+$"},
        "data": {
            "type": "string",
            "contentMediaType": "application/json",
            "contentSchema": {
                "anyOf": [
                    {"$ref": "#/components/schemas/SimulationJobPublic"},
                    {"type": "object", "required": ["id"], "properties": {"id": {"type": "string"}}},
                    {"$ref": "#/components/schemas/ErrorResponse"},
                ]
            },
        },
    },
}


def _event(sequence: int, kind: str, data: str) -> str:
    return f"id: {sequence}\nevent: {kind}\ndata: {data}\n\n"


async def job_events(view: TenantJobs, first: Job) -> AsyncIterator[str]:
    """The Server-Sent Events of one job: an ``status`` event with the job object now, another at
    every status change and a ``progress`` event at every other change (denoising step, queue
    position, cancellation requested), ending after the event of a terminal status. The store is
    read every EVENTS_POLL_S, so the client does not poll; an idle stream gets a comment line every
    EVENTS_KEEPALIVE_S. A job that vanishes (its record purged) ends the stream with ``gone``; an
    unreachable queue with ``error`` (the client reconnects, as EventSource does by itself)."""
    job: Job | None = first
    last: tuple[object, ...] | None = None
    sequence = 0
    quiet_since = time.monotonic()
    while True:
        if job is None:
            sequence += 1
            yield _event(sequence, "gone", json.dumps({"id": first.id}))
            return
        state = (job.status, job.progress_step, job.progress_total, job.queue_position, job.cancel_requested)
        if state != last:
            sequence += 1
            kind = "status" if last is None or job.status != last[0] else "progress"
            yield _event(sequence, kind, job_public(job).model_dump_json())
            last, quiet_since = state, time.monotonic()
            if job.status.terminal:
                return
        elif time.monotonic() - quiet_since >= EVENTS_KEEPALIVE_S:
            yield ": keep-alive\n\n"
            quiet_since = time.monotonic()
        await asyncio.sleep(EVENTS_POLL_S)
        try:
            job = await run_in_threadpool(view.get, first.id)
        except QueueUnavailableError as error:
            sequence += 1
            detail = {"code": "queue_unavailable", "field": None, "reason": str(error)}
            body = {"error": {**detail, "request_id": current_request_id()}}
            yield _event(sequence, "error", json.dumps(body))
            return


@router.get(
    "/simulate/{job_id}/events",
    summary="Follow a job: Server-Sent Events of its status and progress, until it is terminal",
    description=(
        "A `text/event-stream`: `event: status` with the job object at once and at every status change, "
        "`event: progress` at every denoising step or queue-position change, ending after the event of a "
        "terminal status (succeeded, failed, canceled, expired). Each event's `data` is the job object of "
        "`GET /simulate/{id}`."
    ),
    response_class=StreamingResponse,
    responses={
        200: {"content": {"text/event-stream": {"schema": EVENT_SCHEMA}}, "description": "the events"},
        **error_responses(401, 404, 503),
    },  # fmt: skip
)
async def simulation_events(jobs: SimulationJobsDep, tenant: TenantDep, job_id: str) -> StreamingResponse:
    view = _view(jobs, tenant)
    first = await _get_job(view, job_id)  # 404 (or 503) before the stream starts
    return StreamingResponse(
        job_events(view, first),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )


class WebhookSecretPublic(BaseModel):
    secret: str = Field(description="the key this tenant's webhook deliveries are signed with")
    signature_header: str = SIGNATURE_HEADER
    timestamp_header: str = TIMESTAMP_HEADER
    scheme: str = Field(
        default="v1=<hex HMAC-SHA256 under the secret of '<timestamp>.<raw body>'>",
        description="how the signature header is computed",
    )


@router.get(
    "/webhooks/secret",
    summary="The caller's webhook signing key",
    response_model=WebhookSecretPublic,
    responses=error_responses(401, 404),
)
async def webhook_secret(jobs: SimulationJobsDep, tenant: TenantDep) -> WebhookSecretPublic:
    if not jobs.webhooks.enabled:
        raise ApiError(404, "webhooks_off", "webhooks are off on this service (WORLDDRIVE_WEBHOOK_HOSTS)")
    return WebhookSecretPublic(secret=jobs.webhooks.tenant_secret(tenant.name))
