"""``worlddrive bench simulate``: simulation jobs per minute through the real queue and worker, batched
vs sequential in the same run, and time per denoising step.

Jobs of random frames (``tools.testkit.sample_input``) are submitted to a fresh SQLite (or Redis)
queue, then drained by an in-process ``SimulationWorker`` with batches of 1 or ``--batch``; the rounds
alternate, so machine noise hits both. Per round: wall seconds, jobs per minute, process CPU seconds
per job, the median time of a denoising step (the first, which also encodes the frames, left out)
and the encoding time per job.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from tools.testkit import sample_input
from worker.jobs import JobSpec, JobStatus
from worker.loop import BatchReport, SimulationWorker, WorkerOptions
from worker.queue import JobQueue, QueueConfig


def _open(args: argparse.Namespace, directory: Path) -> tuple[JobQueue, str | None]:
    if args.backend == "redis":
        from tools.testkit import unique_prefix
        from worker.queue.redis import RedisJobQueue

        prefix = unique_prefix()
        return RedisJobQueue(args.redis_url, QueueConfig(), prefix=prefix), prefix
    from worker.queue.sqlite import SQLiteJobQueue

    return SQLiteJobQueue(directory / "jobs.db", directory / "videos"), None


def _round(queue: JobQueue, runner: Any, spec: JobSpec, jobs: int, batch: int) -> dict[str, Any]:
    """Submit ``jobs`` jobs, then drain them with batches of up to ``batch``; wall time of the drain."""
    ids = [
        queue.submit(JobSpec(**{**spec.__dict__, "seed": i}), sample_input(spec.height, spec.width, i))[0].id
        for i in range(jobs)
    ]
    worker = SimulationWorker(queue, runner, f"bench-b{batch}", WorkerOptions(max_batch=batch))
    reports: list[BatchReport] = []
    began, cpu_began = time.perf_counter(), time.process_time()
    while (report := worker.run_once()).claimed:
        reports.append(report)
    elapsed, cpu = time.perf_counter() - began, time.process_time() - cpu_began
    finished = [queue.get(job_id) for job_id in ids]
    if not all(job is not None and job.status is JobStatus.SUCCEEDED for job in finished):
        raise RuntimeError("a benchmark job did not succeed")
    # The first step also includes encoding the history frames: leave it out of the step time.
    steps = [s for report in reports for s in report.step_s[1:]]
    return {
        "seconds": elapsed,
        "jobs_per_min": 60 * jobs / elapsed,
        "cpu_s_per_job": cpu / jobs,  # all threads of this process: steadier than wall time on a busy box
        "batches": len(reports),
        "ms_per_step": 1000 * statistics.median(steps) if steps else None,
        "ms_encode_per_job": 1000 * sum(r.encode_s for r in reports) / jobs,
    }


def run_simulate_bench(args: argparse.Namespace) -> int:
    import torch

    from worker.runner import ModelRunner

    torch.set_num_threads(args.threads)
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    preset = args.preset or ("paper" if device == "cuda" else "cpu")
    runner = ModelRunner.load(None, preset, seed=0, device=device)
    height, width = runner.image_size
    steps = args.steps or runner.model.default_simulation_steps
    spec = JobSpec(preset=runner.preset, height=height, width=width, steps=steps, seed=0, fps=2.0)
    with tempfile.TemporaryDirectory(prefix="worlddrive-bench-") as directory:
        queue, prefix = _open(args, Path(directory))
        try:
            _round(queue, runner, spec, min(args.batch, args.jobs), args.batch)  # warm-up
            single = _round(queue, runner, spec, 1, 1)
            rounds: dict[str, list[dict[str, Any]]] = {"sequential": [], "batched": []}
            for _ in range(args.rounds):
                rounds["sequential"].append(_round(queue, runner, spec, args.jobs, 1))
                rounds["batched"].append(_round(queue, runner, spec, args.jobs, args.batch))
        finally:
            queue.close()
            if prefix is not None:
                from tools.testkit import delete_prefix

                delete_prefix(args.redis_url, prefix)

    def total(mode: str) -> float:
        return 60 * args.jobs * len(rounds[mode]) / sum(r["seconds"] for r in rounds[mode])

    def cpu_per_job(mode: str) -> float:
        return statistics.mean(r["cpu_s_per_job"] for r in rounds[mode])

    result = {
        "preset": preset,
        "device": device,
        "image_size": [height, width],
        "steps": steps,
        "backend": args.backend,
        "threads": args.threads,
        "jobs_per_round": args.jobs,
        "batch": args.batch,
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "single_job_seconds": round(single["seconds"], 3),
        "rounds": rounds,
        "jobs_per_min": {"sequential": round(total("sequential"), 2), "batched": round(total("batched"), 2)},
        "speedup": round(total("batched") / total("sequential"), 3),
        "cpu_s_per_job": {
            "sequential": round(cpu_per_job("sequential"), 3),
            "batched": round(cpu_per_job("batched"), 3),
        },
        "cpu_speedup": round(cpu_per_job("sequential") / cpu_per_job("batched"), 3),
    }
    print(
        f"simulate bench: preset {preset} on {device}, {height}x{width}, {steps} steps, "
        f"{args.backend} queue, {args.threads} torch threads"
    )
    print(f"one 9-frame video, submit to stored MP4: {single['seconds']:.2f} s")
    print(
        f"{'mode':<11} {'round':>5} {'batch':>5} {'jobs':>4} {'seconds':>8} {'jobs/min':>9} "
        f"{'ms/step':>8} {'ms/step/job':>11} {'encode ms/job':>13} {'CPU s/job':>9}"
    )
    for mode, size in (("sequential", 1), ("batched", args.batch)):
        for index, row in enumerate(rounds[mode]):
            step = row["ms_per_step"] or 0.0
            print(
                f"{mode:<11} {index:>5} {size:>5} {args.jobs:>4} {row['seconds']:>8.2f} "
                f"{row['jobs_per_min']:>9.1f} {step:>8.1f} {step / size:>11.1f} "
                f"{row['ms_encode_per_job']:>13.1f} {row['cpu_s_per_job']:>9.2f}"
            )
    print(
        f"jobs/min: sequential {result['jobs_per_min']['sequential']:.1f}, batched "
        f"{result['jobs_per_min']['batched']:.1f} -> {result['speedup']:.2f}x; CPU s/job: sequential "
        f"{result['cpu_s_per_job']['sequential']:.2f}, batched {result['cpu_s_per_job']['batched']:.2f} -> "
        f"{result['cpu_speedup']:.2f}x"
    )
    print(json.dumps(result))
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(result, indent=2))
    return 0


def register(cli: Any) -> None:
    """Add ``worlddrive bench simulate``."""
    bench = cli.add_command(
        "simulate",
        "simulation jobs per minute, batched vs sequential, and time per denoising step",
        run_simulate_bench,
        group="bench",
    )
    bench.add_argument("--preset", default=None, help="model preset (default: cpu; paper on CUDA)")
    bench.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    bench.add_argument("--jobs", type=int, default=8, help="jobs per round")
    bench.add_argument("--batch", type=int, default=4, help="batch size of the batched rounds")
    bench.add_argument("--steps", type=int, default=None, help="denoising steps (default: the preset's)")
    bench.add_argument("--rounds", type=int, default=2, help="alternating sequential/batched rounds")
    bench.add_argument("--threads", type=int, default=2, help="torch threads")
    bench.add_argument("--backend", choices=("sqlite", "redis"), default="sqlite")
    bench.add_argument("--redis-url", default="redis://127.0.0.1:6379/15")
    bench.add_argument("--json", dest="json_path", help="also write the results here")
