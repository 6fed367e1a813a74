"""NAVSIM v2 terms (EPDMS) on hand-made scenes, each with a hand-computed expectation.

Ego geometry used below (nuPlan Pacifica, rear-axle poses): the box centre is 1.461 m ahead of the
rear axle, the front bumper 4.049 m ahead and the rear bumper 1.127 m behind.
"""

from dataclasses import replace

import numpy as np
import pytest

from model.data.agents import DT_S, T0_INDEX, TIMELINE_STEPS, AgentTracks
from model.data.scenarios import arc_plan, constant_speed_plan, straight_road, two_way_road
from model.data.traffic_lights import GREEN, RED, TrafficLights
from model.evaluation.pdm import (
    EPDMS_CONFIG,
    NUM_STATES,
    STATE_HEADING,
    STATE_VX,
    STATE_X,
    STATE_Y,
    PDMScorer,
    PDMScorerConfig,
    ScorerContext,
)

SCORER = PDMScorer(EPDMS_CONFIG)
WIDE_ROAD = straight_road(lanes=5)  # lanes 0..4 at y = 0, 3.5, .. 14, all along +x


def context(road=WIDE_ROAD, speed=10.0, **kwargs) -> ScorerContext:
    return ScorerContext(
        road_map=road,
        agents=AgentTracks.empty(),
        ego_velocity=np.array([speed, 0.0]),
        ego_acceleration=np.zeros(2),
        **kwargs,
    )


