"""Procedural samples: determinism, splits, the driving-command rule, the expert, sample shapes."""

import pickle

import numpy as np
import pytest

from model.data.generate import ProceduralDataset, make_sample, split_seed
from model.data.sample import trajectory_frame_poses
from model.data.scene_builder import driving_command
from model.evaluation.pdm import PDMScorer
from model.types import EgoStatus, InvalidInputError, validate_trajectory


def test_same_index_gives_the_same_sample():
    first, second = make_sample("test", 3), make_sample("test", 3)
    assert first.token == second.token == "test-0000003"
    np.testing.assert_array_equal(first.expert_trajectory, second.expert_trajectory)
    np.testing.assert_array_equal(first.agents.poses, second.agents.poses)
    assert first.ego_status == second.ego_status
    np.testing.assert_array_equal(first.history_frames(32, 64), second.history_frames(32, 64))


def test_splits_use_disjoint_seeds():
    seeds = {split: {split_seed(split, i) for i in range(1000)} for split in ("train", "val", "test")}
    assert (
        not seeds["train"] & seeds["val"]
        and not seeds["train"] & seeds["test"]
        and not seeds["val"] & seeds["test"]
    )
    assert not np.allclose(
        make_sample("train", 0).expert_trajectory, make_sample("test", 0).expert_trajectory
    )
    with pytest.raises(ValueError, match="unknown split"):
        split_seed("dev", 0)
    with pytest.raises(IndexError):
        ProceduralDataset("val", 5)[5]


def test_driving_command_rule():
    straight = np.stack([np.arange(-10.0, 60.0, 0.5), np.zeros(140)], -1)
    assert driving_command(straight, np.zeros(2)) == "straight"
    # Straight for 10 m, then a quarter circle of radius 10 m to the left: 20 m ahead is at
    # (10 + 10 sin 1, 10 - 10 cos 1) = (18.4, 4.6) in the route frame -> left.
    phi = np.linspace(0.0, np.pi / 2, 60)
    turn = np.stack([10.0 + 10.0 * np.sin(phi), 10.0 - 10.0 * np.cos(phi)], -1)
    left = np.concatenate([np.stack([np.arange(-10.0, 10.0, 0.5), np.zeros(40)], -1), turn])
    assert driving_command(left, np.zeros(2)) == "left"
    right = left * np.array([1.0, -1.0])
    assert driving_command(right, np.zeros(2)) == "right"
    # A gentle drift: 1.5 m lateral at 20 m is below the 2 m rule.
    drift = np.stack([np.arange(0.0, 60.0, 0.5), 1.5 * (np.arange(0.0, 60.0, 0.5) / 20.0) ** 2], -1)
    assert driving_command(drift, np.zeros(2)) == "straight"


def test_sample_contents():
    sample = make_sample("val", 11)
    validate_trajectory(sample.expert_trajectory)
    assert sample.expert_trajectory.shape == (8, 3)
    assert sample.ego_history.shape == (4, 3)
    np.testing.assert_allclose(sample.ego_history[-1], 0.0, atol=1e-9)  # current pose is the origin
    assert sample.ego_status.to_vector().shape == (8,)
    assert sample.history_frames(64, 128).shape == (4, 64, 128, 3)
    frames = sample.future_frames(32, 64)
    assert frames.shape == (9, 32, 64, 3) and frames.dtype == np.uint8
    ctx = sample.scorer_context()
    assert ctx.agents.poses.shape[1] == 66


def test_expert_is_near_perfect():
    scorer = PDMScorer()
    samples = [make_sample("test", i) for i in range(12)]
    rows = [scorer.score(s.expert_trajectory, s.scorer_context()).row(0) for s in samples]
    assert all(r["nc"] == 1.0 and r["dac"] == 1.0 for r in rows)
    assert np.mean([r["pdms"] for r in rows]) > 0.97


def test_counterfactual_future_frames_follow_the_trajectory():
    sample = make_sample("test", 5)
    logged = sample.future_frames(32, 64)
    replay = sample.future_frames(32, 64, trajectory=sample.expert_trajectory)
    np.testing.assert_array_equal(logged[:8], replay[:8])  # the expert's poses are the logged ones
    swerve = sample.expert_trajectory.copy()
    swerve[:, 1] += np.linspace(0.5, 4.0, 8)
    assert np.abs(sample.future_frames(32, 64, swerve)[4:].astype(int) - logged[4:]).mean() > 1.0
    with pytest.raises(InvalidInputError):
        sample.future_frames(32, 64, trajectory=np.zeros((8, 2)))


def test_ninth_frame_pose_extrapolates_constant_velocity_and_yaw_rate():
    t = 0.5 * np.arange(1, 9)
    straight = np.stack([5.0 * t, np.zeros(8), np.zeros(8)], -1)
    assert trajectory_frame_poses(straight)[-1] == pytest.approx([22.5, 0.0, 0.0])
    # A circle of radius 10 m at 0.1 rad per pose: the 9th pose continues the circle.
    angle = 0.1 * np.arange(1, 9)
    circle = np.stack([10 * np.sin(angle), 10 * (1 - np.cos(angle)), angle], -1)
    assert trajectory_frame_poses(circle)[-1] == pytest.approx(
        [10 * np.sin(0.9), 10 * (1 - np.cos(0.9)), 0.9]
    )


def test_planner_view_has_history_only():
    agent_input = make_sample("test", 1).agent_input()
    assert agent_input.camera_frames(16, 32).shape == (4, 16, 32, 3)
    with pytest.raises(ValueError, match="history"):
        agent_input.camera.frames((0.5,), None, 16, 32)


def test_samples_pickle_and_score_the_same_after():
    sample = make_sample("test", 2)
    before = PDMScorer().score(sample.expert_trajectory, sample.scorer_context()).row(0)
    restored = pickle.loads(pickle.dumps(sample))
    assert "lane_polygons" not in restored.road_map.__dict__  # cached geometries are not pickled
    assert PDMScorer().score(restored.expert_trajectory, restored.scorer_context()).row(0) == before
    np.testing.assert_array_equal(restored.history_frames(16, 32), sample.history_frames(16, 32))


def test_unknown_command_is_rejected_naming_the_field():
    with pytest.raises(InvalidInputError) as error:
        EgoStatus(velocity=(1.0, 0.0), acceleration=(0.0, 0.0), driving_command="u-turn")
    assert error.value.field == "driving_command"
