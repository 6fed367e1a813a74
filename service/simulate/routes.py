"""The ``/simulate`` job API: create, read, list, download the video, cancel.

``POST /simulate`` answers 202 with ``Location`` and the job object; the video is made later by a
worker (the embedded one of ``worlddrive serve``, or standalone ``worlddrive worker`` processes on a
shared Redis). Every client mistake is a 4xx naming the field; an unreachable queue is a 503.
"""

from __future__ import annotations

import hashlib
import json
import math
import secrets
from dataclasses import dataclass
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Header, Query, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, Field, ValidationError
from starlette.concurrency import run_in_threadpool

from model.types import NUM_HISTORY_FRAMES, NUM_POSES, validate_trajectory
from service.errors import ApiError, error_responses, invalid_input
from service.request_ids import current_request_id
from service.simulate.component import SimulationJobs
from service.simulate.schemas import SimulationJobPublic, SimulationJobsPublic, job_public
from service.uploads import (
    FRAMES_PART_SCHEMA,
    JSON,
    MULTIPART,
    decode_base64,
    decode_frames,
    form_files,
    read_form,
    require_media_type,
)
from worker.jobs import Job, JobSpec, JobStatus, SimulationInput
from worker.queue import IdempotencyConflictError, QueueUnavailableError

router = APIRouter(tags=["simulate"])

FORM_FIELDS = frozenset({"frames", "trajectory", "steps", "seed", "fps"})
MAX_SEED = 2**31 - 1
MAX_FPS = 30.0
DEFAULT_FPS = 2.0  # the future frames are 0.5 s apart: real time
MAX_IDEMPOTENCY_KEY = 255

_MULTIPART_SCHEMA: dict[str, object] = {
    "type": "object",
    "required": ["frames", "trajectory"],
    "properties": {
        "frames": FRAMES_PART_SCHEMA,
        "trajectory": {
            "type": "string",
            "description": f"JSON: {NUM_POSES} poses [x, y, heading] (m, m, rad; ego frame; 0.5 s apart)",
            "example": json.dumps([[2.0 * (i + 1), 0.0, 0.0] for i in range(NUM_POSES)]),
        },
        "steps": {"type": "integer", "minimum": 1, "description": "denoising steps (default: the model's)"},
        "seed": {"type": "integer", "minimum": 0, "maximum": MAX_SEED, "description": "default: random"},
        "fps": {"type": "number", "exclusiveMinimum": 0, "maximum": MAX_FPS, "default": DEFAULT_FPS},
    },
}


class SimulateJsonRequest(BaseModel):
    """The JSON variant of ``POST /simulate``: frames as base64 strings."""

    frames: list[str] = Field(min_length=NUM_HISTORY_FRAMES, max_length=NUM_HISTORY_FRAMES)
    trajectory: list[list[float]]
    steps: int | None = None
    seed: int | None = None
    fps: float | None = None


@dataclass(frozen=True)
class _Request:
    """A parsed ``POST /simulate`` body, before the frames are decoded."""

    blobs: list[bytes]
    trajectory: np.ndarray
    steps: int | None
    seed: int | None
    fps: float | None

    def fingerprint(self) -> str:
        digest = hashlib.sha256()
        for blob in self.blobs:
            digest.update(hashlib.sha256(blob).digest())
        digest.update(json.dumps([self.trajectory.tolist(), self.steps, self.seed, self.fps]).encode())
        return digest.hexdigest()


def _component(request: Request) -> SimulationJobs:
    return request.app.state.simulation


def _unavailable(error: QueueUnavailableError) -> ApiError:
    return ApiError(503, "queue_unavailable", str(error), headers={"Retry-After": "5"})


def _trajectory(value: object) -> np.ndarray:
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except json.JSONDecodeError as error:
            raise invalid_input("trajectory", f"not valid JSON ({error.msg})") from error
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise invalid_input("trajectory", f"expected {NUM_POSES} poses of [x, y, heading] numbers") from error
    return validate_trajectory(array, "trajectory").astype(np.float32)


