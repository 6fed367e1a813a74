"""The ego's front camera in the loop: the benchmark's renderer at the ego's true pose each tick.

``model.data.camera.render_view`` draws the ground from a bird's-eye raster that covers
x in [-40, 170] m, |y| <= 85 m of its road map's frame. A route is longer than that, so the map
(with the agents and signals) is re-expressed in an *anchor* frame, a recent ego pose, and the
raster is rebuilt when the ego gets near the raster's edge or turns away from the anchor's heading.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from model.data.agents import AgentTracks
from model.data.camera import render_view
from model.data.geometry import poses_to_local, rotation
from model.data.roads import RoadMap
from model.data.traffic_lights import TrafficLights

ANCHOR_MAX_AHEAD_M = 60.0
ANCHOR_MAX_SIDE_M = 35.0
ANCHOR_MAX_TURN_RAD = np.radians(35.0)
ANCHOR_BACK_M = 20.0  # the anchor is put this far behind the ego, so the raster covers its past view too


class EgoCamera:
    """Renders (H, W, 3) uint8 frames of a map-frame scene from map-frame ego poses."""

    def __init__(self, road_map: RoadMap, height: int, width: int) -> None:
        self.road_map = road_map
        self.height, self.width = height, width
        self.anchor: np.ndarray | None = None
        self.local_map: RoadMap | None = None

    def _anchor_for(self, pose: np.ndarray) -> None:
        local = poses_to_local(pose[None], self.anchor)[0] if self.anchor is not None else None
        if (
            local is not None
            and -ANCHOR_BACK_M / 2 < local[0] < ANCHOR_MAX_AHEAD_M
            and abs(local[1]) < ANCHOR_MAX_SIDE_M
            and abs(local[2]) < ANCHOR_MAX_TURN_RAD
        ):
            return
        back = rotation(pose[2]) @ np.array([-ANCHOR_BACK_M, 0.0])
        self.anchor = np.array([pose[0] + back[0], pose[1] + back[1], pose[2]])
        self.local_map = self.road_map.transformed(self.anchor)

    def render(self, pose: np.ndarray, agents: AgentTracks, lights: TrafficLights | None) -> np.ndarray:
        """The view from map-frame rear-axle ``pose`` of one-step ``agents`` and ``lights``."""
        self._anchor_for(np.asarray(pose, dtype=np.float64))
        assert self.anchor is not None and self.local_map is not None
        local_agents = agents
        if len(agents):
            local_agents = replace(
                agents,
                poses=poses_to_local(agents.poses, self.anchor),
                velocities=np.einsum("ij,atj->ati", rotation(-self.anchor[2]), agents.velocities),
            )
        local_lights = lights.transformed(self.anchor) if lights is not None else None
        local_pose = poses_to_local(np.asarray(pose)[None], self.anchor)[0]
        return render_view(
            self.local_map, local_agents, local_pose, -1.5, self.height, self.width, local_lights
        )
