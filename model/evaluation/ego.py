"""Ego geometry and kinematics shared by the PDM scorer and reactive traffic (a leaf module).

* the ego box: nuPlan's Chrysler Pacifica (``get_pacifica_parameters``), poses are rear-axle poses;
* the state layout (N, T, 7): x, y, heading, vx, vy, ax, ay, velocities and accelerations in the
  body frame (x longitudinal, y lateral), as NAVSIM's ``StateIndex`` minus steering and yaw terms;
* ``trajectories_to_states``: 8 poses -> 41 states at 10 Hz (how is in the function's docstring);
* ``poses_to_states``: a 10 Hz pose log -> states by finite differences;
* ``ego_boxes``: box corners and centres of rear-axle states;
* ``yaw_derivatives``: yaw rate and yaw acceleration of a state sequence, for the quantities NAVSIM
  reads from its states' angular velocity and angular acceleration.

Nothing here imports from ``model.evaluation``, so ``pdm`` and ``reactive`` both import it at the top.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline

from model.data.agents import DT_S
from model.data.geometry import box_corners
from model.types import NUM_POSES, POSE_INTERVAL_S

# nuPlan's get_pacifica_parameters()
EGO_LENGTH_M = 5.176
EGO_WIDTH_M = 2.297
REAR_AXLE_TO_CENTER_M = 1.461
EGO_FRONT_M = REAR_AXLE_TO_CENTER_M + EGO_LENGTH_M / 2  # rear axle to front bumper
EGO_REAR_M = EGO_LENGTH_M / 2 - REAR_AXLE_TO_CENTER_M

NUM_STATES = NUM_POSES * int(round(POSE_INTERVAL_S / DT_S)) + 1  # 41

STATE_X, STATE_Y, STATE_HEADING, STATE_VX, STATE_VY, STATE_AX, STATE_AY = range(7)


def trajectories_to_states(
    trajectories: np.ndarray, velocity: np.ndarray, acceleration: np.ndarray | None = None
) -> np.ndarray:
    """(N, 8, 3) plans -> (N, 41, 7) states [x, y, heading, vx, vy, ax, ay] at 10 Hz.

    NAVSIM tracks an interpolated plan with an LQR controller and a kinematic bicycle model; we have
    no tracker. The current pose (0, 0, 0) is prepended to the 8 poses at t = 0, 0.5 .. 4 s; x(t)
    and y(t) are cubic splines whose derivative at t = 0 is clamped to the ego's current velocity
    (not-a-knot at 4 s, so constant-acceleration plans are reproduced exactly); the heading is a
    not-a-knot cubic spline of the (unwrapped) pose headings. Velocity and acceleration are the
    spline's first and second derivatives rotated into the body frame. ``acceleration`` is accepted
    for interface symmetry (a cubic spline can clamp only one derivative at t = 0).
    """
    del acceleration
    trajectories = np.asarray(trajectories, dtype=np.float64)
    n = trajectories.shape[0]
    knots_t = np.arange(NUM_POSES + 1) * POSE_INTERVAL_S
    poses = np.concatenate([np.zeros((n, 1, 3)), trajectories], axis=1)  # (N, 9, 3)
    headings = np.unwrap(poses[..., 2], axis=1)
    t = np.arange(NUM_STATES) * DT_S
    start_velocity = np.broadcast_to(np.asarray(velocity, dtype=np.float64), (n, 2))
    xy = np.moveaxis(poses[..., :2], 1, 0)  # (9, N, 2)
    spline = CubicSpline(knots_t, xy, axis=0, bc_type=((1, start_velocity), "not-a-knot"))
    position = np.moveaxis(spline(t), 0, 1)
    vel = np.moveaxis(spline(t, 1), 0, 1)
    acc = np.moveaxis(spline(t, 2), 0, 1)
    heading = CubicSpline(knots_t, headings.T, axis=0)(t).T
    c, s = np.cos(heading), np.sin(heading)
    states = np.empty((n, NUM_STATES, 7))
    states[..., STATE_X] = position[..., 0]
    states[..., STATE_Y] = position[..., 1]
    states[..., STATE_HEADING] = heading
    states[..., STATE_VX] = c * vel[..., 0] + s * vel[..., 1]
    states[..., STATE_VY] = -s * vel[..., 0] + c * vel[..., 1]
    states[..., STATE_AX] = c * acc[..., 0] + s * acc[..., 1]
    states[..., STATE_AY] = -s * acc[..., 0] + c * acc[..., 1]
    return states


def poses_to_states(poses: np.ndarray) -> np.ndarray:
    """(T, 3) rear-axle poses at 10 Hz (a log) -> (T, 7) states, derivatives by finite differences."""
    poses = np.asarray(poses, dtype=np.float64)
    heading = np.unwrap(poses[:, 2])
    vel = np.gradient(poses[:, :2], DT_S, axis=0, edge_order=2)
    acc = np.gradient(vel, DT_S, axis=0, edge_order=2)
    c, s = np.cos(heading), np.sin(heading)
    states = np.empty((len(poses), 7))
    states[:, STATE_X], states[:, STATE_Y], states[:, STATE_HEADING] = poses[:, 0], poses[:, 1], heading
    states[:, STATE_VX] = c * vel[:, 0] + s * vel[:, 1]
    states[:, STATE_VY] = -s * vel[:, 0] + c * vel[:, 1]
    states[:, STATE_AX] = c * acc[:, 0] + s * acc[:, 1]
    states[:, STATE_AY] = -s * acc[:, 0] + c * acc[:, 1]
    return states


def ego_boxes(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Corners (..., 4, 2: FL, RL, RR, FR) and centres (..., 2) of the ego box for rear-axle states."""
    heading = states[..., STATE_HEADING]
    center = states[..., :2] + REAR_AXLE_TO_CENTER_M * np.stack([np.cos(heading), np.sin(heading)], -1)
    return box_corners(center, heading, EGO_LENGTH_M, EGO_WIDTH_M), center


def yaw_derivatives(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Yaw rate and yaw acceleration (..., T) of (..., T, 7) states at 10 Hz.

    NAVSIM's states carry angular velocity and acceleration (from the log, or from its bicycle
    model); ours do not, so they are the heading's first and second finite differences (second
    order, ``np.gradient``), exact for headings that are quadratic in time.
    """
    heading = np.unwrap(states[..., STATE_HEADING], axis=-1)
    if heading.shape[-1] < 3:
        zeros = np.zeros_like(heading)
        return zeros, zeros
    rate = np.gradient(heading, DT_S, axis=-1, edge_order=2)
    return rate, np.gradient(rate, DT_S, axis=-1, edge_order=2)
