"""Request and response models of the ``/simulate`` job API (``SimulationJobPublic`` is the job object).

Bounds the pydantic models do not check themselves (``json_schema_extra``) are checked by
``model.types.validate_trajectory`` (errors name ``trajectory``); ``steps`` is also at most
``WORLDDRIVE_SIMULATION_MAX_STEPS``, which the app's OpenAPI document states
(:func:`document_max_steps`). A pose's distance from the ego (at most 200 m) is a bound on two
numbers together, which a JSON schema cannot state; the description says it.
"""

from __future__ import annotations

import datetime as dt
import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator
from pydantic_core import PydanticCustomError

from model.types import (
    MAX_POSE_DISTANCE_M,
    NUM_FUTURE_FRAMES,
    NUM_POSES,
    InvalidInputError,
    validate_trajectory,
)
from service.schemas.frames import Base64Frames
from service.schemas.types import INTEGRAL
from worker.jobs import Job, JobStatus, WebhookStatus

MAX_SEED = 2**31 - 1
MAX_FPS = 30.0
DEFAULT_FPS = 2.0  # the future frames are 0.5 s apart: real time
MAX_IDEMPOTENCY_KEY = 255
MAX_WEBHOOK_URL = 2048

_COORDINATE = {"type": "number", "minimum": -MAX_POSE_DISTANCE_M, "maximum": MAX_POSE_DISTANCE_M}
_HEADING = {"type": "number", "minimum": -4 * math.pi, "maximum": 4 * math.pi}
TrajectoryIn = Annotated[
    list[list[float]],
    Field(
        description=f"{NUM_POSES} poses [x, y, heading] (m, m, rad; ego frame; 0.5 s apart from t = 0.5 s), "
        f"each within {MAX_POSE_DISTANCE_M:g} m of the ego, headings within +-4 pi",
        examples=[[[2.0 * (i + 1), 0.0, 0.0] for i in range(NUM_POSES)]],
        json_schema_extra={
            "minItems": NUM_POSES,
            "maxItems": NUM_POSES,
            "items": {
                "type": "array",
                "prefixItems": [_COORDINATE, _COORDINATE, _HEADING],
                "minItems": 3,
                "maxItems": 3,
            },
        },
    ),
]


class SimulateFields(BaseModel):
    """What a ``POST /simulate`` request carries besides its frames (both body variants)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    trajectory: TrajectoryIn
    steps: Annotated[int, Field(ge=1), INTEGRAL] | None = Field(
        default=None, description="denoising steps; absent or null: the model's default"
    )
    seed: Annotated[int, Field(ge=0, le=MAX_SEED), INTEGRAL] | None = Field(
        default=None, description="noise seed; absent or null: random"
    )
    fps: Annotated[float, Field(gt=0, le=MAX_FPS)] | None = Field(
        default=None, description=f"frame rate of the video; absent or null: {DEFAULT_FPS:g} (real time)"
    )
    webhook: (
        Annotated[str, Field(min_length=1, max_length=MAX_WEBHOOK_URL, json_schema_extra={"format": "uri"})]
        | None
    ) = Field(
        default=None,
        description="an http(s) URL to POST the job to, signed, once it is succeeded, failed or canceled; "
        "its host must be one of the service's WORLDDRIVE_WEBHOOK_HOSTS (webhooks are off without them)",
    )

    @field_validator("trajectory", mode="before")
    @classmethod
    def _check_poses(cls, value: object) -> list[list[float]]:
        """``model.types.validate_trajectory``'s rules; every error names ``trajectory`` itself."""
        return checked_poses(value)


def checked_poses(value: object) -> list[list[float]]:
    """``value`` if it is ``NUM_POSES`` valid poses of JSON numbers (not strings or booleans), else a
    validation error whose message is the reason."""
    expected = f"expected {NUM_POSES} poses of [x, y, heading] numbers"
    numbers = isinstance(value, list) and all(
        isinstance(pose, list) and all(isinstance(x, int | float) and not isinstance(x, bool) for x in pose)
        for pose in value
    )
    if not numbers:
        raise PydanticCustomError("poses", expected)
    try:
        return validate_trajectory(value).tolist()
    except InvalidInputError as error:
        raise PydanticCustomError("poses", error.reason) from error
    except ValueError as error:  # ragged poses
        raise PydanticCustomError("poses", expected) from error


class SimulateRequest(SimulateFields):
    """The ``application/json`` body of ``POST /simulate``: the fields and the frames as base64 strings."""

    frames: Base64Frames


