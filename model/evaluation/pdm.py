"""The NAVSIM v1 PDM score (PDMS) and v2 extended score (EPDMS), vectorised over candidate trajectories.

Follows ``navsim/planning/simulation/planner/pdm_planner/scoring/pdm_scorer.py`` and
``pdm_comfort_metrics.py`` (NAVSIM v1.1):

* PDMS = NC x DAC x (5 EP + 5 TTC + 2 C) / 12 (DDC computed, weight 0);
* ego box: nuPlan's Chrysler Pacifica (length 5.176 m, width 2.297 m, rear axle 1.461 m behind the
  box centre); poses are rear-axle poses;
* NC: at-fault collisions (active front, stopped track, or lateral while in multiple lanes / off
  the drivable area) score 0 for vehicles and 0.5 for static objects; non-at-fault collisions
  (stopped ego, active rear, lateral in a single lane) put the track on the proposal's ignore list;
* DAC: 0 if any ego corner leaves the drivable area at any of the 41 steps;
* TTC: the ego box moved at constant speed along its heading by 0, 0.3, 0.6, 0.9 s, checked
  against agents at that future step; 0 for a hit with an agent ahead (within 30 degrees) or, when
  the ego is in multiple lanes, off-road or in an intersection, any agent not behind (150 degrees);
* EP: route progress of the box centre, masked by NC x DAC, divided by the larger of itself and the
  PDM-Closed reference's masked progress when that exceeds 5 m; else 1 (0 when NC x DAC = 0);
* Comfort: NAVSIM's Savitzky-Golay filters and bounds, including its window lengths.

How 8 poses become 41 states (NAVSIM tracks an interpolated plan with an LQR controller and a
kinematic bicycle model; we have no tracker): the current pose (0, 0, 0) is prepended to the 8 poses
at t = 0, 0.5 .. 4 s; x(t) and y(t) are cubic splines whose derivative at t = 0 is clamped to the
ego's current velocity (not-a-knot at 4 s, so constant-acceleration plans are reproduced exactly);
the heading is a not-a-knot cubic spline of the (unwrapped) pose headings. Velocity and
acceleration are the spline's first and second derivatives, rotated into the body frame
(x longitudinal, y lateral), at t = 0, 0.1 .. 4 s. So the
ego follows the plan exactly through its 8 poses (a tracker would lag slightly), and a plan that
contradicts the current speed shows up as a hard acceleration, where an LQR would saturate instead.
Other differences: agents are non-reactive log replay (as NAVSIM v1); the drivable area is our
procedural map; the PDM-Closed reference is IDM on the route centreline at several speeds only
(no lateral offsets, see ``model.data.generate``).

NAVSIM v2 (EPDMS) is the same scorer with ``PDMScorerConfig(extended_metrics=True)`` (``EPDMS_CONFIG``):
the v1 sub-scores and PDMS are computed exactly as above and ``PDMResult.extended`` adds

* DDC (v2): travel with the box centre outside the route's roadblocks (every lane of the road
  directions the route uses, ``RoadMap.route_direction_area``) and outside intersections, summed over
  a 1 s window; max < 2 m gives 1, < 6 m 0.5, else 0;
* TLC: 0 if the ego box touches the stop line of a red signal at any step (``TrafficLights``);
* LK: 0 if the box centre is more than 0.5 m from the route centreline for 2 s (20 consecutive
  steps), steps with the centre in an intersection excused;
* HC: the v1 comfort checks on the human past (``ScorerContext.history_states``, 10 Hz up to t = 0)
  followed by the simulated future (the future alone when no history is given);
* EC: the RMS, over the overlapping 3.5 s, of the differences between this plan's and the previous
  frame's plan (made 0.5 s earlier, ``previous_trajectories``) acceleration magnitude, jerk, yaw rate
  and yaw acceleration must stay within 0.7 m/s^2, 0.5 m/s^3, 0.1 rad/s and 0.1 rad/s^2 (1 when no
  previous plan is given);
* EP (v2): raw progress / max(raw progress x NC x DAC x DDC x TLC) over the batch (joint) or over
  itself and the reference, clipped to [0, 1], when that exceeds 5 m; else 1;
* the human-penalty filter: a metric the logged human trajectory (``ScorerContext.human_trajectory``)
  scores 0 on is set to 1 for every proposal (NC, DAC, DDC, TLC, TTC, LK, HC);
* EPDMS = NC x DAC x DDC x TLC x (5 EP + 5 TTC + 2 LK + 2 HC + 2 EC) / 16.

With ``reactive_traffic=True`` and a context that carries ``ReactiveTraffic`` (the hard split),
vehicles follow IDM from their logged t = 0 state and react to each proposal's simulated ego
(``model.evaluation.reactive``) instead of replaying their log; every collision-based term uses them.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np
import shapely
from scipy.signal import savgol_filter

from model.data.agents import DT_S, T0_INDEX, AgentTracks
from model.data.geometry import box_corners, boxes_overlap, convex_overlap
from model.data.roads import RoadMap
from model.data.traffic_lights import TrafficLights
from model.evaluation.ego import (
    EGO_FRONT_M,
    EGO_LENGTH_M,
    EGO_REAR_M,
    EGO_WIDTH_M,
    NUM_STATES,
    REAR_AXLE_TO_CENTER_M,
    STATE_AX,
    STATE_AY,
    STATE_HEADING,
    STATE_VX,
    STATE_VY,
    STATE_X,
    STATE_Y,
    ego_boxes,
    poses_to_states,
    trajectories_to_states,
)
from model.evaluation.reactive import ReactiveTraffic
from model.types import (
    MAX_POSE_DISTANCE_M,
    NUM_POSES,
    InvalidInputError,
    validate_trajectory,
)

TTC_STEPS = np.arange(0, 10, 3)  # 0, 0.3, 0.6, 0.9 s
STOPPED_EGO_SPEED = 5e-2  # collision classification (nuPlan)
STOPPED_TRACK_SPEED = 5e-2
TTC_STOPPED_SPEED = 5e-3  # PDMScorerConfig.stopped_speed_threshold
AHEAD_DEG = 30.0  # nuPlan is_agent_ahead
BEHIND_DEG = 150.0  # nuPlan is_agent_behind

# Comfort bounds (pdm_comfort_metrics.py)
MIN_LON_ACCEL, MAX_LON_ACCEL = -4.05, 2.40
MAX_ABS_LAT_ACCEL = 4.89
MAX_ABS_JERK = 8.37
MAX_ABS_LON_JERK = 4.13
MAX_ABS_YAW_ACCEL = 1.93
MAX_ABS_YAW_RATE = 0.95

METRIC_NAMES = ("nc", "dac", "ddc", "ttc", "comfort", "ep", "pdms")
EPDMS_METRIC_NAMES = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec", "epdms")
HUMAN_FILTERED_METRICS = ("nc", "dac", "ddc", "tlc", "ttc", "lk", "hc")

# NAVSIM v2 two-frame extended comfort: RMS bounds of the differences between consecutive plans
PREVIOUS_FRAME_S = 0.5
EC_MAX_ACCEL_RMS = 0.7
EC_MAX_JERK_RMS = 0.5
EC_MAX_YAW_RATE_RMS = 0.1
EC_MAX_YAW_ACCEL_RMS = 0.1


@dataclass(frozen=True)
class PDMScorerConfig:
    progress_weight: float = 5.0
    ttc_weight: float = 5.0
    comfortable_weight: float = 2.0
    driving_direction_weight: float = 0.0
    driving_direction_horizon_s: float = 1.0
    driving_direction_compliance_m: float = 2.0
    driving_direction_violation_m: float = 6.0
    progress_distance_threshold_m: float = 5.0
    # NAVSIM v2 (EPDMS); off by default so v1 scoring costs nothing extra
    extended_metrics: bool = False
    lane_keeping_weight: float = 2.0
    history_comfort_weight: float = 2.0
    extended_comfort_weight: float = 2.0
    lane_keeping_deviation_m: float = 0.5
    lane_keeping_horizon_s: float = 2.0
    human_penalty_filter: bool = True
    reactive_traffic: bool = False


EPDMS_CONFIG = PDMScorerConfig(extended_metrics=True)
REACTIVE_EPDMS_CONFIG = PDMScorerConfig(extended_metrics=True, reactive_traffic=True)


@dataclass(frozen=True)
class ScorerContext:
    """Everything the scorer needs about one scene, in the ego frame at t = 0.

    ``agents`` is on the 10 Hz timeline of ``model.data.agents`` (t = 0 at ``T0_INDEX``; TTC reads up
    to t = 4.9 s). ``reference_progress`` is the masked route progress (m) of the PDM-Closed-style
    reference, the EP normaliser.
    """

    road_map: RoadMap
    agents: AgentTracks
    ego_velocity: np.ndarray
    ego_acceleration: np.ndarray
    reference_progress: float = 0.0
    # NAVSIM v2 inputs (all optional; absent ones make their term 1, see the module docstring)
    traffic_lights: TrafficLights | None = None
    history_states: np.ndarray | None = None  # (H, 7) human states at 10 Hz, the last at t = 0
    human_trajectory: np.ndarray | None = None  # (8, 3) logged human plan, for the penalty filter
    previous_velocity: np.ndarray | None = None  # ego (vx, vy) at t = -0.5 s, in that frame (EC)
    reactive: ReactiveTraffic | None = None


@dataclass
class ExtendedMetrics:
    """NAVSIM v2 sub-scores and EPDMS per proposal, (N,) each; ``filtered`` names the metrics the
    human-penalty filter set to 1 (the human log scored 0 on them)."""

    nc: np.ndarray
    dac: np.ndarray
    ddc: np.ndarray
    tlc: np.ndarray
    ep: np.ndarray
    ttc: np.ndarray
    lk: np.ndarray
    hc: np.ndarray
    ec: np.ndarray
    epdms: np.ndarray
    filtered: tuple[str, ...] = ()

    def row(self, index: int) -> dict[str, float]:
        return {name: float(getattr(self, name)[index]) for name in EPDMS_METRIC_NAMES}


@dataclass
class PDMResult:
    """Per-proposal sub-scores, (N,) each, plus raw progress and the simulated states."""

    nc: np.ndarray
    dac: np.ndarray
    ddc: np.ndarray
    ttc: np.ndarray
    comfort: np.ndarray
    ep: np.ndarray
    pdms: np.ndarray
    progress: np.ndarray
    masked_progress: np.ndarray
    states: np.ndarray
    offending_agents: list[set[int]] = field(default_factory=list)
    extended: ExtendedMetrics | None = None

    def metrics(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in METRIC_NAMES}

    def row(self, index: int) -> dict[str, float]:
        return {name: float(getattr(self, name)[index]) for name in METRIC_NAMES}

    def epdms_row(self, index: int) -> dict[str, float]:
        """The NAVSIM v2 sub-scores and EPDMS of one proposal (needs ``extended_metrics``)."""
        if self.extended is None:
            raise ValueError("EPDMS was not computed: score with PDMScorerConfig(extended_metrics=True)")
        return self.extended.row(index)


# ---------------------------------------------------------------------------------------------
# Comfort (NAVSIM pdm_comfort_metrics, same windows, orders and bounds)


def _within(values: np.ndarray, low: float, high: float) -> np.ndarray:
    return np.all((values > low) & (values < high), axis=-1)


@lru_cache(maxsize=32)
def _savgol_matrix(length: int, window: int, poly: int, deriv: int) -> np.ndarray:
    """scipy's savgol_filter (mode "interp") along a length-``length`` axis, as a linear map."""
    return savgol_filter(
        np.eye(length), window_length=window, polyorder=poly, deriv=deriv, delta=DT_S, axis=0
    )


