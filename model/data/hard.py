"""The hard split: signalised intersections, oncoming lanes, reactive traffic, two-stage scenes.

NAVSIM v2's navhard counterpart on the procedural benchmark, behind its own split name (``"hard"``,
seeds from ``HARD_SEED_BASE``) so the default train / val / test samples are untouched. Every scene
is a four-way intersection (left, right or straight through, 1-3 lanes and 1-2 oncoming lanes)
with a signal per approach (``TrafficLights``: stop lines painted across the lanes and signal columns
with a lit lamp that the camera sees; near- and far-side columns for the ego's approach). Phases:
the ego's approach (and the oncoming one) is either red until ``t_green`` and green after, or green
throughout; the cross road is the complement, with 3 s of yellow before it turns red. Vehicles stop
for a non-green signal when they still can (an IDM obstacle at the stop line), cross traffic drives
on its green, and the expert stops for red. Samples carry ``ReactiveTraffic`` (for scoring with
``REACTIVE_EPDMS_CONFIG``) and, for NAVSIM's two-stage pseudo-simulation, follow-up scenes that start
at 4 s near the expert's endpoint (offsets ``STAGE_TWO_OFFSETS_M``), with the world simulated on,
and their previous frame: the same scene 0.5 s earlier (``DrivingSample.previous_frame``, scored as
a scene of its own) with follow-ups at 3.5 s paired with the 4 s ones. A follow-up pair whose ego
would start overlapping an agent is not generated.
"""

from __future__ import annotations

from dataclasses import replace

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
from model.data.geometry import Path, box_corners, convex_overlap, poses_to_global, poses_to_local, rotation
from model.data.roads import Marking, build_intersection
from model.data.sample import POSE_TIMES_S, PREVIOUS_FRAME_S, DrivingSample
from model.data.scene_builder import (
    WARMUP_S,
    agent_tracks,
    driving_command,
    populate_traffic,
    reference_proposals,
    run_to_poses,
)
from model.data.traffic_lights import GREEN, RED, YELLOW, TrafficLights
from model.evaluation.pdm import (
    EGO_FRONT_M,
    EGO_LENGTH_M,
    EGO_REAR_M,
    EGO_WIDTH_M,
    EPDMS_CONFIG,
    REAR_AXLE_TO_CENTER_M,
    PDMScorer,
    ScorerContext,
)
from model.evaluation.reactive import ReactiveAgent, ReactiveTraffic
from model.types import EgoStatus

HARD_SPLIT = "hard"
HARD_SEED_BASE = 30_000_000
MAX_ATTEMPTS = 12
STAGE_TWO_START_S = 4.0
STAGE_TWO_OFFSETS_M = ((0.0, 0.0), (0.0, 1.0), (0.0, -1.0), (3.0, 0.0), (-3.0, 0.0))  # (along, left)
LONG_END_S = STAGE_TWO_START_S + 5.0  # the world is simulated to the follow-ups' timeline end
LONG_STEPS = int(round((LONG_END_S - TIMELINE_START_S) / DT_S)) + 1
STAGE_TWO_OFFSET_STEPS = int(round(STAGE_TWO_START_S / DT_S))
PREVIOUS_FRAME_STEPS = int(round(PREVIOUS_FRAME_S / DT_S))  # the previous frame is 0.5 s earlier
STOP_LINE_GAP_M = 1.5  # stop line this far before the intersection box
STOP_LINE_DEPTH_M = 0.5
YELLOW_S = 3.0
STOP_DECEL = 3.0  # a vehicle stops for a non-green signal if it can at this deceleration


def intersection_signals(box: np.ndarray, n_forward: int, n_backward: int, n_cross: int, w: float):
    """Stop-line polygons, pole poses and phase group ("A" main road, "B" cross road) per signal."""
    half_x, y_low, y_high = box[1, 0], box[0, 1], box[2, 1]
    g, d = STOP_LINE_GAP_M, STOP_LINE_DEPTH_M

    def rect(x0, x1, y0, y1):
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])

    main_f = rect(-half_x - g - d, -half_x - g, y_low, 0.0)
    main_b = rect(half_x + g, half_x + g + d, 0.0, y_high)
    cross_f = rect(0.0, n_cross * w, y_low - g - d, y_low - g)
    cross_b = rect(-n_cross * w, 0.0, y_high + g, y_high + g + d)
    return (
        ("main_f", main_f, (-half_x - g, y_low - 1.2, 0.0), "A"),
        ("main_f_far", main_f, (half_x + 3.0, y_low - 1.2, 0.0), "A"),
        ("main_b", main_b, (half_x + g, y_high + 1.2, np.pi), "A"),
        ("cross_f", cross_f, (n_cross * w + 1.2, y_low - g, np.pi / 2), "B"),
        ("cross_b", cross_b, (-n_cross * w - 1.2, y_high + g, -np.pi / 2), "B"),
    )


