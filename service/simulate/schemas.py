"""Response bodies of the ``/simulate`` job API (``SimulationJobPublic`` is the job object)."""

from __future__ import annotations

import datetime as dt
from typing import Literal

from pydantic import BaseModel, Field

from model.types import NUM_FUTURE_FRAMES
from worker.jobs import Job, JobStatus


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


class JobUrls(BaseModel):
    self: str
    video: str
    cancel: str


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
        created_at=_time(job.created_at),
        started_at=_time(job.started_at),
        finished_at=_time(job.finished_at),
        expires_at=_time(job.expires_at),
        error=None if job.error is None else JobErrorPublic(code=job.error.code, message=job.error.message),
        attempts=job.attempts,
        cancel_requested=job.cancel_requested,
        input=SimulationInputPublic(**spec.__dict__),
        request_id=job.request_id,
        video=video,
        urls=JobUrls(self=base, video=f"{base}/video", cancel=f"{base}/cancel"),
    )
