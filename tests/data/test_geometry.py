"""Geometry helpers: the rectangle overlap test agrees with the general separating-axis test."""

import numpy as np

from model.data.geometry import box_corners, boxes_overlap, convex_overlap


def test_boxes_overlap_matches_convex_overlap():
    rng = np.random.default_rng(0)
    n = 5000
    centre_a, centre_b = rng.uniform(-4, 4, (n, 2)), rng.uniform(-4, 4, (n, 2))
    heading_a, heading_b = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    half_a, half_b = rng.uniform(0.2, 3.0, (n, 2)), rng.uniform(0.2, 3.0, (n, 2))
    fast = boxes_overlap(centre_a, heading_a, half_a, centre_b, heading_b, half_b)
    corners_a = box_corners(centre_a, heading_a, 2 * half_a[:, 0], 2 * half_a[:, 1])
    corners_b = box_corners(centre_b, heading_b, 2 * half_b[:, 0], 2 * half_b[:, 1])
    np.testing.assert_array_equal(fast, convex_overlap(corners_a, corners_b))
    assert 0.2 < fast.mean() < 0.8  # both outcomes are exercised


def test_touching_boxes_overlap():
    half = np.array([1.0, 0.5])
    assert boxes_overlap(np.zeros(2), 0.0, half, np.array([2.0, 0.0]), 0.0, half)
    assert not boxes_overlap(np.zeros(2), 0.0, half, np.array([2.01, 0.0]), 0.0, half)


def test_route_progress_matches_shapely():
    import shapely

    from model.data.generate import make_sample

    road_map = make_sample("test", 4).road_map
    rng = np.random.default_rng(2)
    points = rng.uniform([-20, -30], [80, 30], (400, 2))
    expected = shapely.line_locate_point(road_map.route_line, shapely.points(points))
    np.testing.assert_allclose(road_map.route_progress(points), expected, atol=1e-6)
