"""Drawing plan candidates on the current camera frame (``POST /plan?render=png``).

The projection is a :class:`GroundProjector`; :class:`PinholeCamera` is a simple forward-looking
pinhole at a fixed height, used until the benchmark's own camera model is available. Swap it by
passing another projector to :func:`render_candidates`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

SELECTED_COLOUR = (40, 220, 60)  # RGB
CANDIDATE_COLOUR = (255, 160, 30)
MIN_RENDER_WIDTH = 512


class GroundProjector(Protocol):
    def project(self, points: np.ndarray, image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) and a visibility mask (N,) of ego-frame ground points (N, 2)."""
        ...


@dataclass(frozen=True)
class PinholeCamera:
    """A front camera ``height_m`` above the ground at the ego origin, looking along x, pitched down."""

    horizontal_fov_deg: float = 70.0
    height_m: float = 1.5
    pitch_down_deg: float = 2.0
    min_depth_m: float = 0.5

    def project(self, points: np.ndarray, image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        height, width = image_size
        focal = (width / 2) / math.tan(math.radians(self.horizontal_fov_deg) / 2)
        x_forward, y_left = points[:, 0], points[:, 1]
        # Camera axes: right = -y, down = camera height above the ground point, forward = x; then pitch.
        right, down, forward = -y_left, np.full_like(x_forward, self.height_m), x_forward
        pitch = math.radians(self.pitch_down_deg)
        depth = forward * math.cos(pitch) + down * math.sin(pitch)
        down_c = down * math.cos(pitch) - forward * math.sin(pitch)
        visible = depth > self.min_depth_m
        safe = np.where(visible, depth, 1.0)
        u = focal * right / safe + width / 2
        v = focal * down_c / safe + height / 2
        return np.stack([u, v], -1), visible


def render_candidates(
    frame: np.ndarray,
    candidates: np.ndarray,
    selected: int,
    projector: GroundProjector | None = None,
) -> bytes:
    """PNG bytes of ``frame`` (RGB uint8) with ``candidates`` (k, N, 3 poses) drawn, ``selected`` on top."""
    projector = projector or PinholeCamera()
    image = frame
    if image.shape[1] < MIN_RENDER_WIDTH:
        scale = MIN_RENDER_WIDTH / image.shape[1]
        image = cv2.resize(
            image, (MIN_RENDER_WIDTH, round(image.shape[0] * scale)), interpolation=cv2.INTER_LINEAR
        )
    canvas = np.ascontiguousarray(image[..., ::-1])  # OpenCV draws on BGR
    height, width = canvas.shape[:2]
    thickness = max(2, width // 300)
    order = [i for i in range(len(candidates)) if i != selected] + [selected]
    for index in order:
        poses = np.concatenate([np.zeros((1, 2)), np.asarray(candidates[index])[:, :2]], 0)
        pixels, visible = projector.project(poses, (height, width))
        points = np.round(pixels[visible]).astype(np.int32).reshape(-1, 1, 2)
        if len(points) < 2:
            continue
        colour = SELECTED_COLOUR if index == selected else CANDIDATE_COLOUR
        cv2.polylines(
            canvas, [points], False, colour[::-1], thickness * (2 if index == selected else 1), cv2.LINE_AA
        )
        for point in points[1:, 0]:
            cv2.circle(canvas, (int(point[0]), int(point[1])), thickness + 1, colour[::-1], -1, cv2.LINE_AA)
    ok, encoded = cv2.imencode(".png", canvas)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return encoded.tobytes()