def _text_field(form, name: str) -> str | None:
    values = form.getlist(name)
    if not values:
        return None
    if len(values) > 1 or not isinstance(values[0], str):
        raise invalid_input(name, "send it once, as a text field")
    return values[0].strip()


def _integer(text: str | int | None, name: str, low: int, high: int) -> int | None:
    if text is None:
        return None
    if isinstance(text, str):
        if not text.lstrip("+-").isdigit():
            raise invalid_input(name, f"must be an integer in {low}..{high}, got {text[:20]!r}")
        text = int(text)
    if not low <= text <= high:
        raise invalid_input(name, f"must be within {low}..{high}, got {text}")
    return text


def _fps(value: str | float | None) -> float | None:
    if value is None:
        return None
    try:
        fps = float(value)
    except ValueError as error:
        raise invalid_input("fps", f"must be a number in (0, {MAX_FPS:g}]") from error
    if not math.isfinite(fps) or not 0 < fps <= MAX_FPS:
        raise invalid_input("fps", f"must be within (0, {MAX_FPS:g}], got {value}")
    return fps


async def _read_request(request: Request, max_steps: int) -> _Request:
    kind = require_media_type(request, (MULTIPART, JSON))
    if kind == MULTIPART:
        form = await read_form(request, max_files=NUM_HISTORY_FRAMES + 4)
        unknown = sorted(set(form.keys()) - FORM_FIELDS)
        if unknown:
            raise invalid_input(unknown[0], f"unknown form field; expected {sorted(FORM_FIELDS)}")
        if "frames" not in form:
            raise invalid_input("frames", f"missing: send {NUM_HISTORY_FRAMES} files named 'frames'")
        blobs = await form_files(form, "frames")
        trajectory_text = _text_field(form, "trajectory")
        if trajectory_text is None:
            raise invalid_input("trajectory", f"missing: send {NUM_POSES} poses [x, y, heading] as JSON")
        trajectory = _trajectory(trajectory_text)
        steps = _integer(_text_field(form, "steps"), "steps", 1, max_steps)
        seed = _integer(_text_field(form, "seed"), "seed", 0, MAX_SEED)
        fps = _fps(_text_field(form, "fps"))
        return _Request(blobs, trajectory, steps, seed, fps)
    try:
        parsed = SimulateJsonRequest.model_validate_json(await request.body())
    except ValidationError as error:
        first = error.errors()[0]
        field = ".".join(str(part) for part in first.get("loc", ())) or "body"
        raise invalid_input(field, first.get("msg", "invalid value")) from error
    blobs = [decode_base64(text, f"frames[{i}]") for i, text in enumerate(parsed.frames)]
    return _Request(
        blobs,
        _trajectory(parsed.trajectory),
        _integer(parsed.steps, "steps", 1, max_steps),
        _integer(parsed.seed, "seed", 0, MAX_SEED),
        _fps(parsed.fps),
    )


def _frames_at(blobs: list[bytes], size: tuple[int, int], max_pixels: int) -> np.ndarray:
    """Decode and resize to the world model's size (bilinear, as ``WorldDrive.prepare_frames``)."""
    import cv2

    images = decode_frames(blobs, "frames", NUM_HISTORY_FRAMES, max_pixels, size)
    height, width = size
    return np.stack([cv2.resize(image, (width, height), interpolation=cv2.INTER_LINEAR) for image in images])


