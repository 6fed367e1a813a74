"""The hard split: signals the expert obeys and the camera shows, follow-up scenes, previous frames."""

import numpy as np
import pytest

from model.data.agents import T0_INDEX
from model.data.camera import SceneCamera
from model.data.generate import make_sample, split_seed
from model.data.geometry import poses_to_local, to_global
from model.data.hard import STAGE_TWO_OFFSET_STEPS, STAGE_TWO_OFFSETS_M
from model.data.traffic_lights import LAMP_COLORS, RED
from model.evaluation.baselines import ConstantVelocityPlanner
from model.evaluation.pdm import EGO_FRONT_M, EPDMS_CONFIG, PDMScorer


@pytest.fixture(scope="module")
def red_sample():
    return make_sample("hard", 0)  # the ego's signal is red for the whole scored horizon


def test_hard_split_is_separate_and_deterministic(red_sample):
    assert red_sample.token == "hard-0000000" and red_sample.split == "hard"
    np.testing.assert_array_equal(red_sample.expert_trajectory, make_sample("hard", 0).expert_trajectory)
    assert split_seed("hard", 0) == 30_000_000 > split_seed("test", 9_999_999)
    default = make_sample("test", 0)
    assert default.traffic_lights is None and default.reactive is None and default.follow_ups == ()


def test_expert_stops_for_the_red_signal_and_constant_velocity_runs_it(red_sample):
    lights = red_sample.traffic_lights
    ego_signal = lights.ids.index("main_f")
    assert (lights.states[ego_signal, T0_INDEX : T0_INDEX + 41] == RED).all()
    line_x = lights.stop_lines[ego_signal][:, 0].min()  # the ego approaches along +x
    assert 0.0 < line_x < 60.0
    # The expert's front bumper stays short of the stop line; its TLC is 1.
    front = red_sample.expert_trajectory[:, 0] + EGO_FRONT_M * np.cos(red_sample.expert_trajectory[:, 2])
    assert front.max() < line_x
    scorer = PDMScorer(EPDMS_CONFIG)
    context = red_sample.scorer_context()
    assert scorer.score(red_sample.expert_trajectory, context).extended.tlc[0] == 1.0
    plan = ConstantVelocityPlanner().plan(red_sample.agent_input())
    assert plan[-1, 0] + EGO_FRONT_M > line_x  # it drives over the line within 4 s ...
    assert scorer.score(plan, context).extended.tlc[0] == 0.0  # ... on red


def test_the_camera_shows_the_signal_lamps(red_sample):
    frame = red_sample.history_frames(64, 128)[-1].astype(int)
    unlit = SceneCamera(red_sample.road_map, red_sample.agents, red_sample.ego_poses)
    plain = unlit.frames((0.0,), None, 64, 128)[0].astype(int)
    lamp_red = (np.abs(frame - LAMP_COLORS[RED]).sum(-1) < 60).sum()
    assert lamp_red > 0 and (np.abs(plain - LAMP_COLORS[RED]).sum(-1) < 60).sum() == 0


def test_follow_ups_start_around_the_expert_endpoint_four_seconds_later(red_sample):
    follow_ups = red_sample.follow_ups
    assert len(follow_ups) == len(STAGE_TWO_OFFSETS_M)
    end = red_sample.expert_trajectory[-1]
    for (start, scene), (along, left) in zip(follow_ups, STAGE_TWO_OFFSETS_M, strict=True):
        offset = to_global(np.array([along, left]), np.array([0.0, 0.0, end[2]]))
        np.testing.assert_allclose(start[:2], end[:2] + offset, atol=1e-6)
        assert scene.synthetic and scene.scorer_context().human_trajectory is None and not scene.follow_ups
        np.testing.assert_array_equal(
            scene.traffic_lights.states[:, T0_INDEX],
            red_sample.traffic_lights.states[:, T0_INDEX + STAGE_TWO_OFFSET_STEPS],
        )
    assert red_sample.scorer_context().human_trajectory is not None