def _savgol(values: np.ndarray, window: int, poly: int, deriv: int = 0) -> np.ndarray:
    """``savgol_filter(values, window, poly, deriv, delta=0.1, axis=-1)``, exactly, by a cached matrix."""
    length = values.shape[-1]
    return values @ _savgol_matrix(length, min(window, length), poly, deriv).T


def _smoothed_acceleration(values: np.ndarray, window: int = 8) -> np.ndarray:
    return np.round(_savgol(values, window, 2), 8)


def _derivative(values: np.ndarray, window: int, poly: int, order: int) -> np.ndarray:
    return _savgol(values, window, poly, order)


def comfort_checks(states: np.ndarray) -> np.ndarray:
    """(N, 6) booleans: lon accel, lat accel, jerk, lon jerk, yaw accel, yaw rate within bounds."""
    n_time = states.shape[1]
    ax, ay = states[..., STATE_AX], states[..., STATE_AY]
    lon_accel = _smoothed_acceleration(ax, window=n_time)
    lat_accel = _smoothed_acceleration(ay, window=n_time)
    jerk = np.round(_derivative(_smoothed_acceleration(np.hypot(ax, ay)), n_time, 2, 1), 8)
    lon_jerk = np.round(_derivative(_smoothed_acceleration(ax), n_time, 2, 1), 8)
    heading = np.unwrap(states[..., STATE_HEADING], axis=-1)
    # NAVSIM passes window_length to _extract_ego_yaw_rate, which does not forward it: window 5.
    yaw_accel = np.round(_derivative(heading, 5, 3, 2), 8)
    yaw_rate = np.round(_derivative(heading, 5, 2, 1), 8)
    return np.stack(
        [
            _within(lon_accel, MIN_LON_ACCEL, MAX_LON_ACCEL),
            _within(lat_accel, -MAX_ABS_LAT_ACCEL, MAX_ABS_LAT_ACCEL),
            _within(jerk, -MAX_ABS_JERK, MAX_ABS_JERK),
            _within(lon_jerk, -MAX_ABS_LON_JERK, MAX_ABS_LON_JERK),
            _within(yaw_accel, -MAX_ABS_YAW_ACCEL, MAX_ABS_YAW_ACCEL),
            _within(yaw_rate, -MAX_ABS_YAW_RATE, MAX_ABS_YAW_RATE),
        ],
        axis=-1,
    )


