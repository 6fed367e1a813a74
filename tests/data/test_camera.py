"""Front-camera renderer: pinhole projection of known points, and what the frames show."""

import numpy as np
import pytest

from model.data.camera import SKY_TOP, CameraModel, render_view
from model.data.scenarios import constant_agent, straight_road
from model.types import InvalidInputError


def test_projection_of_known_points():
    camera = CameraModel(height=100, width=200)  # 90 degree FOV: focal = 100 px
    cx, cy = camera.center
    assert camera.focal == pytest.approx(100.0)
    ahead = camera.mount_forward_m + 10.0
    pixels, depth = camera.project(
        np.array(
            [
                [ahead, 0.0, camera.mount_height_m],  # on the optical axis
                [ahead, -10.0, camera.mount_height_m],  # 45 degrees right: the right edge
                [ahead, 0.0, 0.0],  # ground 10 m ahead: 1.6 m below the axis
                [ahead, 2.0, camera.mount_height_m + 1.0],  # 2 m left, 1 m up
            ]
        )
    )
    assert depth == pytest.approx([10.0] * 4)
    assert pixels[0] == pytest.approx([cx, cy])
    assert pixels[1] == pytest.approx([200.0, cy])
    assert pixels[2] == pytest.approx([cx, cy + 100.0 * 1.6 / 10.0])
    assert pixels[3] == pytest.approx([cx - 20.0, cy - 10.0])
    assert camera.project(np.array([[0.0, 0.0, 1.0]]))[1][0] < 0  # behind the camera


def test_frame_shows_sky_road_and_a_car_ahead():
    road = straight_road(lanes=2)
    car = constant_agent((20.0, 0.0), size=(4.5, 1.9, 1.6))
    frame = render_view(road, car, np.zeros(3), 0.0, 128, 256)
    assert frame.shape == (128, 256, 3) and frame.dtype == np.uint8
    top = frame[2, 128].astype(float)
    assert np.abs(top - SKY_TOP).max() < 25  # sky at the top
    road_pixel = frame[120, 128].astype(int)
    assert abs(road_pixel[0] - road_pixel[1]) < 20 and 60 < road_pixel.mean() < 130  # grey asphalt
    camera = CameraModel(128, 256)
    pixels, _ = camera.project(np.array([[20.0 - 2.25, 0.0, 0.4]]))  # the car's rear face
    u, v = pixels[0]
    car_pixel = frame[int(v), int(u)].astype(int)
    assert car_pixel[0] > car_pixel[1] + 60  # the red car body
    empty = render_view(road, car.subset(np.array([False])), np.zeros(3), 0.0, 128, 256)
    assert not np.array_equal(empty[int(v), int(u)], frame[int(v), int(u)])


def test_any_pose_and_resolution():
    road = straight_road(lanes=2)
    car = constant_agent((20.0, 0.0))
    for height, width in ((16, 32), (64, 128), (256, 512)):
        assert render_view(road, car, np.zeros(3), 0.0, height, width).shape == (height, width, 3)
    base = render_view(road, car, np.zeros(3), 0.0, 64, 128)
    turned = render_view(road, car, np.array([0.0, 0.0, 0.6]), 0.0, 64, 128)
    assert np.abs(base.astype(int) - turned).mean() > 5
    with pytest.raises(InvalidInputError, match="8..4096"):
        render_view(road, car, np.zeros(3), 0.0, 4, 4)
