"""The world around the ego: reactive IDM traffic and traffic lights, stepped at 10 Hz with the ego.

Background vehicles follow their path (a lane centreline, or the ego's route for the leads and the
follower) with the benchmark's IDM and jerk limit (``model.data.agents``; NAVSIM v2's reactive
policy, ``model.evaluation.reactive``), taking as leader the nearest of: the vehicle ahead on the
same path, the stop line of their path's signal while it is not green and they can still stop at
``STOP_DECEL`` (then they hold until green), and the ego whenever its box centre is within
``EGO_IN_LANE_M`` of their path and ahead of them. Vehicles that brake in the scenario do so from
their brake time; standing vehicles and static objects stay put. Lights follow their phase plan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from model.data.agents import AgentTracks, IDMParams
from model.data.geometry import Path
from model.data.traffic_lights import GREEN, TrafficLights
from model.evaluation.closed_loop.policy import SIM_DT_S, WorldView
from model.evaluation.closed_loop.routes import WARMUP_S, EpisodeSpec
from model.evaluation.closed_loop.vehicle import VehicleState
from model.evaluation.ego import EGO_LENGTH_M, REAR_AXLE_TO_CENTER_M
from model.evaluation.reactive import EGO_IN_LANE_M

STOP_DECEL = 3.0


def idm_accel(params: IDMParams, v: float, a_prev: float, desired: float, gap: float, lead_v: float) -> float:
    """IDM acceleration with the benchmark's jerk limit (``model.data.agents.simulate_path``)."""
    desired = max(desired, 0.1)
    target = params.max_accel * (1.0 - (max(v, 0.0) / desired) ** params.exponent)
    if math.isfinite(gap):
        s_star = params.min_gap + max(
            0.0,
            v * params.time_headway
            + v * (v - lead_v) / (2.0 * math.sqrt(params.max_accel * params.comfort_decel)),
        )
        target -= params.max_accel * (s_star / max(gap, 0.1)) ** 2
    target = min(max(target, -params.max_decel), params.max_accel)
    step = params.max_jerk * SIM_DT_S
    accel = min(max(target, a_prev - step), a_prev + step)
    return 0.0 if v <= 0.0 and accel < 0.0 else accel


@dataclass
class _Agent:
    index: int
    path: Path
    path_id: str
    s: float
    v: float
    a: float
    holding: bool = False
    standing_since: float | None = None
    resumed: bool = False


