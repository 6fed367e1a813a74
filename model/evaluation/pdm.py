"""The NAVSIM v1 PDM score (PDMS) and v2 extended score (EPDMS), vectorised over candidate trajectories.

v1 follows ``pdm_scorer.py`` and ``pdm_comfort_metrics.py`` of NAVSIM v1.1 (``NAVSIM_V1_VERSION``):

* PDMS = NC x DAC x (5 EP + 5 TTC + 2 C) / 12 (DDC computed, weight 0);
* ego box: nuPlan's Chrysler Pacifica (``model.evaluation.ego``); poses are rear-axle poses;
* NC: at-fault collisions (active front, stopped track, or lateral while in multiple lanes / off
  the drivable area) score 0 for vehicles and 0.5 for static objects; non-at-fault collisions
  (stopped ego, active rear, lateral in a single lane) put the track on the proposal's ignore list.
  Tracks overlapping the ego at t = 0 are ignored and a track's speed is read at the collision
  step (NAVSIM reads neither so; kept for v1, whose numbers are pinned);
* DAC: 0 if any ego corner leaves the drivable area at any of the 41 steps;
* DDC (weight 0): travel with the centre outside every lane of the route's roadblocks over 1 s;
* TTC: the ego box moved at constant speed along its heading by 0, 0.3, 0.6, 0.9 s, checked
  against agents at that future step; 0 for a hit with an agent ahead (within 30 degrees) or, when
  the ego is in multiple lanes, off-road or in an intersection, any agent not behind (150 degrees);
* EP: route progress of the box centre, masked by NC x DAC, divided by the larger of itself and the
  PDM-Closed reference's masked progress when that exceeds 5 m; else 1 (0 when NC x DAC = 0);
* Comfort: v1.1's Savitzky-Golay filters and bounds, including its window lengths.

How 8 poses become 41 states: ``model.evaluation.ego.trajectories_to_states`` (cubic splines
through the poses, started at the current velocity; NAVSIM tracks the plan with an LQR controller
and a kinematic bicycle model instead). Other differences: the drivable area is our procedural
map; the PDM-Closed reference is IDM on the route centreline at several speeds only (no lateral
offsets, see ``model.data.generate``).

v2 (EPDMS) is the same scorer with ``PDMScorerConfig(extended_metrics=True)`` (``EPDMS_CONFIG``),
following navsim main (``NAVSIM_VERSION``): the v1 sub-scores and PDMS are computed as above and
``PDMResult.extended`` adds, each rule in the docstring of the function that computes it,

* NC and TTC (v2): tracks overlapping the ego at t = 0 are scored, a track is stopped by its speed
  at its first observation, and TTC evaluates ego steps 0 .. 31 only;
* DDC (v2): as v1, with steps whose centre is in an intersection ignored;
* TLC: 0 if the ego box touches a red on-route signal's connector (``traffic_light_compliance``);
* LK: 0 after 20 counted steps (2 s) with the centre more than 0.5 m from the route centreline,
  intersection steps neither counted nor breaking the run (``lane_keeping``);
* HC: v2's comfort checks on the human past up to t = -0.2 s followed by the simulated future
  (``history_comfort``; 1 without a past);
* EC: two-frame extended comfort against the plan made 0.5 s earlier (``extended_comfort``); not
  evaluated (NaN) without a previous plan, when its weight drops out;
* EP (v2): raw progress / max(raw progress x NC x DAC x DDC x TLC) over the batch (joint) or over
  itself and the reference, clipped to [0, 1], when that exceeds 5 m; else 1;
* the human-penalty filter: the logged human trajectory (``ScorerContext.human_trajectory``) is
  scored alone, without its past; every metric it scores 0 on is set to 1 for every proposal
  (NC, DAC, DDC, TLC, TTC or LK; EP and HC cannot be 0 for it), after EP is computed;
* EPDMS = NC x DAC x DDC x TLC x (5 EP + 5 TTC + 2 LK + 2 HC + 2 EC) / 16 (``weighted_epdms``).

With ``reactive_traffic=True`` and a context that carries ``ReactiveTraffic`` (the hard split),
vehicles follow IDM from their logged t = 0 state and react to each proposal's simulated ego
(``model.evaluation.reactive``) instead of replaying their log; every collision-based term uses them.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np
import shapely
import shapely.ops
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
    yaw_derivatives,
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
HUMAN_FILTERED_METRICS = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc")

# The NAVSIM code each scorer follows (autonomousvision/navsim): v1 PDMS and v2 EPDMS
NAVSIM_V1_VERSION = "navsim v1.1 (tag v1.1 @ 0811876)"
NAVSIM_VERSION = "navsim v2.2 (main @ 0a380a9; tag v2.2 @ 359c7f7 has the same scoring code)"

# NAVSIM v2 comfort windows (pdm_comfort_metrics.py, navsim main) and the human past it uses
V2_ACCEL_WINDOW = 8  # _extract_ego_acceleration
V2_JERK_WINDOW = 15  # _extract_ego_jerk
YAW_WINDOW = 5  # _approximate_derivatives' default (_extract_ego_yaw_rate does not forward its window)
HC_HISTORY_DROPPED = 2  # the past is sampled over [start, end) and its last sample dropped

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
    # NAVSIM v2 inputs (all optional: without lights TLC is 1, without a history HC is 1, without
    # a human plan nothing is filtered, without a previous velocity EC cannot be evaluated)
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

    def extended_metrics(self) -> ExtendedMetrics:
        """The NAVSIM v2 metrics (computed with ``PDMScorerConfig(extended_metrics=True)`` only)."""
        if self.extended is None:
            raise ValueError("EPDMS was not computed: score with PDMScorerConfig(extended_metrics=True)")
        return self.extended

    def epdms_row(self, index: int) -> dict[str, float]:
        """The NAVSIM v2 sub-scores and EPDMS of one proposal (needs ``extended_metrics``)."""
        return self.extended_metrics().row(index)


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


def history_comfort_checks(states: np.ndarray, yaw_rate: np.ndarray, yaw_accel: np.ndarray) -> np.ndarray:
    """(N, 6) booleans of NAVSIM v2's comfort checks, in ``comfort_checks``' order.

    ``ego_is_comfortable`` in ``pdm_comfort_metrics.py`` (navsim main): accelerations smoothed with
    window 8 (``_extract_ego_acceleration``), jerks with window 15 (``_extract_ego_jerk``), yaw
    terms with window 5 (``_approximate_derivatives``' default). Longitudinal and lateral
    accelerations are read at the box centre (``state_array_to_center_state_array``), where
    ``get_acceleration_shifted`` adds displacement x (w^2 + dw/dt) to both axes of a rear-axle
    acceleration; the displacement is (1.461 m, 0), so ax gains 1.461 (w^2 + dw/dt) and ay nothing.
    ``yaw_rate`` and ``yaw_accel`` (N, T) stand for the states' angular velocity and acceleration.
    """
    ax, ay = states[..., STATE_AX], states[..., STATE_AY]
    center_ax = ax + REAR_AXLE_TO_CENTER_M * (yaw_rate**2 + yaw_accel)
    lon_accel = _smoothed_acceleration(center_ax, V2_ACCEL_WINDOW)
    lat_accel = _smoothed_acceleration(ay, V2_ACCEL_WINDOW)
    magnitude = _smoothed_acceleration(np.hypot(ax, ay), V2_ACCEL_WINDOW)
    jerk = np.round(_derivative(magnitude, V2_JERK_WINDOW, 2, 1), 8)
    lon_jerk = np.round(_derivative(lon_accel, V2_JERK_WINDOW, 2, 1), 8)
    heading = np.unwrap(states[..., STATE_HEADING], axis=-1)
    yaw_acceleration = np.round(_derivative(heading, YAW_WINDOW, 3, 2), 8)
    yaw_rate_smoothed = np.round(_derivative(heading, YAW_WINDOW, 2, 1), 8)
    return np.stack(
        [
            _within(lon_accel, MIN_LON_ACCEL, MAX_LON_ACCEL),
            _within(lat_accel, -MAX_ABS_LAT_ACCEL, MAX_ABS_LAT_ACCEL),
            _within(jerk, -MAX_ABS_JERK, MAX_ABS_JERK),
            _within(lon_jerk, -MAX_ABS_LON_JERK, MAX_ABS_LON_JERK),
            _within(yaw_acceleration, -MAX_ABS_YAW_ACCEL, MAX_ABS_YAW_ACCEL),
            _within(yaw_rate_smoothed, -MAX_ABS_YAW_RATE, MAX_ABS_YAW_RATE),
        ],
        axis=-1,
    )


def history_comfort(history_states: np.ndarray | None, states: np.ndarray) -> np.ndarray:
    """NAVSIM v2 history comfort (HC), (N,) in {0, 1}: ``history_comfort_checks`` on the human past
    followed by the (N, T, 7) simulated states.

    ``PDMScorer._calculate_history_comfort`` (navsim main) samples the past human trajectory
    (t = -1.5 .. 0 s) at 0.1 s over [start, end) and drops the last sample: the 14 states at
    t = -1.5 .. -0.2 s (``history_states[:-2]``; the -0.1 s and 0 s states are not used), then
    scores them and the 41 simulated states as one sequence at 0.1 s. Without a past trajectory HC
    is 1 (as there). Yaw rate and acceleration come from each part's own headings
    (``yaw_derivatives``), so the 0.2 s gap at the join does not enter them.
    """
    n = states.shape[0]
    if history_states is None or len(history_states) <= HC_HISTORY_DROPPED:
        return np.ones(n)
    history = np.asarray(history_states, dtype=np.float64)
    history_rate, history_accel = yaw_derivatives(history)
    future_rate, future_accel = yaw_derivatives(states)
    kept = len(history) - HC_HISTORY_DROPPED
    padded = np.concatenate([np.broadcast_to(history[:kept], (n, kept, 7)), states], axis=1)
    rate = np.concatenate([np.broadcast_to(history_rate[:kept], (n, kept)), future_rate], axis=1)
    accel = np.concatenate([np.broadcast_to(history_accel[:kept], (n, kept)), future_accel], axis=1)
    return np.asarray(history_comfort_checks(padded, rate, accel).all(-1), dtype=np.float64)


def comfort_signals(states: np.ndarray) -> np.ndarray:
    """(N, T, 4) acceleration magnitude, jerk, yaw rate and yaw acceleration of NAVSIM v2's extended
    comfort (``extract_features`` in ``pdm_comfort_metrics.py``, navsim main).

    Acceleration: the rear-axle magnitude smoothed with window 8; jerk: its derivative with window 15
    (``_extract_ego_jerk``); yaw rate and yaw acceleration: first and second derivatives of the
    heading with window 5 and polynomial order 2 (``_extract_ego_yaw_rate`` with its defaults; the
    yaw acceleration here keeps order 2, unlike comfort's order 3). Each rounded to 8 decimals.
    """
    accel = _smoothed_acceleration(np.hypot(states[..., STATE_AX], states[..., STATE_AY]), V2_ACCEL_WINDOW)
    jerk = np.round(_derivative(accel, V2_JERK_WINDOW, 2, 1), 8)
    heading = np.unwrap(states[..., STATE_HEADING], axis=-1)
    yaw_rate = np.round(_derivative(heading, YAW_WINDOW, 2, 1), 8)
    yaw_accel = np.round(_derivative(heading, YAW_WINDOW, 2, 2), 8)
    return np.stack([accel, jerk, yaw_rate, yaw_accel], -1)


def extended_comfort(states: np.ndarray, previous_states: np.ndarray) -> np.ndarray:
    """NAVSIM v2 two-frame extended comfort (EC), (N,) in {0, 1}.

    ``SceneAggregator._compute_two_frame_comfort`` and ``ego_is_two_frame_extended_comfort``
    (navsim main): the simulated states of this plan without their last 0.5 s and those of the plan
    made ``PREVIOUS_FRAME_S`` earlier without their first 0.5 s cover the same 3.5 s; the RMS over
    those steps of the differences of their ``comfort_signals`` must stay within the four bounds.
    ``previous_states`` is (N or 1, T, 7).
    """
    shift = int(round(PREVIOUS_FRAME_S / DT_S))
    current = comfort_signals(states[:, : states.shape[1] - shift])
    previous = comfort_signals(previous_states[:, shift:])
    rms = np.sqrt(np.mean((current - previous) ** 2, axis=1))  # (N, 4)
    bounds = np.array([EC_MAX_ACCEL_RMS, EC_MAX_JERK_RMS, EC_MAX_YAW_RATE_RMS, EC_MAX_YAW_ACCEL_RMS])
    return np.all(rms <= bounds, axis=-1).astype(np.float64)


def lane_keeping(off_centre: np.ndarray, excused: np.ndarray, steps: int) -> np.ndarray:
    """NAVSIM v2 lane keeping (LK), (N,) in {0, 1}: 0 once ``steps`` off-centre steps follow one
    another, where excused steps (the centre in an intersection) neither count nor break the run.

    ``PDMScorer._calculate_lane_keeping`` (navsim main) skips intersection steps with ``continue``:
    its counter keeps its value through them and is reset only by a step on the centreline.
    """
    run = np.zeros(off_centre.shape[:-1], dtype=np.int64)
    failed = np.zeros(off_centre.shape[:-1], dtype=bool)
    for k in range(off_centre.shape[-1]):
        counted = ~excused[..., k]
        run = np.where(counted, np.where(off_centre[..., k], run + 1, 0), run)
        failed |= run >= steps
    return np.where(failed, 0.0, 1.0)


def weighted_epdms(
    config: PDMScorerConfig,
    multiplicative: np.ndarray,
    ep: np.ndarray,
    ttc: np.ndarray,
    lk: np.ndarray,
    hc: np.ndarray,
    ec: np.ndarray,
) -> np.ndarray:
    """EPDMS = multiplicative x weighted mean of EP, TTC, LK, HC and EC.

    ``compute_final_scores`` (navsim main, ``run_pdm_score.py`` and ``run_pdm_score_one_stage.py``):
    EC is injected after per-frame scoring; where it was not evaluated (NaN: no previous frame) its
    weight is dropped, so the mean is over the other four.
    """
    ec = np.asarray(ec, dtype=np.float64)
    missing = np.isnan(ec)
    ec_weight = np.where(missing, 0.0, config.extended_comfort_weight)
    weighted = (
        config.progress_weight * ep
        + config.ttc_weight * ttc
        + config.lane_keeping_weight * lk
        + config.history_comfort_weight * hc
        + ec_weight * np.where(missing, 0.0, ec)
    )
    fixed = config.progress_weight + config.ttc_weight + config.lane_keeping_weight
    total = fixed + config.history_comfort_weight + ec_weight
    return multiplicative * weighted / total


def _horizon(array: np.ndarray, start: int, steps: int) -> np.ndarray:
    """``array[:, start:start + steps]``, the last step repeated past the end of the timeline."""
    index = np.clip(np.arange(start, start + steps), 0, array.shape[1] - 1)
    return array[:, index]


def red_light_areas(road_map: RoadMap, lights: TrafficLights) -> list[shapely.Geometry | None]:
    """Per signal, the area that is a red-light pseudo-object while it is red (None: not on the route).

    ``PDMObservation._get_traffic_light_geometries`` (navsim main) turns a red signal into the
    polygon of the lane connector it controls, and only for connectors on the route; a connector
    starts at its stop line. Our signals are stop lines, so a signal is on the route when the route
    centreline crosses its stop line, and its connector is the route corridor (the on-route lane's
    width) from where the route enters the stop line to where it leaves the intersection (to the
    stop line's far edge without one), cut off at the stop line's near edge (where the route curves
    there, a flat end across the route would reach back past the line).
    """
    route = road_map.route_line
    widths = [lane.width for lane in road_map.lanes if lane.on_route]
    half_width = (max(widths) if widths else EGO_WIDTH_M) / 2
    areas: list[shapely.Geometry | None] = []
    for stop_line in lights.stop_lines:
        crossing = route.intersection(shapely.Polygon(stop_line))
        if crossing.is_empty:
            areas.append(None)
            continue
        along = route.project(shapely.points(shapely.get_coordinates(crossing)))
        start, end = float(along.min()), float(along.max())
        if road_map.intersection_area is not None:
            inside = route.intersection(road_map.intersection_area)
            spans = [
                route.project(shapely.points(shapely.get_coordinates(piece)))
                for piece in shapely.get_parts(inside)
            ]
            after = [(float(a.min()), float(a.max())) for a in spans if a.size and a.max() > start]
            if after:
                end = max(end, min(after)[1])
        corridor = shapely.ops.substring(route, start, end).buffer(half_width, cap_style="flat")
        areas.append(corridor.intersection(_past_near_edge(stop_line, route.interpolate(start))))
    return areas


def _past_near_edge(stop_line: np.ndarray, entry: shapely.Point) -> shapely.Polygon:
    """The half-plane (as a large rectangle) past the stop-line edge nearest to ``entry``."""
    edges = [(stop_line[k], stop_line[(k + 1) % len(stop_line)]) for k in range(len(stop_line))]
    a, b = min(edges, key=lambda edge: shapely.LineString(edge).distance(entry))
    along = (b - a) / np.linalg.norm(b - a)
    normal = np.array([-along[1], along[0]])
    if normal @ (stop_line.mean(0) - a) < 0:
        normal = -normal
    far = 1e4
    return shapely.Polygon(
        [a - far * along, b + far * along, b + far * along + far * normal, a - far * along + far * normal]
    )


def traffic_light_compliance(
    road_map: RoadMap, lights: TrafficLights | None, corners: np.ndarray
) -> np.ndarray:
    """NAVSIM v2 traffic-light compliance (TLC), (N,) in {0, 1}: 0 when the ego box (N, T, 4, 2)
    touches the area of a red on-route signal (``red_light_areas``) at a step where it is red.

    ``PDMScorer._calculate_traffic_light_compliance`` (navsim main): an ego polygon intersecting a
    red-light pseudo-object at any of the 41 steps.
    """
    n, n_time = corners.shape[:2]
    tlc = np.ones(n)
    if lights is None or not len(lights):
        return tlc
    red = _horizon(lights.red, T0_INDEX, n_time)  # (L, T)
    polygons = None
    for signal, area in enumerate(red_light_areas(road_map, lights)):
        red_steps = np.flatnonzero(red[signal])
        if area is None or not len(red_steps):
            continue
        if polygons is None:
            polygons = shapely.polygons(corners)  # (N, T)
        touching = shapely.intersects(polygons[:, red_steps], area).any(-1)
        tlc[touching] = 0.0
    return tlc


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
        oncoming = ~shapely.contains_xy(road_map.route_direction_area, centers[..., 0], centers[..., 1])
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
        reactive = context.reactive if self.config.reactive_traffic and len(agents) > 0 else None
        if reactive is not None:
            a_poses, a_vel = reactive.simulate(states, horizon)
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
        a_valid: np.ndarray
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
        cfg = self.config
        stride = max(n_agents, 1)

        def no_collision(pairs, stopped_track: np.ndarray):
            """NC (N,) and the at-fault (proposal, agent) pairs of intersecting (p, t, a) triples.

            nuPlan's ``get_collision_type``: at fault for a stopped track, or an active front hit, or
            a lateral hit while in multiple lanes / off the drivable area; the ego standing, or a
            track behind it, is not at fault and puts the track on the proposal's ignore list.
            ``stopped_track`` is indexed like the triples.
            """
            p, t, a = pairs
            stopped_ego = speed[p, t] <= STOPPED_EGO_SPEED
            angle = _relative_angle_deg(rear_axle[p, t], heading[p, t], a_poses[proposal(p), a, t, :2])
            behind = angle > BEHIND_DEG
            front_edge = corners[p, t][:, [0, 3]]
            front = convex_overlap(front_edge, a_corners[proposal(p), a, t])
            at_fault = ~stopped_ego & (stopped_track | (~behind & (front | risky_area[p, t])))
            pair = p * stride + a
            first_clear = _first_key(t[~at_fault].astype(float), pair[~at_fault], n * stride)
            counted = at_fault & (t < first_clear[pair])
            score = np.ones(n)
            np.minimum.at(score, p[counted], np.where(a_static[a[counted]], 0.5, 0.0))
            return score, p[counted], a[counted]

        def time_to_collision(candidates, ignored: np.ndarray, last_step: int):
            """TTC (N,) and the violating (proposal * stride + agent) groups.

            ``candidates[i]``: the (p, t, a) triples of the ego box moved by ``TTC_STEPS[i]`` steps
            at constant velocity against the agents that many steps later; ``ignored`` (A,) tracks
            are skipped; ego steps after ``last_step`` are not evaluated.
            """
            keys, groups, danger = [], [], []
            for step_index, (delta, (p, t, a)) in enumerate(zip(TTC_STEPS, candidates, strict=True)):
                keep = ~ignored[a] & (speed[p, t] >= TTC_STOPPED_SPEED) & (t <= last_step)
                p, t, a = p[keep], t[keep], a[keep]
                angle = _relative_angle_deg(
                    rear_axle[p, t], heading[p, t], a_poses[proposal(p), a, t + delta, :2]
                )
                dangerous = (angle < AHEAD_DEG) | (
                    (risky_area[p, t] | in_intersection[p, t]) & (angle <= BEHIND_DEG)
                )
                keys.append(t * len(TTC_STEPS) + step_index)
                groups.append(p * stride + a)
                danger.append(dangerous)
            keys_all = np.concatenate(keys).astype(float)
            groups_all = np.concatenate(groups)
            danger_all = np.concatenate(danger)
            first_safe = _first_key(keys_all[~danger_all], groups_all[~danger_all], n * stride)
            hit = danger_all & (keys_all < first_safe[groups_all])
            score = np.ones(n)
            score[groups_all[hit] // stride] = 0.0
            return score, groups_all[hit]

        # ---- NC (v1: tracks already in collision at t = 0 are ignored, the track's speed is read at
        # the collision step, see the module docstring)
        # tracks already in collision at t = 0
        _, _, a0 = overlaps(centers[:1, :1], steps[:1])
        initially_collided = np.zeros(n_agents, dtype=bool)
        initially_collided[a0] = True
        nc_pairs = overlaps(centers, steps)
        keep = ~initially_collided[nc_pairs[2]]
        p, t, a = (x[keep] for x in nc_pairs)
        stopped_at_step = a_static[a] | (a_speed[proposal(p), a, t] <= STOPPED_TRACK_SPEED)
        nc, fault_p, fault_a = no_collision((p, t, a), stopped_at_step)
        offenders: list[set[int]] = [set() for _ in range(n)]
        for pi, ai in zip(fault_p, fault_a, strict=True):
            offenders[pi].add(int(ai))

        # ---- DAC, DDC (v1 oncoming: the centre outside every lane of the route's roadblocks)
        dac = np.where(non_drivable.any(-1), 0.0, 1.0)
        ddc = self._driving_direction(centers, oncoming)

        # ---- TTC (v1: all 41 steps, tracks in collision at t = 0 ignored)
        direction = np.stack([np.cos(heading), np.sin(heading)], -1) * speed[..., None]
        ttc_candidates = [overlaps(centers + direction * delta * DT_S, steps + delta) for delta in TTC_STEPS]
        ttc, ttc_groups = time_to_collision(ttc_candidates, initially_collided, n_time - 1)
        for g in ttc_groups:
            offenders[g // stride].add(int(g % stride))

        # ---- Progress along the route centreline (box centre, start to end)
        located = road_map.route_progress(np.concatenate([centers[:, 0], centers[:, -1]]))
        progress = np.clip(located[n:] - located[:n], 0.0, None)

        comfort = np.asarray(comfort_checks(states).all(-1), dtype=np.float64)

        # ---- aggregate (PDMScorer._aggregate_scores)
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
            # NAVSIM v2 (navsim main): the observation's collided_track_ids start empty (PDMObservation.
            # update_detections_tracks), so tracks overlapping the ego at t = 0 are scored; a track is
            # "stopped" by its speed at its first observation (observation.unique_objects keeps each
            # token's first tracked object); TTC evaluates ego steps 0 .. 40 - 9 only
            # (n_proposal_steps_to_evaluate in PDMScorer._calculate_ttc).
            first_seen = np.argmax(a_valid, axis=1) if n_agents else np.zeros(0, dtype=np.int64)
            first_speed = a_speed[:, np.arange(n_agents), first_seen]  # (P, A)
            p, t, a = nc_pairs
            stopped_first = a_static[a] | (first_speed[proposal(p), a] <= STOPPED_TRACK_SPEED)
            nc_v2, _, _ = no_collision(nc_pairs, stopped_first)
            nobody = np.zeros(n_agents, dtype=bool)
            ttc_v2, _ = time_to_collision(ttc_candidates, nobody, n_time - 1 - int(TTC_STEPS[-1]))
            result.extended = self._extended_metrics(
                result, context, centers, corners, nc_v2, ttc_v2, joint, previous_states
            )
        return result

    def _extended_metrics(
        self,
        result: PDMResult,
        context: ScorerContext,
        centers: np.ndarray,
        corners: np.ndarray,
        nc: np.ndarray,
        ttc: np.ndarray,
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
            "nc": nc,
            "dac": result.dac.copy(),
            "ddc": self._driving_direction(centers, oncoming),
            "tlc": traffic_light_compliance(road_map, context.traffic_lights, corners),
            "ttc": ttc,
        }
        # LK: the centre more than the limit off the centreline for 20 counted steps in a row
        deviation = road_map.route_distance(centers.reshape(-1, 2)).reshape(n, n_time)
        off_lane = deviation > cfg.lane_keeping_deviation_m
        window = int(np.ceil(cfg.lane_keeping_horizon_s / DT_S))
        metrics["lk"] = lane_keeping(off_lane, center_in_intersection, window)
        metrics["hc"] = history_comfort(context.history_states, result.states)
        # EP v2 (PDMScorer._aggregate_pdm_scores): raw progress over the best progress masked by the
        # multiplicative metrics, computed before the human filter touches them
        multiplicative = metrics["nc"] * metrics["dac"] * metrics["ddc"] * metrics["tlc"]
        raw = result.progress
        masked = raw * multiplicative
        normaliser = np.full(n, masked.max()) if joint else np.maximum(masked, context.reference_progress)
        metrics["ep"] = np.where(
            normaliser > cfg.progress_distance_threshold_m,
            np.clip(raw / np.maximum(normaliser, 1e-9), 0.0, 1.0),
            1.0,
        )
        filtered: list[str] = []
        if cfg.human_penalty_filter and context.human_trajectory is not None:
            # pdm_score (navsim main): the human is simulated and scored on its own, without its past
            # trajectory (so HC is 1) and without a previous frame (EC is not a column yet)
            human_context = replace(
                context,
                human_trajectory=None,
                history_states=None,
                previous_velocity=None,
                reference_progress=0.0,
            )
            human_row = self.score(context.human_trajectory, human_context).extended_metrics().row(0)
            for name in HUMAN_FILTERED_METRICS:
                if human_row[name] == 0.0:
                    metrics[name] = np.ones(n)
                    filtered.append(name)
        if previous_states is None:
            ec = np.full(n, np.nan)
        else:
            ec = extended_comfort(result.states, previous_states)
        multiplicative = metrics["nc"] * metrics["dac"] * metrics["ddc"] * metrics["tlc"]
        epdms = weighted_epdms(
            cfg, multiplicative, metrics["ep"], metrics["ttc"], metrics["lk"], metrics["hc"], ec
        )
        return ExtendedMetrics(
            nc=metrics["nc"],
            dac=metrics["dac"],
            ddc=metrics["ddc"],
            tlc=metrics["tlc"],
            ep=metrics["ep"],
            ttc=metrics["ttc"],
            lk=metrics["lk"],
            hc=metrics["hc"],
            ec=ec,
            epdms=epdms,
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
    "NAVSIM_V1_VERSION",
    "NAVSIM_VERSION",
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
    "history_comfort",
    "lane_keeping",
    "poses_to_states",
    "red_light_areas",
    "traffic_light_compliance",
    "trajectories_to_states",
    "weighted_epdms",
]