def comfort_signals(states: np.ndarray) -> np.ndarray:
    """(N, T, 4) acceleration magnitude, jerk, yaw rate, yaw acceleration, filtered as in comfort_checks."""
    n_time = states.shape[1]
    accel = _smoothed_acceleration(np.hypot(states[..., STATE_AX], states[..., STATE_AY]))
    jerk = _derivative(accel, n_time, 2, 1)
    heading = np.unwrap(states[..., STATE_HEADING], axis=-1)
    return np.stack([accel, jerk, _derivative(heading, 5, 2, 1), _derivative(heading, 5, 3, 2)], -1)


def extended_comfort(states: np.ndarray, previous_states: np.ndarray) -> np.ndarray:
    """NAVSIM v2 two-frame extended comfort, (N,) in {0, 1}.

    ``previous_states`` (N or 1, T, 7) simulate the plan made ``PREVIOUS_FRAME_S`` earlier; the
    signals (frame independent) of both plans' states over the overlapping steps are compared by the
    RMS of their differences.
    """
    shift = int(round(PREVIOUS_FRAME_S / DT_S))
    current = comfort_signals(states[:, : states.shape[1] - shift])
    previous = comfort_signals(previous_states[:, shift:])
    rms = np.sqrt(np.mean((current - previous) ** 2, axis=1))  # (N, 4)
    bounds = np.array([EC_MAX_ACCEL_RMS, EC_MAX_JERK_RMS, EC_MAX_YAW_RATE_RMS, EC_MAX_YAW_ACCEL_RMS])
    return np.all(rms <= bounds, axis=-1).astype(np.float64)


