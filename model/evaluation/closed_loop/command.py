"""``worlddrive eval closed-loop``: drive the test routes with the planners, table + JSON + MP4."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from model.evaluation.closed_loop.policy import POLICY_NAMES

TABLE = (
    ("driving_score", "DS", 100),
    ("route_completion", "RC", 100),
    ("command_following", "Cmd", 100),
    ("collision_rate", "Coll", 100),
    ("at_fault_collisions_per_km", "AF/km", 1),
    ("drivable_area_violation_rate", "DAV", 100),
    ("red_light_violation_rate", "Red", 100),
    ("lane_violations_per_episode", "Lane/ep", 1),
    ("ttc_events_per_episode", "TTC/ep", 1),
    ("comfort_rate", "Comf", 100),
    ("mean_speed_mps", "v m/s", 1),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--split", choices=("train", "val", "test"), default="test")
    parser.add_argument("--episodes", type=int, default=20, help="routes (default 20)")
    parser.add_argument("--start", type=int, default=0, help="first route index (default 0)")
    parser.add_argument("--duration", type=float, default=20.0, help="seconds per episode (default 20)")
    parser.add_argument(
        "--planner",
        choices=(*POLICY_NAMES, "all"),
        default="all",
        help="who drives (default all): worlddrive (planner alone), worlddrive-rewarder (top-K + rewarder), "
        "constant-velocity, pdm-closed (privileged reference), expert (privileged route expert)",
    )
    parser.add_argument("--checkpoint", default="checkpoints/worlddrive-cpu")
    parser.add_argument("--seed", type=int, default=0, help="route seed (default 0)")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument("--camera", type=int, nargs=2, default=(64, 128), metavar=("H", "W"))
    parser.add_argument(
        "--out", default=None, help="write the JSON report (aggregates and every episode) here"
    )
    parser.add_argument("--json", action="store_true", help="print the JSON report instead of the table")
    parser.add_argument(
        "--video", type=int, default=None, metavar="EPISODE_INDEX", help="record this episode"
    )
    parser.add_argument("--video-out", default="closed-loop.mp4", help="where --video writes its MP4")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def format_table(aggregates: dict[str, dict]) -> str:
    """One row per planner: the aggregate metrics (in % where the column is a share)."""
    width = max(len("planner"), *(len(name) for name in aggregates)) + 2
    header = f"{'planner':<{width}}" + "".join(f"{label:>9}" for _, label, _ in TABLE)
    lines = [header, "-" * len(header)]
    for name, row in aggregates.items():
        cells = "".join(
            f"{scale * row[key]:>9.1f}" if row.get(key) == row.get(key) else f"{'n/a':>9}"
            for key, _, scale in TABLE
        )
        lines.append(f"{name:<{width}}{cells}")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from model.evaluation.closed_loop.episode import run_episode
    from model.evaluation.closed_loop.metrics import aggregate
    from model.evaluation.closed_loop.parallel import PolicyFactory, prepare_routes, run_episodes
    from tools.bench.machine import cpu_info, flags_line

    if args.episodes <= 0:
        print("--episodes must be positive", file=sys.stderr)
        return 2
    if args.workers <= 0:
        print("--workers must be positive", file=sys.stderr)
        return 2
    if not 0 < args.duration <= 120:
        print("--duration must be in (0, 120] seconds", file=sys.stderr)
        return 2
    if args.video is not None and not 0 <= args.video < args.episodes:
        print(f"--video must be an episode index in [0, {args.episodes})", file=sys.stderr)
        return 2
    planners = list(POLICY_NAMES) if args.planner == "all" else [args.planner]
    if any(p.startswith("worlddrive") for p in planners) and not Path(args.checkpoint).is_dir():
        print(f"--checkpoint {args.checkpoint}: no such checkpoint directory", file=sys.stderr)
        return 2
    info = cpu_info()
    factory = PolicyFactory(args.checkpoint)
    camera = (int(args.camera[0]), int(args.camera[1]))
    bar = (
        None
        if args.no_progress
        else tqdm(total=args.episodes * (1 + len(planners)), desc="closed loop", file=sys.stderr)
    )
    step = bar.update if bar is not None else None
    t0 = time.perf_counter()
    specs = prepare_routes(
        args.split, args.episodes, args.seed, args.duration, camera, args.workers, args.start, step
    )
    prepare_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    results = run_episodes(specs, planners, factory, args.workers, step)
    drive_s = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    aggregates = {name: aggregate(rows) for name, rows in results.items()}
    timings = {}
    for name, rows in results.items():
        steps = sum(r.steps for r in rows)
        wall = sum(r.wall_s for r in rows)
        latencies = [x for r in rows for x in r.latencies_s]
        timings[name] = {
            "sim_steps": steps,
            "episode_wall_s": wall,
            "sim_steps_per_s": steps / wall if wall > 0 else float("nan"),
            "ticks_per_s": sum(r.ticks for r in rows) / wall if wall > 0 else float("nan"),
            "mean_plan_ms": 1e3 * sum(latencies) / max(len(latencies), 1),
        }
        aggregates[name]["sim_steps_per_s"] = timings[name]["sim_steps_per_s"]
    report = {
        "split": args.split,
        "episodes": args.episodes,
        "start": args.start,
        "seed": args.seed,
        "duration_s": args.duration,
        "camera": list(camera),
        "checkpoint": args.checkpoint,
        "workers": args.workers,
        "cpu": info,
        "seconds": {"prepare_routes": prepare_s, "drive": drive_s},
        "aggregates": aggregates,
        "timings": timings,
        "routes": [
            {
                "token": s.token,
                "kind": s.kind,
                "turn": s.turn,
                "agents": len(s.agents),
                "signals": s.signals is not None,
                "goal_m": s.goal_distance_m,
                "expert_progress_m": s.expert_progress_m,
                "command_checkpoint": s.checkpoint_s is not None,
            }
            for s in specs
        ],
        "episodes_by_planner": {name: [r.to_json() for r in rows] for name, rows in results.items()},
    }
    if args.video is not None:
        from model.evaluation.closed_loop.video import write_episode_video

        spec = specs[args.video]
        for name in planners:
            policy = factory.build(name)
            recorded = run_episode(spec, policy, record=True)
            target = Path(args.video_out)
            if len(planners) > 1:
                target = target.with_name(f"{target.stem}-{name}{target.suffix}")
            write_episode_video(spec, recorded, target)
            report.setdefault("videos", {})[name] = str(target)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(report, indent=2))
    if args.json:
        json.dump(report, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    print(flags_line(info))
    print(
        f"Closed loop, {args.split} routes {args.start}..{args.start + args.episodes - 1} "
        f"(seed {args.seed}), {args.duration:g} s episodes, {args.workers} worker(s); shares in %"
    )
    print(format_table(aggregates))
    print()
    for name, timing in timings.items():
        print(
            f"{name:<22} {timing['sim_steps_per_s']:8.1f} sim steps/s  {timing['ticks_per_s']:6.1f} ticks/s  "
            f"plan {timing['mean_plan_ms']:6.1f} ms/tick"
        )
    print(f"routes prepared in {prepare_s:.1f} s, driven in {drive_s:.1f} s")
    for name, path in report.get("videos", {}).items():
        print(f"video ({name}): {path}")
    return 0
