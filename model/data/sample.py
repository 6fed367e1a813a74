"""The benchmark's sample type and the planner's view of it (NAVSIM's Scene and AgentInput).

A ``DrivingSample`` is one scene at its current frame (t = 0): the map, the other agents and the
logged (expert) ego motion on the 10 Hz timeline of ``model.data.agents``, all in the ego frame at
t = 0 (NAVSIM's local frame); the ego status; the expert trajectory (8 poses at 0.5 s); and a
camera (``FrameSource``) that yields history and future frames at any resolution. Procedural
samples render their frames from any ego pose; samples loaded from NAVSIM/OpenScene read JPEGs and
have no map (their ``scorer_context`` raises).

The planner sees only ``AgentInput``: ego status, the ego's past poses and the camera history.
``previous_agent_input`` is the same view one frame (0.5 s) earlier, for NAVSIM v2's two-frame
extended comfort. Samples of the hard split also carry traffic lights, the data for reactive traffic
and their stage-2 follow-up scenes (``model.data.hard``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from model.data.agents import AgentTracks, time_index
from model.data.geometry import to_global, to_local
from model.data.roads import RoadMap
from model.data.scene_builder import driving_command
from model.data.traffic_lights import TrafficLights
from model.evaluation.pdm import ScorerContext, poses_to_states
from model.types import (
    FRAME_INTERVAL_S,
    NUM_FUTURE_FRAMES,
    NUM_HISTORY_FRAMES,
    NUM_POSES,
    POSE_INTERVAL_S,
    EgoStatus,
    validate_trajectory,
)

if TYPE_CHECKING:
    from model.evaluation.reactive import ReactiveTraffic

HISTORY_TIMES_S = tuple(-FRAME_INTERVAL_S * (NUM_HISTORY_FRAMES - 1 - i) for i in range(NUM_HISTORY_FRAMES))
FUTURE_TIMES_S = tuple(FRAME_INTERVAL_S * (i + 1) for i in range(NUM_FUTURE_FRAMES))
POSE_TIMES_S = tuple(POSE_INTERVAL_S * (i + 1) for i in range(NUM_POSES))


class FrameSource(Protocol):
    """Front-camera frames of one sample, RGB uint8 (K, H, W, 3)."""

    def frames(
        self, times_s: tuple[float, ...], poses: np.ndarray | None, height: int, width: int
    ) -> np.ndarray:
        """Frames at ``times_s``; ``poses`` (K, 3) are the camera's ego poses (None: as logged)."""
        ...


def trajectory_frame_poses(trajectory: np.ndarray) -> np.ndarray:
    """The 9 future-frame poses (t = 0.5 .. 4.5 s) of an 8-pose plan: its poses plus one more.

    The 4.5 s pose is extrapolated from the last two poses at constant velocity and yaw rate.
    """
    trajectory = validate_trajectory(trajectory)
    last, previous = trajectory[-1], trajectory[-2]
    step_in_previous = to_local(last[:2], previous)  # the last step, seen from the pose before it
    extra_xy = to_global(step_in_previous, last)  # ... repeated from the last pose
    extra = np.array([extra_xy[0], extra_xy[1], last[2] + (last[2] - previous[2])])
    return np.concatenate([trajectory, extra[None]])


@dataclass(frozen=True)
class AgentInput:
    """What a planner may see (NAVSIM AgentInput): ego status, past ego poses, camera history."""

    token: str
    ego_status: EgoStatus
    ego_history: np.ndarray  # (4, 3) ego poses at t = -1.5 .. 0 s in the current ego frame
    camera: FrameSource

    def camera_frames(self, height: int, width: int) -> np.ndarray:
        """(4, H, W, 3) uint8 front-camera history, oldest first."""
        return self.camera.frames(HISTORY_TIMES_S, None, height, width)


