"""Where the EPDMS scorer used to differ from NAVSIM v2 (issue 22): one hand-built scene per rule.

The rules are those of autonomousvision/navsim main @ 0a380a9 (``pdm.NAVSIM_VERSION``); each
test names the official function it follows and works its expectation out from that rule.
Ego geometry (nuPlan Pacifica, rear-axle poses): the box centre is 1.461 m ahead of the rear axle,
the front bumper 4.049 m ahead and the rear bumper 1.127 m behind; the box is 2.297 m wide.
"""

from dataclasses import replace

import numpy as np
import pytest
from scipy.signal import savgol_filter

from model.data.agents import DT_S, TIMELINE_START_S, TIMELINE_STEPS, AgentTracks
from model.data.generate import make_sample
from model.data.scenarios import arc_plan, constant_agent, constant_speed_plan, moving_agent, straight_road
from model.data.traffic_lights import RED, TrafficLights
from model.evaluation.epdms import score_epdms, stage_two_weights
from model.evaluation.pdm import (
    EPDMS_CONFIG,
    NUM_STATES,
    STATE_AX,
    STATE_HEADING,
    STATE_VX,
    STATE_X,
    STATE_Y,
    PDMScorer,
    ScorerContext,
    comfort_signals,
    extended_comfort,
)

V2 = PDMScorer(EPDMS_CONFIG)
V1 = PDMScorer()
ROAD = straight_road(lanes=2)  # lane_0 (route) on y = 0, lane_1 on y = 3.5, road y in [-1.75, 5.25]
T = DT_S * np.arange(NUM_STATES)  # t = 0 .. 4 s
TIMELINE_T = TIMELINE_START_S + DT_S * np.arange(TIMELINE_STEPS)  # t = -1.5 .. 5 s


def context(road=ROAD, agents=None, speed=10.0, **kwargs) -> ScorerContext:
    return ScorerContext(
        road_map=road,
        agents=agents if agents is not None else AgentTracks.empty(),
        ego_velocity=np.array([speed, 0.0]),
        ego_acceleration=np.zeros(2),
        **kwargs,
    )


def future(ax: float = 0.0, yaw_rate: float = 0.0) -> np.ndarray:
    """(1, 41, 7) states at 10 m/s along +x with acceleration ``ax`` and heading ``yaw_rate * t``."""
    states = np.zeros((1, NUM_STATES, 7))
    states[0, :, STATE_X], states[0, :, STATE_VX] = 10.0 * T, 10.0
    states[0, :, STATE_AX], states[0, :, STATE_HEADING] = ax, yaw_rate * T
    return states


def history_comfort(past: np.ndarray | None, states: np.ndarray) -> float:
    """HC of ``states`` after the human ``past`` (no human filter: no logged plan is given)."""
    return float(V2.score_states(states, context(history_states=past)).extended.hc[0])


def history(ax=None, yaw_rate: float = 0.0) -> np.ndarray:
    """(16, 7) human states at t = -1.5 .. 0 s (the last at t = 0), 10 m/s, acceleration ``ax(t)``."""
    t = DT_S * np.arange(-15, 1)
    states = np.zeros((16, 7))
    states[:, STATE_X], states[:, STATE_VX] = 10.0 * t, 10.0
    states[:, STATE_AX] = 0.0 if ax is None else ax(t)
    states[:, STATE_HEADING] = yaw_rate * t
    return states


# ---- 1. history comfort (PDMScorer._calculate_history_comfort, ego_is_comfortable)


def test_history_comfort_smooths_with_navsim_v2_windows():
    # The human braked at -5 m/s^2 for 1 s (t = -1.2 .. -0.3 s, 10 states), then drove on. NAVSIM v2
    # smooths accelerations over 8 states: a window inside the 10-state brake fits the constant -5,
    # and -5 < -4.05: HC 0. (One window over all 56 states averaged the brake out: HC 1.)
    braking = history(lambda t: np.where((t > -1.25) & (t < -0.25), -5.0, 0.0))
    assert history_comfort(braking, future()) == 0.0
    plan = constant_speed_plan(10.0)
    result = V2.score(plan, context(history_states=braking)).extended
    assert result.hc[0] == 0.0 and result.epdms[0] == pytest.approx((5 + 5 + 2 + 0) / 14)
    assert history_comfort(history(), future()) == 1.0


