"""NAVSIM/OpenScene loader, on fixture logs written here in OpenScene's on-disk format."""

import pickle

import cv2
import numpy as np
import pytest

from model.data.navsim import load_navsim_log, load_navsim_split, quaternion_yaw

LOG = "2021.05.12.22.00.38_veh-35_01008_01518"
SPLIT = "mini"


def _quaternion(yaw: float) -> list[float]:
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def write_fixture(root, frames: int = 14):
    """A log driving along a circle of radius 50 m at 10 m/s (2 Hz), one car ahead, CAM_F0 JPEGs."""
    blobs = root / "sensor_blobs" / SPLIT / LOG / "CAM_F0"
    blobs.mkdir(parents=True)
    (root / "navsim_logs" / SPLIT).mkdir(parents=True)
    records = []
    for i in range(frames):
        angle = 0.1 * i  # 5 m per 0.5 s on radius 50
        yaw = angle
        token = f"tok{i:02d}"
        image = np.full((108, 192, 3), (10 * i, 100, 200), dtype=np.uint8)
        cv2.imwrite(str(blobs / f"{token}.jpg"), image)
        records.append(
            {
                "token": token,
                "frame_idx": i,
                "timestamp": 1_620_000_000_000_000 + i * 500_000,
                "log_name": LOG,
                "log_token": "log",
                "scene_name": "scene",
                "scene_token": "scene",
                "map_location": "us-nv-las-vegas-strip",
                "roadblock_ids": [],
                "vehicle_name": "veh-35",
                "ego2global_translation": [50 * np.sin(angle), 50 * (1 - np.cos(angle)), 0.0],
                "ego2global_rotation": _quaternion(yaw),
                "ego_dynamic_state": [10.0, 0.0, 0.0, 2.0],
                "driving_command": [1, 0, 0, 0],
                "traffic_lights": [],
                "cams": {"CAM_F0": {"data_path": f"{LOG}/CAM_F0/{token}.jpg", "cam_intrinsic": np.eye(3)}},
                "anns": {
                    "gt_boxes": np.array([[15.0, 0.0, 0.8, 4.5, 1.9, 1.6, 0.0]]),
                    "gt_names": ["vehicle"],
                    "gt_velocity_3d": np.array([[10.0, 0.0, 0.0]]),
                    "track_tokens": ["car_a"],
                    "instance_tokens": ["inst_a"],
                },
            }
        )
    with open(root / "navsim_logs" / SPLIT / f"{LOG}.pkl", "wb") as handle:
        pickle.dump(records, handle)


def test_quaternion_yaw():
    assert quaternion_yaw(_quaternion(0.7)) == pytest.approx(0.7)


def test_loader_round_trip(tmp_path):
    write_fixture(tmp_path)
    samples = load_navsim_log(tmp_path, SPLIT, LOG)
    assert len(samples) == 14 - 3 - 8  # 3 history and 8 future frames needed
    sample = samples[0]
    assert sample.token == "tok03" and sample.kind == "navsim"
    assert sample.ego_status.velocity == (10.0, 0.0)
    assert sample.ego_status.acceleration == (0.0, 2.0)
    assert sample.driving_command == "left"
    # Future poses on the circle, in the current frame: angle a = 0.1 k.
    k = np.arange(1, 9)
    expected = np.stack([50 * np.sin(0.1 * k), 50 * (1 - np.cos(0.1 * k)), 0.1 * k], -1)
    np.testing.assert_allclose(sample.expert_trajectory, expected, atol=1e-6)
    history = sample.history_frames(36, 64)
    assert history.shape == (4, 36, 64, 3)
    assert history[0, ..., 0].mean() == pytest.approx(200, abs=3)  # RGB: the fixture's red is 200
    assert history[-1, ..., 2].mean() == pytest.approx(30, abs=3)  # frame 3: blue 10 * 3
    assert sample.future_frames(36, 64).shape == (9, 36, 64, 3)
    # The annotated car: 15 m ahead of the current ego, same heading.
    now = sample.agents.poses[0, 15]
    np.testing.assert_allclose(now, [15.0, 0.0, 0.0], atol=1e-6)
    assert sample.agents.valid[0, :61].all() and not sample.agents.valid[0, 61:].any()  # seen -1.5 .. 4.5 s
    with pytest.raises(ValueError, match="no map"):
        sample.scorer_context()
    with pytest.raises(ValueError, match="logged"):
        sample.future_frames(36, 64, trajectory=sample.expert_trajectory)


def test_split_loader_reads_every_log(tmp_path):
    write_fixture(tmp_path, frames=12)
    assert [s.token for s in load_navsim_split(tmp_path, SPLIT)] == ["tok03"]
