"""The ``/simulate`` job API: create, read, list, download the video, cancel.

``POST /simulate`` answers 202 with ``Location`` and the job object; the video is made later by a
worker (the embedded one of ``worlddrive serve``, or standalone ``worlddrive worker`` processes on a
shared Redis). The body is read by the same code as ``/plan``'s (:mod:`service.requests`); every
client mistake is a 4xx naming the field; an unreachable queue is a 503.
"""

from __future__ import annotations

import hashlib
import json
import secrets
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Header, Query, Request
from fastapi.responses import JSONResponse, Response
from pydantic import Field
from pydantic.json_schema import SkipJsonSchema
from starlette.concurrency import run_in_threadpool

from service.deps import SettingsDep, SimulationJobsDep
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
from service.simulate.component import SimulationJobs
from service.uploads import decode_frames, resize_frames
from worker.jobs import Job, JobSpec, JobStatus, SimulationInput
from worker.queue import IdempotencyConflictError, QueueUnavailableError

router = APIRouter(tags=["simulate"])

# A job's sequence number (next_cursor), within SQLite's INTEGER; empty, like absent, is the first page.
Cursor = Annotated[str, Field(pattern=r"^[0-9]{0,18}$")]
IdempotencyKey = Annotated[str, Field(min_length=1, max_length=MAX_IDEMPOTENCY_KEY)]
REQUEST_MODELS = (SimulateRequest,)  # JSON request bodies; create_app adds them to the OpenAPI components
_FORM, _ = form_schema(SimulateFields, "#/components/schemas/{model}")


def fingerprint(upload: FramesUpload[SimulateFields]) -> str:
    """What an Idempotency-Key is bound to: the frames' bytes and every field."""
    digest = hashlib.sha256()
    for blob in upload.frames:
        digest.update(hashlib.sha256(blob).digest())
    fields = upload.fields
    trajectory = np.asarray(fields.trajectory, dtype=np.float32).tolist()
    digest.update(json.dumps([trajectory, fields.steps, fields.seed, fields.fps]).encode())
    return digest.hexdigest()


def _unavailable(error: QueueUnavailableError) -> ApiError:
    return ApiError(503, "queue_unavailable", str(error), headers={"Retry-After": "5"})


def _frames_at(blobs: list[bytes], size: tuple[int, int], max_pixels: int) -> np.ndarray:
    """Decode and resize to the world model's size (bilinear, as ``WorldDrive.prepare_frames``)."""
    return resize_frames(decode_frames(blobs, "frames", max_pixels, size), size)


def _job_response(job: Job, status_code: int, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(job_public(job).model_dump(mode="json"), status_code=status_code, headers=headers)


async def _get_job(jobs: SimulationJobs, job_id: str) -> Job:
    try:
        job = await run_in_threadpool(jobs.job_queue().get, job_id)
    except QueueUnavailableError as error:
        raise _unavailable(error) from error
    if job is None:
        raise ApiError(404, "not_found", f"no simulation job {job_id!r}", "id")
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
        "`succeeded`. An `Idempotency-Key` header makes a retry return the same job (422 if reused with a "
        "different request)."
    ),
    response_model=SimulationJobPublic,
    responses=error_responses(400, 401, 413, 415, 422, 503),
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
            jobs.job_queue().submit,
            spec,
            SimulationInput(frames=frames, trajectory=trajectory),
            idempotency_key,
            fingerprint(upload),
            current_request_id(),
        )
    except QueueUnavailableError as error:
        raise _unavailable(error) from error
    except IdempotencyConflictError as error:
        raise invalid_input("Idempotency-Key", str(error)) from error
    (jobs.metrics.submitted if created else jobs.metrics.replayed).inc()
    headers = {"Location": f"/simulate/{job.id}"}
    if not created:
        headers["Idempotent-Replayed"] = "true"
    return _job_response(job, 202, headers)


@router.get(
    "/simulate",
    summary="Recent simulation jobs, newest first",
    response_model=SimulationJobsPublic,
    responses=error_responses(401, 422, 503),
)
async def list_simulations(
    jobs: SimulationJobsDep,
    limit: Annotated[int, Query(ge=1, le=100, description="jobs per page")] = 20,
    cursor: Annotated[
        Cursor | SkipJsonSchema[None],
        Query(description="next_cursor of the previous page; absent or empty: the newest jobs"),
    ] = None,
) -> SimulationJobsPublic:
    try:
        found, next_cursor = await run_in_threadpool(jobs.job_queue().list_jobs, limit, cursor or None)
    except QueueUnavailableError as error:
        raise _unavailable(error) from error
    return SimulationJobsPublic(data=[job_public(job) for job in found], next_cursor=next_cursor)


@router.get(
    "/simulate/{job_id}",
    summary="A simulation job: status, progress, queue position, error",
    response_model=SimulationJobPublic,
    responses=error_responses(401, 404, 503),
)
async def get_simulation(jobs: SimulationJobsDep, job_id: str) -> JSONResponse:
    return _job_response(await _get_job(jobs, job_id), 200)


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
async def get_simulation_video(request: Request, jobs: SimulationJobsDep, job_id: str) -> Response:
    job = await _get_job(jobs, job_id)
    if job.status is JobStatus.EXPIRED:
        raise ApiError(410, "expired", f"the video of {job_id} was deleted after the retention period", "id")
    if job.status is not JobStatus.SUCCEEDED:
        waiting = "is not ready yet" if not job.status.terminal else "has no video"
        raise ApiError(409, "not_ready", f"job {job_id} is {job.status.value} and {waiting}", "id")
    try:
        video = await run_in_threadpool(jobs.job_queue().read_video, job_id)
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
async def cancel_simulation(jobs: SimulationJobsDep, job_id: str) -> JSONResponse:
    before = await _get_job(jobs, job_id)
    if before.status.terminal and before.status is not JobStatus.CANCELED:
        raise ApiError(409, "already_finished", f"job {job_id} is already {before.status.value}", "id")
    try:
        job = await run_in_threadpool(jobs.job_queue().cancel, job_id)
    except QueueUnavailableError as error:
        raise _unavailable(error) from error
    if job is None:
        raise ApiError(404, "not_found", f"no simulation job {job_id!r}", "id")
    jobs.metrics.canceled.labels(before.status.value).inc()
    return _job_response(job, 202)
