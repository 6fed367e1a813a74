"""Request and response models of the browser page's helpers (``/web/...``)."""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

from service.schemas.frames import Base64Frame
from service.schemas.plan import MAX_K
from service.schemas.simulate import TrajectoryIn
from service.schemas.types import INTEGRAL


class SceneSummary(BaseModel):
    id: str
    index: int


class ScenesResponse(BaseModel):
    scenes: list[SceneSummary]


class SceneEgoStatus(BaseModel):
    velocity: list[float]
    acceleration: list[float]
    driving_command: str


class SceneDetail(BaseModel):
    id: str
    kind: str = Field(description="road layout of the procedural scene")
    ego_status: SceneEgoStatus
    frames: list[str] = Field(description="URLs of the four history frames, oldest first")
    frame_size: list[int] = Field(description="[height, width] of the frames")
    expert_trajectory: list[list[float]]


class RenderRequest(BaseModel):
    """Candidates of one ``/plan`` answer to draw. ``rewards`` has one entry per candidate and
    ``selected`` indexes ``candidates``: rules between fields, which the route checks (422)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    scene: str | None = Field(
        default=None, description="a scene id from GET /web/scenes; null: uploaded frames"
    )
    frame: Base64Frame | None = Field(
        default=None,
        description="camera view only, without a scene: the current frame, base64 JPEG or PNG",
    )
    candidates: Annotated[list[TrajectoryIn], Field(min_length=1, max_length=MAX_K)] = Field(
        description="the candidates' poses, as in the /plan answer"
    )
    rewards: list[float] = Field(description="one reward per candidate")
    selected: Annotated[int, Field(ge=0), INTEGRAL] = Field(
        default=0, description="index of the selected candidate"
    )
