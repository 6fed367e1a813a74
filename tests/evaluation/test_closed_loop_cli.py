"""``worlddrive eval closed-loop`` end to end, and episodes in worker processes (slow: processes)."""

from __future__ import annotations

import json


def test_cli_smoke_run_writes_the_report(tmp_path) -> None:
    from worlddrive.cli import build_cli

    out = tmp_path / "report.json"
    video = tmp_path / "cv.mp4"
    cli = build_cli()
    args = cli.parser.parse_args(
        [
            "eval",
            "closed-loop",
            "--episodes",
            "2",
            "--duration",
            "2",
            "--planner",
            "constant-velocity",
            "--seed",
            "1",
            "--out",
            str(out),
            "--no-progress",
            "--video",
            "1",
            "--video-out",
            str(video),
        ]
    )
    assert args.handler(args) == 0
    report = json.loads(out.read_text())
    assert report["aggregates"]["constant-velocity"]["episodes"] == 2
    assert len(report["episodes_by_planner"]["constant-velocity"]) == 2
    assert report["cpu"]["model"] and video.stat().st_size > 0
    bad = cli.parser.parse_args(["eval", "closed-loop", "--episodes", "0", "--no-progress"])
    assert bad.handler(bad) == 2


def test_parallel_workers_give_the_serial_results() -> None:
    from model.evaluation.closed_loop.parallel import PolicyFactory, prepare_routes, run_episodes

    specs = prepare_routes("test", 2, seed=2, duration_s=3.0)
    serial = run_episodes(specs, ["constant-velocity"], PolicyFactory(), workers=1)
    parallel = run_episodes(specs, ["constant-velocity"], PolicyFactory(), workers=2)
    assert [r.ego_states for r in serial["constant-velocity"]] == [
        r.ego_states for r in parallel["constant-velocity"]
    ]


def test_the_shipped_checkpoint_drives_a_short_episode() -> None:
    from pathlib import Path

    import numpy as np
    import pytest

    from model.evaluation.closed_loop import make_route, run_episode
    from model.evaluation.closed_loop.planners import WorldDrivePolicy

    checkpoint = Path(__file__).resolve().parents[2] / "checkpoints" / "worlddrive-cpu"
    if not checkpoint.is_dir():
        pytest.skip("no shipped checkpoint")
    from model.worlddrive import WorldDrive

    policy = WorldDrivePolicy(WorldDrive.from_pretrained(checkpoint), rewarder=True)
    spec = make_route("test", 2, duration_s=1.5)
    result = run_episode(spec, policy, record=True)
    assert result.ticks == 3 and len(result.latencies_s) == 3 and policy.k == 5
    plans = np.asarray(result.plans)
    assert plans.shape == (3, 8, 3) and np.isfinite(plans).all()
    assert result.frames[0].shape == (64, 128, 3) and result.frames[0].std() > 5