def _phases(rng: np.random.Generator, times: np.ndarray) -> dict[str, np.ndarray]:
    """Signal states of the two phase groups at ``times``: A red then green (or green), B opposite."""
    if rng.random() < 0.6:
        t_green = float(rng.uniform(0.5, 8.0))
        a = np.where(times < t_green, RED, GREEN)
        b = np.where(times < t_green - YELLOW_S, GREEN, np.where(times < t_green, YELLOW, RED))
    else:
        a = np.full(len(times), GREEN)
        b = np.full(len(times), RED)
    return {"A": a.astype(np.int8), "B": b.astype(np.int8)}


def stop_line_arc_length(path: Path, polygon: np.ndarray) -> float | None:
    """Arc length on ``path`` where it enters the stop-line polygon (None if it never does)."""
    s, lateral = path.project(polygon.mean(0)[None])
    if abs(lateral[0]) > 6.0 or s[0] <= 0.5 or s[0] >= path.length - 0.5:
        return None
    return float(s[0] - STOP_LINE_DEPTH_M / 2)


def _simulate_signalled(
    path: Path, vehicles: list[Vehicle], steps: int, start_s: float, stop_s: float | None, state: np.ndarray
) -> dict[str, PathRun]:
    """Vehicles of one lane, front to back, each following the one ahead and stopping for a
    non-green signal at ``stop_s`` when it still can at ``STOP_DECEL`` (else it goes through)."""
    runs: dict[str, PathRun] = {}
    leader: tuple[np.ndarray, float] | None = None
    far = 1e5 + np.arange(steps) * 30.0
    for vehicle in sorted(vehicles, key=lambda v: -v.s0):
        if vehicle.behaviour in ("stopped", "scripted"):
            run = simulate_path(path, [vehicle], steps, start_s)[vehicle.name]
        else:
            lead_s = far if leader is None else leader[0] - leader[1]

            def run_with(obstacle_s: np.ndarray, vehicle=vehicle) -> PathRun:
                lead = Vehicle(
                    "lead", float(obstacle_s[0]), 0.0, 0.0, 0.0, 0.0, "scripted", scripted_s=obstacle_s
                )
                return simulate_path(path, [lead, replace(vehicle)], steps, start_s)[vehicle.name]

            run = run_with(lead_s)
            if stop_s is not None and vehicle.s0 + vehicle.front < stop_s:
                distance = stop_s - (run.s + vehicle.front)
                can_stop = distance > run.v**2 / (2 * STOP_DECEL)
                active = np.zeros(steps, dtype=bool)
                holding = False
                for k in range(steps):
                    if state[k] == GREEN:
                        holding = False
                    elif holding or (can_stop[k] and distance[k] > 0):
                        holding = True
                    active[k] = holding
                if active.any():
                    run = run_with(np.where(active, np.minimum(lead_s, stop_s), lead_s))
        runs[vehicle.name] = run
        leader = (run.s, vehicle.rear)
    return runs


