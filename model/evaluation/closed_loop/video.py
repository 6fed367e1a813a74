"""An MP4 of a recorded episode: the front camera beside a bird's-eye view, one frame per tick.

The camera panel is the episode re-rendered at the ego's pose of each tick (``camera.EgoCamera``,
at ``camera_size``, larger than what the policy saw); the bird's-eye panel, ego up, shows the
drivable area, lane centrelines, the route (blue), stop lines in their signal's colour, the other
agents, the ego (green) and the plan it is following (yellow). H.264 with PyAV, ``fps`` 2 by
default: real time, one frame per 0.5 s planning tick.
"""

from __future__ import annotations

import math
import tempfile
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np

from model.data.agents import AgentTracks
from model.data.geometry import box_corners
from model.data.traffic_lights import LAMP_COLORS
from model.evaluation.closed_loop.camera import EgoCamera
from model.evaluation.closed_loop.episode import EpisodeResult
from model.evaluation.closed_loop.routes import EpisodeSpec
from model.evaluation.ego import EGO_LENGTH_M, EGO_WIDTH_M, REAR_AXLE_TO_CENTER_M

BEV_METRES = 70.0  # side of the bird's-eye window
BEV_EGO_FROM_BOTTOM = 0.3


def _bev(spec: EpisodeSpec, result: EpisodeResult, tick: int, size: int) -> np.ndarray:
    pose = np.asarray(result.tick_poses[tick])
    scale = size / BEV_METRES
    c, s = math.cos(pose[2]), math.sin(pose[2])

    def pixels(points: np.ndarray) -> np.ndarray:
        d = np.asarray(points, dtype=np.float64)[..., :2] - pose[:2]
        forward = c * d[..., 0] + s * d[..., 1]
        left = -s * d[..., 0] + c * d[..., 1]
        u = size / 2 - left * scale
        v = size * (1 - BEV_EGO_FROM_BOTTOM) - forward * scale
        return np.round(np.stack([u, v], -1) * 16).astype(np.int32)

    image = np.full((size, size, 3), (70, 105, 55), dtype=np.uint8)
    road_map = spec.road_map
    cv2.fillPoly(image, [pixels(p) for p in road_map.drivable_polygons], (95, 95, 100), cv2.LINE_AA, 4)
    for lane in road_map.lanes:
        cv2.polylines(image, [pixels(lane.centerline)], False, (140, 140, 145), 1, cv2.LINE_AA, 4)
    cv2.polylines(image, [pixels(road_map.route)], False, (70, 130, 230), 2, cv2.LINE_AA, 4)
    lights = result.lights[tick]
    if lights is not None:
        for polygon, state in zip(lights.stop_lines, lights.states[:, 0], strict=True):
            cv2.fillPoly(image, [pixels(polygon)], tuple(int(x) for x in LAMP_COLORS[state]), cv2.LINE_AA, 4)
    agents = result.agent_states[tick]
    for j, agent in enumerate(spec.agents):
        corners = box_corners(agents[j, :2], np.asarray(agents[j, 2]), agent.size[0], agent.size[1])
        cv2.fillPoly(image, [pixels(corners)], tuple(int(x) for x in agent.color), cv2.LINE_AA, 4)
    plan = np.asarray(result.plans[tick])
    cv2.polylines(
        image, [pixels(np.concatenate([pose[None], plan]))], False, (250, 220, 40), 2, cv2.LINE_AA, 4
    )
    centre = pose[:2] + REAR_AXLE_TO_CENTER_M * np.array([c, s])
    ego = box_corners(centre, np.asarray(pose[2]), EGO_LENGTH_M, EGO_WIDTH_M)
    cv2.fillPoly(image, [pixels(ego)], (40, 200, 90), cv2.LINE_AA, 4)
    return image


def episode_frames(
    spec: EpisodeSpec, result: EpisodeResult, camera_size: tuple[int, int] = (192, 384)
) -> np.ndarray:
    """(ticks, H, W + H, 3) uint8 RGB frames: camera | bird's-eye view (needs ``record=True``)."""
    if not result.tick_poses:
        raise ValueError("the episode was not recorded: run_episode(..., record=True)")
    height, width = camera_size
    camera = EgoCamera(spec.road_map, height, width)
    frames = []
    for tick, pose in enumerate(result.tick_poses):
        agents = result.agent_states[tick]
        tracks = (
            AgentTracks(
                ids=tuple(a.name for a in spec.agents),
                kinds=tuple(a.kind for a in spec.agents),
                poses=agents[:, None, :],
                velocities=np.zeros((len(spec.agents), 1, 2)),
                sizes=np.array([a.size for a in spec.agents], dtype=np.float64).reshape(-1, 3),
                colors=np.array([a.color for a in spec.agents], dtype=np.uint8).reshape(-1, 3),
            )
            if spec.agents
            else AgentTracks.empty(1)
        )
        view = camera.render(np.asarray(pose), tracks, result.lights[tick])
        bev = _bev(spec, result, tick, height)
        text = f"t={tick * 0.5:4.1f}s  {result.policy}"
        cv2.putText(view, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        frames.append(np.concatenate([view, bev], axis=1))
    return np.stack(frames)


def write_mp4(frames: np.ndarray, path: str | Path, fps: float = 2.0) -> Path:
    """Encode (T, H, W, 3) uint8 RGB frames as H.264 (yuv420p; odd sides padded) at ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    height, width = frames.shape[1:3]
    frames = np.pad(frames, ((0, 0), (0, height % 2), (0, width % 2), (0, 0)), mode="edge")
    with tempfile.TemporaryDirectory(prefix="worlddrive-episode-") as directory:
        scratch = Path(directory) / "episode.mp4"
        with av.open(str(scratch), mode="w", format="mp4", options={"movflags": "+faststart"}) as container:
            stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1000))
            stream.height, stream.width = frames.shape[1:3]
            stream.pix_fmt = "yuv420p"
            stream.options = {"crf": "20"}
            for image in frames:
                for packet in stream.encode(
                    av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
                ):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)
        path.write_bytes(scratch.read_bytes())
    return path


def write_episode_video(
    spec: EpisodeSpec, result: EpisodeResult, path: str | Path, camera_size: tuple[int, int] = (192, 384)
) -> Path:
    """The MP4 of a recorded episode (``episode_frames`` then ``write_mp4``)."""
    return write_mp4(episode_frames(spec, result, camera_size), path)
