"""Reactive background traffic (NAVSIM v2's reactive IDM policy) for the hard split.

Instead of replaying their log, vehicles that drive (IDM or braking in the log) start from their
logged state at t = 0 and follow IDM along their lane, with as leaders: the vehicle ahead on the same
lane (its reactive position), virtual obstacles of that lane (a red signal's stop line), and the ego's
SIMULATED box whenever it is on their lane (centre within ``EGO_IN_LANE_M`` of the lane centreline)
and ahead of them. Parked and waiting vehicles and static objects keep their log. One simulation per
proposal, vectorised over proposals; the lane positions of the ego are found once per batch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from model.data.agents import DT_S, T0_INDEX, IDMParams
from model.data.geometry import Path
from model.evaluation.ego import EGO_LENGTH_M, STATE_VX, STATE_VY, ego_boxes

EGO_IN_LANE_M = 2.0  # lateral distance of the ego centre from a lane centreline to count as in it
EGO_HALF_LENGTH_M = EGO_LENGTH_M / 2


@dataclass(frozen=True)
class ReactiveAgent:
    """One vehicle's lane and IDM set-up; ``log_s`` (T,) is its logged arc length on the timeline."""

    index: int  # row in the sample's AgentTracks
    lane: str
    log_s: np.ndarray
    v0: float
    a0: float
    desired_speed: float
    front: float
    rear: float
    behaviour: str  # "idm" / "brake" react; "stopped" replays
    brake_time_s: float = 0.0
    brake_decel: float = 3.0
    params: IDMParams = field(default_factory=IDMParams)


