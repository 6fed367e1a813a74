"""Request and response models of ``POST /plan``.

Poses are ``[x, y, heading]`` in metres and radians in the current ego frame (x forward, y left),
``NUM_POSES`` of them at 0.5 s steps starting at t = 0.5 s. Bounds the pydantic models do not check
themselves (``json_schema_extra``) are checked by ``model.types.EgoStatus``, whose errors name the
field (``ego_status.velocity``); the schema states them so clients and fuzzers know them.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from model.types import (
    DRIVING_COMMANDS,
    MAX_ACCELERATION_MPS2,
    MAX_SPEED_MPS,
    NUM_POSES,
    EgoStatus,
    InvalidInputError,
)
from model.worlddrive import MAX_TOP_K
from service.schemas.frames import Base64Frames
from service.schemas.types import INTEGRAL

MAX_K = MAX_TOP_K  # the largest k a request may ask: the model's own limit, defined there once
SUB_SCORE_NAMES = ("imitation", "nc", "dac", "ttc", "comfort", "ep")

DrivingCommand = Literal["left", "straight", "right", "unknown"]
assert tuple(DrivingCommand.__args__) == DRIVING_COMMANDS  # type: ignore[attr-defined]


_SPEED = {"type": "number", "minimum": -MAX_SPEED_MPS, "maximum": MAX_SPEED_MPS}
_ACCELERATION = {"type": "number", "minimum": -MAX_ACCELERATION_MPS2, "maximum": MAX_ACCELERATION_MPS2}
Velocity = Annotated[
    tuple[float, float],
    Field(
        description=f"[vx, vy] in m/s, each within +-{MAX_SPEED_MPS:g}",
        examples=[[8.0, 0.0]],
        json_schema_extra={"prefixItems": [_SPEED, _SPEED]},
    ),
]
Acceleration = Annotated[
    tuple[float, float],
    Field(
        description=f"[ax, ay] in m/s^2, each within +-{MAX_ACCELERATION_MPS2:g}",
        examples=[[0.2, 0.0]],
        json_schema_extra={"prefixItems": [_ACCELERATION, _ACCELERATION]},
    ),
]


class EgoStatusIn(BaseModel):
    """The ego vehicle's state at t = 0 (SI units, ego frame)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    velocity: Velocity
    acceleration: Acceleration
    driving_command: DrivingCommand = Field(description="the route's command", examples=["straight"])

    def to_ego_status(self, prefix: str = "ego_status") -> EgoStatus:
        """Validate physical bounds (finite, not absurd); errors name ``ego_status.<field>``."""
        try:
            return EgoStatus(self.velocity, self.acceleration, self.driving_command)
        except InvalidInputError as error:
            raise InvalidInputError(f"{prefix}.{error.field}", error.reason) from error


class PlanFields(BaseModel):
    """What a ``/plan`` request carries besides its frames (both body variants)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    ego_status: EgoStatusIn
    k: Annotated[int, Field(ge=1, le=MAX_K), INTEGRAL] | None = Field(
        default=None,
        description=f"candidates to return, 1..{MAX_K}; absent or null: the service's default "
        "(WORLDDRIVE_DEFAULT_K)",
    )

    def k_or(self, default: int) -> int:
        return default if self.k is None else self.k


class PlanRequest(PlanFields):
    """The ``application/json`` body of ``/plan``: the fields and the frames as base64 strings."""

    frames: Base64Frames


Pose = Annotated[
    tuple[float, float, float], Field(description="[x, y, heading]: metres, metres, radians (ego frame)")
]
Poses = Annotated[list[Pose], Field(min_length=NUM_POSES, max_length=NUM_POSES)]


class Trajectory(BaseModel):
    poses: Poses


class SubScores(BaseModel):
    """The rewarder's sub-scores of one candidate (probabilities in [0, 1])."""

    imitation: float
    nc: float
    dac: float
    ttc: float
    comfort: float
    ep: float


class Candidate(BaseModel):
    poses: Poses
    reward: float
    planner_score: float = Field(description="the planner's log-sum score S, by which candidates are ranked")
    scores: SubScores


class ModelInfo(BaseModel):
    preset: str
    checkpoint: str | None = Field(description="the loaded checkpoint directory; null for random weights")


class PlanResponse(BaseModel):
    """The JSON answer of ``/plan``."""

    trajectory: Trajectory = Field(description="the selected candidate's poses")
    selected: int = Field(description="index in `candidates` of the model's selection (highest reward)")
    candidates: list[Candidate] = Field(description="k candidates in planner-score order")
    timing_ms: dict[str, float] = Field(
        description="decode, queue_wait, the model's stages (encoders, planner, rewarder), model (the "
        "batch's whole forward) and server_total"
    )
    batch_size: int = Field(description="requests in the micro-batch that carried this one")
    model: ModelInfo
