"""Planar geometry for the benchmark: polylines, SE(2) frames, oriented boxes, convex overlap.

Everything is numpy and vectorised over leading axes. Angles are radians, counter-clockwise;
x forward, y left (NAVSIM's ego frame).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import maximum_filter1d


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Map angles to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def quaternion_yaw(quaternion) -> float:
    """Yaw of a (w, x, y, z) quaternion (nuPlan / OpenScene and nuScenes rotations)."""
    w, x, y, z = (float(v) for v in quaternion)
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def rotation(heading: np.ndarray | float) -> np.ndarray:
    """(..., 2, 2) rotation matrices for ``heading``."""
    c, s = np.cos(heading), np.sin(heading)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def to_local(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Express global (..., 2) points in the frame of ``pose`` = (x, y, heading)."""
    delta = np.asarray(points, dtype=np.float64) - pose[:2]
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.stack([c * delta[..., 0] + s * delta[..., 1], -s * delta[..., 0] + c * delta[..., 1]], -1)


def to_global(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Express (..., 2) points given in the frame of ``pose`` in the global frame."""
    points = np.asarray(points, dtype=np.float64)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    x = c * points[..., 0] - s * points[..., 1] + pose[0]
    y = s * points[..., 0] + c * points[..., 1] + pose[1]
    return np.stack([x, y], -1)


def poses_to_local(poses: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(..., 3) global poses in the frame of ``pose``."""
    xy = to_local(poses[..., :2], pose)
    return np.concatenate([xy, wrap_angle(poses[..., 2:3] - pose[2])], -1)


def poses_to_global(poses: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(..., 3) poses given in the frame of ``pose`` in the global frame."""
    xy = to_global(poses[..., :2], pose)
    return np.concatenate([xy, wrap_angle(poses[..., 2:3] + pose[2])], -1)


def box_corners(center: np.ndarray, heading: np.ndarray, length, width) -> np.ndarray:
    """(..., 4, 2) box corners: front-left, rear-left, rear-right, front-right (nuPlan order)."""
    center = np.asarray(center, dtype=np.float64)
    half_l = np.asarray(length, dtype=np.float64)[..., None] / 2.0
    half_w = np.asarray(width, dtype=np.float64)[..., None] / 2.0
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    signs_l = np.array([1.0, -1.0, -1.0, 1.0])
    signs_w = np.array([1.0, 1.0, -1.0, -1.0])
    dx = signs_l * half_l
    dy = signs_w * half_w
    x = center[..., 0:1] + c * dx - s * dy
    y = center[..., 1:2] + s * dx + c * dy
    return np.stack([x, y], -1)


def convex_overlap(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Whether convex polygons intersect (separating-axis test), touching counts as intersecting.

    ``first`` is (..., m, 2) and ``second`` (..., n, 2), vertices in order; the leading axes
    broadcast. A 2-vertex "polygon" is a segment. Returns a boolean array of the leading shape.
    """
    first = np.asarray(first, dtype=np.float64)
    second = np.asarray(second, dtype=np.float64)
    shape = np.broadcast_shapes(first.shape[:-2], second.shape[:-2])
    first = np.broadcast_to(first, shape + first.shape[-2:])
    second = np.broadcast_to(second, shape + second.shape[-2:])
    edges = np.concatenate(
        [np.roll(first, -1, axis=-2) - first, np.roll(second, -1, axis=-2) - second], axis=-2
    )
    axes = np.stack([-edges[..., 1], edges[..., 0]], -1)  # (..., k, 2) edge normals
    proj_first = np.einsum("...kd,...md->...km", axes, first)
    proj_second = np.einsum("...kd,...nd->...kn", axes, second)
    separated = (proj_first.max(-1) < proj_second.min(-1)) | (proj_second.max(-1) < proj_first.min(-1))
    degenerate = np.all(np.abs(axes) < 1e-12, axis=-1)
    return ~np.any(separated & ~degenerate, axis=-1)


def boxes_overlap(
    center_a: np.ndarray,
    heading_a: np.ndarray,
    half_a: np.ndarray,
    center_b: np.ndarray,
    heading_b: np.ndarray,
    half_b: np.ndarray,
) -> np.ndarray:
    """Whether oriented rectangles intersect (separating axes, touching counts), vectorised.

    Centres (..., 2), headings (...), half sizes (..., 2) = (half length, half width); broadcast.
    Same answer as ``convex_overlap`` on their corners, with 4 axes and no corner arrays.
    """
    dx, dy = center_b[..., 0] - center_a[..., 0], center_b[..., 1] - center_a[..., 1]
    ca, sa, cb, sb = np.cos(heading_a), np.sin(heading_a), np.cos(heading_b), np.sin(heading_b)
    c = np.abs(ca * cb + sa * sb)  # |cos(ha - hb)|
    s = np.abs(sa * cb - ca * sb)  # |sin(ha - hb)|
    la, wa, lb, wb = half_a[..., 0], half_a[..., 1], half_b[..., 0], half_b[..., 1]
    on_a1 = np.abs(dx * ca + dy * sa) <= la + lb * c + wb * s
    on_a2 = np.abs(-dx * sa + dy * ca) <= wa + lb * s + wb * c
    on_b1 = np.abs(dx * cb + dy * sb) <= la * c + wa * s + lb
    on_b2 = np.abs(-dx * sb + dy * cb) <= la * s + wa * c + wb
    return on_a1 & on_a2 & on_b1 & on_b2


# ---------------------------------------------------------------------------------------------
# Polylines


def arc_length(polyline: np.ndarray) -> np.ndarray:
    """Cumulative arc length (P,) of a (P, 2) polyline, starting at 0."""
    steps = np.hypot(*np.diff(polyline, axis=0).T)
    return np.concatenate([[0.0], np.cumsum(steps)])


def polyline_headings(polyline: np.ndarray) -> np.ndarray:
    """Tangent heading at each vertex (central differences)."""
    gradient = np.gradient(polyline, axis=0)
    return np.arctan2(gradient[:, 1], gradient[:, 0])


def offset_polyline(polyline: np.ndarray, offset: float) -> np.ndarray:
    """Shift a smooth polyline sideways by ``offset`` metres (positive to the left)."""
    headings = polyline_headings(polyline)
    normals = np.stack([-np.sin(headings), np.cos(headings)], -1)
    return polyline + offset * normals


def resample_polyline(polyline: np.ndarray, spacing: float) -> np.ndarray:
    """Resample a polyline at (about) uniform ``spacing`` in arc length."""
    s = arc_length(polyline)
    count = max(2, int(np.ceil(s[-1] / spacing)) + 1)
    targets = np.linspace(0.0, s[-1], count)
    return np.stack([np.interp(targets, s, polyline[:, 0]), np.interp(targets, s, polyline[:, 1])], -1)


class Path:
    """A polyline parameterised by arc length: poses, curvature and projection of points."""

    def __init__(self, points: np.ndarray) -> None:
        self.points = np.asarray(points, dtype=np.float64)
        self.s = arc_length(self.points)
        self.length = float(self.s[-1])
        self.headings = np.unwrap(polyline_headings(self.points))
        ds = np.gradient(self.s)
        self.curvature = np.gradient(self.headings) / np.maximum(ds, 1e-6)
        self._ahead: dict[float, np.ndarray] = {}

    def max_curvature_ahead(self, distance: float) -> np.ndarray:
        """Per vertex: the largest |curvature| within ``distance`` metres ahead (cached)."""
        if distance not in self._ahead:
            kappa = np.abs(self.curvature)
            spacing = max(self.length / max(len(self.s) - 1, 1), 1e-3)
            window = max(1, int(np.ceil(distance / spacing)))
            # window [i, i + window - 1]: the curvature within ``distance`` ahead of vertex i
            self._ahead[distance] = maximum_filter1d(
                kappa, size=window, origin=-(window // 2), mode="nearest"
            )
        return self._ahead[distance]

    def poses(self, s: np.ndarray | float) -> np.ndarray:
        """(..., 3) poses at arc lengths ``s`` (extrapolated linearly past both ends)."""
        s = np.asarray(s, dtype=np.float64)
        clipped = np.clip(s, 0.0, self.length)
        x = np.interp(clipped, self.s, self.points[:, 0])
        y = np.interp(clipped, self.s, self.points[:, 1])
        heading = np.interp(clipped, self.s, self.headings)
        beyond = s - clipped
        x = x + beyond * np.cos(heading)
        y = y + beyond * np.sin(heading)
        return np.stack([x, y, heading], -1)

    def curvature_at(self, s: np.ndarray | float) -> np.ndarray:
        return np.interp(np.asarray(s, dtype=np.float64), self.s, self.curvature, left=0.0, right=0.0)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length and signed lateral offset (left positive) of (K, 2) points' nearest path points."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        start, end = self.points[:-1], self.points[1:]
        seg = end - start
        seg_len2 = np.maximum((seg**2).sum(-1), 1e-12)
        rel = points[:, None, :] - start[None]
        u = np.clip((rel * seg[None]).sum(-1) / seg_len2, 0.0, 1.0)
        nearest = start[None] + u[..., None] * seg[None]
        dist2 = ((points[:, None, :] - nearest) ** 2).sum(-1)
        best = np.argmin(dist2, axis=1)
        rows = np.arange(len(points))
        s = self.s[best] + u[rows, best] * np.sqrt(seg_len2[best])
        cross = seg[best, 0] * rel[rows, best, 1] - seg[best, 1] * rel[rows, best, 0]
        lateral = np.sign(cross) * np.sqrt(dist2[rows, best])
        return s, lateral


def cubic_bezier(p0, p1, p2, p3, count: int) -> np.ndarray:
    """(count, 2) points of a cubic Bezier curve."""
    t = np.linspace(0.0, 1.0, count)[:, None]
    p0, p1, p2, p3 = (np.asarray(p, dtype=np.float64) for p in (p0, p1, p2, p3))
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3


def curve_from_curvature(start_pose: np.ndarray, curvature: np.ndarray, step: float) -> np.ndarray:
    """Integrate a curvature profile (one value per ``step`` metres) into a (P, 2) polyline."""
    headings = start_pose[2] + np.concatenate([[0.0], np.cumsum(curvature[:-1] * step)])
    x = start_pose[0] + np.concatenate([[0.0], np.cumsum(np.cos(headings[:-1]) * step)])
    y = start_pose[1] + np.concatenate([[0.0], np.cumsum(np.sin(headings[:-1]) * step)])
    return np.stack([x, y], -1)