def test_history_comfort_reads_longitudinal_acceleration_at_the_box_centre():
    # state_array_to_center_state_array + get_acceleration_shifted: ax at the centre is
    # ax + 1.461 (w^2 + dw/dt). At 2.2 m/s^2 (inside 2.40 at the rear axle) turning steadily at
    # w = 0.5 rad/s: 2.2 + 1.461 x 0.25 = 2.565 > 2.40, HC 0; at w = 0.3: 2.2 + 0.131 = 2.331, HC 1.
    # (Yaw rate 0.65 rad/s at most, where the 0.2 s gap at the join counts as 0.1 s: within 0.95.)
    def accelerating(t):
        return np.full_like(t, 2.2)

    fast = history_comfort(history(accelerating, yaw_rate=0.5), future(2.2, yaw_rate=0.5))
    slow = history_comfort(history(accelerating, yaw_rate=0.3), future(2.2, yaw_rate=0.3))
    assert (fast, slow) == (0.0, 1.0)


def test_history_comfort_uses_the_fourteen_states_up_to_minus_0_2_s():
    # The past is sampled at 0.1 s over [-1.5 s, 0 s) and its last sample dropped: -1.5 .. -0.2 s.
    # A -40 m/s^2 glitch in the -0.1 s (or the 0 s) state is not seen; one at -0.2 s fails HC.
    def glitch(index: int) -> np.ndarray:
        states = history()
        states[index, STATE_AX] = -40.0
        return states

    at_0, at_minus_0_1, at_minus_0_2 = (history_comfort(glitch(i), future()) for i in (-1, -2, -3))
    assert (at_0, at_minus_0_1, at_minus_0_2) == (1.0, 1.0, 0.0)
    assert history_comfort(None, future()) == 1.0  # no past trajectory: HC 1, as in NAVSIM


# ---- 2. extended comfort features (extract_features, ego_is_two_frame_extended_comfort)


def test_extended_comfort_yaw_acceleration_uses_polynomial_order_2():
    # _extract_ego_yaw_rate(deriv_order=2) keeps poly_order 2 (window 5). For a heading
    # c k^3 (k = step), mode "interp" fits one quadratic to the first 5 states: k^3 = (u + 2)^3 with
    # u = k - 2, whose u^3 part projects onto u alone, leaving 6 u^2: a second derivative of
    # 12 c per step^2 at k = 0 and 1 (order 3 would give the exact 6 c k: 0 and 6 c).
    c = 1e-4
    states = np.zeros((1, 36, 7))
    states[0, :, STATE_HEADING] = c * np.arange(36) ** 3
    yaw_accel = comfort_signals(states)[0, :, 3]
    np.testing.assert_allclose(yaw_accel[:3], 12 * c / DT_S**2, atol=1e-8)  # 0.12 rad/s^2


def official_jerk_rms(ax: np.ndarray) -> float:
    """RMS of NAVSIM's extended-comfort jerk of a (36,) acceleration, with scipy as NAVSIM calls it."""
    accel = np.round(savgol_filter(np.abs(ax), polyorder=2, window_length=8), 8)
    jerk = savgol_filter(accel, polyorder=2, window_length=15, deriv=1, delta=DT_S)
    return float(np.sqrt(np.mean(np.round(jerk, 8) ** 2)))


def test_extended_comfort_jerk_uses_a_window_of_15():
    # The previous plan surged by 1 m/s^2 for 0.5 s (overlap steps 6-10); this one drives steadily.
    # Acceleration RMS 0.34 (< 0.7) and no yaw, but the jerk over 15-state windows resolves the surge:
    # RMS about 0.86 > 0.5, EC 0. One window over the whole 36-state overlap fits a single quadratic
    # and left about 0.13 (EC 1).
    surge = np.zeros(NUM_STATES)
    surge[5 + 6 : 5 + 11] = 1.0  # previous-plan states 5 .. 40 overlap this plan's 0 .. 35
    previous = future()
    previous[0, :, STATE_AX] = surge
    assert official_jerk_rms(surge[5:]) == pytest.approx(0.856, abs=0.005)
    assert extended_comfort(future(), previous)[0] == 0.0
    assert extended_comfort(future(), future())[0] == 1.0


# ---- 3. TTC horizon (PDMScorer._calculate_ttc: n_proposal_steps_to_evaluate)


