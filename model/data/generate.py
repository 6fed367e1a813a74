"""Deterministic procedural samples: scene layout, traffic, IDM expert, PDM-Closed-style reference.

``make_sample(split, index)`` draws everything from ``numpy.random.default_rng([seed, attempt])``
with ``seed = split_seed(split, index)``; train / val / test use disjoint seed ranges. A scene is
a straight road, a curve (clothoids into an arc) or a four-way intersection (left, right or
straight through), with 1-3 lanes each way. Traffic: a lead vehicle in the ego lane (cruising,
braking to a stop, or standing), a follower behind the ego, vehicles in adjacent lanes, oncoming
vehicles, vehicles waiting on the cross road, and static obstacles (barriers, parked cars). The
expert drives the route with IDM (curve speed limit, jerk limit); the follower reacts to it (as in a
log); everyone else ignores the ego. Agents that the expert would collide with or get a TTC
violation from (e.g. oncoming traffic across a left turn) are removed, and a layout whose expert
leaves the drivable area is redrawn, so the expert is near-perfect by construction.

The driving command follows OpenScene's rule (target 20 m ahead along the route centreline in the
frame of the centreline's nearest pose: y >= 2 m left, y <= -2 m right, else straight). The steps
this split shares with the hard split (traffic, simulation runs, agent tracks, command, reference)
are the public helpers of ``model.data.scene_builder``.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from model.data.agents import (
    DT_S,
    T0_INDEX,
    TIMELINE_START_S,
    TIMELINE_STEPS,
    IDMParams,
    PathRun,
    Vehicle,
    simulate_path,
    time_index,
)
from model.data.camera import SceneCamera
from model.data.geometry import (
    Path,
    box_corners,
    convex_overlap,
    poses_to_local,
)
from model.data.hard import make_hard_sample
from model.data.roads import BuiltRoads, build_intersection, build_straight_or_curve
from model.data.sample import POSE_TIMES_S, DrivingSample
from model.data.scene_builder import (
    WARMUP_S,
    agent_tracks,
    driving_command,
    populate_traffic,
    reference_proposals,
    run_to_poses,
)
from model.evaluation.pdm import (
    EGO_FRONT_M,
    EGO_LENGTH_M,
    EGO_REAR_M,
    EGO_WIDTH_M,
    REAR_AXLE_TO_CENTER_M,
    PDMScorer,
    ScorerContext,
)
from model.types import EgoStatus

SPLITS = ("train", "val", "test")
SPLIT_SEED_BASE = {"train": 0, "val": 10_000_000, "test": 20_000_000, "hard": 30_000_000}
SPLIT_CAPACITY = 10_000_000  # indices per split
MAX_ATTEMPTS = 8


def split_seed(split: str, index: int) -> int:
    """The generator seed of sample ``index`` of ``split``."""
    if split not in SPLIT_SEED_BASE:
        raise ValueError(f"unknown split {split!r}; expected one of {list(SPLITS)}")
    if not 0 <= index < SPLIT_CAPACITY:
        raise ValueError(f"index must be in [0, {SPLIT_CAPACITY}), got {index}")
    return SPLIT_SEED_BASE[split] + int(index)


def _ego_placement(rng: np.random.Generator, built: BuiltRoads, route: Path) -> float:
    """Arc length of the ego on the route at t = 0, near the layout's feature."""
    kind = built.road_map.kind
    if kind == "straight":
        s_origin, _ = route.project(np.array([[0.0, 0.0]]))
        return float(s_origin[0] + rng.uniform(-20.0, 20.0))
    if kind == "curve":
        s_origin, _ = route.project(np.array([[0.0, 0.0]]))
        return float(s_origin[0] + rng.uniform(-45.0, 25.0))
    box = built.road_map.extra["box"]
    s_box, _ = route.project(np.array([[box[0, 0], route.points[0, 1]]]))
    if kind == "intersection_straight":
        return float(s_box[0] - rng.uniform(-8.0, 40.0))
    return float(s_box[0] - rng.uniform(-8.0, 16.0))


