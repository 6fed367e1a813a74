"""One closed-loop episode: the policy plans at 2 Hz, the ego tracks the plan at 10 Hz.

``run_episode(spec, policy)``:

1. warm-up, t = -4 .. 0 s: the route expert drives the ego from its start speed (the ego's
   history, as a log gives it: a planner starts from a state a driver produced, e.g. already
   braking for a slow lead, as in the benchmark's samples) while the world runs, and the camera
   renders the history frames at -1.5, -1.0, -0.5 and 0 s;
2. every tick (0.5 s) the policy gets an ``Observation`` (the latest frame, the four latest
   frames, the ego status with the route's driving command by OpenScene's rule, and for
   privileged policies the world state) and answers an (8, 3) plan;
3. five 10 Hz steps: the tracker turns the active plan into acceleration and steering commands,
   the bicycle model (actuator limits) moves the ego, the world steps reacting to it, and the
   metrics recorder measures the step;
4. the episode ends at ``duration_s``, at the first collision, or when the goal is reached.

Deterministic given the spec and the policy's outputs. With ``realtime_hz`` set, ticks are paced
to the wall clock (tick i is due at start + i / hz); every policy call's wall latency is recorded,
and a reply later than the next tick's due time is a *missed tick*: that tick's motion follows the
previous plan (from the start: no plan, hold speed and steering) and the late plan is used from
the next tick on. Without ``realtime_hz`` the latencies are recorded and nothing is missed.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from model.data.scene_builder import driving_command
from model.evaluation.closed_loop.camera import EgoCamera
from model.evaluation.closed_loop.metrics import EpisodeRecorder, aggregate
from model.evaluation.closed_loop.planners import RouteExpertPolicy
from model.evaluation.closed_loop.policy import SIM_DT_S, STEPS_PER_TICK, TICK_S, DrivingPolicy, Observation
from model.evaluation.closed_loop.routes import WARMUP_S, EpisodeSpec, make_route, without_agents
from model.evaluation.closed_loop.tracker import TrajectoryTracker
from model.evaluation.closed_loop.vehicle import VehicleLimits, VehicleState, step
from model.evaluation.closed_loop.world import World
from model.evaluation.ego import REAR_AXLE_TO_CENTER_M
from model.types import MAX_ACCELERATION_MPS2, EgoStatus, InvalidInputError, validate_trajectory

HISTORY_TICKS = 4
GOAL_MARGIN_M = 0.0


@dataclass
class EpisodeResult:
    """What one episode did: its metrics and driving score, the per-tick latencies, missed ticks."""

    token: str
    policy: str
    metrics: dict
    ticks: int
    steps: int
    end_reason: str  # "duration", "collision", "goal"
    latencies_s: list[float] = field(default_factory=list)
    missed_ticks: int = 0
    missed: list[int] = field(default_factory=list)
    wall_s: float = 0.0
    ego_states: list[list[float]] = field(default_factory=list)  # t, x, y, heading, v per 10 Hz step
    plans: list[list[list[float]]] = field(default_factory=list)  # the active plan per tick (map frame)
    frames: list[np.ndarray] = field(default_factory=list)  # per tick (record=True only)
    agent_states: list[np.ndarray] = field(default_factory=list)  # (A, 3) poses per tick (record)
    light_states: list[list[int]] = field(default_factory=list)  # route signals' states per tick (record)
    tick_poses: list[list[float]] = field(default_factory=list)  # the ego's map pose per tick (record)
    lights: list = field(default_factory=list)  # TrafficLights (one step) per tick, or None (record)

    @property
    def driving_score(self) -> float:
        return float(self.metrics["driving_score"])

    def to_json(self) -> dict:
        """JSON-ready summary (no frames or agent states)."""
        return {
            "token": self.token,
            "policy": self.policy,
            "driving_score": self.driving_score,
            "metrics": self.metrics,
            "ticks": self.ticks,
            "steps": self.steps,
            "end_reason": self.end_reason,
            "latencies_s": self.latencies_s,
            "missed_ticks": self.missed_ticks,
            "missed": self.missed,
            "wall_s": self.wall_s,
        }


def ego_status(state: VehicleState, limits: VehicleLimits, route: np.ndarray) -> EgoStatus:
    """The ego status a planner gets: body-frame velocity and acceleration, the route's command."""
    bound = MAX_ACCELERATION_MPS2 - 1e-6
    return EgoStatus(
        velocity=(state.speed, 0.0),
        acceleration=(
            float(np.clip(state.accel, -bound, bound)),
            float(np.clip(state.lateral_accel(limits), -bound, bound)),
        ),
        driving_command=driving_command(route, np.array([state.x, state.y])),
    )


