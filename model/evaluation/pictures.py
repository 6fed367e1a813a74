"""Pictures of a sample for the service and the README: a BEV plot and the camera frame with plans.

Both return RGB uint8 arrays; ``to_png`` encodes one as PNG bytes. Candidate trajectories are
coloured by score (red 0 -> yellow -> green 1); the expert is drawn in blue, the ego box in white.
"""

from __future__ import annotations

import cv2
import numpy as np

from model.data.agents import T0_INDEX
from model.data.camera import ASPHALT, GRASS, CameraModel, render_view
from model.data.geometry import box_corners
from model.data.sample import DrivingSample
from model.evaluation.pdm import EGO_LENGTH_M, EGO_WIDTH_M, REAR_AXLE_TO_CENTER_M
from model.types import InvalidInputError, validate_trajectory

EXPERT_COLOR = (40, 110, 255)


def score_color(score: float) -> tuple[int, int, int]:
    """RGB for a score in [0, 1]: red -> yellow -> green."""
    score = float(np.clip(score, 0.0, 1.0))
    if score < 0.5:
        return (230, int(60 + 340 * score), 40)
    return (int(230 - 400 * (score - 0.5)), 200, 40)


def to_png(image: np.ndarray) -> bytes:
    """PNG bytes of an RGB uint8 image."""
    ok, buffer = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise ValueError("PNG encoding failed")
    return buffer.tobytes()


def _check_plans(trajectories, scores) -> tuple[np.ndarray, np.ndarray | None]:
    """Validated (N, 8, 3) plans and (N,) finite scores; bad input raises InvalidInputError."""
    plans = np.zeros((0, 8, 3)) if trajectories is None else np.asarray(trajectories, dtype=np.float64)
    if plans.ndim == 2:
        plans = plans[None]
    if plans.ndim != 3:
        raise InvalidInputError("trajectories", f"expected (N, 8, 3) poses, got shape {list(plans.shape)}")
    plans = np.stack(
        [validate_trajectory(p, field=f"trajectories[{i}]") for i, p in enumerate(plans)] or [plans]
    )
    plans = plans.reshape(-1, 8, 3)
    values = None if scores is None else np.asarray(scores, dtype=np.float64).reshape(-1)
    if values is not None and len(values) != len(plans):
        raise InvalidInputError("scores", f"got {len(values)} scores for {len(plans)} trajectories")
    if values is not None and not np.all(np.isfinite(values)):
        raise InvalidInputError("scores", "scores must be finite")
    return plans, values


def bev_image(
    sample: DrivingSample,
    trajectories: np.ndarray | None = None,
    scores: np.ndarray | None = None,
    size: int = 512,
    extent_m: tuple[float, float, float, float] = (-15.0, 65.0, -40.0, 40.0),
    show_expert: bool = True,
) -> np.ndarray:
    """(size, size, 3) top view at t = 0: road, agents (with their future), expert, candidates.

    ``extent_m`` = (x_min, x_max, y_min, y_max) in the ego frame; x points up in the picture.
    """
    plans, values = _check_plans(trajectories, scores)
    x_min, x_max, y_min, y_max = extent_m
    scale = size / max(x_max - x_min, y_max - y_min)

    def px(points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, dtype=np.float64)
        col = (y_max - points[..., 1]) * scale
        row = (x_max - points[..., 0]) * scale
        return np.round(np.stack([col, row], -1) * 16).astype(np.int32)

    image = np.empty((size, size, 3), dtype=np.uint8)
    image[:] = GRASS
    road_map = sample.road_map
    if road_map is not None:
        cv2.fillPoly(image, [px(p) for p in road_map.drivable_polygons], ASPHALT.tolist(), cv2.LINE_AA, 4)
        for marking in road_map.markings:
            color = (230, 190, 40) if marking.color == "yellow" else (225, 225, 225)
            cv2.polylines(image, [px(marking.points)], False, color, 1, cv2.LINE_AA, 4)
        cv2.polylines(image, [px(road_map.route)], False, (120, 170, 255), 1, cv2.LINE_AA, 4)
    agents = sample.agents
    for i in range(len(agents)):
        future = agents.poses[i, T0_INDEX::5, :2]
        cv2.polylines(image, [px(future)], False, (200, 200, 200), 1, cv2.LINE_AA, 4)
        pose = agents.poses[i, T0_INDEX]
        corners = box_corners(pose[:2], pose[2], agents.sizes[i, 0], agents.sizes[i, 1])
        agent_color = tuple(int(c) for c in agents.colors[i])
        cv2.fillPoly(image, [px(corners)], agent_color, cv2.LINE_AA, 4)
        cv2.polylines(image, [px(corners)], True, (20, 20, 20), 1, cv2.LINE_AA, 4)
    order = np.argsort(values) if values is not None else np.arange(len(plans))
    for k in order:
        color = score_color(values[k]) if values is not None else (255, 160, 40)
        points = np.concatenate([np.zeros((1, 2)), plans[k, :, :2]])
        cv2.polylines(image, [px(points)], False, color, 2, cv2.LINE_AA, 4)
    if show_expert:
        points = np.concatenate([np.zeros((1, 2)), sample.expert_trajectory[:, :2]])
        cv2.polylines(image, [px(points)], False, EXPERT_COLOR, 2, cv2.LINE_AA, 4)
    ego = box_corners(np.array([REAR_AXLE_TO_CENTER_M, 0.0]), np.array(0.0), EGO_LENGTH_M, EGO_WIDTH_M)
    cv2.fillPoly(image, [px(ego)], (245, 245, 245), cv2.LINE_AA, 4)
    return image


def camera_image(
    sample: DrivingSample,
    trajectories: np.ndarray | None = None,
    scores: np.ndarray | None = None,
    height: int = 256,
    width: int = 512,
    show_expert: bool = True,
) -> np.ndarray:
    """(H, W, 3) current front-camera frame with trajectories drawn on the ground plane."""
    plans, values = _check_plans(trajectories, scores)
    if sample.road_map is not None:
        image = render_view(sample.road_map, sample.agents, np.zeros(3), 0.0, height, width)
    else:
        image = sample.history_frames(height, width)[-1].copy()
    camera = CameraModel(height, width)
    lines = [
        (plans[k], score_color(values[k]) if values is not None else (255, 160, 40))
        for k in (np.argsort(values) if values is not None else range(len(plans)))
    ]
    if show_expert:
        lines.append((sample.expert_trajectory, EXPERT_COLOR))
    thickness = max(1, width // 256)
    for plan, color in lines:
        points = np.concatenate([np.zeros((1, 2)), plan[:, :2]])
        dense = np.stack([np.interp(np.linspace(0, 8, 81), np.arange(9), points[:, k]) for k in range(2)], -1)
        pixels, depth = camera.project(np.c_[dense, np.zeros(len(dense))])
        visible = depth > 0.5
        if visible.sum() < 2:
            continue
        cv2.polylines(
            image, [np.round(pixels[visible] * 16).astype(np.int32)], False, color, thickness, cv2.LINE_AA, 4
        )
    return image
