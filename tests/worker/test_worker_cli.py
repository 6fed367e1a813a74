"""The worker's commands: registration, and a tiny real run of ``worlddrive bench simulate``."""

from __future__ import annotations

import json

from worlddrive.cli import build_cli, main


def test_commands_are_registered() -> None:
    cli = build_cli()
    args = cli.parser.parse_args(["worker", "--max-batch", "2", "--queue-url", "redis://x:6379/0"])
    assert args.max_batch == 2 and args.queue_url == "redis://x:6379/0"
    assert cli.parser.parse_args(["bench", "simulate", "--jobs", "3"]).jobs == 3
    assert cli.parser.parse_args(["bench", "simulate-faults", "--trials", "5"]).trials == 5


def test_bench_simulate_runs_and_reports(capsys, tmp_path) -> None:
    out = tmp_path / "bench.json"
    argv = [
        "bench",
        "simulate",
        "--jobs",
        "2",
        "--batch",
        "2",
        "--rounds",
        "1",
        "--steps",
        "2",
        "--threads",
        "1",
    ]
    assert main([*argv, "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "jobs/min: sequential" in printed and "ms/step" in printed
    result = json.loads(out.read_text())
    assert result["steps"] == 2 and result["batch"] == 2 and result["preset"] == "cpu"
    assert len(result["rounds"]["sequential"]) == len(result["rounds"]["batched"]) == 1
    assert (
        result["rounds"]["batched"][0]["batches"] == 1 and result["rounds"]["sequential"][0]["batches"] == 2
    )
    assert result["jobs_per_min"]["batched"] > 0 and result["speedup"] > 0