@dataclass(frozen=True)
class ReactiveTraffic:
    """Lanes (centrelines in the sample frame), agents on them and per-lane virtual obstacles.

    ``obstacles[lane]``: (K, T) arc lengths on the timeline of stop lines etc. (inf when absent).
    """

    lanes: dict[str, np.ndarray]
    agents: tuple[ReactiveAgent, ...]
    obstacles: dict[str, np.ndarray] = field(default_factory=dict)

    def simulate(self, ego_states: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """Agents' (N, A, H, 3) poses (box centre, heading) and (N, A, H, 2) velocities from t = 0."""
        n, n_time = ego_states.shape[:2]
        count = len(self.agents)
        _, centers = ego_boxes(ego_states)
        # the ego beyond the scored horizon: its last state held
        centers = np.concatenate([centers, np.repeat(centers[:, -1:], horizon - n_time, 1)], 1)
        paths = {lane: Path(points) for lane, points in self.lanes.items()}
        ego_s, ego_in = {}, {}
        driving_lanes = {a.lane for a in self.agents if a.behaviour in ("idm", "brake")}
        for lane, path in paths.items():
            if lane not in driving_lanes:
                continue
            s, lateral = _locate(path, centers.reshape(-1, 2))
            ego_s[lane] = s.reshape(n, horizon)
            ego_in[lane] = (np.abs(lateral) < EGO_IN_LANE_M).reshape(n, horizon)
        s = np.zeros((n, count, horizon))
        v = np.zeros((n, count, horizon))
        cur_s = np.array([[a.log_s[T0_INDEX] for a in self.agents]] * n, dtype=np.float64)
        cur_v = np.array([[a.v0 for a in self.agents]] * n, dtype=np.float64)
        cur_a = np.array([[a.a0 for a in self.agents]] * n, dtype=np.float64)
        same_lane = np.array([[a.lane == b.lane and a is not b for b in self.agents] for a in self.agents])
        rears = np.array([a.rear for a in self.agents])
        for k in range(horizon):
            t = k * DT_S
            for i, agent in enumerate(self.agents):
                if agent.behaviour not in ("idm", "brake"):
                    cur_s[:, i] = agent.log_s[min(T0_INDEX + k, len(agent.log_s) - 1)]
                    cur_v[:, i] = 0.0
            s[:, :, k], v[:, :, k] = cur_s, cur_v
            for i, agent in enumerate(self.agents):
                if agent.behaviour not in ("idm", "brake"):
                    continue
                front_of = cur_s[:, i] + agent.front
                gap = np.full(n, np.inf)
                lead_v = np.zeros(n)
                mates = np.flatnonzero(same_lane[i])
                if len(mates):
                    ahead = cur_s[:, mates] > cur_s[:, i : i + 1]
                    gaps = np.where(ahead, cur_s[:, mates] - rears[mates] - front_of[:, None], np.inf)
                    j = np.argmin(gaps, axis=1)
                    gap = gaps[np.arange(n), j]
                    lead_v = cur_v[np.arange(n), mates[j]]
                for obstacle in self.obstacles.get(agent.lane, ()):
                    o = obstacle[min(T0_INDEX + k, len(obstacle) - 1)]
                    if np.isfinite(o):
                        og = np.where(o > cur_s[:, i] + agent.front - 0.5, o - front_of, np.inf)
                        closer = og < gap
                        gap, lead_v = np.where(closer, og, gap), np.where(closer, 0.0, lead_v)
                es = ego_s[agent.lane][:, k]
                eg = np.where(
                    ego_in[agent.lane][:, k] & (es > cur_s[:, i]), es - EGO_HALF_LENGTH_M - front_of, np.inf
                )
                ego_speed = np.hypot(*ego_states[:, min(k, n_time - 1), [STATE_VX, STATE_VY]].T)
                closer = eg < gap
                gap, lead_v = np.where(closer, eg, gap), np.where(closer, ego_speed, lead_v)
                cur_a[:, i] = _idm(agent, cur_v[:, i], cur_a[:, i], gap, lead_v, t)
            for i, agent in enumerate(self.agents):
                if agent.behaviour in ("idm", "brake"):
                    new_v = np.maximum(0.0, cur_v[:, i] + cur_a[:, i] * DT_S)
                    cur_s[:, i] += 0.5 * (cur_v[:, i] + new_v) * DT_S
                    cur_v[:, i] = new_v
        poses = np.zeros((n, count, horizon, 3))
        velocities = np.zeros((n, count, horizon, 2))
        for i, agent in enumerate(self.agents):
            pose = paths[agent.lane].poses(s[:, i])
            poses[:, i] = pose
            velocities[:, i] = v[:, i, :, None] * np.stack([np.cos(pose[..., 2]), np.sin(pose[..., 2])], -1)
        return poses, velocities


def _idm(agent: ReactiveAgent, v, a_prev, gap, lead_v, t_s: float) -> np.ndarray:
    """IDM acceleration with the jerk limit of ``model.data.agents.simulate_path`` (vectorised)."""
    p = agent.params
    if agent.behaviour == "brake" and t_s >= agent.brake_time_s:
        free = np.where(v > 0, -agent.brake_decel, 0.0)
    else:
        free = p.max_accel * (1.0 - (np.maximum(v, 0.0) / max(agent.desired_speed, 0.1)) ** p.exponent)
    s_star = p.min_gap + np.maximum(
        0.0, v * p.time_headway + v * (v - lead_v) / (2.0 * math.sqrt(p.max_accel * p.comfort_decel))
    )
    interaction = np.where(np.isfinite(gap), p.max_accel * (s_star / np.maximum(gap, 0.1)) ** 2, 0.0)
    target = np.clip(free - interaction, -p.max_decel, p.max_accel)
    step = p.max_jerk * DT_S
    accel = np.clip(target, a_prev - step, a_prev + step)
    return np.where((v <= 0.0) & (accel < 0.0), 0.0, accel)


def _locate(path: Path, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc length and signed lateral offset of points on ``path`` (nearest of the two segments at the
    nearest vertex)."""
    tree = cKDTree(path.points)
    _, nearest = tree.query(points)
    best_s, best_d, best_l = np.zeros(len(points)), np.full(len(points), np.inf), np.zeros(len(points))
    for offset in (-1, 0):
        start = np.clip(nearest + offset, 0, len(path.points) - 2)
        a, seg = path.points[start], path.points[start + 1] - path.points[start]
        length2 = np.maximum((seg**2).sum(-1), 1e-12)
        rel = points - a
        u = np.clip((rel * seg).sum(-1) / length2, 0.0, 1.0)
        d = np.hypot(*(rel - u[:, None] * seg).T)
        cross = seg[:, 0] * rel[:, 1] - seg[:, 1] * rel[:, 0]
        better = d < best_d
        best_d = np.where(better, d, best_d)
        best_s = np.where(better, path.s[start] + u * np.sqrt(length2), best_s)
        best_l = np.where(better, np.sign(cross) * d, best_l)
    return best_s, best_l
