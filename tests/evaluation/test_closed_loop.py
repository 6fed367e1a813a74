"""The closed-loop simulator: vehicle limits, tracking, episodes, metrics, determinism, pacing."""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import pytest

from model.evaluation.closed_loop import EpisodeSpec, aggregate, make_route, run_episode
from model.evaluation.closed_loop.episode import reference_spec
from model.evaluation.closed_loop.planners import ConstantVelocityPolicy, RouteExpertPolicy
from model.evaluation.closed_loop.routes import AgentSpec
from model.evaluation.closed_loop.tracker import TrajectoryTracker
from model.evaluation.closed_loop.vehicle import VehicleLimits, VehicleState, step
from model.types import NUM_POSES

LIMITS = VehicleLimits()


def _route(kind: str, duration_s: float = 20.0, **conditions) -> EpisodeSpec:
    """The first test route of ``kind`` (deterministic), with its expert reference."""
    for index in range(60):
        spec = make_route("test", index, duration_s=duration_s)
        if spec.kind == kind and all(getattr(spec, k) == v for k, v in conditions.items()):
            return spec
    raise AssertionError(f"no {kind} route among the first 60")


def test_bicycle_respects_actuator_limits() -> None:
    state = VehicleState(0.0, 0.0, 0.0, 10.0)
    commands = [(50.0, 2.0)] * 20 + [(-50.0, -2.0)] * 30 + [(0.0, 0.0)] * 10
    for accel_cmd, steer_cmd in commands:
        new = step(state, accel_cmd, steer_cmd, LIMITS)
        assert -LIMITS.max_brake - 1e-9 <= new.accel <= LIMITS.max_accel + 1e-9
        if new.speed > 0.0:  # at standstill the brakes hold the car (acceleration 0)
            assert abs(new.accel - state.accel) <= LIMITS.max_jerk * 0.1 + 1e-9
        assert abs(new.steer) <= LIMITS.max_steer + 1e-9
        assert abs(new.steer - state.steer) <= LIMITS.max_steer_rate * 0.1 + 1e-9
        assert new.speed >= 0.0
        state = new
    assert state.speed == 0.0  # braked to a stop and held, never reversing


def _arc_plan(state: VehicleState, radius: float, speed: float, centre: np.ndarray | None) -> np.ndarray:
    """An ego-frame plan along a straight line (radius inf) or a circle through the ego's nearest point."""
    t = 0.5 * np.arange(1, NUM_POSES + 1)
    if centre is None:  # the line y = 0, heading 0
        xs = state.x + speed * t
        world = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], -1)
    else:
        phase = math.atan2(state.y - centre[1], state.x - centre[0]) + speed * t / radius
        world = np.stack(
            [centre[0] + radius * np.cos(phase), centre[1] + radius * np.sin(phase), phase + math.pi / 2], -1
        )
    c, s = math.cos(state.heading), math.sin(state.heading)
    d = world[:, :2] - [state.x, state.y]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], world[:, 2] - state.heading], -1)


@pytest.mark.parametrize("radius", [math.inf, 30.0])
def test_tracker_follows_straight_and_curved_references(radius: float) -> None:
    speed = 8.0
    centre = None if math.isinf(radius) else np.array([0.0, radius])
    state = VehicleState(0.0, 0.3, 0.0, speed)  # starts 0.3 m off the reference
    tracker = TrajectoryTracker(LIMITS)
    errors, speeds = [], []
    for k in range(150):  # 15 s, replanning at 2 Hz
        if k % 5 == 0:
            tracker.set_plan(_arc_plan(state, radius, speed, centre), state, k * 0.1)
        accel, steer = tracker.command(state, k * 0.1)
        state = step(state, accel, steer, LIMITS)
        lateral = (
            abs(state.y)
            if centre is None
            else abs(math.hypot(state.x - centre[0], state.y - centre[1]) - radius)
        )
        errors.append(lateral)
        speeds.append(state.speed)
    assert max(errors[30:]) < 0.35, max(errors[30:])
    assert abs(np.mean(speeds[30:]) - speed) < 0.3


def test_expert_takes_the_turn_and_constant_velocity_does_not() -> None:
    spec = reference_spec(_route("intersection_left"))
    assert spec.checkpoint_s is not None, "the expert reaches this route's turn"
    expert = run_episode(spec, RouteExpertPolicy())
    assert expert.metrics["collisions"] == 0
    assert expert.metrics["command_followed"] is True
    assert expert.metrics["red_light_violations"] == 0
    assert expert.metrics["scores"]["dac"] == 1.0
    assert expert.driving_score > 0.8
    straight = run_episode(spec, ConstantVelocityPolicy())
    assert straight.metrics["command_followed"] is False
    assert straight.driving_score < expert.driving_score


def test_collision_with_a_stopped_car_is_detected_and_at_fault() -> None:
    spec = _route("straight")
    car = AgentSpec(
        "parked",
        "route",
        spec.start_s + 30.0,
        0.0,
        0.0,
        2.3,
        2.3,
        "stopped",
        "vehicle",
        (4.6, 1.9, 1.6),
        (200, 30, 30),
    )
    spec = replace(spec, agents=(car,), duration_s=8.0)
    result = run_episode(spec, ConstantVelocityPolicy())
    assert result.end_reason == "collision"
    assert result.metrics["collisions"] == 1 and result.metrics["at_fault_collisions"] == 1
    assert result.metrics["scores"]["nc"] == 0.0 and result.driving_score == 0.0
    assert result.metrics["collision_events"][0]["agent"] == "parked"
    # the expert stops behind it instead
    assert run_episode(spec, RouteExpertPolicy()).metrics["collisions"] == 0


