"""nuScenes open-loop planning metrics, SparseDrive protocol: L2 and collision rate.

As SparseDrive's ``projects/mmdet3d_plugin/datasets/evaluation/planning/planning_eval.py``.

Trajectories are 6 (x, y) points at 0.5 s (3 s). Samples whose ground-truth future is incomplete
are skipped. Per-step values are averaged over samples; the value at horizon T is the mean of the
per-step values over all steps up to T (1 s = steps 1-2, 2 s = 1-4, 3 s = 1-6), "avg" the mean of the
three. Collision: the ego box (length 4.084 m, width 1.85 m) at each predicted point, its yaw from
finite differences of the points (starting at the origin) or pi/2 when the whole trajectory moves
less than 0.5 m, its centre shifted 0.5 m forward along the yaw (UniAD), intersected with that
step's ground-truth boxes; a step counts only if the ground-truth ego trajectory does not collide
there. SparseDrive checks collisions in the nuScenes LiDAR frame (x right, y forward); pass
``frame="ego"`` for NAVSIM-style (x forward, y left) inputs, which are rotated into it.
"""

from __future__ import annotations

import numpy as np

from model.data.geometry import box_corners, convex_overlap

NUM_STEPS = 6
EGO_LENGTH_M = 4.084
EGO_WIDTH_M = 1.85
HORIZONS_S = (1.0, 2.0, 3.0)


def _to_lidar(points: np.ndarray) -> np.ndarray:
    """(x forward, y left) -> (x right, y forward)."""
    return np.stack([-points[..., 1], points[..., 0]], -1)


def _ego_boxes(trajectory: np.ndarray) -> np.ndarray:
    """(6, 4, 2) ego box corners along a (6, 2) LiDAR-frame trajectory."""
    points = np.concatenate([np.zeros((1, 2)), trajectory])
    delta = np.diff(points, axis=0)
    yaw = np.arctan2(delta[:, 1], delta[:, 0])
    if np.hypot(*(trajectory[-1] - points[0])) < 0.5:
        yaw = np.full(len(trajectory), np.pi / 2)
    centre = trajectory + 0.5 * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    return box_corners(centre, yaw, EGO_LENGTH_M, EGO_WIDTH_M)


def _collides(ego: np.ndarray, boxes: np.ndarray) -> bool:
    """Whether ego corners (4, 2) intersect any (K, 5) box (x, y, length, width, yaw)."""
    if len(boxes) == 0:
        return False
    corners = box_corners(boxes[:, :2], boxes[:, 4], boxes[:, 2], boxes[:, 3])
    return bool(convex_overlap(ego[None], corners).any())


def _cumulative(per_step: np.ndarray) -> dict[str, float]:
    out = {}
    for horizon in HORIZONS_S:
        steps = int(round(horizon / 0.5))
        out[f"{int(horizon)}s"] = float(per_step[:steps].mean())
    out["avg"] = float(np.mean([out[f"{int(h)}s"] for h in HORIZONS_S]))
    return out


def open_loop_metrics(
    predictions: np.ndarray,
    ground_truth: np.ndarray,
    gt_mask: np.ndarray | None = None,
    gt_boxes: list[list[np.ndarray]] | None = None,
    frame: str = "lidar",
) -> dict[str, dict[str, float]]:
    """L2 (m) and collision rate (%) at 1/2/3 s and their average.

    predictions, ground_truth: (B, 6, 2) (x, y) at 0.5 .. 3 s; gt_mask (B, 6) valid future steps;
    gt_boxes[b][t]: (K, 5) boxes (x, y, length, width, yaw) at step t, in the trajectories' frame.
    """
    predictions = np.asarray(predictions, dtype=np.float64)
    ground_truth = np.asarray(ground_truth, dtype=np.float64)
    if predictions.shape != ground_truth.shape or predictions.shape[1:] != (NUM_STEPS, 2):
        raise ValueError(
            f"expected predictions and ground truth of shape (B, {NUM_STEPS}, 2), got "
            f"{list(predictions.shape)} and {list(ground_truth.shape)}"
        )
    if frame not in ("lidar", "ego"):
        raise ValueError(f"frame must be 'lidar' or 'ego', got {frame!r}")
    mask = np.ones(predictions.shape[:2], bool) if gt_mask is None else np.asarray(gt_mask, bool)
    keep = mask.all(axis=1)
    if not keep.any():
        raise ValueError("no sample has a complete ground-truth future")
    l2 = np.hypot(*(predictions[keep] - ground_truth[keep]).transpose(2, 0, 1)).mean(axis=0)
    result = {"l2": _cumulative(l2)}
    if gt_boxes is not None:
        collisions = np.zeros(NUM_STEPS)
        kept = np.flatnonzero(keep)
        for b in kept:
            pred, gt = predictions[b], ground_truth[b]
            boxes = [np.asarray(x, dtype=np.float64).reshape(-1, 5) for x in gt_boxes[b]]
            if frame == "ego":
                pred, gt = _to_lidar(pred), _to_lidar(gt)
                boxes = [np.c_[_to_lidar(x[:, :2]), x[:, 2:4], x[:, 4] + np.pi / 2] for x in boxes]
            pred_boxes, gt_ego = _ego_boxes(pred), _ego_boxes(gt)
            for t in range(NUM_STEPS):
                if _collides(pred_boxes[t], boxes[t]) and not _collides(gt_ego[t], boxes[t]):
                    collisions[t] += 1
        result["collision_rate"] = {k: 100.0 * v for k, v in _cumulative(collisions / len(kept)).items()}
    return result
