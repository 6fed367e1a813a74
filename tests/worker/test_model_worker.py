"""The worker with the real model (CPU preset): batching must not change a job's video, the videos
are real 9-frame H.264 files, and the kill -9 fault trial (a small version of
``worlddrive bench simulate-faults``) loses and duplicates nothing on either backend."""

from __future__ import annotations

import time

import numpy as np
import pytest

from tools.bench.faults import campaign_passed, run_campaign
from tools.testkit import redis_test_url, sample_input
from worker.jobs import JobSpec, JobStatus
from worker.loop import SimulationWorker, WorkerOptions
from worker.runner import ModelRunner
from worker.video import decode_mp4


@pytest.fixture(scope="module")
def runner() -> ModelRunner:
    from model.worlddrive import WorldDrive

    return ModelRunner(WorldDrive.from_preset("cpu", seed=0))


def spec_for(runner: ModelRunner, seed: int, steps: int = 4) -> JobSpec:
    height, width = runner.image_size
    return JobSpec("cpu", height, width, steps, seed, fps=2.0)


def test_a_batch_equals_its_rows_run_alone(runner: ModelRunner) -> None:
    specs = [spec_for(runner, seed) for seed in (3, 4)]
    inputs = [sample_input(spec.height, spec.width, seed=spec.seed) for spec in specs]
    steps_seen: list[tuple[int, int]] = []
    batched = runner(specs, inputs, lambda step, total: steps_seen.append((step, total)))
    assert batched.shape == (2, 9, specs[0].height, specs[0].width, 3) and batched.dtype == np.uint8
    assert steps_seen == [(step, 4) for step in range(1, 5)]
    for row, (spec, item) in enumerate(zip(specs, inputs, strict=True)):
        alone = runner([spec], [item], lambda *_: None)[0]
        difference = np.abs(alone.astype(int) - batched[row].astype(int))
        assert difference.mean() < 1.0, f"row {row} differs from its single run by {difference.mean():.2f}"
    assert np.abs(batched[0].astype(int) - batched[1].astype(int)).mean() > 1.0  # seeds and inputs matter


def test_worker_with_the_model_stores_playable_videos(runner: ModelRunner, queue) -> None:
    ids = [
        queue.submit(spec_for(runner, seed, steps=3), sample_input(64, 128, seed))[0].id for seed in range(2)
    ]
    report = SimulationWorker(queue, runner, "w1", WorkerOptions(max_batch=4)).run_once()
    assert report.succeeded == ids
    for job_id in ids:
        assert queue.get(job_id).status is JobStatus.SUCCEEDED
        frames, fps, codec = decode_mp4(queue.read_video(job_id))
        assert frames.shape == (9, 64, 128, 3) and codec == "h264" and fps == pytest.approx(2.0)


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["sqlite", "redis"])
def test_kill_9_mid_job_then_the_job_is_reclaimed_and_finishes(backend: str) -> None:
    url = redis_test_url() if backend == "redis" else ""
    result = run_campaign(backend, trials=2, jobs_per_trial=2, steps=20, lease_s=1.0, redis_url=url)
    assert result["killed_mid_job"] == 2 and result["reclaimed"] >= 2, result
    assert campaign_passed(result), result


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["sqlite", "redis"])
def test_sigterm_releases_a_batch_that_cannot_finish_in_time(backend: str, tmp_path) -> None:
    import signal

    from tools.bench.faults import WorkerPool
    from tools.testkit import delete_prefix, unique_prefix
    from worker.queue import open_queue

    prefix = unique_prefix()
    url = redis_test_url() if backend == "redis" else f"sqlite:///{tmp_path / 'jobs.db'}"
    queue = open_queue(url, tmp_path, redis_prefix=prefix)
    pool = WorkerPool(url, tmp_path, prefix, 30.0, tmp_path)
    try:
        job_id = queue.submit(JobSpec("cpu", 64, 128, 200, 0, 2.0), sample_input(64, 128))[0].id
        name = pool.spawn(("--drain-timeout-s", "0"))
        deadline = time.monotonic() + 120
        while queue.get(job_id).progress_step < 1:
            assert time.monotonic() < deadline, "the worker never started the job"
            time.sleep(0.02)
        process = pool.processes.pop(name)
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=60) == 0
        job = queue.get(job_id)
        assert job.status is JobStatus.QUEUED and job.attempts == 0 and job.progress_step == 0
        assert "released 1 jobs" in pool.logs[name].read_text()
    finally:
        pool.stop_all()
        queue.close()
        if backend == "redis":
            delete_prefix(url, prefix)
