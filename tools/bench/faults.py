"""``worlddrive bench simulate-faults``: kill -9 trials against real worker processes.

Per backend: two ``worlddrive worker`` processes share a fresh queue. Each trial submits a few jobs,
waits until one is running mid-denoising, SIGKILLs the worker holding it, starts a replacement, and
waits until every job of the trial is terminal. Afterwards it checks, over all trials: no job lost
(every one succeeded with a decodable 9-frame video) and none completed twice (each accepted
completion is logged by the worker that made it; a job must appear exactly once across all logs).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from tools.testkit import delete_prefix, sample_input, unique_prefix
from worker.jobs import Job, JobSpec, JobStatus
from worker.queue import JobQueue, QueueConfig, open_queue
from worker.video import decode_mp4

COMPLETION_LOG = re.compile(r"job (sim_[A-Za-z0-9_-]+) succeeded")
T = TypeVar("T")


@dataclass
class WorkerPool:
    """``worlddrive worker`` child processes, each logging to its own file."""

    queue_url: str
    data_dir: Path
    prefix: str
    lease_s: float
    log_dir: Path
    processes: dict[str, subprocess.Popen] = field(default_factory=dict)
    logs: dict[str, Path] = field(default_factory=dict)
    started: int = 0

    def spawn(self, extra_args: tuple[str, ...] = ()) -> str:
        """Start one more worker; returns its name (also its worker id)."""
        self.started += 1
        name = f"fault-w{self.started}"
        log_path = self.log_dir / f"{name}.log"
        # The VAE decode stays on torch: the trials test the queue, and choosing a decode runtime
        # (export, check, timing) would lengthen every replacement worker's start.
        command = [
            sys.executable, "-m", "worlddrive.cli", "worker",
            "--queue-url", self.queue_url, "--data-dir", str(self.data_dir),
            "--queue-key-prefix", self.prefix, "--lease-s", str(self.lease_s), "--max-batch", "2",
            "--threads", "1", "--worker-id", name, "--preset", "cpu", "--seed", "0",
            "--poll-interval-s", "0.05", "--decode-runtime", "torch", *extra_args,
        ]  # fmt: skip
        with log_path.open("wb") as log:
            self.processes[name] = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
        self.logs[name] = log_path
        return name

    def wait_ready(self, name: str, timeout_s: float = 120.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if f"worker {name} ready" in self.logs[name].read_text(errors="replace"):
                return
            if self.processes[name].poll() is not None:
                raise RuntimeError(f"{name} exited: {self.logs[name].read_text(errors='replace')[-2000:]}")
            time.sleep(0.05)
        raise TimeoutError(f"{name} not ready after {timeout_s} s")

    def kill(self, name: str) -> None:
        process = self.processes.pop(name)
        os.kill(process.pid, signal.SIGKILL)
        process.wait()

    def stop_all(self) -> None:
        for process in self.processes.values():
            process.send_signal(signal.SIGTERM)
        for process in self.processes.values():
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        self.processes.clear()

    def completions(self) -> collections.Counter[str]:
        """How many times each job's completion was logged, over every worker's log."""
        counts: collections.Counter[str] = collections.Counter()
        for path in self.logs.values():
            counts.update(COMPLETION_LOG.findall(path.read_text(errors="replace")))
        return counts


def _job(queue: JobQueue, job_id: str) -> Job:
    job = queue.get(job_id)
    if job is None:
        raise KeyError(f"job {job_id} is not in the queue")
    return job


def _wait_for(condition: Callable[[], T | None], timeout_s: float, what: str, poll_s: float = 0.02) -> T:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(poll_s)
    raise TimeoutError(f"timed out after {timeout_s} s waiting for {what}")


def run_campaign(
    backend: str, trials: int, jobs_per_trial: int, steps: int, lease_s: float, redis_url: str
) -> dict[str, Any]:
    """Run ``trials`` kill -9 trials on one backend; returns the counts (see the module docstring)."""
    with tempfile.TemporaryDirectory(prefix=f"worlddrive-faults-{backend}-") as directory:
        data_dir = Path(directory)
        prefix = unique_prefix()
        url = redis_url if backend == "redis" else f"sqlite:///{data_dir / 'jobs.db'}"
        queue = open_queue(url, data_dir, QueueConfig(lease_s=lease_s), redis_prefix=prefix)
        pool = WorkerPool(url, data_dir, prefix, lease_s, data_dir)
        try:
            return _trials(queue, pool, backend, trials, jobs_per_trial, steps, lease_s)
        finally:
            pool.stop_all()
            queue.close()
            if backend == "redis":
                delete_prefix(redis_url, prefix)


def _trials(
    queue: JobQueue,
    pool: WorkerPool,
    backend: str,
    trials: int,
    jobs_per_trial: int,
    steps: int,
    lease_s: float,
) -> dict[str, Any]:
    from model.presets import get_config

    height, width = get_config("cpu").world_model_image_size
    for name in (pool.spawn(), pool.spawn()):
        pool.wait_ready(name)
    all_ids: list[str] = []
    killed_mid_job = 0
    began = time.monotonic()
    for trial in range(trials):
        ids = [
            queue.submit(
                JobSpec("cpu", height, width, steps, seed=trial * 100 + i, fps=2.0),
                sample_input(height, width, seed=trial * 100 + i),
            )[0].id
            for i in range(jobs_per_trial)
        ]
        all_ids += ids

        def running_mid_job(ids: list[str] = ids) -> Job | None:
            for job_id in ids:
                job = _job(queue, job_id)
                mid_job = job.status is JobStatus.RUNNING and 1 <= job.progress_step < steps
                if mid_job and job.worker_id in pool.processes:
                    return job
            return None

        victim = _wait_for(running_mid_job, 120, f"a running job in trial {trial}")
        assert victim.worker_id is not None  # running_mid_job found it in pool.processes
        pool.kill(victim.worker_id)
        if _job(queue, victim.id).status is JobStatus.RUNNING:
            killed_mid_job += 1
        if trial < trials - 1:  # a restarted worker for the next trials; the survivor reclaims meanwhile
            pool.wait_ready(pool.spawn())

        def all_terminal(ids: list[str] = ids) -> bool:
            return all(_job(queue, job_id).status.terminal for job_id in ids)

        _wait_for(all_terminal, 300, f"the jobs of trial {trial}", poll_s=0.1)
    elapsed = time.monotonic() - began
    completions = pool.completions()
    jobs = {job_id: _job(queue, job_id) for job_id in all_ids}
    succeeded = [job_id for job_id, job in jobs.items() if job.status is JobStatus.SUCCEEDED]
    playable = 0
    for job_id in succeeded:
        video = queue.read_video(job_id)
        if video is not None:
            frames, _, codec = decode_mp4(video)
            playable += int(frames.shape[0] == 9 and codec == "h264")
    return {
        "backend": backend,
        "trials": trials,
        "kills": trials,
        "killed_mid_job": killed_mid_job,
        "jobs": len(all_ids),
        "succeeded": len(succeeded),
        "playable_videos": playable,
        "lost": len(all_ids) - len(succeeded),
        "completed_twice": sum(1 for job_id in all_ids if completions[job_id] > 1),
        "completion_not_logged": sum(1 for job_id in succeeded if completions[job_id] == 0),
        "reclaimed": sum(1 for job in jobs.values() if job.reclaims > 0),
        "max_attempts_seen": max(job.attempts for job in jobs.values()),
        "steps": steps,
        "lease_s": lease_s,
        "seconds": round(elapsed, 1),
    }


def campaign_passed(result: dict[str, Any]) -> bool:
    """No job lost or completed twice, every completion logged, every video playable."""
    return (
        result["lost"] == 0
        and result["completed_twice"] == 0
        and result["completion_not_logged"] == 0
        and result["playable_videos"] == result["jobs"]
    )


def run_fault_trials(args: argparse.Namespace) -> int:
    backends = ["sqlite", "redis"] if args.backend == "both" else [args.backend]
    results = []
    for backend in backends:
        result = run_campaign(
            backend, args.trials, args.jobs_per_trial, args.steps, args.lease_s, args.redis_url
        )
        results.append(result)
        print(
            f"{backend}: {result['trials']} kill -9 trials ({result['killed_mid_job']} mid-job), "
            f"{result['jobs']} jobs: {result['succeeded']} succeeded, {result['lost']} lost, "
            f"{result['completed_twice']} completed twice, {result['reclaimed']} reclaimed, "
            f"{result['playable_videos']} playable videos, {result['seconds']} s",
            flush=True,
        )
    print(json.dumps(results))
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(results, indent=2))
    return 0 if all(campaign_passed(result) for result in results) else 1


def register(cli: Any) -> None:
    """Add ``worlddrive bench simulate-faults``."""
    faults = cli.add_command(
        "simulate-faults",
        "kill -9 trials: workers are killed mid-job; every job must finish exactly once",
        run_fault_trials,
        group="bench",
    )
    faults.add_argument("--trials", type=int, default=20)
    faults.add_argument("--backend", choices=("sqlite", "redis", "both"), default="both")
    faults.add_argument("--redis-url", default="redis://127.0.0.1:6379/15")
    faults.add_argument("--jobs-per-trial", type=int, default=3)
    faults.add_argument("--steps", type=int, default=60, help="denoising steps per job (long enough to kill)")
    faults.add_argument("--lease-s", type=float, default=2.0)
    faults.add_argument("--json", dest="json_path", help="also write the results here")
