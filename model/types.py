"""Driving I/O shared by the model, the benchmark and the service.

Conventions (NAVSIM): poses are (x, y, heading) in the current ego (rear-axle) frame, x forward,
y left, heading in radians, counter-clockwise; a trajectory is ``NUM_POSES`` poses at
``POSE_INTERVAL_S`` starting at t = 0.5 s. The ego status vector is
``[command one-hot (left, straight, right, unknown), vx, vy, ax, ay]`` in SI units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

NUM_POSES = 8  # trajectory poses, 4 s horizon
POSE_INTERVAL_S = 0.5
NUM_HISTORY_FRAMES = 4  # t = -1.5, -1.0, -0.5, 0 s (oldest first)
NUM_FUTURE_FRAMES = 9  # t = 0.5 .. 4.5 s
FRAME_INTERVAL_S = 0.5
DRIVING_COMMANDS: tuple[str, ...] = ("left", "straight", "right", "unknown")
EGO_STATUS_DIM = len(DRIVING_COMMANDS) + 4
# The PDM sub-scores the planner's five simulation heads predict, in the authors' order (the
# ``sim_keys`` of their ``navsim/agents/worlddrive/worlddrive_features.py``): the planner's heads,
# the training cache's per-anchor targets and the evaluations all index sub-scores this way.
SIM_KEYS: tuple[str, ...] = ("nc", "dac", "ep", "ttc", "comfort")

# Bounds beyond which a value is not a physical driving state (rejected, never clipped).
MAX_SPEED_MPS = 60.0
MAX_ACCELERATION_MPS2 = 20.0
MAX_POSE_DISTANCE_M = 200.0


class InvalidInputError(ValueError):
    """Bad driving input. ``field`` names the offending field, for 4xx answers."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


def _check_vector(field: str, values: object, length: int, bound: float) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if array.shape != (length,):
        raise InvalidInputError(field, f"expected {length} numbers, got shape {list(array.shape)}")
    if not np.all(np.isfinite(array)):
        raise InvalidInputError(field, "values must be finite (no NaN or inf)")
    if np.any(np.abs(array) > bound):
        raise InvalidInputError(field, f"magnitude above {bound:g} is not a physical value")
    return array


@dataclass(frozen=True)
class EgoStatus:
    """Ego velocity (m/s) and acceleration (m/s^2) in the ego frame, and the driving command."""

    velocity: tuple[float, float]
    acceleration: tuple[float, float]
    driving_command: str

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "velocity", tuple(_check_vector("velocity", self.velocity, 2, MAX_SPEED_MPS).tolist())
        )
        object.__setattr__(
            self,
            "acceleration",
            tuple(_check_vector("acceleration", self.acceleration, 2, MAX_ACCELERATION_MPS2).tolist()),
        )
        if self.driving_command not in DRIVING_COMMANDS:
            raise InvalidInputError(
                "driving_command", f"{self.driving_command!r} is not one of {list(DRIVING_COMMANDS)}"
            )

    @property
    def command_index(self) -> int:
        return DRIVING_COMMANDS.index(self.driving_command)

    def to_vector(self) -> np.ndarray:
        """The model's (8,) float32 status feature: one-hot command, then vx, vy, ax, ay."""
        vector = np.zeros(EGO_STATUS_DIM, dtype=np.float32)
        vector[self.command_index] = 1.0
        vector[4:6] = self.velocity
        vector[6:8] = self.acceleration
        return vector


def validate_trajectory(poses: object, field: str = "trajectory") -> np.ndarray:
    """Return ``poses`` as a (NUM_POSES, 3) float64 array, or raise naming ``field``."""
    array = (
        np.asarray(poses, dtype=np.float64) if not isinstance(poses, np.ndarray) else poses.astype(np.float64)
    )
    if array.shape != (NUM_POSES, 3):
        raise InvalidInputError(
            field, f"expected {NUM_POSES} poses of [x, y, heading], got shape {list(array.shape)}"
        )
    if not np.all(np.isfinite(array)):
        raise InvalidInputError(field, "poses must be finite (no NaN or inf)")
    if np.any(np.hypot(array[:, 0], array[:, 1]) > MAX_POSE_DISTANCE_M):
        raise InvalidInputError(field, f"a pose lies more than {MAX_POSE_DISTANCE_M:g} m from the ego")
    if np.any(np.abs(array[:, 2]) > 4 * math.pi):
        raise InvalidInputError(field, "headings must be radians within +-4 pi")
    return array
