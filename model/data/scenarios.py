"""Hand-made scenes in the ego frame at t = 0, for tests, examples and sanity checks.

``straight_road`` is a straight road along +x with the ego lane centred on y = 0 (lanes of
``lane_width`` stacked to the left, all driving along +x); ``constant_agent`` and
``moving_agent`` are single tracks on the 10 Hz timeline. ``context`` bundles them for the scorer.
"""

from __future__ import annotations

import numpy as np

from model.data.agents import DT_S, TIMELINE_START_S, TIMELINE_STEPS, AgentTracks
from model.data.roads import Lane, Marking, RoadMap


def straight_road(
    lanes: int = 2, lane_width: float = 3.5, x_range: tuple[float, float] = (-60.0, 200.0)
) -> RoadMap:
    """A straight road; lane 0 (the ego's, on the route) is centred on y = 0, others to its left."""
    x = np.arange(x_range[0], x_range[1] + 1e-9, 0.5)
    lane_list = [
        Lane(f"lane_{i}", np.stack([x, np.full_like(x, i * lane_width)], -1), lane_width, on_route=i == 0)
        for i in range(lanes)
    ]
    low, high = -lane_width / 2, (lanes - 0.5) * lane_width
    polygon = np.array([[x[0], low], [x[-1], low], [x[-1], high], [x[0], high]])
    markings = [Marking(np.stack([x, np.full_like(x, y)], -1), "white", False) for y in (low, high)]
    markings += [
        Marking(np.stack([x, np.full_like(x, (i + 0.5) * lane_width)], -1), "white", True)
        for i in range(lanes - 1)
    ]
    return RoadMap(
        lanes=tuple(lane_list),
        drivable_polygons=(polygon,),
        intersection_polygons=(),
        markings=tuple(markings),
        route=lane_list[0].centerline,
        kind="straight",
    )


def moving_agent(
    start: tuple[float, float],
    velocity: tuple[float, float],
    size: tuple[float, float, float] = (4.5, 1.9, 1.6),
    kind: str = "vehicle",
    name: str = "agent",
) -> AgentTracks:
    """One agent moving at constant ``velocity`` (m/s), at ``start`` (box centre) at t = 0."""
    t = TIMELINE_START_S + DT_S * np.arange(TIMELINE_STEPS)
    vx, vy = velocity
    heading = float(np.arctan2(vy, vx)) if np.hypot(vx, vy) > 1e-6 else 0.0
    poses = np.stack([start[0] + vx * t, start[1] + vy * t, np.full_like(t, heading)], -1)
    return AgentTracks(
        ids=(name,),
        kinds=(kind,),
        poses=poses[None],
        velocities=np.tile(np.array([vx, vy], dtype=np.float64), (1, TIMELINE_STEPS, 1)),
        sizes=np.array([size], dtype=np.float64),
        colors=np.array([[200, 30, 35]], dtype=np.uint8),
    )


def constant_agent(
    position: tuple[float, float],
    heading: float = 0.0,
    size=(4.5, 1.9, 1.6),
    kind: str = "vehicle",
    name="agent",
) -> AgentTracks:
    """One agent standing still."""
    tracks = moving_agent(position, (0.0, 0.0), size, kind, name)
    tracks.poses[..., 2] = heading
    return tracks


def merge(*tracks: AgentTracks) -> AgentTracks:
    """Concatenate agent tracks."""
    if not tracks:
        return AgentTracks.empty()
    return AgentTracks(
        ids=tuple(i for t in tracks for i in t.ids),
        kinds=tuple(k for t in tracks for k in t.kinds),
        poses=np.concatenate([t.poses for t in tracks]),
        velocities=np.concatenate([t.velocities for t in tracks]),
        sizes=np.concatenate([t.sizes for t in tracks]),
        colors=np.concatenate([t.colors for t in tracks]),
    )


def constant_speed_plan(speed: float, lateral: float = 0.0) -> np.ndarray:
    """(8, 3) plan straight along +x at ``speed`` (optionally drifting to y = ``lateral`` at 4 s)."""
    t = 0.5 * np.arange(1, 9)
    y = lateral * (t / 4.0) ** 2
    heading = np.arctan2(np.gradient(y, t), speed) if speed > 0 else np.zeros(8)
    return np.stack([speed * t, y, heading], -1)


def two_way_road(lane_width: float = 3.5, x_range: tuple[float, float] = (-60.0, 200.0)) -> RoadMap:
    """A straight two-way road: the ego lane ``main_f0`` on y = 0 (along +x, on the route) and the
    oncoming lane ``main_b0`` on y = ``lane_width`` (driving along -x)."""
    x = np.arange(x_range[0], x_range[1] + 1e-9, 0.5)
    forward = Lane("main_f0", np.stack([x, np.zeros_like(x)], -1), lane_width, on_route=True)
    backward = Lane("main_b0", np.stack([x[::-1], np.full_like(x, lane_width)], -1), lane_width)
    low, high = -lane_width / 2, 1.5 * lane_width
    polygon = np.array([[x[0], low], [x[-1], low], [x[-1], high], [x[0], high]])
    markings = [Marking(np.stack([x, np.full_like(x, y)], -1), "white", False) for y in (low, high)]
    markings.append(Marking(np.stack([x, np.full_like(x, lane_width / 2)], -1), "yellow", False))
    return RoadMap(
        lanes=(forward, backward),
        drivable_polygons=(polygon,),
        intersection_polygons=(),
        markings=tuple(markings),
        route=forward.centerline,
        kind="straight",
    )


def arc_plan(speed: float, curvature: float) -> np.ndarray:
    """(8, 3) plan along a circular arc of signed ``curvature`` (1/m, left positive) at ``speed``."""
    arc = speed * 0.5 * np.arange(1, 9)
    if abs(curvature) < 1e-12:
        return np.stack([arc, np.zeros(8), np.zeros(8)], -1)
    heading = curvature * arc
    return np.stack([np.sin(heading) / curvature, (1.0 - np.cos(heading)) / curvature, heading], -1)