class World:
    """Background traffic and signals of one episode (``step`` advances them by ``SIM_DT_S``)."""

    def __init__(self, spec: EpisodeSpec) -> None:
        self.spec = spec
        self.paths = {name: Path(points) for name, points in spec.paths.items()}
        self.route = self.paths["route"]
        self.specs = spec.agents
        self.agents = [
            _Agent(i, self.paths[a.path], a.path, a.s0, a.v0, 0.0) for i, a in enumerate(spec.agents)
        ]
        self.step_index = 0  # steps since t = -WARMUP_S
        self.sizes = np.array([a.size for a in spec.agents], dtype=np.float64).reshape(-1, 3)
        self.colors = np.array([a.color for a in spec.agents], dtype=np.uint8).reshape(-1, 3)
        self.ids = tuple(a.name for a in spec.agents)
        self.kinds = tuple(a.kind for a in spec.agents)
        self._by_path: dict[str, list[int]] = {}
        for i, a in enumerate(spec.agents):
            self._by_path.setdefault(a.path, []).append(i)
        self._curvature = {name: path.max_curvature_ahead(35.0) for name, path in self.paths.items()}
        self.poses, self.velocities = self._poses()

    @property
    def time_s(self) -> float:
        return -WARMUP_S + self.step_index * SIM_DT_S

    def light_state(self, light: int) -> int:
        assert self.spec.signals is not None
        return self.spec.signals.state(light, self.step_index)

    def _poses(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.agents:
            return np.zeros((0, 3)), np.zeros((0, 2))
        poses = np.stack([a.path.poses(a.s) for a in self.agents])
        speed = np.array([a.v for a in self.agents])
        velocities = speed[:, None] * np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], -1)
        return poses, velocities

    def step(self, ego: VehicleState) -> None:
        """Advance every agent by one step, reacting to the ego's state ``ego`` (at the current time)."""
        centre = np.array([ego.x, ego.y]) + REAR_AXLE_TO_CENTER_M * np.array(
            [math.cos(ego.heading), math.sin(ego.heading)]
        )
        ego_on: dict[str, float] = {}
        for path_id, members in self._by_path.items():
            if all(self.specs[i].behaviour == "stopped" and self.specs[i].resume_s is None for i in members):
                continue
            s, lateral = self.paths[path_id].project(centre[None])
            if abs(lateral[0]) < EGO_IN_LANE_M:
                ego_on[path_id] = float(s[0])
        signals = self.spec.signals
        t = self.time_s
        new_a = []
        for agent in self.agents:
            spec = self.specs[agent.index]
            if spec.behaviour == "stopped" and not (spec.resume_s is not None and t >= spec.resume_s):
                new_a.append(0.0)
                continue
            braking = spec.behaviour == "brake" and t >= spec.brake_time_s and not agent.resumed
            if braking and agent.v <= 0.0 and spec.resume_s is not None:
                agent.standing_since = t if agent.standing_since is None else agent.standing_since
                if t - agent.standing_since >= spec.resume_s:
                    agent.resumed, braking = True, False
            front = agent.s + spec.front
            gap, lead_v = math.inf, 0.0
            for j in self._by_path[agent.path_id]:
                other = self.agents[j]
                if other is agent or other.s <= agent.s:
                    continue
                g = other.s - self.specs[j].rear - front
                if g < gap:
                    gap, lead_v = g, other.v
            if signals is not None and agent.path_id in signals.stops:
                stop_s, light = signals.stops[agent.path_id]
                if self.light_state(light) == GREEN:
                    agent.holding = False
                elif not agent.holding and front < stop_s:
                    agent.holding = stop_s - front > agent.v**2 / (2 * STOP_DECEL)
                if agent.holding and stop_s - front < gap and front < stop_s + 0.5:
                    gap, lead_v = stop_s - front, 0.0
            if agent.path_id in ego_on and ego_on[agent.path_id] > agent.s:
                g = ego_on[agent.path_id] - EGO_LENGTH_M / 2 - front
                if g < gap:
                    gap, lead_v = g, ego.speed
            if braking:
                accel = -spec.brake_decel if agent.v > 0 else 0.0
            else:
                desired = spec.desired_speed
                kappa = float(np.interp(agent.s, agent.path.s, self._curvature[agent.path_id]))
                if kappa > 1e-4:
                    desired = min(desired, math.sqrt(spec.params.max_lateral_accel / kappa))
                accel = idm_accel(spec.params, agent.v, agent.a, desired, gap, lead_v)
            new_a.append(accel)
        for agent, accel in zip(self.agents, new_a, strict=True):
            agent.a = accel
            new_v = max(0.0, agent.v + accel * SIM_DT_S)
            agent.s += 0.5 * (agent.v + new_v) * SIM_DT_S
            agent.v = new_v
        self.step_index += 1
        self.poses, self.velocities = self._poses()

    # ---------------------------------------------------------------- views of the current state
    def tracks(self) -> AgentTracks:
        """The agents now as a one-step ``AgentTracks`` (what the renderer draws)."""
        count = len(self.agents)
        if count == 0:
            return AgentTracks.empty(1)
        return AgentTracks(
            ids=self.ids,
            kinds=self.kinds,
            poses=self.poses[:, None, :].copy(),
            velocities=self.velocities[:, None, :].copy(),
            sizes=self.sizes,
            colors=self.colors,
        )

    def lights_now(self) -> TrafficLights | None:
        """The signals with their current state only (one step), or None without signals."""
        signals = self.spec.signals
        if signals is None:
            return None
        lights = signals.lights
        k = min(self.step_index, lights.states.shape[1] - 1)
        return TrafficLights(lights.ids, lights.stop_lines, lights.poles, lights.states[:, k : k + 1])

    def route_lights(self) -> tuple[tuple[float, ...], tuple[int, ...]]:
        """Stop-line arc lengths on the route and their current states."""
        signals = self.spec.signals
        if signals is None or "route" not in signals.stops:
            return (), ()
        stop_s, light = signals.stops["route"]
        return (stop_s,), (self.light_state(light),)

    def view(self, ego: VehicleState) -> WorldView:
        """The privileged :class:`WorldView` of the current state."""
        stops, states = self.route_lights()
        return WorldView(
            time_s=self.time_s,
            ego=ego.pose,
            ego_speed=ego.speed,
            ego_acceleration=ego.accel,
            route=self.route,
            road_map=self.spec.road_map,
            agent_ids=self.ids,
            agent_kinds=self.kinds,
            agent_poses=self.poses.copy(),
            agent_velocities=self.velocities.copy(),
            agent_sizes=self.sizes,
            route_stop_s=stops,
            route_light_state=states,
            cruise_speed=self.spec.cruise_speed,
        )
