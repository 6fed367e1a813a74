"""Scene-building helpers shared by the procedural splits (``model.data.generate``, ``model.data.hard``).

A procedural scene is built in the same steps whichever split draws it: background traffic is
placed along the road network's paths (:func:`populate_traffic`, collected in a :class:`Traffic`),
every path's vehicles are simulated with IDM (``model.data.agents.simulate_path``), each run is
turned into world poses (:func:`run_to_poses`) and then into the ego frame
(:func:`agent_tracks`), the driving command is read off the route (:func:`driving_command`) and
the PDM-Closed-style reference is the best of IDM proposals on the route
(:func:`reference_proposals`). The split modules decide the layout, the signals and which agents
survive; these helpers are the parts they share.

Every helper draws from the ``numpy.random.Generator`` it is given, in a fixed order, so the
samples of a split are a pure function of their seeds: reordering draws here changes every sample
(``tests/data/test_default_splits_pinned.py`` pins them).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from model.data.agents import DT_S, AgentTracks, IDMParams, PathRun, Vehicle, simulate_path
from model.data.geometry import Path, poses_to_local, rotation, to_local
from model.data.roads import BuiltRoads
from model.evaluation.pdm import EGO_FRONT_M, EGO_REAR_M
from model.types import NUM_POSES, POSE_INTERVAL_S

COMMAND_LOOKAHEAD_M = 20.0
COMMAND_LATERAL_M = 2.0
REFERENCE_SPEED_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)
WARMUP_S = 4.0  # the ego's lane is simulated this long before the timeline starts (no start-up transient)
STEPS_PER_POSE = int(round(POSE_INTERVAL_S / DT_S))  # 10 Hz simulation steps between trajectory poses


def driving_command(route: np.ndarray, position: np.ndarray) -> str:
    """OpenScene's driving command from a route centreline (P, 2) and the ego position (2,).

    The target is ``COMMAND_LOOKAHEAD_M`` ahead along the route, seen from the centreline's pose
    nearest the ego: ``"left"`` at y >= ``COMMAND_LATERAL_M``, ``"right"`` at y <= -that, else
    ``"straight"``; a route shorter than 1 m gives ``"unknown"``.
    """
    path = Path(route)
    if path.length < 1.0:
        return "unknown"
    s, _ = path.project(position[None])
    here = path.poses(s)[0]
    target = path.poses(s + COMMAND_LOOKAHEAD_M)[0]
    lateral = to_local(target[:2], here)[1]
    if lateral >= COMMAND_LATERAL_M:
        return "left"
    if lateral <= -COMMAND_LATERAL_M:
        return "right"
    return "straight"


CAR_COLORS = np.array(
    [
        [200, 30, 35],
        [30, 60, 160],
        [230, 230, 230],
        [25, 25, 28],
        [150, 150, 155],
        [20, 120, 70],
        [210, 170, 30],
        [120, 40, 110],
        [90, 60, 40],
        [60, 150, 200],
    ],
    dtype=np.float64,
)


class Traffic:
    """Background vehicles collected per path before simulation.

    ``by_path`` maps a path id (``"route"`` or a lane id of ``BuiltRoads.paths``) to the vehicles
    that drive it; ``meta`` maps a vehicle name to its path, kind (``"vehicle"`` / ``"static"``),
    size (length, width, height) and colour.
    """

    def __init__(self) -> None:
        self.by_path: dict[str, list[Vehicle]] = {}
        self.meta: dict[str, dict] = {}

    def add(self, path_id: str, vehicle: Vehicle, kind: str, size: ArrayLike, color: np.ndarray) -> None:
        """Put ``vehicle`` on path ``path_id``."""
        self.by_path.setdefault(path_id, []).append(vehicle)
        self.meta[vehicle.name] = {
            "path": path_id,
            "kind": kind,
            "size": np.asarray(size, float),
            "color": color,
        }

    def free(self, path_id: str, s: float, length: float, margin: float = 6.0) -> bool:
        """Whether a vehicle of ``length`` centred at arc length ``s`` keeps ``margin`` metres from
        every vehicle already on ``path_id``."""
        for other in self.by_path.get(path_id, []):
            other_length = other.front + other.rear
            if abs(other.s0 - s) < (length + other_length) / 2 + margin:
                return False
        return True


def vehicle_size(rng: np.random.Generator) -> np.ndarray:
    """(length, width, height) in metres: a truck or bus one time in ten, else a car."""
    if rng.random() < 0.1:
        return np.array([rng.uniform(7.5, 10.0), rng.uniform(2.4, 2.6), rng.uniform(2.8, 3.4)])
    return np.array([rng.uniform(4.2, 5.2), rng.uniform(1.75, 2.05), rng.uniform(1.45, 1.9)])


def vehicle_color(rng: np.random.Generator) -> np.ndarray:
    """An RGB body colour: one of ``CAR_COLORS`` with a little noise."""
    base = CAR_COLORS[rng.integers(len(CAR_COLORS))]
    return np.clip(base + rng.normal(0, 8, 3), 0, 255)


def populate_traffic(
    rng: np.random.Generator, built: BuiltRoads, route: Path, s_ego0: float, v_ego0: float, cruise: float
) -> Traffic:
    """Draw the background traffic of a layout around an ego at arc length ``s_ego0`` of ``route``.

    Lead vehicles in the ego lane (cruising, braking to a stop or standing; they drive the route, so
    they turn where the ego turns), a follower behind the ego, vehicles and static obstacles
    (barriers, parked cars) in the other lanes of the main road and, at an intersection, vehicles
    waiting on the cross road. ``v_ego0`` is the ego's speed then, ``cruise`` its desired speed.
    """
    traffic = Traffic()
    road_map = built.road_map
    ego_point = route.poses(s_ego0)[None, :2]
    counter = iter(range(1000))

    def name() -> str:
        return f"agent_{next(counter)}"

    # Lead vehicles in the ego lane (on the route path: they turn where the ego turns).
    if rng.random() < 0.7:
        size = vehicle_size(rng)
        gap = rng.uniform(max(6.0, 1.2 * v_ego0), 45.0)
        s0 = s_ego0 + EGO_FRONT_M + gap + size[0] / 2
        mode = rng.choice(["cruise", "brake", "stopped"], p=[0.45, 0.35, 0.2])
        speed = 0.0 if mode == "stopped" else rng.uniform(0.3, 1.0) * max(cruise, 4.0)
        vehicle = Vehicle(
            name(),
            s0,
            speed,
            desired_speed=max(speed, 2.0) if mode != "stopped" else 0.0,
            front=size[0] / 2,
            rear=size[0] / 2,
            behaviour="stopped" if mode == "stopped" else ("brake" if mode == "brake" else "idm"),
            brake_time_s=rng.uniform(-1.5, 2.5),
            brake_decel=rng.uniform(1.5, 3.5),
        )
        traffic.add("route", vehicle, "vehicle", size, vehicle_color(rng))
        if rng.random() < 0.4:
            size2 = vehicle_size(rng)
            s2 = s0 + size[0] / 2 + rng.uniform(8.0, 30.0) + size2[0] / 2
            speed2 = 0.0 if mode == "stopped" else speed * rng.uniform(0.8, 1.1)
            traffic.add(
                "route",
                Vehicle(
                    name(),
                    s2,
                    speed2,
                    max(speed2, 2.0),
                    size2[0] / 2,
                    size2[0] / 2,
                    behaviour="stopped" if mode == "stopped" else "idm",
                ),
                "vehicle",
                size2,
                vehicle_color(rng),
            )
    # A follower behind the ego.
    if rng.random() < 0.5:
        size = vehicle_size(rng)
        s0 = s_ego0 - EGO_REAR_M - rng.uniform(5.0, 20.0) - size[0] / 2
        speed = max(0.0, v_ego0 + rng.uniform(-1.0, 3.0))
        traffic.add(
            "route",
            Vehicle(name(), s0, speed, cruise + rng.uniform(0.0, 3.0), size[0] / 2, size[0] / 2),
            "vehicle",
            size,
            vehicle_color(rng),
        )
    # Other lanes of the main road.
    for lane in road_map.lanes:
        lane_id = lane.lane_id
        if lane_id == built.ego_lane or lane.on_route or not lane_id.startswith("main"):
            continue
        path = Path(built.paths[lane_id])
        s_here, _ = path.project(ego_point)
        oncoming = "_b" in lane_id
        for _ in range(int(rng.integers(0, 3))):
            size = vehicle_size(rng)
            s0 = s_here[0] - rng.uniform(10.0, 130.0) if oncoming else s_here[0] + rng.uniform(-35.0, 60.0)
            if not traffic.free(lane_id, s0, size[0]) or abs(s0 - s_here[0]) < 8.0:
                continue
            speed = rng.uniform(3.0, 15.0)
            traffic.add(
                lane_id,
                Vehicle(name(), s0, speed, speed + rng.uniform(0.0, 2.0), size[0] / 2, size[0] / 2),
                "vehicle",
                size,
                vehicle_color(rng),
            )
        # Static obstacles: a barrier or a parked car ahead in this lane.
        if rng.random() < 0.2:
            s0 = s_here[0] + (-1 if oncoming else 1) * rng.uniform(15.0, 70.0)
            if rng.random() < 0.5:
                size = np.array([0.6, rng.uniform(1.5, min(3.0, lane.width)), 1.0])
                kind, color = "static", np.array([235.0, 120.0, 30.0])
            else:
                size = vehicle_size(rng)
                kind, color = "vehicle", vehicle_color(rng)
            if traffic.free(lane_id, s0, size[0], margin=10.0):
                traffic.add(
                    lane_id,
                    Vehicle(name(), s0, 0.0, 0.0, size[0] / 2, size[0] / 2, behaviour="stopped"),
                    kind,
                    size,
                    color,
                )
    # Cross traffic waiting at the intersection.
    if road_map.kind.startswith("intersection"):
        box = road_map.extra["box"]
        for lane in road_map.lanes:
            if not lane.lane_id.startswith("cross") or rng.random() < 0.5:
                continue
            path = Path(built.paths[lane.lane_id])
            entry = path.project(
                np.array([[lane.centerline[0, 0], box[0, 1] if "_f" in lane.lane_id else box[2, 1]]])
            )[0][0]
            size = vehicle_size(rng)
            s0 = entry - 9.0 - size[0] / 2 - rng.uniform(0.0, 3.0)
            traffic.add(
                lane.lane_id,
                Vehicle(name(), s0, 0.0, 0.0, size[0] / 2, size[0] / 2, behaviour="stopped"),
                "vehicle",
                size,
                vehicle_color(rng),
            )
    return traffic


def run_to_poses(path: Path, run: PathRun) -> tuple[np.ndarray, np.ndarray]:
    """A simulated run along ``path`` as world poses (T, 3) and velocities (T, 2)."""
    poses = path.poses(run.s)
    velocity = run.v[:, None] * np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], -1)
    return poses, velocity


def agent_tracks(
    traffic: Traffic,
    paths: dict[str, Path],
    runs: dict[str, PathRun],
    origin: np.ndarray,
    window: slice | np.ndarray = slice(None),
) -> AgentTracks:
    """Every background vehicle's run over the timeline ``window``, in the ego frame at ``origin``."""
    names = list(traffic.meta)
    if not names:
        return AgentTracks.empty()
    tracks = [run_to_poses(paths[traffic.meta[n]["path"]], runs[n]) for n in names]
    poses = poses_to_local(np.stack([t[0][window] for t in tracks]), origin)
    velocities = np.einsum("ij,atj->ati", rotation(-origin[2]), np.stack([t[1][window] for t in tracks]))
    return AgentTracks(
        ids=tuple(names),
        kinds=tuple(traffic.meta[n]["kind"] for n in names),
        poses=poses,
        velocities=velocities,
        sizes=np.stack([traffic.meta[n]["size"] for n in names]),
        colors=np.stack([traffic.meta[n]["color"] for n in names]).astype(np.uint8),
    )


