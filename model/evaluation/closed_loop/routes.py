"""Procedural closed-loop routes: a road layout, a start, a goal, a turn, traffic and signals.

``make_route(split, index, seed, duration_s)`` draws one :class:`EpisodeSpec` from
``numpy.random.default_rng([CLOSED_LOOP_SEED, seed, split_seed(split, index), attempt])`` with the
layouts of the procedural benchmark (``model.data.roads``): a straight road, a curve, or a four-way
intersection the route turns left or right at or crosses straight. Roads are 400 m long, so a
route has room for ``duration_s`` of driving. At an intersection the ego starts 20-75 m before the
box and every approach has a signal (``model.data.hard``'s stop lines and columns) whose phase is
green throughout, red then green, or green then yellow then red; cross traffic waits for its
green. Background traffic is the benchmark's (``model.data.scene_builder.populate_traffic``):
leads on the route (cruising, braking, standing), a follower, vehicles and static obstacles in
the other lanes and cross traffic; in the loop it reacts with IDM (``world``).

Everything is in the map frame of the layout. The goal is ``goal_distance_m`` along the route
(what a driver at the cruise speed covers in 80 % of the episode, at most the road left); the
route's command checkpoint (``checkpoint_s``) is the point past its turn that shows the turn was
taken (``None`` on a straight road).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from model.data.agents import IDMParams
from model.data.generate import split_seed
from model.data.geometry import Path
from model.data.hard import intersection_signals, stop_line_arc_length
from model.data.roads import BuiltRoads, Marking, RoadMap, build_intersection, build_straight_or_curve
from model.data.scene_builder import populate_traffic
from model.data.traffic_lights import GREEN, RED, YELLOW, TrafficLights
from model.evaluation.closed_loop.policy import SIM_DT_S
from model.evaluation.ego import EGO_FRONT_M

CLOSED_LOOP_SEED = 24_000  # keeps these draws apart from the open-loop benchmark's
WARMUP_S = 4.0  # the route expert drives the ego this long before t = 0 (its history and frames)
YELLOW_S = 3.0
ALL_RED_S = 1.0
GOAL_FRACTION = 0.8
MAX_ATTEMPTS = 8
LEAD_MIN_HEADWAY_S = 1.5


@dataclass(frozen=True)
class AgentSpec:
    """A background road user: its path, IDM set-up at t = -``WARMUP_S`` and appearance."""

    name: str
    path: str  # "route" or a lane id of ``EpisodeSpec.paths``
    s0: float
    v0: float
    desired_speed: float
    front: float
    rear: float
    behaviour: str  # "idm", "brake" (brake_decel from brake_time_s), "stopped"
    kind: str  # "vehicle" or "static"
    size: tuple[float, float, float]
    color: tuple[int, int, int]
    brake_time_s: float = 0.0
    brake_decel: float = 3.0
    params: IDMParams = field(default_factory=IDMParams)
    resume_s: float | None = (
        None  # "stopped": drives off (IDM) from this time; "brake": after standing this long
    )


@dataclass(frozen=True)
class SignalSpec:
    """Traffic lights in the map frame (states on the episode's 10 Hz timeline from -WARMUP_S) and,
    per path, the stop line's arc length and the light index that controls it."""

    lights: TrafficLights
    stops: dict[str, tuple[float, int]]

    def state(self, light: int, step: int) -> int:
        return int(self.lights.states[light, min(max(step, 0), self.lights.states.shape[1] - 1)])


@dataclass(frozen=True)
class EpisodeSpec:
    """Everything one closed-loop episode needs; a pure function of (split, index, seed, duration)."""

    token: str
    split: str
    index: int
    seed: int
    kind: str  # straight, curve, intersection_left / _right / _straight
    turn: str  # left, right or straight: the route's turn
    road_map: RoadMap
    paths: dict[str, np.ndarray]  # lane centrelines other agents follow; "route" is the route
    agents: tuple[AgentSpec, ...]
    signals: SignalSpec | None
    start_s: float  # route arc length of the ego's rear axle at t = 0
    start_speed: float
    cruise_speed: float
    goal_distance_m: float
    checkpoint_s: float | None
    duration_s: float = 20.0
    camera_height: int = 64
    camera_width: int = 128
    expert_progress_m: float | None = None  # the route expert's progress (filled by closed_loop_routes)

    @property
    def route(self) -> Path:
        return Path(self.road_map.route)

    @property
    def steps(self) -> int:
        """10 Hz steps of the episode (t = 0 .. duration_s)."""
        return int(round(self.duration_s / SIM_DT_S))

    def with_camera(self, height: int, width: int) -> EpisodeSpec:
        return replace(self, camera_height=height, camera_width=width)


def _phases(rng: np.random.Generator, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """States of phase group A (the main road) and B (the cross road) at ``times``."""
    mode = rng.choice(["green", "red_then_green", "green_then_red"], p=[0.4, 0.35, 0.25])
    if mode == "green":
        a = np.full(len(times), GREEN)
        b = np.full(len(times), RED)
    elif mode == "red_then_green":
        t_green = float(rng.uniform(1.0, 9.0))
        a = np.where(times < t_green, RED, GREEN)
        b = np.where(
            times < t_green - ALL_RED_S - YELLOW_S, GREEN, np.where(times < t_green - ALL_RED_S, YELLOW, RED)
        )
    else:
        t_yellow = float(rng.uniform(2.0, 10.0))
        a = np.where(times < t_yellow, GREEN, np.where(times < t_yellow + YELLOW_S, YELLOW, RED))
        b = np.where(times < t_yellow + YELLOW_S + ALL_RED_S, RED, GREEN)
    return a.astype(np.int8), b.astype(np.int8)


def _signals(
    rng: np.random.Generator, built: BuiltRoads, paths: dict[str, Path], steps: int
) -> tuple[SignalSpec, RoadMap]:
    road_map = built.road_map
    box, n_cross = road_map.extra["box"], road_map.extra["n_cross"]
    n_forward = sum(1 for lane in road_map.lanes if lane.lane_id.startswith("main_f"))
    n_backward = sum(1 for lane in road_map.lanes if lane.lane_id.startswith("main_b"))
    width = road_map.lanes[0].width
    signals = intersection_signals(box, n_forward, n_backward, n_cross, width)
    times = -WARMUP_S + SIM_DT_S * np.arange(steps)
    group_a, group_b = _phases(rng, times)
    states = np.stack([group_a if group == "A" else group_b for *_, group in signals])
    lights = TrafficLights(
        ids=tuple(name for name, *_ in signals),
        stop_lines=np.stack([polygon for _, polygon, _, _ in signals]),
        poles=np.array([pole for _, _, pole, _ in signals], dtype=np.float64),
        states=states,
    )
    stops: dict[str, tuple[float, int]] = {}
    for path_id, path in paths.items():
        group = "main_f" if path_id == "route" else path_id.rstrip("0123456789")
        for light, (name, polygon, _, _) in enumerate(signals):
            if name == group:
                s_stop = stop_line_arc_length(path, polygon)
                if s_stop is not None:
                    stops[path_id] = (s_stop, light)
    markings = list(road_map.markings)
    for name, polygon, _, _ in signals:
        if name.endswith("_far"):
            continue
        for frac in (0.2, 0.5, 0.8):  # a thick painted stop line, as on the hard split
            a = polygon[0] + frac * (polygon[1] - polygon[0])
            b = polygon[3] + frac * (polygon[2] - polygon[3])
            markings.append(Marking(np.stack([a, b]), "white", False))
    return SignalSpec(lights, stops), replace(road_map, markings=tuple(markings))


def _rgb(color: np.ndarray) -> tuple[int, int, int]:
    r, g, b = (int(round(c)) for c in np.clip(color, 0, 255))
    return r, g, b


def _agent_specs(
    rng: np.random.Generator,
    built: BuiltRoads,
    route: Path,
    s_init: float,
    v0: float,
    cruise: float,
    signalled: bool,
) -> tuple[AgentSpec, ...]:
    traffic = populate_traffic(rng, built, route, s_init, v0, cruise)
    agents = []
    min_gap = LEAD_MIN_HEADWAY_S * v0 + 5.0
    for path_id, vehicles in traffic.by_path.items():
        shift = 0.0
        for vehicle in sorted(vehicles, key=lambda v: v.s0):
            meta = traffic.meta[vehicle.name]
            if path_id == "route" and vehicle.s0 > s_init:
                # leads start at least LEAD_MIN_HEADWAY_S ahead (the episode does not open braking)
                shift = max(shift, s_init + EGO_FRONT_M + min_gap + vehicle.rear - vehicle.s0)
                vehicle.s0 += shift
            behaviour, desired = vehicle.behaviour, vehicle.desired_speed
            if signalled and path_id.startswith("cross") and behaviour == "stopped":
                behaviour, desired = "idm", float(rng.uniform(7.0, 11.0))  # cross traffic drives on its green
            brake_time, resume = 0.0, None
            if behaviour == "brake":  # brakes to a stop somewhen in the first seconds, waits, drives on
                brake_time = float(vehicle.brake_time_s) + float(rng.uniform(0.0, 6.0))
                resume = float(rng.uniform(2.0, 5.0))
            elif behaviour == "stopped" and path_id == "route" and meta["kind"] == "vehicle":
                resume = float(rng.uniform(2.0, 8.0))  # a car standing in the ego's lane drives off
                desired = float(rng.uniform(6.0, 10.0))
            agents.append(
                AgentSpec(
                    name=vehicle.name,
                    path=path_id,
                    s0=float(vehicle.s0),
                    v0=float(vehicle.v0),
                    desired_speed=float(desired),
                    front=float(vehicle.front),
                    rear=float(vehicle.rear),
                    behaviour=behaviour,
                    kind=meta["kind"],
                    size=(float(meta["size"][0]), float(meta["size"][1]), float(meta["size"][2])),
                    color=_rgb(meta["color"]),
                    brake_time_s=brake_time,
                    brake_decel=float(vehicle.brake_decel),
                    params=vehicle.params,
                    resume_s=resume,
                )
            )
    return tuple(agents)


def _checkpoint(kind: str, route: Path, road_map: RoadMap) -> float | None:
    """Route arc length past the route's turn (the command checkpoint), or None."""
    if kind.startswith("intersection"):
        box = road_map.extra["box"]
        if kind == "intersection_straight":
            s, _ = route.project(np.array([[box[1, 0] + 10.0, route.points[0, 1]]]))
            return float(s[0])
        # the end of the turn: where the route's heading has turned by 80 degrees
        turned = np.abs(route.headings - route.headings[0]) > np.radians(80.0)
        return float(route.s[np.argmax(turned)] + 8.0)
    if kind == "curve":  # 30 degrees into the curve (or its end): the command has said left / right
        bent = np.abs(route.headings - route.headings[0])
        return float(route.s[np.argmax(bent >= min(np.radians(30.0), bent[-1] - 1e-3))] + 10.0)
    return None


def _try_route(
    rng: np.random.Generator, split: str, index: int, seed: int, duration_s: float
) -> EpisodeSpec | None:
    kind = str(rng.choice(["straight", "curve", "intersection"], p=[0.15, 0.25, 0.6]))
    n_forward = int(rng.integers(1, 4))
    n_backward = int(rng.integers(1, 3))
    lane_width = float(rng.uniform(3.3, 3.8))
    if kind == "intersection":
        turn = str(rng.choice(["left", "right", "straight"], p=[0.4, 0.35, 0.25]))
        built = build_intersection(rng, turn, n_forward, n_backward, lane_width)
    else:
        turn = "straight"
        built = build_straight_or_curve(rng, kind, n_forward, n_backward, lane_width)
    route = Path(built.road_map.route)
    paths = {"route": route} | {lane_id: Path(points) for lane_id, points in built.paths.items()}
    cruise = float(rng.uniform(7.0, 12.0))
    start_speed = float(cruise * rng.uniform(0.5, 1.0))
    road_map = built.road_map
    if kind == "intersection":
        box = road_map.extra["box"]
        s_box, _ = route.project(np.array([[box[0, 0], route.points[0, 1]]]))
        start_s = float(s_box[0] - rng.uniform(20.0, 75.0))
    elif kind == "curve":
        s_curve, _ = route.project(np.array([[0.0, route.points[0, 1]]]))
        start_s = float(s_curve[0] - rng.uniform(15.0, 60.0))
    else:
        start_s = float(rng.uniform(60.0, 120.0))
    if kind == "curve" and route.length - start_s < 150.0:
        return None
    s_init = start_s - start_speed * WARMUP_S
    steps = int(round((duration_s + WARMUP_S) / SIM_DT_S)) + 2
    signals = None
    if kind == "intersection":
        signals, road_map = _signals(rng, built, paths, steps)
    agents = _agent_specs(rng, built, route, s_init, start_speed, cruise, signals is not None)
    goal = min(route.length - start_s - 15.0, GOAL_FRACTION * cruise * duration_s)
    checkpoint = _checkpoint(road_map.kind, route, road_map)
    if checkpoint is not None and checkpoint > start_s + goal:
        checkpoint = None  # the turn lies beyond this episode's goal
    return EpisodeSpec(
        token=f"closed-loop-{split}-{index:05d}-s{seed}",
        split=split,
        index=index,
        seed=seed,
        kind=road_map.kind,
        turn=turn if kind == "intersection" else "straight",
        road_map=road_map,
        paths={name: path.points for name, path in paths.items()},
        agents=agents,
        signals=signals,
        start_s=start_s,
        start_speed=start_speed,
        cruise_speed=cruise,
        goal_distance_m=float(goal),
        checkpoint_s=checkpoint,
        duration_s=float(duration_s),
    )


def make_route(split: str, index: int, seed: int = 0, duration_s: float = 20.0) -> EpisodeSpec:
    """Route ``index`` of ``split`` for ``seed``: the same arguments always give the same spec."""
    if duration_s <= 0 or duration_s > 120:
        raise ValueError(f"duration_s must be in (0, 120], got {duration_s}")
    base = split_seed(split, index)
    for attempt in range(MAX_ATTEMPTS):
        rng = np.random.default_rng([CLOSED_LOOP_SEED, seed, base, attempt])
        spec = _try_route(rng, split, index, seed, duration_s)
        if spec is not None:
            return spec
    raise RuntimeError(f"no valid route for {split}[{index}] seed {seed}")


def without_agents(spec: EpisodeSpec, names: set[str]) -> EpisodeSpec:
    """``spec`` with the named agents removed."""
    return replace(spec, agents=tuple(a for a in spec.agents if a.name not in names))
