"""In-process driving policies: constant velocity, the route expert, PDM-Closed, WorldDrive.

* ``constant-velocity``: NAVSIM's ConstantVelocityAgent, the current speed straight ahead;
* ``expert``: the privileged route-following expert, IDM along the route centreline at the
  route's cruise speed (slowing ahead of curves at a comfortable rate, jerk limit) behind the
  nearest obstacle on the route corridor: agents in it (moving at their speed along the route),
  agents whose constant-velocity forecast crosses it within ``YIELD_HORIZON_S`` (held where they
  cross) and a red or yellow route signal it can still stop for (held until green). It plays the
  procedural benchmark's expert (there is no log to replay in a closed loop) and its progress
  normalises everyone's;
* ``pdm-closed``: the PDM-Closed-style privileged reference of the open-loop benchmark: the same
  IDM proposals at ``REFERENCE_SPEED_FRACTIONS`` of the cruise speed, PDM-scored
  (``model.evaluation.pdm``, joint EP) against constant-velocity forecasts of the agents, the best
  by PDMS then progress;
* ``worlddrive`` / ``worlddrive-rewarder``: a checkpoint's planner alone (its top-1 by the planner
  score, ``k = 1``) or the rewarder's choice among its top K (``k = config.topk``, what ``/plan``
  serves), from the four latest frames and the ego status.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from model.data.agents import T0_INDEX, TIMELINE_STEPS, AgentTracks, IDMParams
from model.data.geometry import Path, poses_to_local, wrap_angle
from model.data.scene_builder import REFERENCE_SPEED_FRACTIONS
from model.data.traffic_lights import GREEN
from model.evaluation.closed_loop.policy import POLICY_NAMES, Observation, WorldView
from model.evaluation.closed_loop.routes import EpisodeSpec
from model.evaluation.closed_loop.world import idm_accel
from model.evaluation.ego import EGO_FRONT_M, EGO_WIDTH_M
from model.evaluation.pdm import PDMScorer, ScorerContext
from model.types import NUM_POSES, POSE_INTERVAL_S
from model.worlddrive import WorldDrive

PLAN_TIMES_S = POSE_INTERVAL_S * np.arange(1, NUM_POSES + 1)
SIM_STEPS = NUM_POSES * 5 + 1  # 10 Hz over the 4 s horizon
EXPERT_IDM = IDMParams(max_accel=1.5, max_decel=4.0, max_jerk=3.0, max_lateral_accel=2.5)
CORRIDOR_MARGIN_M = 0.5
YIELD_HORIZON_S = 3.0
STOP_DECEL = 3.0
CURVE_PREVIEW_M = 60.0
CURVE_DECEL = 1.2


class ConstantVelocityPolicy:
    """The current speed, straight ahead (NAVSIM's ConstantVelocityAgent)."""

    name = "constant-velocity"
    needs_camera = False
    privileged = False

    def reset(self, episode: EpisodeSpec) -> None:
        pass

    def plan(self, observation: Observation) -> np.ndarray:
        vx, vy = observation.ego_status.velocity
        return np.stack([vx * PLAN_TIMES_S, vy * PLAN_TIMES_S, np.zeros(NUM_POSES)], -1)

    def close(self) -> None:
        pass


class _RouteIDM:
    """IDM along the route behind the corridor's obstacles (shared by the expert and PDM-Closed)."""

    needs_camera = False
    privileged = True

    def __init__(self) -> None:
        self._holding = False
        self._limits: tuple[Path, np.ndarray] | None = None

    def reset(self, episode: EpisodeSpec) -> None:
        self._holding = False
        self._limits = None

    def _curve_limit(self, route: Path) -> np.ndarray:
        """Per route vertex: the speed it may be passed at (lateral acceleration bound), cached."""
        if self._limits is None or self._limits[0] is not route:
            kappa = np.maximum(np.abs(route.curvature), 1e-6)
            self._limits = (route, np.sqrt(EXPERT_IDM.max_lateral_accel / kappa))
        return self._limits[1]

    def close(self) -> None:
        pass

    def _obstacle(self, view: WorldView, s_ego: float) -> np.ndarray:
        """(SIM_STEPS,) arc length of the nearest obstacle's rear on the route over the horizon."""
        route = view.route
        t = np.arange(SIM_STEPS) * 0.1
        nearest = np.full(SIM_STEPS, 1e5 + 30.0 * t)
        if len(view.agent_ids):
            s, lateral = route.project(view.agent_poses[:, :2])
            route_heading = route.poses(s)[:, 2]
            delta = wrap_angle(view.agent_poses[:, 2] - route_heading)
            length, width = view.agent_sizes[:, 0], view.agent_sizes[:, 1]
            along = np.abs(np.cos(delta)) * length / 2 + np.abs(np.sin(delta)) * width / 2
            across = np.abs(np.sin(delta)) * length / 2 + np.abs(np.cos(delta)) * width / 2
            inside = np.abs(lateral) < across + EGO_WIDTH_M / 2 + CORRIDOR_MARGIN_M
            speed = np.hypot(view.agent_velocities[:, 0], view.agent_velocities[:, 1])
            along_speed = np.clip(speed * np.cos(delta), 0.0, None)
            for j in np.flatnonzero(inside & (s > s_ego)):
                nearest = np.minimum(nearest, s[j] - along[j] + along_speed[j] * t)
            crossing = ~inside & (speed > 0.5) & (np.abs(np.cos(delta)) < math.cos(math.radians(30)))
            for j in np.flatnonzero(crossing):
                for horizon in np.arange(0.5, YIELD_HORIZON_S + 1e-9, 0.5):
                    future = view.agent_poses[j, :2] + view.agent_velocities[j] * horizon
                    fs, fl = route.project(future[None])
                    if abs(fl[0]) < across[j] + EGO_WIDTH_M / 2 + CORRIDOR_MARGIN_M and fs[0] > s_ego:
                        nearest = np.minimum(nearest, fs[0] - along[j])
                        break
        front = s_ego + EGO_FRONT_M
        for stop_s, state in zip(view.route_stop_s, view.route_light_state, strict=True):
            if state == GREEN or front > stop_s + 0.5:
                if state == GREEN:
                    self._holding = False
                continue
            if not self._holding:
                self._holding = stop_s - front > view.ego_speed**2 / (2 * STOP_DECEL)
            if self._holding:
                nearest = np.minimum(nearest, stop_s)
        return nearest

    def proposals(self, view: WorldView, fractions: tuple[float, ...]) -> np.ndarray:
        """(F, 8, 3) ego-frame plans: IDM along the route at each fraction of the cruise speed."""
        route: Path = view.route
        s_ego = float(route.project(view.ego[None, :2])[0][0])
        obstacle = self._obstacle(view, s_ego)
        limit = self._curve_limit(route)
        plans = []
        for fraction in fractions:
            run_s = rollout(
                route,
                limit,
                s_ego,
                view.ego_speed,
                float(np.clip(view.ego_acceleration, -EXPERT_IDM.max_decel, EXPERT_IDM.max_accel)),
                max(fraction * view.cruise_speed, 0.5),
                obstacle,
            )
            poses = route.poses(run_s[5::5])
            plans.append(poses_to_local(poses, view.ego))
        return np.stack(plans)


def rollout(
    route: Path,
    curve_limit: np.ndarray,
    s0: float,
    v0: float,
    a0: float,
    cruise: float,
    obstacle: np.ndarray,
) -> np.ndarray:
    """(SIM_STEPS,) rear-axle arc lengths of IDM along ``route`` behind ``obstacle`` (arc lengths).

    The desired speed at s anticipates curves: min(cruise, sqrt(v_c(s')^2 + 2 b (s' - s))) over the
    next ``CURVE_PREVIEW_M``, v_c the vertex's curve limit and b = ``CURVE_DECEL`` (so the expert
    slows before a turn at a comfortable rate instead of braking when the turn comes into view).
    """
    spacing = max(route.length / max(len(route.s) - 1, 1), 1e-3)
    window = int(np.ceil(CURVE_PREVIEW_M / spacing))
    offsets = np.arange(window) * spacing
    s, v, a = s0, max(v0, 0.0), a0
    out = np.empty(SIM_STEPS)
    for k in range(SIM_STEPS):
        out[k] = s
        start = int(np.clip(np.searchsorted(route.s, s), 0, len(route.s) - 1))
        ahead = curve_limit[start : start + window]
        desired = min(cruise, float(np.min(np.sqrt(ahead**2 + 2 * CURVE_DECEL * offsets[: len(ahead)]))))
        gap = float(obstacle[k]) - (s + EGO_FRONT_M)
        lead_v = (
            (float(obstacle[min(k + 1, SIM_STEPS - 1)]) - float(obstacle[k])) / 0.1
            if k + 1 < SIM_STEPS
            else 0.0
        )
        a = idm_accel(EXPERT_IDM, v, a, desired, gap if gap < 1e4 else math.inf, max(lead_v, 0.0))
        new_v = max(0.0, v + a * 0.1)
        s += 0.5 * (v + new_v) * 0.1
        v = new_v
    return out


class RouteExpertPolicy(_RouteIDM):
    """The privileged route-following expert (see the module docstring)."""

    name = "expert"

    def plan(self, observation: Observation) -> np.ndarray:
        if observation.privileged is None:
            raise ValueError("the expert needs the privileged world view")
        return self.proposals(observation.privileged, (1.0,))[0]


class PDMClosedPolicy(_RouteIDM):
    """The PDM-Closed-style reference: IDM proposals at several speeds, PDM-scored."""

    name = "pdm-closed"

    def __init__(self) -> None:
        super().__init__()
        self.scorer = PDMScorer()

    def plan(self, observation: Observation) -> np.ndarray:
        view = observation.privileged
        if view is None:
            raise ValueError("pdm-closed needs the privileged world view")
        proposals = self.proposals(view, REFERENCE_SPEED_FRACTIONS)
        context = ScorerContext(
            road_map=view.road_map.transformed(view.ego),
            agents=forecast_tracks(view),
            ego_velocity=np.array([view.ego_speed, 0.0]),
            ego_acceleration=np.array([view.ego_acceleration, 0.0]),
        )
        result = self.scorer.score(proposals, context, joint=True)
        return proposals[int(np.lexsort((result.progress, result.pdms))[-1])]


def forecast_tracks(view: WorldView) -> AgentTracks:
    """The agents on the scorer's 10 Hz timeline in the ego frame: constant-velocity forecasts
    from now (t = 0 at ``T0_INDEX``), held at the current pose for the past steps."""
    count = len(view.agent_ids)
    if count == 0:
        return AgentTracks.empty()
    t = np.clip(np.arange(TIMELINE_STEPS) - T0_INDEX, 0, None) * 0.1
    xy = view.agent_poses[:, None, :2] + view.agent_velocities[:, None, :] * t[None, :, None]
    heading = np.repeat(view.agent_poses[:, None, 2:3], TIMELINE_STEPS, axis=1)
    poses = poses_to_local(np.concatenate([xy, heading], -1), view.ego)
    c, s = math.cos(view.ego[2]), math.sin(view.ego[2])
    local_v = np.stack(
        [
            c * view.agent_velocities[:, 0] + s * view.agent_velocities[:, 1],
            -s * view.agent_velocities[:, 0] + c * view.agent_velocities[:, 1],
        ],
        -1,
    )
    return AgentTracks(
        ids=view.agent_ids,
        kinds=view.agent_kinds,
        poses=poses,
        velocities=np.repeat(local_v[:, None], TIMELINE_STEPS, axis=1),
        sizes=view.agent_sizes,
        colors=np.zeros((count, 3), dtype=np.uint8),
    )


class WorldDrivePolicy:
    """A WorldDrive checkpoint: the planner alone (``k = 1``) or the rewarder over its top K."""

    needs_camera = True
    privileged = False

    def __init__(self, model, rewarder: bool, name: str | None = None) -> None:
        self.model = model
        self.model.eval()
        self.k = int(model.config.topk) if rewarder else 1
        self.name = name or ("worlddrive-rewarder" if rewarder else "worlddrive")

    def reset(self, episode: EpisodeSpec) -> None:
        pass

    def plan(self, observation: Observation) -> np.ndarray:
        frames = self.model.prepare_frames(list(observation.frames), self.model.planner_image_size)
        ego = torch.from_numpy(observation.ego_status.to_vector()[None])
        output = self.model.plan(frames[None], ego, k=self.k)
        return output.selected_trajectories[0].double().numpy()

    def close(self) -> None:
        pass


def make_policy(name: str, checkpoint: str | None = None, model=None):
    """The policy called ``name`` (one of ``POLICY_NAMES``); WorldDrive ones load ``checkpoint``."""
    if name == "constant-velocity":
        return ConstantVelocityPolicy()
    if name == "expert":
        return RouteExpertPolicy()
    if name == "pdm-closed":
        return PDMClosedPolicy()
    if name in ("worlddrive", "worlddrive-rewarder"):
        if model is None:
            if checkpoint is None:
                raise ValueError(f"{name} needs a checkpoint")
            model = WorldDrive.from_pretrained(checkpoint)
        return WorldDrivePolicy(model, rewarder=name == "worlddrive-rewarder")
    raise ValueError(f"unknown planner {name!r}; expected one of {list(POLICY_NAMES)}")
