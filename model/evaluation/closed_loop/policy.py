"""What a driving policy sees each planning tick and the interface it implements.

A policy is asked every ``TICK_S`` (0.5 s) of simulated time with an :class:`Observation`: the
front-camera frame just rendered at the ego's true pose, the four latest frames (t - 1.5, -1.0,
-0.5, 0 s, what ``/plan`` takes) and the ego status; privileged policies (the route-following
expert, the PDM-Closed-style reference) also get a :class:`WorldView` of the simulator's state.
It answers an (8, 3) trajectory in the ego frame at that tick, poses 0.5 s apart (NAVSIM's
convention), which the tracker then follows at 10 Hz.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from model.types import EgoStatus

if TYPE_CHECKING:
    from model.data.geometry import Path
    from model.data.roads import RoadMap
    from model.evaluation.closed_loop.routes import EpisodeSpec

TICK_S = 0.5  # planning period (2 Hz), the spacing of the camera history
SIM_DT_S = 0.1  # vehicle, tracker and traffic step (10 Hz)
STEPS_PER_TICK = int(round(TICK_S / SIM_DT_S))
# the in-process policies of ``planners`` (``make_policy``), in table order
POLICY_NAMES = ("worlddrive", "worlddrive-rewarder", "constant-velocity", "pdm-closed", "expert")


@dataclass(frozen=True)
class WorldView:
    """The simulator's state at a tick, in the map frame (privileged planners only).

    ``ego`` is the rear-axle pose (x, y, heading); agents are box centres. ``lights_red`` /
    ``lights_stop_s``: per traffic light on the ego's route, whether it is not green now (red or
    yellow) and the route arc length of its stop line.
    """

    time_s: float
    ego: np.ndarray  # (3,)
    ego_speed: float
    ego_acceleration: float
    route: Path
    road_map: RoadMap
    agent_ids: tuple[str, ...]
    agent_kinds: tuple[str, ...]
    agent_poses: np.ndarray  # (A, 3)
    agent_velocities: np.ndarray  # (A, 2) world frame
    agent_sizes: np.ndarray  # (A, 3) length, width, height
    route_stop_s: tuple[float, ...]
    route_light_state: tuple[int, ...]  # 0 green, 1 yellow, 2 red, per entry of route_stop_s
    cruise_speed: float


@dataclass(frozen=True)
class Observation:
    """One planning tick (see the module docstring)."""

    tick: int  # 0, 1, 2, ... one per planning tick
    timestamp_s: float  # simulated time of the tick (tick * TICK_S)
    frame: np.ndarray  # (H, W, 3) uint8: the front-camera frame just rendered at the ego's true pose
    frames: np.ndarray  # (4, H, W, 3) uint8: frames at t - 1.5, -1.0, -0.5, 0 s, oldest first
    ego_status: EgoStatus  # velocity, acceleration (ego frame), driving command
    privileged: WorldView | None = None  # for privileged planners; None for the others


class DrivingPolicy(Protocol):
    """A planner that drives: ``reset`` per episode, ``plan`` per tick, ``close`` at the end.

    Optional attributes read by the episode runner: ``needs_camera`` (default True; False skips
    rendering) and ``privileged`` (default False; True fills ``Observation.privileged``).
    """

    name: str

    def reset(self, episode: EpisodeSpec) -> None: ...

    def plan(self, observation: Observation) -> np.ndarray: ...

    def close(self) -> None: ...
