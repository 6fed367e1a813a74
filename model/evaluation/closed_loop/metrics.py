"""Closed-loop metrics of one episode, the driving score, and their aggregate over episodes.

Recorded every 10 Hz step (``EpisodeRecorder.record``), after the ego and the world have moved:

* collisions: the ego box (nuPlan's Pacifica) against every agent box; each agent counts once.
  At fault (nuPlan's ``get_collision_type``): not when the ego stands (speed <= 0.05 m/s) or the
  agent is behind it (more than 150 degrees off its heading); else when the agent stands, the
  ego's front bumper touches it, or the contact is lateral while the ego straddles lanes or is off
  the drivable area. An episode ends at its first collision;
* drivable area: a box corner more than ``DAC_TOLERANCE_M`` (nuPlan's 0.3 m) outside it;
* driving direction: distance travelled with the box centre on an oncoming lane (outside the
  route's roadblocks and outside intersections), worst over 1 s windows (nuPlan's 2 m / 6 m);
* lane violations: episodes of more than 1 s with the box across two lanes outside an
  intersection, and time with the centre more than ``OFF_ROUTE_M`` from the route centreline;
* red lights: the front bumper crossing a route stop line while its light is red;
* time to collision: steps where the ego box, moved at its speed along its heading by 0.3, 0.6 or
  0.9 s, meets an agent moved at its velocity as long (ahead within 30 degrees, or any agent not
  behind while the ego is in an intersection, straddling lanes or off-road): nuPlan's
  ``least_min_ttc`` of 0.95 s; counted as events (onsets);
* comfort: nuPlan's bounds (``model.evaluation.pdm``) on the smoothed longitudinal and lateral
  acceleration, jerk, longitudinal jerk, yaw rate and yaw acceleration over the episode;
* progress: the largest route arc length the box centre reached (within ``OFF_ROUTE_M`` of the
  route) minus the start; route completion = progress / the route's goal distance;
* command following: whether the box centre passed the route's command checkpoint (past its turn)
  within ``OFF_ROUTE_M`` of the route.

The driving score (``driving_score``) follows nuPlan's closed-loop score (CLS, the devkit's
``docs/nuplan_metrics_aggeregation.md``): multiplicative penalties times a weighted average,

    DS = NC x DAC x DDC x TLC x MP x (5 EP + 5 TTC + 2 C) / 12

NC: 0 after an at-fault collision with a vehicle or several with static objects, 0.5 after one with
a static object, else 1; DAC, TLC: 0 or 1; DDC: 1, 0.5 or 0; EP: ego progress / the route expert's
progress (``min(1, max(p, 1 m) / max(p_expert, 1 m))``, nuPlan's ego_progress_along_expert_route);
MP: EP >= 0.2 (ego_is_making_progress); TTC and C: 0 or 1. Differences from nuPlan: its speed-limit
compliance (weight 4) is left out because the procedural roads carry no speed limits, and
red-light compliance (NAVSIM v2's TLC) is one more multiplier.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import shapely
from scipy.signal import savgol_filter

from model.data.geometry import box_corners, boxes_overlap, convex_overlap
from model.evaluation.closed_loop.policy import SIM_DT_S
from model.evaluation.closed_loop.routes import EpisodeSpec
from model.evaluation.closed_loop.vehicle import VehicleLimits, VehicleState
from model.evaluation.ego import EGO_FRONT_M, EGO_LENGTH_M, EGO_WIDTH_M, REAR_AXLE_TO_CENTER_M
from model.evaluation.pdm import (
    MAX_ABS_JERK,
    MAX_ABS_LAT_ACCEL,
    MAX_ABS_LON_JERK,
    MAX_ABS_YAW_ACCEL,
    MAX_ABS_YAW_RATE,
    MAX_LON_ACCEL,
    MIN_LON_ACCEL,
)

DAC_TOLERANCE_M = 0.3
DDC_COMPLIANCE_M, DDC_VIOLATION_M, DDC_HORIZON_S = 2.0, 6.0, 1.0
OFF_ROUTE_M = 2.5
STOPPED_SPEED = 0.05
TTC_HORIZONS_S = (0.3, 0.6, 0.9)
AHEAD_DEG, BEHIND_DEG = 30.0, 150.0
LANE_STRADDLE_S = 1.0
PROGRESS_THRESHOLD_M = 1.0
MIN_PROGRESS_RATIO = 0.2
WEIGHTS = {"ep": 5.0, "ttc": 5.0, "comfort": 2.0}
MULTIPLIERS = ("nc", "dac", "ddc", "tlc", "mp")


@dataclass
class Collision:
    time_s: float
    agent: str
    kind: str
    at_fault: bool


def _relative_angle_deg(pose: np.ndarray, targets: np.ndarray) -> np.ndarray:
    delta = targets - pose[:2]
    norm = np.maximum(np.hypot(delta[..., 0], delta[..., 1]), 1e-9)
    cos = (math.cos(pose[2]) * delta[..., 0] + math.sin(pose[2]) * delta[..., 1]) / norm
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


@dataclass
class EpisodeRecorder:
    """Accumulates one episode's per-step measurements (see the module docstring)."""

    spec: EpisodeSpec
    limits: VehicleLimits = field(default_factory=VehicleLimits)

    def __post_init__(self) -> None:
        road_map = self.spec.road_map
        self.road_map = road_map
        self.route = self.spec.route
        self.collisions: list[Collision] = []
        self.collided: set[int] = set()
        self.states: list[tuple[float, ...]] = []  # t, x, y, heading, v, a_lon, a_lat, yaw rate
        self.dac_violation = False
        self.max_outside_m = 0.0
        self.oncoming_steps: list[float] = []
        self.straddle_run = 0
        self.lane_violations = 0
        self.off_route_steps = 0
        self.red_light_violations = 0
        self.ttc_steps = 0
        self.ttc_events = 0
        self._ttc_prev = False
        self.best_route_s = -math.inf
        self.start_centre_s: float | None = None
        self.checkpoint_passed = False
        self.distance_m = 0.0
        self._prev: VehicleState | None = None
        self._prev_front_s: float | None = None

    def record(
        self,
        time_s: float,
        ego: VehicleState,
        agent_poses: np.ndarray,
        agent_velocities: np.ndarray,
        agent_sizes: np.ndarray,
        agent_kinds: tuple[str, ...],
        agent_ids: tuple[str, ...],
        light_states: dict[float, int],
    ) -> bool:
        """Measure one step; returns True when the ego collided with an agent for the first time."""
        pose = ego.pose
        direction = np.array([math.cos(ego.heading), math.sin(ego.heading)])
        centre = pose[:2] + REAR_AXLE_TO_CENTER_M * direction
        corners = box_corners(centre, np.asarray(ego.heading), EGO_LENGTH_M, EGO_WIDTH_M)
        road_map = self.road_map
        step_m = 0.0 if self._prev is None else float(np.hypot(ego.x - self._prev.x, ego.y - self._prev.y))
        self.distance_m += step_m
        a_lon = 0.0 if self._prev is None else (ego.speed - self._prev.speed) / SIM_DT_S
        self.states.append(
            (
                time_s,
                ego.x,
                ego.y,
                ego.heading,
                ego.speed,
                a_lon,
                ego.lateral_accel(self.limits),
                ego.yaw_rate(self.limits),
            )
        )

        # ---- areas
        outside = shapely.distance(road_map.drivable_area, shapely.points(corners))
        self.max_outside_m = max(self.max_outside_m, float(outside.max()))
        off_road = bool(outside.max() > 1e-6)
        if outside.max() > DAC_TOLERANCE_M:
            self.dac_violation = True
        lanes_touched, lane_holds_all = 0, False
        for polygon in road_map.lane_polygons:
            inside = shapely.contains_xy(polygon, corners[:, 0], corners[:, 1])
            lanes_touched += bool(inside.any())
            lane_holds_all |= bool(inside.all())
        straddling = lanes_touched > 1 and not lane_holds_all
        in_intersection = road_map.intersection_area is not None and bool(
            shapely.contains_xy(road_map.intersection_area, pose[0], pose[1])
        )
        oncoming = not in_intersection and not bool(
            shapely.contains_xy(road_map.route_direction_area, centre[0], centre[1])
        )
        self.oncoming_steps.append(step_m if oncoming else 0.0)
        if straddling and not in_intersection:
            self.straddle_run += 1
            if self.straddle_run == int(round(LANE_STRADDLE_S / SIM_DT_S)) + 1:
                self.lane_violations += 1
        else:
            self.straddle_run = 0

        # ---- route progress and command checkpoint
        distance = float(road_map.route_distance(centre[None])[0])
        centre_s = float(road_map.route_progress(centre[None])[0])
        if self.start_centre_s is None:
            self.start_centre_s = self.best_route_s = centre_s
        if distance <= OFF_ROUTE_M:
            self.best_route_s = max(self.best_route_s, centre_s)
            if self.spec.checkpoint_s is not None and centre_s >= self.spec.checkpoint_s:
                self.checkpoint_passed = True
        else:
            self.off_route_steps += 1

        # ---- red lights: the front bumper crossing a route stop line while red
        front = pose[:2] + EGO_FRONT_M * direction
        front_s = float(road_map.route_progress(front[None])[0]) if distance <= OFF_ROUTE_M + 2 else None
        if front_s is not None and self._prev_front_s is not None:
            for stop_s, state in light_states.items():
                if self._prev_front_s < stop_s <= front_s and state == 2:
                    self.red_light_violations += 1
        self._prev_front_s = front_s

        # ---- collisions
        new_collision = False
        count = len(agent_ids)
        if count:
            half = agent_sizes[:, :2] / 2
            ego_half = np.array([EGO_LENGTH_M / 2, EGO_WIDTH_M / 2])
            hit = boxes_overlap(
                np.broadcast_to(centre, (count, 2)),
                np.full(count, ego.heading),
                ego_half,
                agent_poses[:, :2],
                agent_poses[:, 2],
                half,
            )
            speeds = np.hypot(agent_velocities[:, 0], agent_velocities[:, 1])
            angles = _relative_angle_deg(pose, agent_poses[:, :2])
            for j in np.flatnonzero(hit):
                if j in self.collided:
                    continue
                self.collided.add(int(j))
                new_collision = True
                static = agent_kinds[j] == "static"
                if ego.speed <= STOPPED_SPEED or angles[j] > BEHIND_DEG:
                    at_fault = False
                elif static or speeds[j] <= STOPPED_SPEED:
                    at_fault = True
                else:
                    a_corners = box_corners(
                        agent_poses[j, :2], agent_poses[j, 2], agent_sizes[j, 0], agent_sizes[j, 1]
                    )
                    front_edge = corners[[0, 3]]
                    at_fault = bool(convex_overlap(front_edge, a_corners)) or straddling or off_road
                self.collisions.append(Collision(time_s, agent_ids[j], agent_kinds[j], at_fault))

            # ---- time to collision within 0.95 s
            ttc = False
            if ego.speed > 5e-3:
                dangerous_cone = BEHIND_DEG if (in_intersection or straddling or off_road) else AHEAD_DEG
                for horizon in TTC_HORIZONS_S:
                    moved = centre + direction * ego.speed * horizon
                    future = agent_poses[:, :2] + agent_velocities * horizon
                    meets = boxes_overlap(
                        np.broadcast_to(moved, (count, 2)),
                        np.full(count, ego.heading),
                        ego_half,
                        future,
                        agent_poses[:, 2],
                        half,
                    )
                    ahead = (
                        _relative_angle_deg(
                            np.array([*moved - direction * REAR_AXLE_TO_CENTER_M, ego.heading]), future
                        )
                        < dangerous_cone
                    )
                    meets &= ahead & ~hit
                    meets[list(self.collided)] = False
                    if meets.any():
                        ttc = True
                        break
            if ttc:
                self.ttc_steps += 1
                if not self._ttc_prev:
                    self.ttc_events += 1
            self._ttc_prev = ttc
        self._prev = ego
        return new_collision

    # ------------------------------------------------------------------------ episode metrics
    def comfort(self) -> dict[str, bool]:
        """nuPlan's comfort checks over the episode (smoothed like NAVSIM v2's history comfort)."""
        states = np.array(self.states)
        if len(states) < 16:
            return {
                name: True for name in ("lon_accel", "lat_accel", "jerk", "lon_jerk", "yaw_accel", "yaw_rate")
            }
        a_lon = savgol_filter(states[:, 5], 7, 2)
        a_lat = savgol_filter(states[:, 6], 7, 2)
        jerk = savgol_filter(np.hypot(a_lon, a_lat), 15, 2, deriv=1, delta=SIM_DT_S)
        lon_jerk = savgol_filter(a_lon, 15, 2, deriv=1, delta=SIM_DT_S)
        yaw_rate = savgol_filter(states[:, 7], 5, 2)
        yaw_accel = savgol_filter(states[:, 7], 5, 2, deriv=1, delta=SIM_DT_S)
        return {
            "lon_accel": bool(np.all((a_lon > MIN_LON_ACCEL) & (a_lon < MAX_LON_ACCEL))),
            "lat_accel": bool(np.all(np.abs(a_lat) < MAX_ABS_LAT_ACCEL)),
            "jerk": bool(np.all(np.abs(jerk) < MAX_ABS_JERK)),
            "lon_jerk": bool(np.all(np.abs(lon_jerk) < MAX_ABS_LON_JERK)),
            "yaw_accel": bool(np.all(np.abs(yaw_accel) < MAX_ABS_YAW_ACCEL)),
            "yaw_rate": bool(np.all(np.abs(yaw_rate) < MAX_ABS_YAW_RATE)),
        }

    def metrics(self) -> dict:
        """The episode's metrics and its driving score (all JSON-ready)."""
        spec = self.spec
        start = self.start_centre_s if self.start_centre_s is not None else spec.start_s
        progress = max(0.0, self.best_route_s - start) if math.isfinite(self.best_route_s) else 0.0
        at_fault = [c for c in self.collisions if c.at_fault]
        vehicle_faults = [c for c in at_fault if c.kind != "static"]
        static_faults = [c for c in at_fault if c.kind == "static"]
        nc = 0.0 if vehicle_faults or len(static_faults) > 1 else (0.5 if static_faults else 1.0)
        window = int(round(DDC_HORIZON_S / SIM_DT_S))
        oncoming = np.array(self.oncoming_steps)
        worst = (
            float(np.convolve(oncoming, np.ones(window), "valid").max())
            if len(oncoming) >= window
            else float(oncoming.sum())
        )
        ddc = 1.0 if worst <= DDC_COMPLIANCE_M else (0.5 if worst <= DDC_VIOLATION_M else 0.0)
        expert = spec.expert_progress_m
        reference = expert if expert is not None else spec.goal_distance_m
        ep = min(1.0, max(progress, PROGRESS_THRESHOLD_M) / max(reference, PROGRESS_THRESHOLD_M))
        comfort = self.comfort()
        values = {
            "nc": nc,
            "dac": 0.0 if self.dac_violation else 1.0,
            "ddc": ddc,
            "tlc": 0.0 if self.red_light_violations else 1.0,
            "mp": 1.0 if ep >= MIN_PROGRESS_RATIO else 0.0,
            "ep": ep,
            "ttc": 0.0 if self.ttc_events else 1.0,
            "comfort": 1.0 if all(comfort.values()) else 0.0,
        }
        duration = self.states[-1][0] if self.states else 0.0
        return {
            "driving_score": driving_score(values),
            "scores": values,
            "route_completion": min(1.0, progress / max(spec.goal_distance_m, 1e-6)),
            "progress_m": progress,
            "distance_m": self.distance_m,
            "duration_s": duration,
            "collisions": len(self.collisions),
            "at_fault_collisions": len(at_fault),
            "collision_events": [c.__dict__ for c in self.collisions],
            "drivable_area_violation": self.dac_violation,
            "max_outside_drivable_m": self.max_outside_m,
            "oncoming_worst_1s_m": worst,
            "lane_violations": self.lane_violations,
            "off_route_s": self.off_route_steps * SIM_DT_S,
            "red_light_violations": self.red_light_violations,
            "ttc_events": self.ttc_events,
            "ttc_steps": self.ttc_steps,
            "comfort_checks": comfort,
            "command_checkpoint": spec.checkpoint_s is not None,
            "command_followed": self.checkpoint_passed if spec.checkpoint_s is not None else None,
            "mean_speed_mps": self.distance_m / duration if duration > 0 else 0.0,
        }