def _status(state: VehicleState, limits: VehicleLimits, spec: EpisodeSpec) -> EgoStatus:
    return ego_status(state, limits, spec.road_map.route)


def _initial_state(spec: EpisodeSpec, s: float, speed: float, limits: VehicleLimits) -> VehicleState:
    route = spec.route
    x, y, heading = route.poses(s)
    kappa = float(route.curvature_at(s))
    return VehicleState(float(x), float(y), float(heading), speed, 0.0, math.atan(kappa * limits.wheelbase))


def run_episode(
    spec: EpisodeSpec,
    policy: DrivingPolicy,
    *,
    realtime_hz: float | None = None,
    record: bool = False,
    limits: VehicleLimits | None = None,
) -> EpisodeResult:
    """Drive ``spec`` with ``policy`` (see the module docstring)."""
    limits = limits or VehicleLimits()
    started = time.perf_counter()
    world = World(spec)
    needs_camera = bool(getattr(policy, "needs_camera", True)) or record
    privileged = bool(getattr(policy, "privileged", False))
    camera = EgoCamera(spec.road_map, spec.camera_height, spec.camera_width) if needs_camera else None
    blank = np.zeros((spec.camera_height, spec.camera_width, 3), dtype=np.uint8)

    # 1. warm-up: the route expert drives the ego (its history, like a log); the history frames
    warm_steps = int(round(WARMUP_S / SIM_DT_S))
    first_frame = warm_steps - (HISTORY_TICKS - 1) * STEPS_PER_TICK
    history: list[np.ndarray] = []
    state = _initial_state(spec, spec.start_s - spec.start_speed * WARMUP_S, spec.start_speed, limits)
    warm_expert, warm_tracker = RouteExpertPolicy(), TrajectoryTracker(limits)
    warm_expert.reset(spec)
    for k in range(warm_steps + 1):
        if k >= first_frame and (k - first_frame) % STEPS_PER_TICK == 0:
            history.append(camera.render(state.pose, world.tracks(), world.lights_now()) if camera else blank)
        if k == warm_steps:
            break
        now = world.time_s
        if k % STEPS_PER_TICK == 0:
            view = Observation(
                0,
                now,
                blank,
                np.stack([blank] * HISTORY_TICKS),
                _status(state, limits, spec),
                world.view(state),
            )
            warm_tracker.set_plan(warm_expert.plan(view), state, now)
        state = step(state, *warm_tracker.command(state, now), limits)
        world.step(state)

    policy.reset(spec)
    tracker = TrajectoryTracker(limits)
    recorder = EpisodeRecorder(spec, limits)
    result = EpisodeResult(spec.token, policy.name, {}, 0, 0, "duration")
    n_ticks = int(math.ceil(spec.steps / STEPS_PER_TICK))
    start_s = float(spec.route.project(np.array([[state.x, state.y]]))[0][0])
    goal_s = start_s + REAR_AXLE_TO_CENTER_M + spec.goal_distance_m
    wall_start = time.perf_counter()
    pending: np.ndarray | None = None  # a late plan, used from the next tick
    pending_state, pending_time = state, 0.0
    end = None
    for tick in range(n_ticks):
        t = tick * TICK_S
        if pending is not None:
            tracker.set_plan(pending, pending_state, pending_time)
            pending = None
        frames = np.stack(history[-HISTORY_TICKS:])
        observation = Observation(
            tick=tick,
            timestamp_s=t,
            frame=history[-1],
            frames=frames,
            ego_status=_status(state, limits, spec),
            privileged=world.view(state) if privileged else None,
        )
        if realtime_hz is not None:
            due = wall_start + tick / realtime_hz
            wait = due - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        call = time.perf_counter()
        plan = validate_trajectory(policy.plan(observation), f"{policy.name}.plan")
        latency = time.perf_counter() - call
        result.latencies_s.append(latency)
        late = realtime_hz is not None and time.perf_counter() > wall_start + (tick + 1) / realtime_hz
        if late:
            result.missed_ticks += 1
            result.missed.append(tick)
            pending, pending_state, pending_time = plan, state, t
        else:
            tracker.set_plan(plan, state, t)
        if record:
            result.plans.append(_plan_in_map(plan, state).tolist())
            result.agent_states.append(world.poses.copy())
            result.light_states.append(list(world.route_lights()[1]))
            result.frames.append(history[-1])
            result.tick_poses.append(state.pose.tolist())
            result.lights.append(world.lights_now())
        for sub in range(STEPS_PER_TICK):
            now = t + sub * SIM_DT_S
            accel, steer = tracker.command(state, now)
            state = step(state, accel, steer, limits)
            world.step(state)
            stops, lights = world.route_lights()
            collided = recorder.record(
                now + SIM_DT_S,
                state,
                world.poses,
                world.velocities,
                world.sizes,
                world.kinds,
                world.ids,
                dict(zip(stops, lights, strict=True)),
            )
            result.steps += 1
            result.ego_states.append([now + SIM_DT_S, state.x, state.y, state.heading, state.speed])
            if collided:
                end = "collision"
            elif recorder.best_route_s >= goal_s:
                end = "goal"
            if end or result.steps >= spec.steps:
                break
        result.ticks += 1
        if end or result.steps >= spec.steps:
            break
        if camera is not None:
            history.append(camera.render(state.pose, world.tracks(), world.lights_now()))
        else:
            history.append(blank)
        history = history[-HISTORY_TICKS:]
    result.end_reason = end or "duration"
    result.metrics = recorder.metrics()
    result.wall_s = time.perf_counter() - started
    return result