def _job_response(job: Job, status_code: int, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(job_public(job).model_dump(mode="json"), status_code=status_code, headers=headers)


async def _get_job(component: SimulationJobs, job_id: str) -> Job:
    try:
        job = await run_in_threadpool(component.queue.get, job_id)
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
                MULTIPART: {"schema": _MULTIPART_SCHEMA},
                JSON: {"schema": SimulateJsonRequest.model_json_schema()},
            },
        }
    },
)
async def create_simulation(
    request: Request,
    idempotency_key: Annotated[
        str | None,
        Header(alias="Idempotency-Key", min_length=1, max_length=MAX_IDEMPOTENCY_KEY),
    ] = None,
) -> JSONResponse:
    component = _component(request)
    settings = component.settings
    # 1. Prepare: parse and validate everything, decode and resize the frames.
    body = await _read_request(request, settings.simulation_max_steps)
    preset, size, default_steps = component.job_shape()
    frames = await run_in_threadpool(_frames_at, body.blobs, size, settings.max_image_pixels)
    spec = JobSpec(
        preset=preset,
        height=size[0],
        width=size[1],
        steps=body.steps or default_steps,
        seed=body.seed if body.seed is not None else secrets.randbelow(MAX_SEED + 1),
        fps=body.fps or DEFAULT_FPS,
    )
    # 2. Submit, unless too many jobs wait already.
    if component.queue_full():
        raise ApiError(
            503,
            "queue_full",
            f"{settings.simulation_max_queued} simulation jobs are waiting; retry later",
            headers={"Retry-After": "30"},
        )
    try:
        job, created = await run_in_threadpool(
            component.queue.submit,
            spec,
            SimulationInput(frames=frames, trajectory=body.trajectory),
            idempotency_key,
            body.fingerprint(),
            current_request_id(),
        )
    except QueueUnavailableError as error:
        raise _unavailable(error) from error
    except IdempotencyConflictError as error:
        raise invalid_input("Idempotency-Key", str(error)) from error
    (component.metrics.submitted if created else component.metrics.replayed).inc()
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
    request: Request,
    limit: Annotated[int, Query(ge=1, le=100, description="jobs per page")] = 20,
    cursor: Annotated[
        str | None, Query(max_length=20, description="next_cursor of the previous page")
    ] = None,
) -> SimulationJobsPublic:
    if cursor is not None and not cursor.isdigit():
        raise invalid_input("cursor", "not a cursor returned by this endpoint")
    component = _component(request)
    try:
        jobs, next_cursor = await run_in_threadpool(component.queue.list_jobs, limit, cursor)
    except QueueUnavailableError as error:
        raise _unavailable(error) from error
    return SimulationJobsPublic(data=[job_public(job) for job in jobs], next_cursor=next_cursor)


@router.get(
    "/simulate/{job_id}",
    summary="A simulation job: status, progress, queue position, error",
    response_model=SimulationJobPublic,
    responses=error_responses(401, 404, 503),
)
async def get_simulation(request: Request, job_id: str) -> JSONResponse:
    return _job_response(await _get_job(_component(request), job_id), 200)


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
async def get_simulation_video(request: Request, job_id: str) -> Response:
    component = _component(request)
    job = await _get_job(component, job_id)
    if job.status is JobStatus.EXPIRED:
        raise ApiError(410, "expired", f"the video of {job_id} was deleted after the retention period", "id")
    if job.status is not JobStatus.SUCCEEDED:
        waiting = "is not ready yet" if not job.status.terminal else "has no video"
        raise ApiError(409, "not_ready", f"job {job_id} is {job.status.value} and {waiting}", "id")
    try:
        video = await run_in_threadpool(component.queue.read_video, job_id)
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
async def cancel_simulation(request: Request, job_id: str) -> JSONResponse:
    component = _component(request)
    before = await _get_job(component, job_id)
    if before.status.terminal and before.status is not JobStatus.CANCELED:
        raise ApiError(409, "already_finished", f"job {job_id} is already {before.status.value}", "id")
    try:
        job = await run_in_threadpool(component.queue.cancel, job_id)
    except QueueUnavailableError as error:
        raise _unavailable(error) from error
    if job is None:
        raise ApiError(404, "not_found", f"no simulation job {job_id!r}", "id")
    component.metrics.canceled.labels(before.status.value).inc()
    return _job_response(job, 202)