def _try_hard(rng: np.random.Generator, index: int, seed: int) -> DrivingSample | None:
    n_forward, n_backward = int(rng.integers(1, 4)), int(rng.integers(1, 3))
    lane_width = float(rng.uniform(3.3, 3.8))
    turn = str(rng.choice(["left", "right", "straight"], p=[0.35, 0.3, 0.35]))
    built = build_intersection(rng, turn, n_forward, n_backward, lane_width)
    box, n_cross = built.road_map.extra["box"], built.road_map.extra["n_cross"]
    signals = intersection_signals(box, n_forward, n_backward, n_cross, lane_width)
    route = Path(built.road_map.route)
    paths = {"route": route} | {lane_id: Path(points) for lane_id, points in built.paths.items()}
    warm = int(round(WARMUP_S / DT_S))
    times = TIMELINE_START_S - WARMUP_S + DT_S * np.arange(LONG_STEPS + warm)
    phase = _phases(rng, times)

    stop_on = {}  # path id -> (stop arc length, state over the warm + long timeline)
    for path_id, path in paths.items():
        for name, polygon, _, group in signals:
            if name.endswith("_far"):
                continue
            lane_group = "main_f" if path_id == "route" else path_id.rstrip("0123456789")
            if lane_group == name:
                s_stop = stop_line_arc_length(path, polygon)
                if s_stop is not None:
                    stop_on[path_id] = (s_stop, phase[group])
    s_stop_route = stop_on["route"][0]

    cruise = float(rng.uniform(7.0, 14.0))
    v_t0_guess = float(cruise * rng.uniform(0.4, 1.0))
    s_t0_guess = s_stop_route - EGO_FRONT_M - float(rng.uniform(3.0, 45.0))
    s_init = s_t0_guess - v_t0_guess * (-TIMELINE_START_S)
    ego_params = IDMParams(
        max_accel=float(rng.uniform(1.2, 1.8)), max_decel=3.2, max_jerk=3.0, max_lateral_accel=2.5
    )
    traffic = populate_traffic(rng, built, route, s_init, v_t0_guess, cruise)
    for path_id, vehicles in traffic.by_path.items():
        if path_id.startswith("cross"):
            for vehicle in vehicles:  # cross traffic drives on its green
                vehicle.behaviour, vehicle.desired_speed = "idm", float(rng.uniform(7.0, 11.0))
    ego = Vehicle("ego", s_init, v_t0_guess, cruise, EGO_FRONT_M, EGO_REAR_M, params=ego_params)
    traffic.by_path.setdefault("route", []).append(ego)

    runs: dict[str, PathRun] = {}
    for path_id, vehicles in traffic.by_path.items():
        s_stop, state = stop_on.get(path_id, (None, np.full(len(times), GREEN)))
        if path_id == "route":
            for vehicle in vehicles:
                vehicle.s0 -= vehicle.v0 * WARMUP_S
            settled = _simulate_signalled(
                paths[path_id], vehicles, LONG_STEPS + warm, TIMELINE_START_S - WARMUP_S, s_stop, state
            )
            runs |= {n: PathRun(r.s[warm:], r.v[warm:], r.a[warm:]) for n, r in settled.items()}
            # the ego's warm-up just before the timeline: the previous frame's oldest history
            pre = slice(warm - PREVIOUS_FRAME_STEPS, warm)
            ego_before = PathRun(settled["ego"].s[pre], settled["ego"].v[pre], settled["ego"].a[pre])
        else:
            runs |= _simulate_signalled(
                paths[path_id], vehicles, LONG_STEPS, TIMELINE_START_S, s_stop, state[warm:]
            )

    ego_global_long, _ = run_to_poses(route, runs["ego"])
    ego_global_before, _ = run_to_poses(route, ego_before)
    if runs["ego"].s[T0_INDEX] + EGO_FRONT_M > s_stop_route - 0.5:
        return None  # the ego starts at or past its stop line: nothing to test
    light_states = np.stack([phase[group][warm:] for _, _, _, group in signals])
    lights_map = TrafficLights(
        ids=tuple(name for name, *_ in signals),
        stop_lines=np.stack([polygon for _, polygon, _, _ in signals]),
        poles=np.array([pole for _, _, pole, _ in signals], dtype=np.float64),
        states=light_states,
    )
    markings = list(built.road_map.markings)
    for name, polygon, _, _ in signals:
        if name.endswith("_far"):
            continue
        for frac in (0.2, 0.5, 0.8):  # a thick painted stop line
            a, b = (
                polygon[0] + frac * (polygon[1] - polygon[0]),
                polygon[3] + frac * (polygon[2] - polygon[3]),
            )
            markings.append(Marking(np.stack([a, b]), "white", False))
    map_frame = replace(built.road_map, markings=tuple(markings))
    names = list(traffic.meta)

    def scene(origin_step: int, offset: tuple[float, float], token: str, synthetic: bool):
        """A sample whose t = 0 is long-timeline step ``T0_INDEX + origin_step``, the ego shifted.

        ``origin_step`` may be down to ``-PREVIOUS_FRAME_STEPS`` (the previous frame): the ego's
        history then reaches into its warm-up run, and the other agents, lights and obstacles hold
        their first timeline state for those history steps (never scored)."""
        steps = origin_step + np.arange(TIMELINE_STEPS)
        window = np.maximum(steps, 0)
        ego_global = np.concatenate([ego_global_before, ego_global_long])[steps + PREVIOUS_FRAME_STEPS]
        anchor = ego_global[T0_INDEX]
        shift = rotation(anchor[2]) @ np.asarray(offset)
        ego_global[:, :2] += shift
        origin = ego_global[T0_INDEX].copy()
        ego_poses = poses_to_local(ego_global, origin)
        road_map = map_frame.transformed(origin)
        lights = lights_map.window(origin_step, TIMELINE_STEPS).transformed(origin)
        agents = agent_tracks(traffic, paths, runs, origin, window)
        run = runs["ego"]
        k0 = origin_step + T0_INDEX
        v0, a0 = float(run.v[k0]), float(run.a[k0])
        s_ego = float(route.project(origin[None, :2])[0][0])
        kappa = float(route.curvature_at(run.s[k0]))
        status_command = driving_command(road_map.route, np.zeros(2))
        status = EgoStatus(
            velocity=(v0, 0.0), acceleration=(a0, v0 * v0 * kappa), driving_command=status_command
        )
        expert = ego_poses[[time_index(t) for t in POSE_TIMES_S]]
        return dict(
            origin=origin,
            window=window,
            road_map=road_map,
            lights=lights,
            agents=agents,
            ego_poses=ego_poses,
            status=status,
            expert=expert,
            s_ego=s_ego,
            v0=v0,
            a0=a0,
            token=token,
            synthetic=synthetic,
            k0=k0,
        )

    first = scene(0, (0.0, 0.0), f"{HARD_SPLIT}-{index:07d}", False)
    agents = first["agents"]
    keep = np.ones(len(agents), dtype=bool)
    if len(agents):
        hist = slice(0, T0_INDEX + 1)
        ego_hist = first["ego_poses"][hist]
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
    # Agents the expert hits or gets a TTC violation from are removed from the world: in this
    # scene's 4 s and in the centre follow-up's (the log goes on there: a human would not crash).
    centre = scene(STAGE_TWO_OFFSET_STEPS, (0.0, 0.0), f"{HARD_SPLIT}-{index:07d}/stage2-0", True)
    scorer = PDMScorer()
    for _ in range(4):
        offenders: set[int] = set()
        for parts in (first, centre):
            context = ScorerContext(
                parts["road_map"],
                parts["agents"].subset(keep),
                np.asarray(parts["status"].velocity),
                np.asarray(parts["status"].acceleration),
            )
            result = scorer.score(parts["expert"], context)
            if result.dac[0] < 1.0:
                return None
            offenders |= result.offending_agents[0]
        if not offenders:
            break
        kept_index = np.flatnonzero(keep)
        keep[kept_index[sorted(offenders)]] = False
    else:
        return None
    kept_names = [n for n, k in zip(names, keep, strict=True) if k]

    def finish(parts: dict, follow_ups: tuple, previous: DrivingSample | None = None) -> DrivingSample:
        agents = parts["agents"].subset(keep)
        k0 = parts["k0"]
        leaders = [
            (runs[n].s[k0:], traffic.meta[n]["size"][0] / 2)
            for n in kept_names
            if traffic.meta[n]["path"] == "route" and runs[n].s[k0] > runs["ego"].s[k0]
        ]
        stop_state = stop_on["route"][1][warm:][k0:]
        stop_track = np.where(stop_state != GREEN, s_stop_route + 0.0, 1e5)
        if runs["ego"].s[k0] + EGO_FRONT_M < s_stop_route:
            leaders.append((stop_track, 0.0))
        proposals = reference_proposals(
            route, parts["s_ego"], parts["v0"], parts["a0"], cruise, leaders, ego_params
        )
        # reference_proposals is in the frame of the route pose at s_ego; move it into this sample's frame
        route_origin = route.poses(parts["s_ego"])
        proposals = np.stack(
            [poses_to_local(poses_to_global(p, route_origin), parts["origin"]) for p in proposals]
        )
        reactive = _reactive(parts, kept_names)
        sample = DrivingSample(
            token=parts["token"],
            split=HARD_SPLIT,
            index=index,
            seed=seed,
            kind=parts["road_map"].kind,
            road_map=parts["road_map"],
            agents=agents,
            ego_poses=parts["ego_poses"],
            ego_status=parts["status"],
            expert_trajectory=parts["expert"],
            camera=SceneCamera(parts["road_map"], agents, parts["ego_poses"], lights=parts["lights"]),
            traffic_lights=parts["lights"],
            reactive=reactive,
            follow_ups=follow_ups,
            synthetic=parts["synthetic"],
            previous_frame=previous,
        )
        ref = PDMScorer(EPDMS_CONFIG).score(
            proposals, replace(sample.scorer_context(), human_trajectory=None), joint=True
        )
        ext = ref.extended_metrics()
        masked = ref.progress * ext.nc * ext.dac * ext.ddc * ext.tlc
        best = int(np.lexsort((ref.progress, ext.epdms))[-1])
        return replace(sample, reference_trajectory=proposals[best], reference_progress=float(masked[best]))

    def _reactive(parts: dict, kept: list[str]) -> ReactiveTraffic:
        origin, window = parts["origin"], parts["window"]
        lanes = {
            pid: poses_to_local(np.c_[p.points, np.zeros(len(p.points))], origin)[:, :2]
            for pid, p in paths.items()
        }
        reactive_agents = []
        for row, n in enumerate(kept):
            meta, vehicle = (
                traffic.meta[n],
                next(v for vs in traffic.by_path.values() for v in vs if v.name == n),
            )
            r = runs[n]
            k0 = parts["k0"]
            reactive_agents.append(
                ReactiveAgent(
                    index=row,
                    lane=meta["path"],
                    log_s=r.s[window],
                    v0=float(r.v[k0]),
                    a0=float(r.a[k0]),
                    desired_speed=vehicle.desired_speed,
                    front=vehicle.front,
                    rear=vehicle.rear,
                    behaviour=vehicle.behaviour,
                    brake_time_s=vehicle.brake_time_s - (k0 - T0_INDEX) * DT_S,
                    brake_decel=vehicle.brake_decel,
                    params=vehicle.params,
                )
            )
        obstacles = {
            pid: np.where(state[warm:][window] == GREEN, np.inf, s_stop)[None]
            for pid, (s_stop, state) in stop_on.items()
        }
        return ReactiveTraffic(lanes=lanes, agents=tuple(reactive_agents), obstacles=obstacles)

    # NAVSIM's two-stage mapping pairs the current frame and its previous frame (0.5 s earlier), each
    # with follow-ups: at 4 s after the current frame and at 3.5 s (4 s after the previous frame),
    # the same offsets around the expert's pose there. A pair whose ego would start overlapping
    # an agent is not generated (NAVSIM would score that as a collision at t = 0).
    previous_token = f"{HARD_SPLIT}-{index:07d}@-{PREVIOUS_FRAME_S:g}s"
    previous_first = scene(-PREVIOUS_FRAME_STEPS, (0.0, 0.0), previous_token, False)
    follow_ups, previous_follow_ups = [], []
    for j, offset in enumerate(STAGE_TWO_OFFSETS_M):
        token = f"{HARD_SPLIT}-{index:07d}/stage2-{j}"
        parts = centre if offset == (0.0, 0.0) else scene(STAGE_TWO_OFFSET_STEPS, offset, token, True)
        previous_parts = scene(
            STAGE_TWO_OFFSET_STEPS - PREVIOUS_FRAME_STEPS, offset, f"{previous_token}/stage2-{j}", True
        )
        if _starts_overlapping(parts, keep) or _starts_overlapping(previous_parts, keep):
            continue
        start = poses_to_local(parts["origin"][None], first["origin"])[0]
        follow_ups.append((start, finish(parts, ())))
        previous_start = poses_to_local(previous_parts["origin"][None], previous_first["origin"])[0]
        previous_follow_ups.append((previous_start, finish(previous_parts, ())))
    previous = finish(previous_first, tuple(previous_follow_ups))
    sample = finish(first, tuple(follow_ups), previous)
    check = PDMScorer(EPDMS_CONFIG).score(
        sample.expert_trajectory, replace(sample.scorer_context(), human_trajectory=None)
    )
    if check.extended_metrics().tlc[0] < 1.0 or check.extended_metrics().nc[0] < 1.0:
        return None
    return sample


