"""PDM scorer on hand-made scenes with hand-computed expectations (NAVSIM v1 rules)."""

import numpy as np
import pytest

from model.data.agents import AgentTracks
from model.data.scenarios import constant_agent, constant_speed_plan, merge, moving_agent, straight_road
from model.evaluation.pdm import PDMScorer, ScorerContext, comfort_checks, trajectories_to_states
from model.types import InvalidInputError

ROAD = straight_road(lanes=2)


def context(agents=None, speed=10.0, reference_progress=0.0) -> ScorerContext:
    return ScorerContext(
        road_map=ROAD,
        agents=agents if agents is not None else AgentTracks.empty(),
        ego_velocity=np.array([speed, 0.0]),
        ego_acceleration=np.zeros(2),
        reference_progress=reference_progress,
    )


def score(plan, ctx, **kwargs):
    return PDMScorer().score(plan, ctx, **kwargs).row(0)


def test_free_road_constant_speed_is_perfect():
    row = score(constant_speed_plan(10.0), context())
    assert row == pytest.approx({"nc": 1, "dac": 1, "ddc": 1, "ttc": 1, "comfort": 1, "ep": 1, "pdms": 1})


def test_at_fault_front_collision_scores_zero():
    # Lead car at x = 20 m doing 2 m/s: the ego's bumper (4.049 m ahead of the rear axle, 10 m/s)
    # reaches its rear (17.75 + 2 t) at t = (17.75 - 4.049) / 8 = 1.71 s: active front collision.
    lead = moving_agent((20.0, 0.0), (2.0, 0.0))
    row = score(constant_speed_plan(10.0), context(lead))
    assert row["nc"] == 0.0
    assert row["ttc"] == 0.0
    assert row["pdms"] == 0.0


def test_rear_end_by_another_car_is_not_at_fault():
    # Ego at 3 m/s (rear bumper at -1.127 + 3 t). A car behind at 6 m/s (centre -8 + 6 t) hits it at
    # t = 1.36 s and then pushes along 0.3 m into the ego's rear: always behind -> active rear.
    follower = moving_agent((-8.0, 0.0), (6.0, 0.0))
    t = -1.5 + 0.1 * np.arange(follower.poses.shape[1])  # the 10 Hz timeline
    stuck = -1.127 + 3.0 * t + 0.3 - 2.25
    follower.poses[0, :, 0] = np.minimum(-8.0 + 6.0 * t, stuck)
    follower.velocities[0, :, 0] = np.where(-8.0 + 6.0 * t < stuck, 6.0, 3.0)
    result = PDMScorer().score(constant_speed_plan(3.0), context(follower, speed=3.0))
    assert result.nc[0] == 1.0  # active rear collision: not at fault
    assert result.ttc[0] == 1.0  # the track is behind: ignored
    assert result.pdms[0] == pytest.approx(1.0)  # progress 12 m > 5 m and it is the best: EP = 1
    # The same contact while the ego is at fault (it drives into a slower car ahead) scores 0.
    ahead = moving_agent((10.0, 0.0), (1.0, 0.0))
    assert PDMScorer().score(constant_speed_plan(3.0), context(ahead, speed=3.0)).nc[0] == 0.0


def test_static_object_hit_scores_half():
    # A barrier in the ego lane at x = 25 m: stopped-track collision with a static object -> NC 0.5.
    barrier = constant_agent((25.0, 0.0), size=(0.6, 2.5, 1.0), kind="static")
    row = score(constant_speed_plan(10.0), context(barrier))
    assert row["nc"] == 0.5
    assert row["ttc"] == 0.0
    # masked progress 40 m x 0.5 = 20 m is the best (reference 0) -> EP 1; comfort 1:
    assert row["pdms"] == pytest.approx(0.5 * (5 * 1 + 5 * 0 + 2 * 1) / 12)


def test_stopped_vehicle_hit_scores_zero():
    parked = constant_agent((25.0, 0.0))
    assert score(constant_speed_plan(10.0), context(parked))["nc"] == 0.0


