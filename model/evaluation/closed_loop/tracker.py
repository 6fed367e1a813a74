"""Trajectory tracking: pure pursuit for steering and a speed PI controller with feed-forward.

A plan (8 poses at 0.5 .. 4 s in the ego frame at the tick it was made) becomes a time-indexed
reference in the map frame: the ego's pose at the planning tick is prepended at t = 0 and x(t),
y(t) are cubic splines through the nine poses whose derivative at t = 0 is the ego's velocity then
(the interpolation ``model.evaluation.ego.trajectories_to_states`` uses to score plans). Each 10 Hz
step the tracker reads the reference ``preview_s`` ahead of the time elapsed since the plan:

* longitudinal: a = a_ref + k_v (v_ref - v) + k_s (s_ref - s) + integral term, where s is the ego's
  arc length along the reference (so a plan's timing is followed, not only its speeds); a plan that
  stands still (its reference speed near 0 and the ego nearly stopped) is held with the brakes;
* lateral: pure pursuit at a look-ahead of ``lookahead_min_m + lookahead_gain_s * v`` along the
  reference path (extended beyond its end along the plan's last heading), delta = atan(2 L sin(alpha)
  / l_d).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from model.data.geometry import to_local
from model.evaluation.closed_loop.vehicle import VehicleLimits, VehicleState
from model.types import NUM_POSES, POSE_INTERVAL_S, validate_trajectory

REFERENCE_DT_S = 0.05
HOLD_BRAKE_MPS2 = 1.0  # brake command that holds a stopped plan


@dataclass(frozen=True)
class TrackerGains:
    k_speed: float = 1.2
    k_position: float = 0.4
    k_integral: float = 0.1
    preview_s: float = 0.2
    lookahead_min_m: float = 3.0
    lookahead_gain_s: float = 0.6
    stop_speed: float = 0.3  # below this reference speed (and ego speed) the plan means "stand"


class Reference:
    """A plan as a time-indexed path in the map frame (see the module docstring)."""

    def __init__(self, plan: np.ndarray, origin: VehicleState, start_time_s: float) -> None:
        plan = validate_trajectory(plan, "plan")
        c, s = math.cos(origin.heading), math.sin(origin.heading)
        world = np.empty((NUM_POSES + 1, 2))
        world[0] = origin.x, origin.y
        world[1:, 0] = origin.x + c * plan[:, 0] - s * plan[:, 1]
        world[1:, 1] = origin.y + s * plan[:, 0] + c * plan[:, 1]
        knots = np.arange(NUM_POSES + 1) * POSE_INTERVAL_S
        velocity = origin.speed * np.array([c, s])
        self.spline = CubicSpline(knots, world, axis=0, bc_type=((1, velocity), "not-a-knot"))
        self.start_time_s = start_time_s
        self.horizon_s = float(knots[-1])
        t = np.arange(0.0, self.horizon_s + 1e-9, REFERENCE_DT_S)
        points = self.spline(t)
        steps = np.hypot(*np.diff(points, axis=0).T)
        self.times = t
        self.points = points
        self.arc = np.concatenate([[0.0], np.cumsum(steps)])
        # past its end the path goes on along the plan's own final heading (at low speeds the
        # direction between the last poses is mostly noise)
        self.end_heading = origin.heading + float(plan[-1, 2])

    def speed(self, elapsed: float) -> tuple[float, float]:
        """Reference speed and acceleration along the path at ``elapsed`` seconds after the plan."""
        t = min(max(elapsed, 0.0), self.horizon_s)
        velocity, accel = self.spline(t, 1), self.spline(t, 2)
        v = float(np.hypot(*velocity))
        along = float(accel @ velocity / v) if v > 1e-3 else 0.0
        if elapsed > self.horizon_s:  # past the plan: hold its last speed
            along = 0.0
        return v, along

    def arc_at(self, elapsed: float) -> float:
        """Reference arc length at ``elapsed`` (extrapolated at the end speed past the horizon)."""
        if elapsed <= self.horizon_s:
            return float(np.interp(max(elapsed, 0.0), self.times, self.arc))
        return float(self.arc[-1] + (elapsed - self.horizon_s) * self.speed(self.horizon_s)[0])

    def project(self, point: np.ndarray) -> float:
        """Arc length of the reference point nearest ``point`` (2,)."""
        d = np.hypot(*(self.points - point).T)
        return float(self.arc[int(np.argmin(d))])

    def point_at_arc(self, arc: float) -> np.ndarray:
        """The reference point at arc length ``arc`` (straight on past the end)."""
        if arc <= self.arc[-1]:
            return np.array(
                [np.interp(arc, self.arc, self.points[:, 0]), np.interp(arc, self.arc, self.points[:, 1])]
            )
        extra = arc - self.arc[-1]
        return self.points[-1] + extra * np.array([math.cos(self.end_heading), math.sin(self.end_heading)])


class TrajectoryTracker:
    """Turns the active plan into acceleration and steering commands for the bicycle model."""

    def __init__(self, limits: VehicleLimits | None = None, gains: TrackerGains | None = None) -> None:
        self.limits = limits or VehicleLimits()
        self.gains = gains or TrackerGains()
        self.reference: Reference | None = None
        self._integral = 0.0

    def set_plan(self, plan: np.ndarray, state: VehicleState, time_s: float) -> None:
        """Follow ``plan`` (ego frame at ``state``, made at simulated time ``time_s``) from now on."""
        self.reference = Reference(plan, state, time_s)

    def command(self, state: VehicleState, time_s: float) -> tuple[float, float]:
        """(acceleration, steering angle) commands at ``time_s``; with no plan: hold speed and steer."""
        ref = self.reference
        if ref is None:
            return 0.0, 0.0
        g, limits = self.gains, self.limits
        elapsed = time_s - ref.start_time_s
        v_ref, a_ref = ref.speed(elapsed + g.preview_s)
        position = np.array([state.x, state.y])
        s_ego = ref.project(position)
        s_ref = ref.arc_at(elapsed)
        if v_ref < g.stop_speed and state.speed < g.stop_speed + 0.5 and ref.arc[-1] - s_ego < 1.0:
            self._integral = 0.0
            return -HOLD_BRAKE_MPS2, state.steer
        error = v_ref - state.speed
        self._integral = min(max(self._integral + error * 0.1, -5.0), 5.0)
        position_error = min(max(s_ref - s_ego, -5.0), 5.0)
        accel = a_ref + g.k_speed * error + g.k_position * position_error + g.k_integral * self._integral
        lookahead = g.lookahead_min_m + g.lookahead_gain_s * state.speed
        target = ref.point_at_arc(s_ego + lookahead)
        local = to_local(target, state.pose)
        distance = float(np.hypot(*local))
        if distance < 0.5:
            return accel, state.steer
        alpha = math.atan2(local[1], local[0])
        steer = math.atan2(2.0 * limits.wheelbase * math.sin(alpha), distance)
        return accel, steer