def driving_score(scores: dict[str, float]) -> float:
    """nuPlan-CLS-style score: the product of ``MULTIPLIERS`` times the ``WEIGHTS`` average."""
    product = float(np.prod([scores[name] for name in MULTIPLIERS]))
    weighted = sum(WEIGHTS[name] * scores[name] for name in WEIGHTS) / sum(WEIGHTS.values())
    return product * weighted


def aggregate(results: list) -> dict:
    """Aggregate metrics over ``EpisodeResult``s (or their ``metrics`` dicts) of one planner."""
    rows = [r if isinstance(r, dict) else r.metrics for r in results]
    if not rows:
        return {"episodes": 0}
    km = sum(r["distance_m"] for r in rows) / 1000.0
    commanded = [r["command_followed"] for r in rows if r["command_followed"] is not None]
    out = {
        "episodes": len(rows),
        "driving_score": float(np.mean([r["driving_score"] for r in rows])),
        "route_completion": float(np.mean([r["route_completion"] for r in rows])),
        "progress_m": float(np.mean([r["progress_m"] for r in rows])),
        "distance_km": km,
        "collisions": int(sum(r["collisions"] for r in rows)),
        "at_fault_collisions": int(sum(r["at_fault_collisions"] for r in rows)),
        "collisions_per_km": sum(r["collisions"] for r in rows) / km if km > 0 else float("nan"),
        "at_fault_collisions_per_km": sum(r["at_fault_collisions"] for r in rows) / km
        if km > 0
        else float("nan"),
        "collision_rate": float(np.mean([r["collisions"] > 0 for r in rows])),
        "drivable_area_violation_rate": float(np.mean([r["drivable_area_violation"] for r in rows])),
        "lane_violations_per_episode": float(np.mean([r["lane_violations"] for r in rows])),
        "off_route_s": float(np.mean([r["off_route_s"] for r in rows])),
        "red_light_violations": int(sum(r["red_light_violations"] for r in rows)),
        "red_light_violation_rate": float(np.mean([r["red_light_violations"] > 0 for r in rows])),
        "ttc_events_per_episode": float(np.mean([r["ttc_events"] for r in rows])),
        "comfort_rate": float(np.mean([r["scores"]["comfort"] for r in rows])),
        "command_following": float(np.mean(commanded)) if commanded else float("nan"),
        "command_episodes": len(commanded),
        "mean_speed_mps": float(np.mean([r["mean_speed_mps"] for r in rows])),
    }
    for name in ("nc", "dac", "ddc", "tlc", "mp", "ep", "ttc", "comfort"):
        out[f"score_{name}"] = float(np.mean([r["scores"][name] for r in rows]))
    return out
