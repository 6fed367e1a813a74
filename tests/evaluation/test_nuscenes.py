"""nuScenes open-loop metric (SparseDrive protocol) with hand-computed values."""

import numpy as np
import pytest

from model.evaluation.nuscenes import open_loop_metrics

GT = np.stack([np.zeros(6), 2.0 * np.arange(1, 7)], -1)[None]  # LiDAR frame: y forward, 2 m per step


def test_l2_is_the_cumulative_mean_over_steps():
    constant = open_loop_metrics(GT + np.array([0.3, 0.4]), GT)
    assert constant["l2"] == pytest.approx({"1s": 0.5, "2s": 0.5, "3s": 0.5, "avg": 0.5})
    growing = GT + np.stack([np.arange(1, 7), np.zeros(6)], -1)  # error t at step t
    values = open_loop_metrics(growing, GT)["l2"]
    assert values == pytest.approx({"1s": 1.5, "2s": 2.5, "3s": 3.5, "avg": 2.5})


def test_incomplete_ground_truth_is_skipped():
    preds = np.concatenate([GT, GT + 10.0])
    mask = np.ones((2, 6), bool)
    mask[1, 5] = False
    assert open_loop_metrics(preds, np.concatenate([GT, GT]), mask)["l2"]["avg"] == 0.0


def test_collision_rate_counts_steps_where_only_the_prediction_collides():
    pred = GT.copy()
    pred[0, :, 0] = 5.0  # drive 5 m to the right of the ground truth
    boxes = [[np.zeros((0, 5)) for _ in range(6)]]
    boxes[0][2] = np.array([[5.0, 6.0, 4.0, 2.0, np.pi / 2]])  # a car on the predicted step 3 only
    rate = open_loop_metrics(pred, GT, gt_boxes=boxes)["collision_rate"]
    # per-step collisions [0, 0, 1, 0, 0, 0] -> 1 s: 0, 2 s: 1/4, 3 s: 1/6 (in percent)
    assert rate == pytest.approx({"1s": 0.0, "2s": 25.0, "3s": 100 / 6, "avg": (25.0 + 100 / 6) / 3})
    # A box that the ground truth also hits does not count.
    boxes[0][2] = np.array([[2.5, 6.0, 8.0, 2.0, 0.0]])
    assert open_loop_metrics(pred, GT, gt_boxes=boxes)["collision_rate"]["avg"] == 0.0


def test_ego_frame_inputs_are_rotated():
    ego_gt = np.stack([2.0 * np.arange(1, 7), np.zeros(6)], -1)[None]  # x forward
    pred = ego_gt.copy()
    pred[0, :, 1] = -5.0  # 5 m to the right
    boxes = [[np.zeros((0, 5)) for _ in range(6)]]
    boxes[0][2] = np.array([[6.0, -5.0, 4.0, 2.0, 0.0]])
    rate = open_loop_metrics(pred, ego_gt, gt_boxes=boxes, frame="ego")["collision_rate"]
    assert rate["2s"] == pytest.approx(25.0)


def test_bad_shapes_are_rejected():
    with pytest.raises(ValueError, match="shape"):
        open_loop_metrics(np.zeros((1, 8, 2)), np.zeros((1, 8, 2)))
