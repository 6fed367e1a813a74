"""Request and response models of ``POST /plan``.

Poses are ``[x, y, heading]`` in metres and radians in the current ego frame (x forward, y left),
``NUM_POSES`` of them at 0.5 s steps starting at t = 0.5 s.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from model.types import DRIVING_COMMANDS, NUM_HISTORY_FRAMES, NUM_POSES, EgoStatus, InvalidInputError
from model.worlddrive import MAX_TOP_K
from service.uploads import FRAMES_PART_SCHEMA

DrivingCommand = Literal["left", "straight", "right", "unknown"]
assert tuple(DrivingCommand.__args__) == DRIVING_COMMANDS  # type: ignore[attr-defined]

MAX_K = MAX_TOP_K  # the largest k a request may ask: the model's own limit
SUB_SCORE_NAMES = ("imitation", "nc", "dac", "ttc", "comfort", "ep")
Pose = tuple[float, float, float]


class EgoStatusIn(BaseModel):
    """The ego vehicle's state at t = 0 (SI units, ego frame)."""

    model_config = ConfigDict(extra="forbid")

    velocity: tuple[float, float] = Field(description="[vx, vy] in m/s", examples=[[8.0, 0.0]])
    acceleration: tuple[float, float] = Field(description="[ax, ay] in m/s^2", examples=[[0.2, 0.0]])
    driving_command: DrivingCommand = Field(description="the route's command", examples=["straight"])

    def to_ego_status(self, prefix: str = "ego_status") -> EgoStatus:
        """Validate physical bounds (finite, not absurd); errors name ``ego_status.<field>``."""
        try:
            return EgoStatus(tuple(self.velocity), tuple(self.acceleration), self.driving_command)
        except InvalidInputError as error:
            raise InvalidInputError(f"{prefix}.{error.field}", error.reason) from error


class PlanJsonRequest(BaseModel):
    """The ``application/json`` variant of ``/plan``: frames as base64 strings."""

    model_config = ConfigDict(extra="forbid")

    frames: list[str] = Field(
        min_length=NUM_HISTORY_FRAMES,
        max_length=NUM_HISTORY_FRAMES,
        description="base64 JPEG or PNG frames of the front camera, oldest first: t = -1.5, -1.0, -0.5, 0 s",
    )
    ego_status: EgoStatusIn
    k: int = Field(default=5, ge=1, le=MAX_K, description="candidates to return")


# The multipart/form-data variant, for the OpenAPI document (the route parses the form itself).
MULTIPART_SCHEMA: dict[str, object] = {
    "type": "object",
    "required": ["frames", "ego_status"],
    "properties": {
        "frames": FRAMES_PART_SCHEMA,
        "ego_status": {
            "type": "string",
            "description": 'JSON: {"velocity": [vx, vy], "acceleration": [ax, ay], '
            '"driving_command": "left" | "straight" | "right" | "unknown"}',
            "example": '{"velocity": [8.0, 0.0], "acceleration": [0.0, 0.0], "driving_command": "straight"}',
        },
        "k": {"type": "integer", "minimum": 1, "maximum": MAX_K, "default": 5},
    },
}


class Trajectory(BaseModel):
    poses: list[Pose] = Field(min_length=NUM_POSES, max_length=NUM_POSES)


class SubScores(BaseModel):
    """The rewarder's sub-scores of one candidate (probabilities in [0, 1])."""

    imitation: float
    nc: float
    dac: float
    ttc: float
    comfort: float
    ep: float


class Candidate(BaseModel):
    poses: list[Pose] = Field(min_length=NUM_POSES, max_length=NUM_POSES)
    reward: float
    planner_score: float
    scores: SubScores


class ModelInfo(BaseModel):
    preset: str
    checkpoint: str | None = Field(description="the loaded checkpoint directory; null for random weights")


class PlanResponse(BaseModel):
    trajectory: Trajectory = Field(description="the selected candidate's poses")
    selected: int = Field(description="index of the selected candidate in `candidates`")
    candidates: list[Candidate]
    timing_ms: dict[str, float] = Field(
        description="decode, queue_wait, the model's stages (encoders, planner, rewarder), model (the "
        "batch's whole forward) and server_total"
    )
    batch_size: int = Field(description="requests in the micro-batch that carried this one")
    model: ModelInfo