def _plan_in_map(plan: np.ndarray, state: VehicleState) -> np.ndarray:
    c, s = math.cos(state.heading), math.sin(state.heading)
    x = state.x + c * plan[:, 0] - s * plan[:, 1]
    y = state.y + s * plan[:, 0] + c * plan[:, 1]
    return np.stack([x, y, plan[:, 2] + state.heading], -1)


def reference_spec(spec: EpisodeSpec, attempts: int = 4) -> EpisodeSpec:
    """``spec`` with the route expert's progress filled in, and the agents the expert collides with
    removed first (as the open-loop benchmark removes the agents its expert hits)."""
    for _ in range(attempts):
        result = run_episode(spec, RouteExpertPolicy())
        hits = {event["agent"] for event in result.metrics["collision_events"]}
        if not hits:
            break
        spec = without_agents(spec, hits)
    else:
        result = run_episode(spec, RouteExpertPolicy())
    checkpoint = spec.checkpoint_s if result.metrics["command_followed"] else None  # the turn out of reach
    return replace(spec, expert_progress_m=float(result.metrics["progress_m"]), checkpoint_s=checkpoint)


def closed_loop_routes(
    split: str,
    count: int,
    seed: int = 0,
    duration_s: float = 20.0,
    start: int = 0,
    camera_size: tuple[int, int] = (64, 128),
    reference: bool = True,
) -> list[EpisodeSpec]:
    """Routes ``start .. start + count - 1`` of ``split`` for ``seed``, each with the route expert's
    progress (``reference``; it normalises the driving score's progress term)."""
    if count < 0:
        raise InvalidInputError("count", "must be >= 0")
    specs = []
    for index in range(start, start + count):
        spec = make_route(split, index, seed, duration_s).with_camera(*camera_size)
        specs.append(reference_spec(spec) if reference else spec)
    return specs


__all__ = ["EpisodeResult", "aggregate", "closed_loop_routes", "reference_spec", "run_episode"]