def _longest_run(flags: np.ndarray) -> np.ndarray:
    """(N,) length of the longest run of True along the last axis."""
    run = np.zeros(flags.shape[:-1], dtype=np.int64)
    best = np.zeros_like(run)
    for k in range(flags.shape[-1]):
        run = np.where(flags[..., k], run + 1, 0)
        best = np.maximum(best, run)
    return best


def _horizon(array: np.ndarray, start: int, steps: int) -> np.ndarray:
    """``array[:, start:start + steps]``, the last step repeated past the end of the timeline."""
    index = np.clip(np.arange(start, start + steps), 0, array.shape[1] - 1)
    return array[:, index]


# ---------------------------------------------------------------------------------------------
# Scorer


def _relative_angle_deg(rear_axle: np.ndarray, heading: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Angle between the ego heading and the direction from the rear axle to ``target`` (nuPlan)."""
    delta = target - rear_axle
    norm = np.maximum(np.hypot(delta[..., 0], delta[..., 1]), 1e-9)
    cos = (np.cos(heading) * delta[..., 0] + np.sin(heading) * delta[..., 1]) / norm
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _first_key(keys: np.ndarray, groups: np.ndarray, n_groups: int) -> np.ndarray:
    """Smallest key per group (inf for groups without entries)."""
    first = np.full(n_groups, np.inf)
    np.minimum.at(first, groups, keys)
    return first


def _validate_batch(trajectories: np.ndarray) -> None:
    """``validate_trajectory`` on every plan, vectorised; the first bad one raises, naming its index."""
    ok = trajectories.shape[1:] == (NUM_POSES, 3)
    if ok:
        finite = np.isfinite(trajectories).all(axis=(1, 2))
        near = (np.hypot(trajectories[..., 0], trajectories[..., 1]) <= MAX_POSE_DISTANCE_M).all(axis=1)
        headings = (np.abs(trajectories[..., 2]) <= 4 * np.pi).all(axis=1)
        ok = bool((finite & near & headings).all())
    if not ok:
        for i, trajectory in enumerate(trajectories):
            validate_trajectory(trajectory, field=f"trajectories[{i}]")


class PDMScorer:
    """Scores (N, 8, 3) trajectories against a ``ScorerContext`` (see the module docstring)."""

    def __init__(self, config: PDMScorerConfig | None = None) -> None:
        self.config = config or PDMScorerConfig()

    def score(
        self,
        trajectories: np.ndarray,
        context: ScorerContext,
        joint: bool = False,
        previous_trajectories: np.ndarray | None = None,
    ) -> PDMResult:
        """Score plans; ``joint=True`` normalises EP by the batch's best (PDM-Closed's own scoring).

        ``previous_trajectories`` (8, 3) or (N, 8, 3): the plan(s) made at the previous frame
        (t = -0.5 s, in that frame's ego coordinates, started at ``context.previous_velocity``), for EC.
        """
        trajectories = np.asarray(trajectories, dtype=np.float64)
        if trajectories.ndim == 2:
            trajectories = trajectories[None]
        if trajectories.ndim != 3 or trajectories.shape[0] == 0:
            raise InvalidInputError(
                "trajectories", f"expected (N, {NUM_POSES}, 3) poses, got shape {list(trajectories.shape)}"
            )
        _validate_batch(trajectories)
        states = trajectories_to_states(trajectories, context.ego_velocity, context.ego_acceleration)
        previous_states = None
        if previous_trajectories is not None and self.config.extended_metrics:
            previous = np.asarray(previous_trajectories, dtype=np.float64)
            previous = previous[None] if previous.ndim == 2 else previous
            if previous.ndim != 3 or previous.shape[0] not in (1, len(trajectories)):
                raise InvalidInputError(
                    "previous_trajectories",
                    f"expected (8, 3) or ({len(trajectories)}, 8, 3) poses, got {list(previous.shape)}",
                )
            _validate_batch(previous)
            if context.previous_velocity is None:
                raise ValueError("extended comfort needs context.previous_velocity (the ego at t = -0.5 s)")
            previous_states = trajectories_to_states(previous, context.previous_velocity)
        return self.score_states(states, context, joint=joint, previous_states=previous_states)

    def score_states(
        self,
        states: np.ndarray,
        context: ScorerContext,
        joint: bool = False,
        previous_states: np.ndarray | None = None,
    ) -> PDMResult:
        """Score (N, 41, 7) simulated states (``previous_states``: the previous frame's plan, for EC)."""
        n, n_time = states.shape[:2]
        road_map = context.road_map
        corners, centers = ego_boxes(states)
        rear_axle, heading = states[..., :2], states[..., STATE_HEADING]
        speed = np.hypot(states[..., STATE_VX], states[..., STATE_VY])

        # ---- ego areas
        cx, cy = corners[..., 0], corners[..., 1]
        non_drivable = ~np.all(shapely.contains_xy(road_map.drivable_area, cx, cy), axis=-1)
        lane_any = np.zeros((n, n_time), dtype=np.int32)
        lane_all = np.zeros((n, n_time), dtype=bool)
        for polygon in road_map.lane_polygons:
            inside = shapely.contains_xy(polygon, cx, cy)
            lane_any += inside.any(-1)
            lane_all |= inside.all(-1)
        multiple_lanes = (lane_any > 1) & ~lane_all
        oncoming = ~shapely.contains_xy(road_map.route_area, centers[..., 0], centers[..., 1])
        if road_map.intersection_area is not None:
            in_intersection = shapely.contains_xy(
                road_map.intersection_area, rear_axle[..., 0], rear_axle[..., 1]
            )
        else:
            in_intersection = np.zeros((n, n_time), dtype=bool)
        risky_area = multiple_lanes | non_drivable

        # ---- agents over the scored horizon (+0.9 s for TTC): (P, A, H, .) with P = 1 (log replay,
        # shared by all proposals) or N (reactive traffic, one simulation per proposal)
        agents = context.agents
        horizon = n_time + TTC_STEPS[-1]
        reactive = self.config.reactive_traffic and context.reactive is not None and len(agents) > 0
        if reactive:
            a_poses, a_vel = context.reactive.simulate(states, horizon)
        else:
            a_poses = agents.poses[:, T0_INDEX : T0_INDEX + horizon]
            if a_poses.shape[1] < horizon and len(agents):
                pad = horizon - a_poses.shape[1]
                a_poses = np.concatenate([a_poses, np.repeat(a_poses[:, -1:], pad, axis=1)], axis=1)
            a_vel = agents.velocities[:, T0_INDEX : T0_INDEX + horizon]
            if a_vel.shape[1] < horizon and len(agents):
                a_vel = np.concatenate(
                    [a_vel, np.repeat(a_vel[:, -1:], horizon - a_vel.shape[1], axis=1)], axis=1
                )
            a_poses, a_vel = a_poses[None], a_vel[None]
        a_corners = box_corners(
            a_poses[..., :2], a_poses[..., 2], agents.sizes[:, None, 0], agents.sizes[:, None, 1]
        )
        a_speed = np.hypot(a_vel[..., 0], a_vel[..., 1])
        a_static = np.array([kind == "static" for kind in agents.kinds], dtype=bool)
        if agents.valid is None:
            a_valid = np.ones(a_poses.shape[1:3], dtype=bool)
        else:
            a_valid = agents.valid[:, T0_INDEX : T0_INDEX + horizon]
            if a_valid.shape[1] < horizon:
                a_valid = np.concatenate(
                    [a_valid, np.repeat(a_valid[:, -1:], horizon - a_valid.shape[1], 1)], 1
                )
        a_radius = np.hypot(agents.sizes[:, 0], agents.sizes[:, 1]) / 2
        ego_radius = np.hypot(EGO_LENGTH_M, EGO_WIDTH_M) / 2
        n_agents = len(agents)

        ego_half = np.array([EGO_LENGTH_M / 2, EGO_WIDTH_M / 2])
        a_half = agents.sizes[:, :2] / 2

        def proposal(p: np.ndarray) -> np.ndarray:
            """Index into the agents' proposal axis (0 for log replay)."""
            return p if reactive else np.zeros_like(p)

        def overlaps(ego_centers: np.ndarray, agent_time: np.ndarray):
            """Intersecting (proposal, time, agent) triples; agent_time (T,) indexes agents' steps."""
            if n_agents == 0:
                empty = np.zeros(0, dtype=np.int64)
                return empty, empty, empty
            poses_t = a_poses[: len(ego_centers) if reactive else 1, :, agent_time, :2]  # (P, A, T, 2)
            d = ego_centers[:, :, None, :] - poses_t.transpose(0, 2, 1, 3)
            near = d[..., 0] ** 2 + d[..., 1] ** 2 <= (ego_radius + a_radius[None, None, :] + 1e-6) ** 2
            near &= a_valid[:, agent_time].T[None]
            p, t, a = np.nonzero(near)
            agent_pose = a_poses[proposal(p), a, agent_time[t]]
            hit = boxes_overlap(
                ego_centers[p, t], heading[p, t], ego_half, agent_pose[:, :2], agent_pose[:, 2], a_half[a]
            )
            return p[hit], t[hit], a[hit]

        steps = np.arange(n_time)
        # tracks already in collision at t = 0 (NAVSIM observation.collided_track_ids)
        p0, _, a0 = overlaps(centers[:1, :1], steps[:1])
        initially_collided = np.zeros(n_agents, dtype=bool)
        initially_collided[a0] = True

        # ---- NC
        p, t, a = overlaps(centers, steps)
        keep = ~initially_collided[a]
        p, t, a = p[keep], t[keep], a[keep]
        stopped_ego = speed[p, t] <= STOPPED_EGO_SPEED
        stopped_track = a_static[a] | (a_speed[proposal(p), a, t] <= STOPPED_TRACK_SPEED)
        angle = _relative_angle_deg(rear_axle[p, t], heading[p, t], a_poses[proposal(p), a, t, :2])
        behind = angle > BEHIND_DEG
        front_edge = corners[p, t][:, [0, 3]]
        front = convex_overlap(front_edge, a_corners[proposal(p), a, t])
        at_fault = ~stopped_ego & (stopped_track | (~behind & (front | risky_area[p, t])))
        pair = p * max(n_agents, 1) + a
        first_clear = _first_key(t[~at_fault].astype(float), pair[~at_fault], n * max(n_agents, 1))
        counted = at_fault & (t < first_clear[pair])
        nc = np.ones(n)
        np.minimum.at(nc, p[counted], np.where(a_static[a[counted]], 0.5, 0.0))
        offenders: list[set[int]] = [set() for _ in range(n)]
        for pi, ai in zip(p[counted], a[counted], strict=True):
            offenders[pi].add(int(ai))

        # ---- DAC, DDC
        dac = np.where(non_drivable.any(-1), 0.0, 1.0)
        ddc = self._driving_direction(centers, oncoming)

        # ---- TTC
        ttc = np.ones(n)
        keys, groups, danger = [], [], []
        direction = np.stack([np.cos(heading), np.sin(heading)], -1) * speed[..., None]
        for step_index, delta in enumerate(TTC_STEPS):
            moved_centers = centers + direction * delta * DT_S
            p, t, a = overlaps(moved_centers, steps + delta)
            keep = ~initially_collided[a] & (speed[p, t] >= TTC_STOPPED_SPEED)
            p, t, a = p[keep], t[keep], a[keep]
            angle = _relative_angle_deg(
                rear_axle[p, t], heading[p, t], a_poses[proposal(p), a, t + delta, :2]
            )
            dangerous = (angle < AHEAD_DEG) | (
                (risky_area[p, t] | in_intersection[p, t]) & (angle <= BEHIND_DEG)
            )
            keys.append(t * len(TTC_STEPS) + step_index)
            groups.append(p * max(n_agents, 1) + a)
            danger.append(dangerous)
        keys_all = np.concatenate(keys).astype(float)
        groups_all = np.concatenate(groups)
        danger_all = np.concatenate(danger)
        first_safe = _first_key(keys_all[~danger_all], groups_all[~danger_all], n * max(n_agents, 1))
        ttc_hit = danger_all & (keys_all < first_safe[groups_all])
        ttc[groups_all[ttc_hit] // max(n_agents, 1)] = 0.0
        for g in groups_all[ttc_hit]:
            offenders[g // max(n_agents, 1)].add(int(g % max(n_agents, 1)))

        # ---- Progress along the route centreline (box centre, start to end)
        located = road_map.route_progress(np.concatenate([centers[:, 0], centers[:, -1]]))
        progress = np.clip(located[n:] - located[:n], 0.0, None)

        comfort = comfort_checks(states).all(-1).astype(np.float64)

        # ---- aggregate (PDMScorer._aggregate_scores)
        cfg = self.config
        multiplicative = nc * dac
        masked = progress * multiplicative
        normaliser = np.full(n, masked.max()) if joint else np.maximum(masked, context.reference_progress)
        safe = np.maximum(normaliser, 1e-9)
        ep = np.where(
            normaliser > cfg.progress_distance_threshold_m,
            masked / safe,
            np.where(multiplicative == 0.0, 0.0, 1.0),
        )
        weights = np.array(
            [cfg.progress_weight, cfg.ttc_weight, cfg.comfortable_weight, cfg.driving_direction_weight]
        )
        weighted = (
            weights[0] * ep + weights[1] * ttc + weights[2] * comfort + weights[3] * ddc
        ) / weights.sum()
        pdms = multiplicative * weighted
        result = PDMResult(nc, dac, ddc, ttc, comfort, ep, pdms, progress, masked, states, offenders)
        if cfg.extended_metrics:
            result.extended = self._extended_metrics(
                result, context, centers, corners, comfort, joint, previous_states
            )
        return result

    def _extended_metrics(
        self,
        result: PDMResult,
        context: ScorerContext,
        centers: np.ndarray,
        corners: np.ndarray,
        comfort: np.ndarray,
        joint: bool,
        previous_states: np.ndarray | None,
    ) -> ExtendedMetrics:
        """NAVSIM v2's terms, the human-penalty filter and EPDMS (module docstring)."""
        cfg = self.config
        road_map = context.road_map
        n, n_time = centers.shape[:2]
        cx, cy = centers[..., 0], centers[..., 1]
        if road_map.intersection_area is not None:
            center_in_intersection = shapely.contains_xy(road_map.intersection_area, cx, cy)
        else:
            center_in_intersection = np.zeros((n, n_time), dtype=bool)
        # DDC v2: oncoming = outside the route's roadblocks, intersections ignored
        oncoming = ~shapely.contains_xy(road_map.route_direction_area, cx, cy) & ~center_in_intersection
        metrics = {
            "nc": result.nc.copy(),
            "dac": result.dac.copy(),
            "ddc": self._driving_direction(centers, oncoming),
            "ttc": result.ttc.copy(),
        }
        # TLC: the ego box on a red signal's stop line
        tlc = np.ones(n)
        lights = context.traffic_lights
        if lights is not None and len(lights):
            red = _horizon(lights.red, T0_INDEX, n_time)  # (L, T)
            line_center = lights.stop_lines.mean(1)  # (L, 2)
            line_radius = np.linalg.norm(lights.stop_lines - line_center[:, None], axis=-1).max(1)
            reach = np.hypot(EGO_LENGTH_M, EGO_WIDTH_M) / 2 + line_radius + 1e-6
            gap = np.linalg.norm(centers[:, :, None] - line_center[None, None], axis=-1)  # (N, T, L)
            p, t, line = np.nonzero((gap <= reach[None, None]) & red.T[None])
            touching = convex_overlap(corners[p, t], lights.stop_lines[line])
            tlc[p[touching]] = 0.0
        metrics["tlc"] = tlc
        # LK: off the centreline by more than the limit for the whole horizon window, outside intersections
        deviation = road_map.route_distance(centers.reshape(-1, 2)).reshape(n, n_time)
        off_lane = (deviation > cfg.lane_keeping_deviation_m) & ~center_in_intersection
        window = int(round(cfg.lane_keeping_horizon_s / DT_S))
        metrics["lk"] = np.where(_longest_run(off_lane) >= window, 0.0, 1.0)
        # HC: comfort over the human past followed by the simulated future
        if context.history_states is not None:
            history = np.broadcast_to(context.history_states[:-1], (n, *context.history_states[:-1].shape))
            full = np.concatenate([history, result.states], axis=1)
            metrics["hc"] = comfort_checks(full).all(-1).astype(np.float64)
        else:
            metrics["hc"] = comfort.copy()
        filtered: list[str] = []
        if cfg.human_penalty_filter and context.human_trajectory is not None:
            human = self.score(context.human_trajectory, replace(context, human_trajectory=None))
            human_row = human.extended.row(0)
            for name in HUMAN_FILTERED_METRICS:
                if human_row[name] == 0.0:
                    metrics[name] = np.ones(n)
                    filtered.append(name)
        ec = np.ones(n) if previous_states is None else extended_comfort(result.states, previous_states)
        multiplicative = metrics["nc"] * metrics["dac"] * metrics["ddc"] * metrics["tlc"]
        # EP v2: raw progress over the best multiplicative-masked progress
        raw = result.progress
        masked = raw * multiplicative
        normaliser = np.full(n, masked.max()) if joint else np.maximum(masked, context.reference_progress)
        ep = np.where(
            normaliser > cfg.progress_distance_threshold_m,
            np.clip(raw / np.maximum(normaliser, 1e-9), 0.0, 1.0),
            1.0,
        )
        weights = np.array(
            [
                cfg.progress_weight,
                cfg.ttc_weight,
                cfg.lane_keeping_weight,
                cfg.history_comfort_weight,
                cfg.extended_comfort_weight,
            ]
        )
        weighted = (
            weights[0] * ep
            + weights[1] * metrics["ttc"]
            + weights[2] * metrics["lk"]
            + weights[3] * metrics["hc"]
            + weights[4] * ec
        ) / weights.sum()
        return ExtendedMetrics(
            nc=metrics["nc"],
            dac=metrics["dac"],
            ddc=metrics["ddc"],
            tlc=metrics["tlc"],
            ep=ep,
            ttc=metrics["ttc"],
            lk=metrics["lk"],
            hc=metrics["hc"],
            ec=ec,
            epdms=multiplicative * weighted,
            filtered=tuple(filtered),
        )

    def _driving_direction(self, centers: np.ndarray, oncoming: np.ndarray) -> np.ndarray:
        cfg = self.config
        travelled = np.zeros(oncoming.shape)
        travelled[:, 1:] = np.linalg.norm(np.diff(centers, axis=1), axis=-1)
        travelled[~oncoming] = 0.0
        horizon = int(round(cfg.driving_direction_horizon_s / DT_S))
        cumulative = np.concatenate([np.zeros((len(centers), 1)), np.cumsum(travelled, axis=1)], axis=1)
        idx = np.arange(oncoming.shape[1])
        window = cumulative[:, idx + 1] - cumulative[:, np.maximum(0, idx - horizon)]
        worst = window.max(axis=1)
        return np.where(
            worst < cfg.driving_direction_compliance_m,
            1.0,
            np.where(worst < cfg.driving_direction_violation_m, 0.5, 0.0),
        )


# the ego geometry lives in ``model.evaluation.ego``; these names stay importable from here
__all__ = [
    "EGO_FRONT_M",
    "EGO_LENGTH_M",
    "EGO_REAR_M",
    "EGO_WIDTH_M",
    "EPDMS_CONFIG",
    "EPDMS_METRIC_NAMES",
    "METRIC_NAMES",
    "NUM_STATES",
    "REACTIVE_EPDMS_CONFIG",
    "REAR_AXLE_TO_CENTER_M",
    "STATE_AX",
    "STATE_AY",
    "STATE_HEADING",
    "STATE_VX",
    "STATE_VY",
    "STATE_X",
    "STATE_Y",
    "ExtendedMetrics",
    "PDMResult",
    "PDMScorer",
    "PDMScorerConfig",
    "ReactiveTraffic",
    "ScorerContext",
    "comfort_checks",
    "comfort_signals",
    "ego_boxes",
    "extended_comfort",
    "poses_to_states",
    "trajectories_to_states",
]
