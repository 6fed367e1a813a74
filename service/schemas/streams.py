"""Request and response models of the per-vehicle streams (``/streams``).

A stream is opened for one camera size; each tick then carries **one** new frame of that size, the
ego status and the tick's timestamp, and the server plans on the four frames the model takes (t - 1.5,
-1.0, -0.5, 0 s) from the stream's history. A tick's answer is ``/plan``'s plus the stream's state.
"""

from __future__ import annotations

import datetime as dt
import math
from typing import Annotated

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from model.types import NUM_HISTORY_FRAMES
from service.schemas.frames import Base64Frame
from service.schemas.plan import PlanFields, PlanResponse
from service.schemas.types import INTEGRAL

MAX_CAMERA_SIDE = 8192
STREAM_ID_PATTERN = r"^[A-Za-z0-9._:-]{1,64}$"
FRAME_FIELD = "frame"
FRAME_DESCRIPTION = (
    "one JPEG or PNG frame of the front camera, the tick's newest, at the size the stream was opened for"
)

StreamId = Annotated[
    str,
    Field(
        pattern=STREAM_ID_PATTERN,
        description="1-64 letters, digits or `._:-`; unique among the caller's live streams",
        examples=["vehicle-0007"],
    ),
]
CameraSide = Annotated[int, Field(ge=1, le=MAX_CAMERA_SIDE), INTEGRAL]


def _finite(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError("must be a finite number of seconds")
    return value


class StreamCreate(BaseModel):
    """The ``POST /streams`` body: the camera size every tick's frame will have."""

    model_config = ConfigDict(extra="forbid", strict=True)

    width: CameraSide = Field(description=f"frame width in pixels, 1..{MAX_CAMERA_SIDE}")
    height: CameraSide = Field(description=f"frame height in pixels, 1..{MAX_CAMERA_SIDE}")
    id: StreamId | None = Field(default=None, description="the stream's id; absent or null: one is made up")


class StreamPublic(BaseModel):
    """A live stream."""

    id: str
    width: int
    height: int
    frames_needed: int = Field(
        default=NUM_HISTORY_FRAMES, description="frames the model takes per plan (t - 1.5, -1.0, -0.5, 0 s)"
    )
    frames_held: int = Field(description="frames the stream holds now, at the model's resolution")
    ticks: int = Field(description="ticks received so far")
    newest_timestamp: float | None = Field(description="the newest frame's timestamp; null before the first")
    ttl_s: float = Field(description="seconds of idleness after which the stream expires")
    expires_at: dt.datetime = Field(description="when it expires unless used again")


class StreamTickFields(PlanFields):
    """What a tick carries besides its frame (both body variants)."""

    timestamp: Annotated[float, AfterValidator(_finite)] = Field(
        description="the tick's time in seconds (any origin, one clock per stream), after the previous "
        "tick's; the model's frames are picked from the history by it",
        examples=[12.5],
    )


class StreamTickRequest(StreamTickFields):
    """The ``application/json`` body of a tick: the fields and the frame as a base64 string."""

    frame: Base64Frame


class StreamTick(BaseModel):
    """The stream's side of a tick's answer."""

    id: str
    tick: int = Field(description="ticks received so far, this one included")
    timestamps: list[float] = Field(description="the timestamps of the four frames planned on, oldest first")
    frames_held: int
    expires_at: dt.datetime


class StreamPlanResponse(PlanResponse):
    """The JSON answer of a tick: ``/plan``'s answer and the stream's state."""

    stream: StreamTick