def document_max_steps(schema: dict[str, Any], max_steps: int) -> None:
    """State ``steps <= max_steps`` (a setting) in every ``steps`` property of an OpenAPI document's
    simulate request bodies (the JSON component and the inline multipart schema)."""
    targets = [schema["components"]["schemas"]["SimulateRequest"]["properties"]["steps"]]
    content = schema["paths"]["/simulate"]["post"]["requestBody"]["content"]
    targets.append(content["multipart/form-data"]["schema"]["properties"]["steps"])
    for target in targets:
        for variant in target.get("anyOf", [target]):
            if variant.get("type") == "integer":
                variant["maximum"] = max_steps


class Progress(BaseModel):
    step: int = Field(description="denoising steps done")
    total: int = Field(description="denoising steps of the job")
    fraction: float = Field(description="step / total")


class JobErrorPublic(BaseModel):
    code: str = Field(description="attempts_exhausted | runner_error | bad_payload | canceled")
    message: str


class SimulationInputPublic(BaseModel):
    preset: str
    height: int
    width: int
    steps: int
    seed: int
    fps: float


class VideoPublic(BaseModel):
    content_type: Literal["video/mp4"] = "video/mp4"
    codec: Literal["h264"] = "h264"
    bytes: int
    frames: int = NUM_FUTURE_FRAMES
    duration_s: float


class WebhookPublic(BaseModel):
    url: str
    status: WebhookStatus = Field(description="pending (until delivered or given up), delivered, failed")
    attempts: int = Field(description="deliveries tried so far")
    error: str | None = Field(description="why the last try failed")


class JobUrls(BaseModel):
    self: str
    video: str
    cancel: str
    events: str


class SimulationJobPublic(BaseModel):
    """A simulation job. Terminal states (succeeded, failed, canceled, expired) never change, except a
    succeeded job becoming expired when its video is deleted after the retention period."""

    id: str
    object: Literal["simulation"] = "simulation"
    status: JobStatus
    progress: Progress
    queue_position: int | None = Field(description="jobs ahead of this one while queued (0: next)")
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
    expires_at: dt.datetime | None = Field(description="when the video (if any) is deleted")
    error: JobErrorPublic | None
    attempts: int
    cancel_requested: bool
    input: SimulationInputPublic
    request_id: str | None = Field(description="the X-Request-ID of the POST /simulate that created the job")
    video: VideoPublic | None = Field(description="set once succeeded, until expired")
    webhook: WebhookPublic | None = Field(default=None, description="the completion webhook, if asked for")
    urls: JobUrls


class SimulationJobsPublic(BaseModel):
    data: list[SimulationJobPublic]
    next_cursor: str | None = Field(description="pass as ?cursor= for the next (older) page; null at the end")


def _time(value: float | None) -> dt.datetime | None:
    return None if value is None else dt.datetime.fromtimestamp(value, tz=dt.UTC)


def job_public(job: Job) -> SimulationJobPublic:
    """The API view of a queue record."""
    spec = job.spec
    total = job.progress_total or spec.steps
    base = f"/simulate/{job.id}"
    video = None
    if job.status is JobStatus.SUCCEEDED and job.video_bytes is not None:
        video = VideoPublic(bytes=job.video_bytes, duration_s=round(NUM_FUTURE_FRAMES / spec.fps, 3))
    return SimulationJobPublic(
        id=job.id,
        status=job.status,
        progress=Progress(
            step=job.progress_step,
            total=total,
            fraction=round(job.progress_step / total, 4) if total else 0.0,
        ),
        queue_position=job.queue_position,
        created_at=dt.datetime.fromtimestamp(job.created_at, tz=dt.UTC),
        started_at=_time(job.started_at),
        finished_at=_time(job.finished_at),
        expires_at=_time(job.expires_at),
        error=None if job.error is None else JobErrorPublic(code=job.error.code, message=job.error.message),
        attempts=job.attempts,
        cancel_requested=job.cancel_requested,
        input=SimulationInputPublic(**spec.__dict__),
        request_id=job.request_id,
        video=video,
        webhook=None
        if job.webhook_url is None or job.webhook_status is None
        else WebhookPublic(
            url=job.webhook_url,
            status=job.webhook_status,
            attempts=job.webhook_attempts,
            error=job.webhook_error,
        ),
        urls=JobUrls(self=base, video=f"{base}/video", cancel=f"{base}/cancel", events=f"{base}/events"),
    )