def test_leaving_the_road_fails_dac():
    # The road spans y in [-1.75, 5.25]; drifting to y = 12 m at 4 s leaves it.
    row = score(constant_speed_plan(10.0, lateral=12.0), context())
    assert row["dac"] == 0.0
    assert row["pdms"] == 0.0
    assert score(constant_speed_plan(10.0, lateral=0.5), context())["dac"] == 1.0


def test_harsh_brake_is_uncomfortable_and_gentle_brake_is_not():
    t = 0.5 * np.arange(1, 9)
    stop_time = 15.0 / 8.0  # braking at 8 m/s^2 from 15 m/s
    x = np.where(t < stop_time, 15.0 * t - 4.0 * t**2, 15.0 * stop_time - 4.0 * stop_time**2)
    harsh = np.stack([x, np.zeros(8), np.zeros(8)], -1)
    row = score(harsh, context(speed=15.0))
    assert row["comfort"] == 0.0 and row["nc"] == 1.0 and row["dac"] == 1.0
    gentle = np.stack([10.0 * t - 0.75 * t**2, np.zeros(8), np.zeros(8)], -1)  # -1.5 m/s^2
    assert score(gentle, context(speed=10.0))["comfort"] == 1.0


def test_stand_still_progress():
    still = np.zeros((8, 3))
    # Reference progressed 20 m (> 5 m): EP = 0 / 20 = 0; stopped ego, comfortable, no collisions.
    row = score(still, context(speed=0.0, reference_progress=20.0))
    assert row["ep"] == 0.0
    assert row["pdms"] == pytest.approx((5 * 0 + 5 * 1 + 2 * 1) / 12)
    # Reference below the 5 m threshold: EP = 1.
    assert score(still, context(speed=0.0, reference_progress=3.0))["ep"] == 1.0


def test_progress_is_normalised_by_the_reference():
    # 10 m/s for 4 s: the box centre progresses 40 m; reference 50 m -> EP 0.8.
    row = score(constant_speed_plan(10.0), context(reference_progress=50.0))
    assert row["ep"] == pytest.approx(0.8, abs=1e-6)
    assert row["pdms"] == pytest.approx((5 * 0.8 + 5 + 2) / 12, abs=1e-6)


def test_joint_scoring_normalises_by_the_best_proposal():
    plans = np.stack([constant_speed_plan(10.0), constant_speed_plan(5.0)])
    result = PDMScorer().score(plans, context(speed=10.0), joint=True)
    assert result.progress == pytest.approx([40.0, 20.0], abs=1e-6)
    assert result.ep == pytest.approx([1.0, 0.5], abs=1e-6)


def test_ttc_violation_without_collision():
    # Brake at 2.5 m/s^2 from 10 m/s to stop at x = 20 m (bumper 24.05 m) behind a car whose rear is
    # at 24.7 m: no collision, but at t = 3 s the 0.9 s projection (bumper 22.8 + 2.25) reaches it.
    t = 0.5 * np.arange(1, 9)
    plan = np.stack([10.0 * t - 1.25 * t**2, np.zeros(8), np.zeros(8)], -1)
    parked = constant_agent((24.7 + 2.25, 0.0))
    row = score(plan, context(parked, speed=10.0))
    assert row["nc"] == 1.0
    assert row["ttc"] == 0.0
    # A car in the next lane (y = 3.5 m) is no threat.
    beside = constant_agent((15.0, 3.5))
    assert score(plan, context(beside, speed=10.0))["ttc"] == 1.0


def test_states_follow_the_plan_and_start_at_the_current_velocity():
    plan = constant_speed_plan(8.0, lateral=2.0)
    states = trajectories_to_states(plan[None], np.array([8.0, 0.0]))
    assert states.shape == (1, 41, 7)
    assert states[0, 5::5, :3] == pytest.approx(plan, abs=1e-9)
    assert states[0, 0, :5] == pytest.approx([0, 0, 0, 8.0, 0.0], abs=1e-9)
    assert comfort_checks(states).all()


