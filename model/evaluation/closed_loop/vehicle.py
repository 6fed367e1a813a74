"""The ego vehicle: a kinematic bicycle model (rear-axle reference) with actuator limits, at 10 Hz.

State: rear-axle pose (x, y, heading), speed v >= 0 (no reversing), longitudinal acceleration a
and front-wheel steering angle delta. Commands are a desired acceleration and a desired steering
angle; the actuators reach them within their limits: acceleration in [-max_brake, max_accel] with
|da/dt| <= max_jerk, |delta| <= max_steer with |d delta/dt| <= max_steer_rate. Then, over one
step dt, v' = a, heading' = v tan(delta) / L and the rear axle moves along the heading
(midpoint integration). L is nuPlan's Chrysler Pacifica wheelbase, the box the scorer uses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from model.evaluation.closed_loop.policy import SIM_DT_S

PACIFICA_WHEELBASE_M = 3.089  # nuPlan get_pacifica_parameters().wheel_base


@dataclass(frozen=True)
class VehicleLimits:
    """Actuator limits (SI units, radians)."""

    wheelbase: float = PACIFICA_WHEELBASE_M
    max_accel: float = 3.0
    max_brake: float = 7.0
    max_jerk: float = 10.0
    max_steer: float = 0.6
    max_steer_rate: float = 0.7


@dataclass(frozen=True)
class VehicleState:
    """Rear-axle pose, speed, longitudinal acceleration and steering angle."""

    x: float
    y: float
    heading: float
    speed: float
    accel: float = 0.0
    steer: float = 0.0

    @property
    def pose(self) -> np.ndarray:
        return np.array([self.x, self.y, self.heading])

    def curvature(self, limits: VehicleLimits) -> float:
        return math.tan(self.steer) / limits.wheelbase

    def lateral_accel(self, limits: VehicleLimits) -> float:
        return self.speed * self.speed * self.curvature(limits)

    def yaw_rate(self, limits: VehicleLimits) -> float:
        return self.speed * self.curvature(limits)


def step(
    state: VehicleState, accel_cmd: float, steer_cmd: float, limits: VehicleLimits, dt: float = SIM_DT_S
) -> VehicleState:
    """The state ``dt`` later under the commands, each clipped to what the actuators can do."""
    target_a = min(max(accel_cmd, -limits.max_brake), limits.max_accel)
    da = limits.max_jerk * dt
    accel = min(max(target_a, state.accel - da), state.accel + da)
    target_d = min(max(steer_cmd, -limits.max_steer), limits.max_steer)
    dd = limits.max_steer_rate * dt
    steer = min(max(target_d, state.steer - dd), state.steer + dd)
    speed = state.speed + accel * dt
    if speed <= 0.0:  # brakes stop the car and hold it; they do not reverse it
        speed, accel = 0.0, max(accel, 0.0)
    mean_speed = 0.5 * (state.speed + speed)
    yaw_rate = mean_speed * math.tan(steer) / limits.wheelbase
    mid_heading = state.heading + 0.5 * yaw_rate * dt
    return replace(
        state,
        x=state.x + mean_speed * math.cos(mid_heading) * dt,
        y=state.y + mean_speed * math.sin(mid_heading) * dt,
        heading=state.heading + yaw_rate * dt,
        speed=speed,
        accel=accel,
        steer=steer,
    )