def test_red_light_violation_is_detected() -> None:
    spec = _route("intersection_straight")
    assert spec.signals is not None
    lights = spec.signals.lights
    states = np.full_like(lights.states, 2)  # every signal red throughout
    spec = replace(spec, agents=(), signals=replace(spec.signals, lights=replace(lights, states=states)))
    ran = run_episode(spec, ConstantVelocityPolicy())
    assert ran.metrics["red_light_violations"] == 1
    assert ran.metrics["scores"]["tlc"] == 0.0 and ran.driving_score == 0.0
    stopped = run_episode(spec, RouteExpertPolicy())
    assert stopped.metrics["red_light_violations"] == 0


def test_same_seed_same_episode() -> None:
    first = run_episode(make_route("test", 3, seed=5, duration_s=6.0), RouteExpertPolicy())
    second = run_episode(make_route("test", 3, seed=5, duration_s=6.0), RouteExpertPolicy())
    assert first.ego_states == second.ego_states
    assert first.metrics == second.metrics
    other = make_route("test", 3, seed=6, duration_s=6.0)
    assert other.start_s != make_route("test", 3, seed=5, duration_s=6.0).start_s


class _SlowPolicy(ConstantVelocityPolicy):
    name = "slow"

    def __init__(self, delay_s: float) -> None:
        self.delay_s = delay_s
        self.calls = 0

    def plan(self, observation):
        self.calls += 1
        time.sleep(self.delay_s)
        return super().plan(observation)


def test_missed_ticks_under_realtime_pacing() -> None:
    spec = replace(_route("straight"), agents=(), duration_s=2.0)
    # 20 Hz pacing: a tick is due every 50 ms; a reply after 80 ms is later than the next tick
    slow = run_episode(spec, _SlowPolicy(0.08), realtime_hz=20.0)
    assert slow.ticks == 4 and len(slow.latencies_s) == 4
    assert slow.missed_ticks == 4 and slow.missed == [0, 1, 2, 3]
    assert min(slow.latencies_s) >= 0.08
    fast = run_episode(spec, _SlowPolicy(0.0), realtime_hz=20.0)
    assert fast.missed_ticks == 0
    # a missed first tick has no previous plan: the ego holds its speed and steering
    assert abs(slow.ego_states[4][4] - slow.ego_states[0][4]) < 0.3
    assert slow.ego_states[4][3] == pytest.approx(slow.ego_states[0][3], abs=1e-3)


def test_aggregate_counts_collisions_per_km() -> None:
    rows = [
        {
            "driving_score": 1.0,
            "route_completion": 1.0,
            "progress_m": 100.0,
            "distance_m": 500.0,
            "collisions": 1,
            "at_fault_collisions": 1,
            "drivable_area_violation": False,
            "lane_violations": 0,
            "off_route_s": 0.0,
            "red_light_violations": 0,
            "ttc_events": 0,
            "scores": {k: 1.0 for k in ("nc", "dac", "ddc", "tlc", "mp", "ep", "ttc", "comfort")},
            "command_followed": True,
            "mean_speed_mps": 5.0,
        },
    ] * 2
    out = aggregate(rows)
    assert out["episodes"] == 2 and out["collisions_per_km"] == pytest.approx(2.0)
    assert out["command_following"] == 1.0


def test_episode_mp4_decodes_with_one_frame_per_tick(tmp_path) -> None:
    av = pytest.importorskip("av")
    from model.evaluation.closed_loop.video import write_episode_video

    spec = replace(_route("intersection_right"), duration_s=3.0)
    result = run_episode(spec, RouteExpertPolicy(), record=True)
    path = write_episode_video(spec, result, tmp_path / "episode.mp4", camera_size=(96, 192))
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        frames = [frame.to_ndarray(format="rgb24") for frame in container.decode(stream)]
        assert stream.codec_context.name == "h264"
    assert len(frames) == result.ticks == 6
    assert frames[0].shape == (96, 192 + 96, 3)
    assert frames[0].std() > 10  # a picture, not a blank frame


def test_driving_score_is_penalties_times_the_weighted_average() -> None:
    from model.evaluation.closed_loop import driving_score

    perfect = {
        "nc": 1.0,
        "dac": 1.0,
        "ddc": 1.0,
        "tlc": 1.0,
        "mp": 1.0,
        "ep": 1.0,
        "ttc": 1.0,
        "comfort": 1.0,
    }
    assert driving_score(perfect) == pytest.approx(1.0)
    assert driving_score(perfect | {"ep": 0.5}) == pytest.approx((5 * 0.5 + 5 + 2) / 12)
    assert driving_score(perfect | {"comfort": 0.0, "nc": 0.5}) == pytest.approx(0.5 * 10 / 12)
    assert driving_score(perfect | {"tlc": 0.0}) == 0.0