def test_pdms_formula_holds_for_a_batch():
    rng = np.random.default_rng(0)
    plans = np.cumsum(rng.normal([3.0, 0.0, 0.0], [1.5, 0.6, 0.05], (64, 8, 3)), axis=1)
    agents = merge(moving_agent((20.0, 0.0), (3.0, 0.0), name="a"), constant_agent((40.0, 3.5), name="b"))
    result = PDMScorer().score(plans, context(agents, speed=6.0, reference_progress=15.0))
    expected = result.nc * result.dac * (5 * result.ep + 5 * result.ttc + 2 * result.comfort) / 12
    assert result.pdms == pytest.approx(expected)
    assert set(np.unique(result.nc)) <= {0.0, 0.5, 1.0}
    assert ((result.ep >= 0) & (result.ep <= 1)).all()


@pytest.mark.parametrize(
    ("plan", "reason"),
    [
        (np.zeros((7, 3)), "expected 8 poses"),
        (np.full((8, 3), np.nan), "finite"),
        (np.array([[np.inf, 0, 0]] * 8), "finite"),
    ],
)
def test_bad_trajectories_are_rejected_naming_the_field(plan, reason):
    with pytest.raises(InvalidInputError) as error:
        PDMScorer().score(plan, context())
    assert error.value.field == "trajectories[0]"
    assert reason in error.value.reason


def test_bad_batch_shape_is_rejected():
    with pytest.raises(InvalidInputError) as error:
        PDMScorer().score(np.zeros((2, 8, 2)), context())
    assert error.value.field == "trajectories[0]"


def test_lateral_collision_is_at_fault_only_while_straddling_lanes():
    # A car in lane 1 (y = 3.5) alongside, 0.75 m behind the ego's rear axle, both at 10 m/s.
    def alongside(y_of_t):
        car = moving_agent((-0.75, 3.5), (10.0, 0.0))
        t = -1.5 + 0.1 * np.arange(car.poses.shape[1])
        car.poses[0, :, 1] = y_of_t(t)
        return car

    # The ego changes lanes (y = 3.5 (t / 4)^2): its left side meets the car at t = 2.5 s while its
    # corners are in both lanes -> active lateral collision in multiple lanes: at fault.
    lane_change = constant_speed_plan(10.0, lateral=3.5)
    assert score(lane_change, context(alongside(lambda t: np.full_like(t, 3.5))))["nc"] == 0.0
    # The car swerves into the ego, which stays inside its lane: lateral, not at fault (NC 1). TTC is
    # 0 as in NAVSIM: the car at t + 0.9 s (9 m further) is compared with the ego's rear axle at t,
    # so it lies 14 degrees off the heading: "ahead".
    swerve = alongside(lambda t: np.clip(3.5 - 1.0 * t, 1.5, 3.5))
    row = score(constant_speed_plan(10.0), context(swerve))
    assert row["nc"] == 1.0 and row["ttc"] == 0.0


def test_tracks_are_ignored_where_they_are_not_observed():
    parked = constant_agent((25.0, 0.0))
    assert score(constant_speed_plan(10.0), context(parked))["nc"] == 0.0
    unseen = AgentTracks(
        parked.ids,
        parked.kinds,
        parked.poses,
        parked.velocities,
        parked.sizes,
        parked.colors,
        valid=np.zeros(parked.poses.shape[:2], dtype=bool),
    )
    assert score(constant_speed_plan(10.0), context(unseen))["nc"] == 1.0


def test_constant_acceleration_plans_are_reproduced_exactly():
    t = 0.5 * np.arange(1, 9)
    plan = np.stack([10.0 * t - 0.75 * t**2, np.zeros(8), np.zeros(8)], -1)  # -1.5 m/s^2
    states = trajectories_to_states(plan[None], np.array([10.0, 0.0]))
    assert states[0, :, 5] == pytest.approx(np.full(41, -1.5), abs=1e-9)  # ax
    assert states[0, :, 3] == pytest.approx(10.0 - 1.5 * 0.1 * np.arange(41), abs=1e-9)  # vx