@dataclass(frozen=True)
class DrivingSample:
    """One benchmark sample; see the module docstring. Arrays are in the ego frame at t = 0."""

    token: str
    split: str
    index: int
    seed: int
    kind: str
    road_map: RoadMap | None
    agents: AgentTracks
    ego_poses: np.ndarray  # (T, 3) logged rear-axle poses on the 10 Hz timeline
    ego_status: EgoStatus
    expert_trajectory: np.ndarray  # (8, 3)
    camera: FrameSource
    reference_trajectory: np.ndarray | None = None  # PDM-Closed-style reference (8, 3)
    reference_progress: float = 0.0
    # hard split (``model.data.hard``); None / () elsewhere
    traffic_lights: TrafficLights | None = None
    reactive: ReactiveTraffic | None = None
    follow_ups: tuple[Any, ...] = ()  # stage-2 scenes: (start (3,) in this frame, DrivingSample)
    synthetic: bool = False  # a stage-2 follow-up: no human-penalty filter (NAVSIM)
    # hard split: this scene 0.5 s earlier, with its own follow-ups (NAVSIM's two-stage previous frame)
    previous_frame: Any = None

    @property
    def driving_command(self) -> str:
        return self.ego_status.driving_command

    @property
    def ego_history(self) -> np.ndarray:
        """(4, 3) ego poses at the history frames' times."""
        return self.ego_poses[[time_index(t) for t in HISTORY_TIMES_S]]

    def agent_input(self) -> AgentInput:
        return AgentInput(self.token, self.ego_status, self.ego_history, _HistoryOnly(self.camera))

    def history_frames(self, height: int, width: int) -> np.ndarray:
        """(4, H, W, 3) uint8 frames at t = -1.5, -1.0, -0.5, 0 s."""
        return self.camera.frames(HISTORY_TIMES_S, None, height, width)

    def future_frames(self, height: int, width: int, trajectory: np.ndarray | None = None) -> np.ndarray:
        """(9, H, W, 3) uint8 frames at t = 0.5 .. 4.5 s: as logged, or seen driving ``trajectory`` (8, 3).

        For a counterfactual trajectory the frames are the TRUE views from its poses (other agents
        replay their log); the 4.5 s pose is extrapolated (``trajectory_frame_poses``).
        """
        poses = None if trajectory is None else trajectory_frame_poses(trajectory)
        return self.camera.frames(FUTURE_TIMES_S, poses, height, width)

    def scorer_context(self) -> ScorerContext:
        """The PDM scorer's view of this scene (``model.evaluation.pdm.ScorerContext``)."""
        if self.road_map is None:
            raise ValueError(f"sample {self.token} has no map: it cannot be PDM-scored")
        logged = poses_to_states(self.ego_poses)
        previous = logged[time_index(-PREVIOUS_FRAME_S)]
        return ScorerContext(
            road_map=self.road_map,
            agents=self.agents,
            ego_velocity=np.asarray(self.ego_status.velocity),
            ego_acceleration=np.asarray(self.ego_status.acceleration),
            reference_progress=self.reference_progress,
            traffic_lights=self.traffic_lights,
            history_states=logged[: time_index(0.0) + 1],
            human_trajectory=None if self.synthetic else self.expert_trajectory,
            previous_velocity=previous[3:5].copy(),  # body frame = that frame's axes
            reactive=self.reactive,
        )

    def previous_agent_input(self) -> AgentInput:
        """The planner's view one frame earlier (t = -0.5 s), in that frame's ego coordinates.

        Its history reaches t = -2.0 s, before the logged timeline: that ego pose is extrapolated
        back from t = -1.5 s at constant velocity and the other agents are drawn as at t = -1.5 s.
        """
        times = tuple(t - PREVIOUS_FRAME_S for t in HISTORY_TIMES_S)
        origin = self.ego_poses[time_index(-PREVIOUS_FRAME_S)]
        world = np.stack([self._pose_at(t) for t in times])
        status_state = poses_to_states(self.ego_poses)[time_index(-PREVIOUS_FRAME_S)]
        route = to_local(self.road_map.route, origin) if self.road_map is not None else None
        command = driving_command(route, np.zeros(2)) if route is not None else self.driving_command
        status = EgoStatus(
            velocity=(float(status_state[3]), float(status_state[4])),
            acceleration=(float(status_state[5]), float(status_state[6])),
            driving_command=command,
        )
        history = np.concatenate([to_local(world[:, :2], origin), (world[:, 2:] - origin[2])], axis=1)
        camera = _ShiftedHistory(self.camera, times, world)
        return AgentInput(f"{self.token}@-{PREVIOUS_FRAME_S:g}s", status, history, camera)

    def previous_expert_trajectory(self) -> np.ndarray:
        """(8, 3) the logged plan of the previous frame: poses at t = 0 .. 3.5 s in the t = -0.5 s frame."""
        origin = self.ego_poses[time_index(-PREVIOUS_FRAME_S)]
        poses = self.logged_poses_at(tuple(t - PREVIOUS_FRAME_S for t in POSE_TIMES_S))
        return np.concatenate([to_local(poses[:, :2], origin), poses[:, 2:] - origin[2]], axis=1)

    def _pose_at(self, t_s: float) -> np.ndarray:
        """Logged ego pose at ``t_s``; before the timeline, extrapolated at the first step's velocity."""
        index = time_index(t_s)
        if index >= 0:
            return self.ego_poses[index]
        first, second = self.ego_poses[0], self.ego_poses[1]
        steps = -index
        return np.array([*(first[:2] - steps * (second[:2] - first[:2])), first[2]])

    def logged_poses_at(self, times_s: tuple[float, ...]) -> np.ndarray:
        return self.ego_poses[[time_index(t) for t in times_s]]


PREVIOUS_FRAME_S = 0.5


class _ShiftedHistory:
    """History frames of the previous frame: asked for t = -1.5 .. 0, renders t - 0.5 s from the
    given world poses (planners see it like any camera history)."""

    def __init__(self, source: FrameSource, times_s: tuple[float, ...], poses: np.ndarray) -> None:
        self._source, self._times, self._poses = source, times_s, poses

    def frames(self, times_s, poses, height, width):
        if poses is not None or tuple(times_s) != HISTORY_TIMES_S:
            raise ValueError("a planner may only see the history frames")
        return self._source.frames(self._times, self._poses, height, width)


class _HistoryOnly:
    """A FrameSource wrapper that refuses future frames (no label leakage to planners)."""

    def __init__(self, source: FrameSource) -> None:
        self._source = source

    def frames(self, times_s, poses, height, width):
        if poses is not None or max(times_s) > 1e-9:
            raise ValueError("a planner may only see history frames (t <= 0)")
        return self._source.frames(times_s, None, height, width)