def _starts_overlapping(parts: dict, keep: np.ndarray) -> bool:
    """Whether the ego box of a scene at its t = 0 intersects a kept agent's box there."""
    agents = parts["agents"].subset(keep)
    if not len(agents):
        return False
    pose = parts["ego_poses"][T0_INDEX]
    centre = pose[:2] + REAR_AXLE_TO_CENTER_M * np.array([np.cos(pose[2]), np.sin(pose[2])])
    ego_box = box_corners(centre, np.asarray(pose[2]), EGO_LENGTH_M, EGO_WIDTH_M)
    at_t0 = agents.poses[:, T0_INDEX]
    agent_box = box_corners(at_t0[:, :2], at_t0[:, 2], agents.sizes[:, 0], agents.sizes[:, 1])
    hits = convex_overlap(ego_box[None], agent_box)
    if agents.valid is not None:
        hits &= agents.valid[:, T0_INDEX]
    return bool(hits.any())


def make_hard_sample(index: int) -> DrivingSample:
    """Sample ``index`` of the hard split (deterministic)."""
    if not 0 <= index < 10_000_000:
        raise ValueError(f"index must be in [0, 10000000), got {index}")
    seed = HARD_SEED_BASE + int(index)
    for attempt in range(MAX_ATTEMPTS):
        sample = _try_hard(np.random.default_rng([seed, attempt]), index, seed)
        if sample is not None:
            return sample
    raise RuntimeError(f"could not generate a valid hard scene for index {index} in {MAX_ATTEMPTS} attempts")