def _try_generate(rng: np.random.Generator, split: str, index: int, seed: int) -> DrivingSample | None:
    kind = rng.choice(["straight", "curve", "intersection"], p=[0.25, 0.3, 0.45])
    n_forward = int(rng.integers(1, 4))
    n_backward = int(rng.integers(1, 3))
    lane_width = float(rng.uniform(3.3, 3.8))
    if kind == "intersection":
        turn = str(rng.choice(["left", "right", "straight"], p=[0.4, 0.35, 0.25]))
        built = build_intersection(rng, turn, n_forward, n_backward, lane_width)
    else:
        built = build_straight_or_curve(rng, str(kind), n_forward, n_backward, lane_width)
    route = Path(built.road_map.route)
    paths = {"route": route} | {lane_id: Path(points) for lane_id, points in built.paths.items()}

    cruise = float(rng.uniform(7.0, 15.0))
    v_t0_guess = 0.0 if rng.random() < 0.08 else float(cruise * rng.uniform(0.5, 1.05))
    s_t0_guess = _ego_placement(rng, built, route)
    s_init = s_t0_guess - v_t0_guess * (-TIMELINE_START_S)
    ego_params = IDMParams(
        max_accel=float(rng.uniform(1.2, 1.8)), max_decel=3.2, max_jerk=3.0, max_lateral_accel=2.5
    )
    traffic = populate_traffic(rng, built, route, s_init, v_t0_guess, cruise)
    ego = Vehicle("ego", s_init, v_t0_guess, cruise, EGO_FRONT_M, EGO_REAR_M, params=ego_params)
    traffic.by_path.setdefault("route", []).append(ego)

    runs: dict[str, PathRun] = {}
    for path_id, vehicles in traffic.by_path.items():
        if path_id != "route":
            runs |= simulate_path(paths[path_id], vehicles, TIMELINE_STEPS)
            continue
        # The ego's lane settles for a few seconds first, so t = 0 shows no start-up transient.
        for vehicle in vehicles:
            vehicle.s0 -= vehicle.v0 * WARMUP_S
        warm = int(round(WARMUP_S / DT_S))
        settled = simulate_path(route, vehicles, TIMELINE_STEPS + warm, TIMELINE_START_S - WARMUP_S)
        runs |= {name: PathRun(r.s[warm:], r.v[warm:], r.a[warm:]) for name, r in settled.items()}

    # Ego log and the t = 0 frame.
    ego_global, _ = run_to_poses(route, runs["ego"])
    origin = ego_global[T0_INDEX].copy()
    ego_poses = poses_to_local(ego_global, origin)
    road_map = built.road_map.transformed(origin)

    names = list(traffic.meta)
    agents = agent_tracks(traffic, paths, runs, origin)

    # Ego status at t = 0 (ego frame): speed along the heading, lateral acceleration v^2 kappa.
    run = runs["ego"]
    v0, a0 = float(run.v[T0_INDEX]), float(run.a[T0_INDEX])
    kappa = float(route.curvature_at(run.s[T0_INDEX]))
    command = driving_command(road_map.route, np.zeros(2))
    status = EgoStatus(velocity=(v0, 0.0), acceleration=(a0, v0 * v0 * kappa), driving_command=command)
    expert = ego_poses[[time_index(t) for t in POSE_TIMES_S]]

    # Remove agents that overlap the logged ego in the history, or that the expert hits / gets TTC from.
    keep = np.ones(len(agents), dtype=bool)
    if len(agents):
        hist = slice(0, T0_INDEX + 1)
        ego_hist = ego_poses[hist]
        centre = ego_hist[:, :2] + REAR_AXLE_TO_CENTER_M * np.stack(
            [np.cos(ego_hist[:, 2]), np.sin(ego_hist[:, 2])], -1
        )
        ego_box = box_corners(centre, ego_hist[:, 2], EGO_LENGTH_M + 1.0, EGO_WIDTH_M + 0.6)
        agent_box = box_corners(
            agents.poses[:, hist, :2],
            agents.poses[:, hist, 2],
            agents.sizes[:, None, 0],
            agents.sizes[:, None, 1],
        )
        keep &= ~convex_overlap(ego_box[None], agent_box).any(axis=1)
    scorer = PDMScorer()
    for _ in range(4):
        current = agents.subset(keep)
        context = ScorerContext(
            road_map, current, np.asarray(status.velocity), np.asarray(status.acceleration)
        )
        result = scorer.score(expert, context)
        if result.dac[0] < 1.0:
            return None
        offenders = result.offending_agents[0]
        if not offenders:
            break
        kept_index = np.flatnonzero(keep)
        keep[kept_index[sorted(offenders)]] = False
    else:
        return None
    agents = agents.subset(keep)

    # PDM-Closed-style reference with the remaining route agents as leaders.
    leaders = [
        (runs[n].s[T0_INDEX:], traffic.meta[n]["size"][0] / 2)
        for n, k in zip(names, keep, strict=True)
        if k and traffic.meta[n]["path"] == "route" and runs[n].s[T0_INDEX] > run.s[T0_INDEX]
    ]
    proposals = reference_proposals(route, float(run.s[T0_INDEX]), v0, a0, cruise, leaders, ego_params)
    context = ScorerContext(road_map, agents, np.asarray(status.velocity), np.asarray(status.acceleration))
    ref_scores = scorer.score(proposals, context, joint=True)
    best = int(np.lexsort((ref_scores.progress, ref_scores.pdms))[-1])

    return DrivingSample(
        token=f"{split}-{index:07d}",
        split=split,
        index=index,
        seed=seed,
        kind=road_map.kind,
        road_map=road_map,
        agents=agents,
        ego_poses=ego_poses,
        ego_status=status,
        expert_trajectory=expert,
        camera=SceneCamera(road_map, agents, ego_poses),
        reference_trajectory=proposals[best],
        reference_progress=float(ref_scores.masked_progress[best]),
    )


def make_sample(split: str, index: int) -> DrivingSample:
    """Sample ``index`` of ``split``; the same arguments always give the same sample.

    ``"hard"`` is the NAVSIM-v2-style split of ``model.data.hard`` (signals, reactive traffic,
    two-stage follow-ups); train / val / test are generated here.
    """
    if split == "hard":
        return make_hard_sample(index)
    seed = split_seed(split, index)
    for attempt in range(MAX_ATTEMPTS):
        rng = np.random.default_rng([seed, attempt])
        sample = _try_generate(rng, split, index, seed)
        if sample is not None:
            return sample
    raise RuntimeError(f"could not generate a valid scene for {split}[{index}] in {MAX_ATTEMPTS} attempts")


def iter_split(split: str, count: int, start: int = 0) -> Iterator[DrivingSample]:
    """Samples ``start .. start + count - 1`` of ``split``."""
    for index in range(start, start + count):
        yield make_sample(split, index)


class ProceduralDataset:
    """Random access to one split: ``dataset[i]`` is ``make_sample(split, i)`` (generated on demand)."""

    def __init__(self, split: str, size: int) -> None:
        split_seed(split, max(size - 1, 0))
        self.split = split
        self.size = size

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, index: int) -> DrivingSample:
        if not 0 <= index < self.size:
            raise IndexError(index)
        return make_sample(self.split, index)