def test_ttc_evaluates_ego_steps_up_to_3_1_s():
    # A parked car's rear at x = 48 m; the ego drives on at 10 m/s (front bumper 4.049 + 10 t, never
    # touching it before 4 s). Its box moved on by 0.9 s (front 13.049 + 10 t) first reaches the car
    # at t = 3.5 s, after the last step NAVSIM v2 evaluates (40 - 9 = 31, t = 3.1 s): TTC 1.
    # v1 evaluates all 41 steps: TTC 0 there, PDMS (5 + 0 + 2) / 12.
    parked = constant_agent((48.0 + 2.25, 0.0))
    result = V2.score(constant_speed_plan(10.0), context(agents=parked))
    assert (result.ttc[0], result.pdms[0]) == (0.0, pytest.approx(7 / 12))
    assert (result.extended.ttc[0], result.extended.nc[0], result.extended.epdms[0]) == (1.0, 1.0, 1.0)
    # Rear at 44.5 m: the 0.9 s box reaches it at t = 3.145 s, first at step 32: still TTC 1.
    closer = constant_agent((44.5 + 2.25, 0.0))
    assert V2.score(constant_speed_plan(10.0), context(agents=closer)).extended.ttc[0] == 1.0
    # Rear at 44.0 m: reached at t = 3.095 s, at step 31 (3.1 s), the last one evaluated: TTC 0.
    nearest = constant_agent((44.0 + 2.25, 0.0))
    assert V2.score(constant_speed_plan(10.0), context(agents=nearest)).extended.ttc[0] == 0.0


# ---- 4. two-stage aggregation (SceneAggregator, calculate_individual_mapping_scores)


def test_stage_two_weights_go_uniform_when_every_start_is_far():
    # exp(-d^2 / 0.2) sums to exp(-20) + exp(-45) = 2.1e-9 for starts 2 m and 3 m away: np.isclose
    # to 0, so both get 1/2 (the endpoint is no evidence for either). At 1.9 m the sum is
    # exp(-18.05) = 1.4e-8, not close to 0: normalised, the nearer start takes it all.
    far = stage_two_weights(np.zeros(3), np.array([[2.0, 0.0], [0.0, 3.0]]))
    np.testing.assert_allclose(far, [0.5, 0.5])
    near = stage_two_weights(np.zeros(3), np.array([[1.9, 0.0], [0.0, 3.0]]))
    np.testing.assert_allclose(near, [1.0, 0.0], atol=1e-9)


@pytest.fixture(scope="module")
def hard_sample():
    return make_sample("hard", 0)


def expert_plans(sample):
    return (
        [scene.expert_trajectory for _, scene in sample.follow_ups],
        [scene.expert_trajectory for _, scene in sample.previous_frame.follow_ups],
    )


def test_stage_two_scores_extended_comfort_between_follow_up_pairs(hard_sample):
    # The logged plans agree with themselves across frames (EC 1 in stage 1 and in every pair).
    # Planned in the 3.5 s follow-ups as a 0.1 /m arc at 4 m/s (a 0.4 rad/s turn against the logged
    # continuation in the 4 s follow-up), every pair's EC is 0, so the two-stage EC is
    # (1 x 0 + 1 x 0) / 2 = 0. (Stage 2 used to count EC as 1.)
    sample, previous = hard_sample, hard_sample.previous_frame
    plans, previous_plans = expert_plans(sample)
    kwargs = dict(reactive=True, previous_follow_up_plans=previous_plans)
    logged = score_epdms(sample, sample.expert_trajectory, previous.expert_trajectory, plans, **kwargs)
    assert logged["ec"] == 1.0
    turning = [arc_plan(4.0, 0.1) for _ in previous_plans]
    kwargs["previous_follow_up_plans"] = turning
    row = score_epdms(sample, sample.expert_trajectory, previous.expert_trajectory, plans, **kwargs)
    assert row["ec"] == 0.0 and row["stage1_epdms"] == logged["stage1_epdms"]