def reference_proposals(
    route: Path,
    s_t0: float,
    v_t0: float,
    a_t0: float,
    cruise: float,
    leaders: list[tuple[np.ndarray, float]],
    ego_params: IDMParams,
) -> np.ndarray:
    """(F, 8, 3) PDM-Closed-style proposals in the frame of the route pose at ``s_t0``.

    One proposal per ``REFERENCE_SPEED_FRACTIONS`` entry: the ego driven along ``route`` by IDM at
    that fraction of ``cruise`` from its state at t = 0 (``s_t0``, ``v_t0``, ``a_t0``), behind the
    ``leaders`` (each an arc-length track from t = 0 on and its half length), sampled at the 8 pose
    times.
    """
    steps = NUM_POSES * STEPS_PER_POSE + 1
    origin = route.poses(s_t0)
    proposals = []
    for fraction in REFERENCE_SPEED_FRACTIONS:
        vehicles = [
            Vehicle(f"lead{i}", float(s[0]), 0.0, 0.0, half, half, behaviour="scripted", scripted_s=s)
            for i, (s, half) in enumerate(leaders)
        ]
        vehicles.append(
            Vehicle("ego", s_t0, v_t0, fraction * cruise, EGO_FRONT_M, EGO_REAR_M, params=ego_params, a0=a_t0)
        )
        runs = simulate_path(route, vehicles, steps, start_time_s=0.0)
        poses = route.poses(runs["ego"].s[STEPS_PER_POSE::STEPS_PER_POSE])
        proposals.append(poses_to_local(poses, origin))
    return np.stack(proposals)


__all__ = [
    "CAR_COLORS",
    "COMMAND_LATERAL_M",
    "COMMAND_LOOKAHEAD_M",
    "REFERENCE_SPEED_FRACTIONS",
    "WARMUP_S",
    "Traffic",
    "agent_tracks",
    "driving_command",
    "populate_traffic",
    "reference_proposals",
    "run_to_poses",
    "vehicle_color",
    "vehicle_size",
]
