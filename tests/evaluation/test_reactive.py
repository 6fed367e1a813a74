"""Reactive IDM traffic: vehicles react to the ego's simulated motion instead of replaying their log."""

import numpy as np

from model.data.agents import DT_S, TIMELINE_START_S, TIMELINE_STEPS
from model.data.scenarios import moving_agent, straight_road, two_way_road
from model.evaluation.pdm import (
    EPDMS_CONFIG,
    NUM_STATES,
    REACTIVE_EPDMS_CONFIG,
    STATE_VX,
    STATE_X,
    STATE_Y,
    PDMScorer,
    ScorerContext,
    trajectories_to_states,
)
from model.evaluation.reactive import ReactiveAgent, ReactiveTraffic

ROAD = straight_road(lanes=2)  # lane_0 centreline from x = -60: arc length s = x + 60
T = TIMELINE_START_S + DT_S * np.arange(TIMELINE_STEPS)
LANES = {lane.lane_id: lane.centerline for lane in ROAD.lanes}


def follower(x0: float, speed: float, behaviour: str = "idm") -> ReactiveAgent:
    return ReactiveAgent(0, "lane_0", x0 + speed * T + 60.0, speed, 0.0, speed, 2.25, 2.25, behaviour)


def test_a_follower_stops_behind_a_standing_ego_instead_of_driving_through_it():
    # The log follower drives at 10 m/s from 30 m behind; the ego (rear bumper at x = -1.127) stands.
    traffic = ReactiveTraffic(LANES, (follower(-30.0, 10.0),))
    stand = trajectories_to_states(np.zeros((1, 8, 3)), np.zeros(2))
    poses, velocities = traffic.simulate(stand, 50)
    front = poses[0, 0, :, 0] + 2.25
    assert front.max() < -1.127 - 2.0  # stays more than 2 m behind the ego's rear bumper ...
    assert velocities[0, 0, -1, 0] < 2.0  # ... having braked from 10 m/s
    assert (-30.0 + 10.0 * 4.9) + 2.25 > 1.0  # where the log would have put it: through the ego


def test_reactive_agents_follow_each_proposal_and_parked_ones_replay():
    traffic = ReactiveTraffic(
        LANES,
        (
            follower(-30.0, 10.0),
            ReactiveAgent(1, "lane_1", np.full(TIMELINE_STEPS, 80.0), 0.0, 0.0, 0.0, 2.25, 2.25, "stopped"),
        ),
    )
    plans = np.zeros((2, 8, 3))
    plans[1, :, 0] = 10.0 * 0.5 * np.arange(1, 9)  # the second proposal drives away at 10 m/s
    poses, _ = traffic.simulate(trajectories_to_states(plans, np.array([10.0, 0.0])), 50)
    assert poses[1, 0, -1, 0] > poses[0, 0, -1, 0] + 10.0  # unhindered behind the moving ego
    np.testing.assert_allclose(poses[:, 1, :, 0], 20.0)  # parked at s = 80 m: x = 20 m


def test_an_oncoming_car_brakes_for_the_ego_in_its_lane_only_with_reactive_traffic():
    # Two-way road; the ego creeps at 0.5 m/s along the oncoming lane's centreline (y = 3.5). An
    # oncoming car (box centre x = 45 m at t = 0, 10 m/s towards the ego). Log replay: its front
    # (42.75 - 10 t) meets the ego's front bumper (4.049 + 0.5 t) at t = 3.69 s < 4 s, an at-fault
    # frontal collision: NC 0 and EPDMS 0. Reactive: it brakes for the ego in its lane and stops
    # short: NC 1, TTC 1; LK 0 (3.5 m off the route), DDC 1 (0.55 m per 1 s window). No previous
    # plan: EC is not evaluated and its weight drops out (NAVSIM's compute_final_scores), so
    # EPDMS = (5 EP + 5 TTC + 2 LK + 2 HC) / 14 = 12/14.
    road = two_way_road()
    lanes = {lane.lane_id: lane.centerline for lane in road.lanes}  # main_b0: s = 200 - x
    agent = moving_agent((45.0, 3.5), (-10.0, 0.0))
    oncoming = ReactiveAgent(0, "main_b0", 200.0 - (45.0 - 10.0 * T), 10.0, 0.0, 10.0, 2.25, 2.25, "idm")
    context = ScorerContext(
        road, agent, np.array([0.5, 0.0]), np.zeros(2), reactive=ReactiveTraffic(lanes, (oncoming,))
    )
    t = DT_S * np.arange(NUM_STATES)
    states = np.zeros((1, NUM_STATES, 7))
    states[0, :, STATE_X], states[0, :, STATE_Y], states[0, :, STATE_VX] = 0.5 * t, 3.5, 0.5
    log = PDMScorer(EPDMS_CONFIG).score_states(states, context)
    reactive = PDMScorer(REACTIVE_EPDMS_CONFIG).score_states(states, context)
    assert (log.nc[0], log.extended.epdms[0]) == (0.0, 0.0)
    assert (reactive.nc[0], reactive.ttc[0], reactive.extended.lk[0], reactive.extended.ddc[0]) == (
        1,
        1,
        0,
        1,
    )
    assert reactive.extended.epdms[0] == 12 / 14