def hand_states(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(1, 41, 7) states at the given rear-axle positions, heading 0, no acceleration."""
    states = np.zeros((1, NUM_STATES, 7))
    states[0, :, STATE_X], states[0, :, STATE_Y] = x, y
    states[0, :, STATE_VX] = np.gradient(x, DT_S)
    return states


def lights(red_from_s: float = -10.0, red_until_s: float = 10.0, x0: float = 30.0) -> TrafficLights:
    """One stop line across the ego lane, x in [x0, x0 + 0.5], red on [red_from_s, red_until_s)."""
    t = -1.5 + DT_S * np.arange(TIMELINE_STEPS)
    red = (t >= red_from_s - 1e-9) & (t < red_until_s - 1e-9)
    stop = np.array([[x0, -1.75], [x0 + 0.5, -1.75], [x0 + 0.5, 1.75], [x0, 1.75]])
    return TrafficLights(("ego",), stop[None], np.array([[x0, -2.5, 0.0]]), np.where(red, RED, GREEN)[None])


T = DT_S * np.arange(NUM_STATES)


def test_v1_scores_are_unchanged_and_a_clean_drive_scores_one():
    plan = constant_speed_plan(10.0)
    v1 = PDMScorer().score(plan, context())
    v2 = SCORER.score(plan, context())
    assert v2.row(0) == v1.row(0) and v1.extended is None
    # Without a previous plan EC is not evaluated (NaN) and drops out of the weighted mean.
    row = v2.epdms_row(0)
    assert np.isnan(row.pop("ec")) and row == pytest.approx({k: 1.0 for k in row})
    both = SCORER.score(plan, context(previous_velocity=np.array([10.0, 0.0])), previous_trajectories=plan)
    assert both.epdms_row(0) == pytest.approx({k: 1.0 for k in both.epdms_row(0)})
    with pytest.raises(ValueError, match="extended_metrics"):
        v1.epdms_row(0)


def test_running_a_red_light_fails_tlc():
    # 10 m/s: the front bumper reaches the stop line (x = 30) when the rear axle is at 25.95 m,
    # t = 2.6 s; the rear bumper leaves it (x = 30.5) when the axle passes 31.63 m, t = 3.16 s.
    plan = constant_speed_plan(10.0)
    red = SCORER.score(plan, context(traffic_lights=lights()))
    assert red.extended.tlc[0] == 0.0 and red.extended.epdms[0] == 0.0
    assert red.pdms[0] == 1.0  # v1 has no traffic-light term
    assert SCORER.score(plan, context(traffic_lights=lights(red_from_s=3.3))).extended.tlc[0] == 1.0
    assert SCORER.score(plan, context(traffic_lights=lights(red_until_s=2.5))).extended.tlc[0] == 1.0
    assert SCORER.score(plan, context(traffic_lights=lights(red_until_s=2.7))).extended.tlc[0] == 0.0
    # Braking at 2.5 m/s^2 from 10 m/s stops the axle at 20 m (bumper at 24.05 m), short of the line.
    t = 0.5 * np.arange(1, 9)
    stop = np.stack([10.0 * t - 1.25 * t**2, np.zeros(8), np.zeros(8)], -1)
    assert SCORER.score(stop, context(traffic_lights=lights())).extended.tlc[0] == 1.0


def test_three_metres_in_the_oncoming_lane_within_one_second_halves_ddc():
    # Two-way road: ego lane |y| <= 1.75, oncoming lane 1.75 < y <= 5.25. The ego (centre at
    # y = 3) has drifted into the oncoming lane; it covers 3 m in its first second, then stands:
    # 3 m of oncoming travel in a 1 s window is between the 2 m and 6 m thresholds -> DDC 0.5.
    road = two_way_road()
    x = np.minimum(3.0 * T, 3.0)
    result = SCORER.score_states(hand_states(x, np.full(NUM_STATES, 3.0)), context(road, speed=3.0))
    ext = result.extended
    assert ext.ddc[0] == 0.5
    # The centre is 3 m from the centreline throughout (LK 0); progress 3 m < 5 m gives EP 1.
    # No previous plan: EC is not evaluated and the weights are 5 + 5 + 2 + 2 = 14.
    assert (ext.lk[0], ext.ep[0], ext.ttc[0], ext.hc[0]) == (0.0, 1.0, 1.0, 1.0) and np.isnan(ext.ec[0])
    assert ext.epdms[0] == pytest.approx(0.5 * (5 + 5 + 0 + 2) / 14)
    slow = SCORER.score_states(hand_states(np.minimum(1.5 * T, 1.5), np.full(41, 3.0)), context(road))
    fast = SCORER.score_states(hand_states(6.5 * T, np.full(41, 3.0)), context(road))
    assert slow.extended.ddc[0] == 1.0 and fast.extended.ddc[0] == 0.0
    # The same drive in the ego lane's neighbour of the same direction is compliant.
    same_direction = SCORER.score_states(hand_states(6.5 * T, np.full(41, 3.5)), context(straight_road(2)))
    assert same_direction.extended.ddc[0] == 1.0


def off_centre(first: int, count: int, offset: float = 0.7) -> np.ndarray:
    y = np.zeros(NUM_STATES)
    y[first : first + count] = offset
    return y


def test_two_and_a_half_seconds_off_the_centreline_fail_lane_keeping():
    x = 10.0 * T
    long = SCORER.score_states(hand_states(x, off_centre(5, 25)), context())  # 2.5 s at 0.7 m
    assert long.extended.lk[0] == 0.0
    assert long.extended.epdms[0] == pytest.approx((5 + 5 + 0 + 2) / 14)
    assert SCORER.score_states(hand_states(x, off_centre(5, 20)), context()).extended.lk[0] == 0.0  # 2.0 s
    assert SCORER.score_states(hand_states(x, off_centre(5, 19)), context()).extended.lk[0] == 1.0
    assert SCORER.score_states(hand_states(x, off_centre(5, 25, 0.45)), context()).extended.lk[0] == 1.0
    # Intersection steps are excused: a box over x in [20, 40] holds the centre (axle + 1.461 m)
    # from t = 1.9 s, leaving 14 of the 25 off-centre steps (t = 0.5 .. 1.8 s): LK 1.
    box = np.array([[20.0, -1.75], [40.0, -1.75], [40.0, 15.75], [20.0, 15.75]])
    crossing = replace(WIDE_ROAD, intersection_polygons=(box,))
    excused = SCORER.score_states(hand_states(x, off_centre(5, 25)), context(crossing))
    assert excused.extended.lk[0] == 1.0


def test_a_plan_that_flips_between_frames_fails_extended_comfort():
    # Previous frame (0.5 s ago): a left arc, kappa = 0.025 / m at 5 m/s (yaw rate 0.125 rad/s,
    # lateral acceleration 0.625 m/s^2). Now: straight on. The RMS yaw-rate difference over the
    # overlap is 0.125 rad/s > 0.1 (acceleration 0.625 < 0.7 and jerk 0 pass): EC 0.
    ctx = context(speed=5.0, previous_velocity=np.array([5.0, 0.0]))
    straight = arc_plan(5.0, 0.0)
    flipped = SCORER.score(straight, ctx, previous_trajectories=arc_plan(5.0, 0.025))
    assert flipped.extended.ec[0] == 0.0
    assert flipped.extended.epdms[0] == pytest.approx((5 + 5 + 2 + 2 + 0) / 16)
    # Keeping the same left arc across frames, or a mild change (yaw rate 0.05, accel 0.25): EC 1.
    kept = SCORER.score(arc_plan(5.0, 0.025), ctx, previous_trajectories=arc_plan(5.0, 0.025))
    mild = SCORER.score(straight, ctx, previous_trajectories=arc_plan(5.0, 0.01))
    assert kept.extended.ec[0] == 1.0 and mild.extended.ec[0] == 1.0
    # Left now, right before: yaw rates +-0.05 differ by 0.1; +-0.06 by 0.12 > 0.1.
    both = SCORER.score(
        np.stack([arc_plan(5.0, 0.01), arc_plan(5.0, 0.012)]),
        ctx,
        previous_trajectories=np.stack([arc_plan(5.0, -0.0098), arc_plan(5.0, -0.012)]),
    )
    np.testing.assert_array_equal(both.extended.ec, [1.0, 0.0])


def swerving_history() -> np.ndarray:
    """(16, 7) human states at t = -1.5 .. 0 s, 10 m/s: the heading ramps at 1.2 rad/s until t = -1 s."""
    t = DT_S * np.arange(-15, 1)
    states = np.zeros((16, 7))
    states[:, STATE_X], states[:, STATE_VX] = 10.0 * t, 10.0
    states[:, STATE_HEADING] = np.minimum(1.2 * (t + 1.0), 0.0)
    return states


def test_history_comfort_is_never_filtered_by_the_human():
    # The logged swerve (yaw rate 1.2 rad/s > 0.95 until t = -1 s) fails history comfort for ANY
    # plan. NAVSIM scores the human for its penalty filter without its past trajectory (HC 1 there),
    # so HC is never filtered: with or without the filter HC is 0 and EPDMS (5 + 5 + 2 + 0) / 14
    # (no previous plan: EC not evaluated). (The filter used to set HC to 1 here.)
    plan, human = constant_speed_plan(10.0), constant_speed_plan(10.0)
    ctx = context(history_states=swerving_history(), human_trajectory=human)
    filtered = SCORER.score(plan, ctx).extended
    assert filtered.hc[0] == 0.0 and filtered.filtered == () and filtered.epdms[0] == pytest.approx(12 / 14)
    unfiltered = PDMScorer(replace(EPDMS_CONFIG, human_penalty_filter=False)).score(plan, ctx).extended
    assert unfiltered.hc[0] == 0.0 and unfiltered.epdms[0] == pytest.approx(12 / 14)
    smooth = swerving_history()
    smooth[:, STATE_HEADING] = 0.0
    assert SCORER.score(plan, replace(ctx, history_states=smooth)).extended.hc[0] == 1.0
    # A metric the human passes is not filtered: a red light the human stops for still counts.
    t = 0.5 * np.arange(1, 9)
    stopping = np.stack([10.0 * t - 1.25 * t**2, np.zeros(8), np.zeros(8)], -1)
    red = SCORER.score(plan, context(traffic_lights=lights(), human_trajectory=stopping)).extended
    assert red.tlc[0] == 0.0 and red.filtered == ()
    # One the human fails is: the human runs the red light too, so TLC is 1 for every proposal.
    ran = SCORER.score(plan, context(traffic_lights=lights(), human_trajectory=human)).extended
    assert ran.tlc[0] == 1.0 and ran.filtered == ("tlc",)


def test_v2_progress_uses_raw_progress_over_the_best_compliant_one():
    # Joint scoring of [40 m through a red light, 20 m stopping before it]: the best progress of a
    # compliant proposal is 20 m; v2 EP = clip(raw / 20) = 1 for both (v1: masked by NC x DAC only).
    t = 0.5 * np.arange(1, 9)
    stopping = np.stack([10.0 * t - 1.25 * t**2, np.zeros(8), np.zeros(8)], -1)
    result = SCORER.score(
        np.stack([constant_speed_plan(10.0), stopping]), context(traffic_lights=lights()), joint=True
    )
    np.testing.assert_allclose(result.extended.ep, [1.0, 1.0])
    np.testing.assert_allclose(result.extended.tlc, [0.0, 1.0])
    np.testing.assert_allclose(result.ep, [1.0, 0.5], atol=1e-6)  # v1: 20 / 40


def test_bad_previous_plan_is_rejected_naming_the_field():
    from model.types import InvalidInputError

    ctx = context(previous_velocity=np.array([10.0, 0.0]))
    with pytest.raises(InvalidInputError, match="previous_trajectories"):
        SCORER.score(constant_speed_plan(10.0), ctx, previous_trajectories=np.zeros((3, 8, 3)))
    assert PDMScorerConfig().extended_metrics is False
    assert T0_INDEX == 15