def test_two_stage_score_averages_in_the_previous_frame_group(hard_sample):
    # The previous frame's plan leaves the road (25 m to the left within 4 s): DAC 0 there, so its
    # stage-1 EPDMS and its whole group are 0 and the sample scores half of the current group.
    sample, previous = hard_sample, hard_sample.previous_frame
    plans, previous_plans = expert_plans(sample)
    off_road = constant_speed_plan(float(previous.ego_status.velocity[0]), lateral=25.0)
    row = score_epdms(
        sample,
        sample.expert_trajectory,
        off_road,
        plans,
        reactive=True,
        previous_follow_up_plans=previous_plans,
    )
    assert row["previous_group_epdms"] == 0.0 and row["current_group_epdms"] > 0.5
    assert row["epdms"] == pytest.approx(row["current_group_epdms"] / 2)
    assert row["dac"] == pytest.approx((1.0 + 0.0) / 2)  # every column is the mean of the two groups


# ---- 6. lane keeping (PDMScorer._calculate_lane_keeping)


def hand_states(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    states = np.zeros((1, NUM_STATES, 7))
    states[0, :, STATE_X], states[0, :, STATE_Y] = x, y
    states[0, :, STATE_VX] = np.gradient(x, DT_S)
    return states


def test_lane_keeping_carries_its_run_through_intersection_steps():
    # 0.7 m off the centreline at steps 5 .. 29 (2.5 s); an intersection holds the centre
    # (x = t + 1.461 at 10 m/s) at steps 15 .. 19. NAVSIM skips those steps without resetting its
    # counter: 10 + 10 = 20 counted steps in a row, LK 0, EPDMS (5 + 5 + 0 + 2) / 14. (The run used
    # to restart after the intersection: 10 and 10, LK 1.) Off until step 28: 10 + 9 = 19, LK 1.
    box = np.array([[16.0, -1.75], [20.9, -1.75], [20.9, 5.25], [16.0, 5.25]])
    crossing = replace(ROAD, intersection_polygons=(box,))
    y = np.zeros(NUM_STATES)
    y[5:30] = 0.7
    result = V2.score_states(hand_states(10.0 * T, y), context(crossing)).extended
    assert result.lk[0] == 0.0 and result.epdms[0] == pytest.approx(12 / 14)
    y[29] = 0.0
    assert V2.score_states(hand_states(10.0 * T, y), context(crossing)).extended.lk[0] == 1.0


# ---- 7, 8. collisions (PDMScorer._calculate_no_at_fault_collision, get_collision_type)


def test_a_stopped_track_is_read_at_its_first_observation():
    # The ego reverses at 2 m/s (rear bumper -1.127 - 2 t). A car behind drove up at 2 m/s and has
    # stood since t = 1 s (front at -7.75): the ego backs into it at t = 3.4 s. NAVSIM reads
    # is_track_stopped on the track's first observation (2 m/s): not stopped; the car is behind the
    # ego, so the collision is an active rear one, not at fault: NC 1, EPDMS 1. Read at the
    # collision step the car is stopped and the ego at fault (v1 keeps that reading: NC 0).
    car = moving_agent((-12.0, 0.0), (2.0, 0.0))
    car.poses[0, :, 0] = -12.0 + 2.0 * np.minimum(TIMELINE_T, 1.0)
    car.velocities[0, :, 0] = np.where(TIMELINE_T < 1.0 - 1e-9, 2.0, 0.0)
    t = 0.5 * np.arange(1, 9)
    reverse = np.stack([-2.0 * t, 0 * t, 0 * t], -1)
    result = V2.score(reverse, context(agents=car, speed=-2.0))
    assert (result.extended.nc[0], result.extended.ttc[0], result.extended.epdms[0]) == (1.0, 1.0, 1.0)
    assert result.nc[0] == 0.0


def test_a_track_overlapping_the_ego_at_t0_is_scored():
    # A parked car whose rear (3.75 m) is already under the ego's front bumper (4.049 m) at t = 0.
    # NAVSIM starts with no collided tracks, so driving on into it at 10 m/s is an at-fault hit on a
    # stopped track: NC 0 (and TTC 0), EPDMS 0. (It was ignored for the whole horizon: NC 1, as v1
    # still does.)
    parked = constant_agent((6.0, 0.0))
    result = V2.score(constant_speed_plan(10.0), context(agents=parked))
    assert (result.extended.nc[0], result.extended.ttc[0], result.extended.epdms[0]) == (0.0, 0.0, 0.0)
    assert (result.nc[0], result.ttc[0]) == (1.0, 1.0)


# ---- minor: traffic lights and the v1 DDC column


def red_light(stop_line: np.ndarray) -> TrafficLights:
    states = np.full(TIMELINE_STEPS, RED, dtype=np.int8)
    return TrafficLights(("signal",), stop_line[None], np.zeros((1, 3)), states[None])


def test_a_red_light_is_its_on_route_lane_connector():
    # _get_traffic_light_geometries: a red light is the polygon of the on-route lane connector it
    # controls. (1) A red stop line across lane_1 only, which the route (lane_0) never crosses, is
    # not a red-light object: changing lanes over it keeps TLC 1 (touching the line used to fail).
    # (2) A red stop line across the route at x in [-3, -2.5], behind the ego, before an
    # intersection x in [-2, 30]: the connector runs from the line through the intersection and the
    # ego is on it from t = 0: TLC 0 (its box never touches the 0.5 m line itself).
    other_lane = np.array([[20.0, 1.75], [20.5, 1.75], [20.5, 5.25], [20.0, 5.25]])
    lane_change = constant_speed_plan(10.0, lateral=3.0)  # left edge at y = 1.9 at x = 20 m
    result = V2.score(lane_change, context(traffic_lights=red_light(other_lane))).extended
    assert (result.tlc[0], result.dac[0]) == (1.0, 1.0)
    behind = np.array([[-3.0, -1.75], [-2.5, -1.75], [-2.5, 1.75], [-3.0, 1.75]])
    box = np.array([[-2.0, -1.75], [30.0, -1.75], [30.0, 5.25], [-2.0, 5.25]])
    crossing = replace(ROAD, intersection_polygons=(box,))
    inside = V2.score(constant_speed_plan(10.0), context(crossing, traffic_lights=red_light(behind)))
    assert inside.extended.tlc[0] == 0.0 and inside.extended.epdms[0] == 0.0
    # (3) The connector starts at the stop line even where the route already turns there: a route
    # bending 45 degrees right at x = 4 crosses a red line at x in [4.5, 5]. A flat end across the
    # route at (4.5, -0.5) would reach back to x = 4.5 - 1.75 sin 45 = 3.26 on its right, under the
    # standing ego's front-right corner (4.049, -1.149); cut at the line, the ego is clear: TLC 1.
    k = np.arange(0.0, 30.0, 0.5)
    bend = np.concatenate([np.stack([k - 60.0, 0 * k], -1)[k - 60.0 < 4.0], np.stack([4 + k, -k], -1)])
    turning = replace(ROAD, route=bend)
    ahead = np.array([[4.5, -8.0], [5.0, -8.0], [5.0, 3.0], [4.5, 3.0]])
    standing = V2.score(np.zeros((8, 3)), context(turning, speed=0.0, traffic_lights=red_light(ahead)))
    assert standing.extended.tlc[0] == 1.0


def test_v1_driving_direction_counts_every_lane_of_the_route_roadblocks():
    # v1.1's oncoming area: the centre outside every on-route lane, i.e. every lane of the route's
    # roadblocks. 40 m in lane_1 (same direction as the route's lane_0) is compliant: DDC 1 (it
    # counted as oncoming: 0). DDC has weight 0 in v1: PDMS is 1 either way.
    result = V1.score_states(hand_states(10.0 * T, np.full(NUM_STATES, 3.5)), context())
    assert (result.ddc[0], result.pdms[0]) == (1.0, 1.0)


# ---- EC not evaluated (compute_final_scores in run_pdm_score_one_stage.py)


def test_extended_comfort_without_a_previous_frame_drops_out_of_epdms():
    # EC NaN: its weight goes, (5 EP + 5 TTC + 2 LK + 2 HC) / 14; evaluated, it weighs 2 of 16.
    from model.evaluation.pdm import weighted_epdms

    ones = np.ones(1)
    nan = weighted_epdms(EPDMS_CONFIG, ones, 0.5 * ones, ones, ones, ones, np.array([np.nan]))
    zero = weighted_epdms(EPDMS_CONFIG, ones, 0.5 * ones, ones, ones, ones, np.array([0.0]))
    assert (nan[0], zero[0]) == (pytest.approx(11.5 / 14), pytest.approx(11.5 / 16))
    result = V2.score(constant_speed_plan(10.0), context())
    assert np.isnan(result.extended.ec[0]) and result.extended.epdms[0] == 1.0