def test_previous_frame_view_is_the_log_half_a_second_earlier():
    sample = make_sample("test", 2)
    previous = sample.previous_agent_input()
    np.testing.assert_allclose(previous.ego_history[-1], 0.0, atol=1e-9)
    # Its history frames at t = -2.0 .. -0.5 s: the last three are the current history's first three.
    np.testing.assert_array_equal(previous.camera_frames(32, 64)[1:], sample.history_frames(32, 64)[:3])
    # The previous frame's logged plan is the current one shifted by 0.5 s.
    origin = sample.ego_poses[T0_INDEX - 5]
    shifted = to_global(sample.previous_expert_trajectory()[1:, :2], origin)
    np.testing.assert_allclose(shifted, sample.expert_trajectory[:7, :2], atol=1e-9)
    assert previous.ego_status.velocity[0] == pytest.approx(sample.ego_status.velocity[0], abs=1.0)
    with pytest.raises(ValueError, match="history"):
        previous.camera.frames((0.5,), None, 32, 64)


def _box_overlaps_an_agent(scene) -> bool:
    """Whether the ego box of ``scene`` at t = 0 intersects an agent's box then."""
    from model.data.geometry import box_corners, convex_overlap
    from model.evaluation.pdm import ego_boxes, poses_to_states

    corners, _ = ego_boxes(poses_to_states(scene.ego_poses)[T0_INDEX])
    poses = scene.agents.poses[:, T0_INDEX]
    boxes = box_corners(poses[:, :2], poses[:, 2], scene.agents.sizes[:, 0], scene.agents.sizes[:, 1])
    return bool(convex_overlap(corners[None], boxes).any()) if len(boxes) else False


def test_no_follow_up_starts_overlapping_an_agent():
    # Hard sample 11: 3 m ahead of the expert's 4 s pose the ego box would start inside the car the
    # expert queues behind (NAVSIM would score a collision at t = 0), so that follow-up, and its
    # 3.5 s partner, are not generated; the other four are.
    sample = make_sample("hard", 11)
    end = sample.expert_trajectory[-1]
    offsets = [
        tuple(np.round(to_global(start[:2] - end[:2], np.array([0.0, 0.0, -end[2]])), 6))
        for start, _ in sample.follow_ups
    ]
    assert offsets == [(0.0, 0.0), (0.0, 1.0), (0.0, -1.0), (-3.0, 0.0)]
    assert len(sample.previous_frame.follow_ups) == 4
    for scene in [sample, sample.previous_frame] + [
        f for s in (sample, sample.previous_frame) for _, f in s.follow_ups
    ]:
        assert not _box_overlaps_an_agent(scene)


def test_the_previous_frame_is_the_same_scene_half_a_second_earlier(red_sample):
    # NAVSIM's two-stage mapping scores the previous frame (t = -0.5 s) as a scene of its own, with
    # follow-ups 4 s after it (3.5 s after the current frame) paired with the current ones.
    previous = red_sample.previous_frame
    assert previous.token == "hard-0000000@-0.5s" and not previous.synthetic
    np.testing.assert_allclose(previous.expert_trajectory, red_sample.previous_expert_trajectory(), atol=1e-9)
    origin = red_sample.ego_poses[T0_INDEX - 5]
    np.testing.assert_allclose(
        previous.ego_poses[5:], poses_to_local(red_sample.ego_poses[:-5], origin), atol=1e-9
    )
    assert previous.previous_frame is None and len(previous.follow_ups) == len(red_sample.follow_ups)
    np.testing.assert_array_equal(
        previous.traffic_lights.states[:, T0_INDEX], red_sample.traffic_lights.states[:, T0_INDEX - 5]
    )
    end = previous.expert_trajectory[-1]
    for (start, scene), (along, left) in zip(previous.follow_ups, STAGE_TWO_OFFSETS_M, strict=True):
        offset = to_global(np.array([along, left]), np.array([0.0, 0.0, end[2]]))
        np.testing.assert_allclose(start[:2], end[:2] + offset, atol=1e-6)
        assert scene.synthetic and scene.previous_frame is None
