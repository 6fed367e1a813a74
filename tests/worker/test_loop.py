"""The batching worker loop over both backends, with a small real runner (the model's own end-to-end
tests are in test_model_worker.py): batching, progress, cancellation, poison jobs, shutdown."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import pytest

from tools.testkit import sample_input
from worker.jobs import ErrorCode, JobSpec, JobStatus, SimulationInput
from worker.loop import SimulationWorker, WorkerOptions
from worker.queue import JobQueue
from worker.video import decode_mp4

SPEC = JobSpec(preset="cpu", height=16, width=24, steps=5, seed=0, fps=2.0)
POISON_SEED = 666


class FadeRunner:
    """A deterministic stand-in for the model: 9 frames fading from the last history frame to grey,
    computed in ``steps`` passes; raises on ``POISON_SEED`` rows."""

    preset = "cpu"

    def __init__(self, during_step: Callable[[int], None] | None = None) -> None:
        self.batches: list[int] = []
        self.during_step = during_step

    def __call__(self, specs: Sequence[JobSpec], inputs: Sequence[SimulationInput], on_step) -> np.ndarray:
        self.batches.append(len(specs))
        if any(spec.seed == POISON_SEED for spec in specs):
            raise RuntimeError("poison input")
        last = np.stack([item.frames[-1].astype(np.float32) for item in inputs])
        total = specs[0].steps
        for step in range(1, total + 1):
            if self.during_step is not None:
                self.during_step(step)
            on_step(step, total)
        weights = np.linspace(1.0, 0.2, 9, dtype=np.float32)[None, :, None, None, None]
        return (last[:, None] * weights + 128 * (1 - weights)).astype(np.uint8)


def submit(queue: JobQueue, seed: int = 0, **changes: object) -> str:
    spec = JobSpec(**{**SPEC.__dict__, "seed": seed, **changes})
    return queue.submit(spec, sample_input(spec.height, spec.width, seed=seed))[0].id


def test_a_batch_of_compatible_jobs_runs_as_one(queue: JobQueue) -> None:
    ids = [submit(queue, seed=i) for i in range(3)]
    other = submit(queue, seed=9, steps=3)
    runner = FadeRunner()
    worker = SimulationWorker(queue, runner, "w1", WorkerOptions(max_batch=4))
    report = worker.run_once()
    assert report.claimed == ids and report.succeeded == ids and runner.batches == [3]
    assert len(report.step_s) == 5
    for job_id in ids:
        job = queue.get(job_id)
        assert job.status is JobStatus.SUCCEEDED and (job.progress_step, job.progress_total) == (5, 5)
        frames, fps, codec = decode_mp4(queue.read_video(job_id))
        assert frames.shape == (9, 16, 24, 3) and codec == "h264" and fps == pytest.approx(2.0)
    assert worker.run_once().succeeded == [other]
    assert worker.run_once().claimed == []


def test_progress_is_written_every_step(queue: JobQueue) -> None:
    job_id = submit(queue)
    seen: list[tuple[int, int]] = []

    def look(step: int) -> None:
        job = queue.get(job_id)
        seen.append((job.progress_step, job.progress_total))

    SimulationWorker(queue, FadeRunner(during_step=look), "w1").run_once()
    assert seen == [(0, 5), (1, 5), (2, 5), (3, 5), (4, 5)]  # read just before each step is reported


def test_cancel_takes_effect_at_the_next_step_and_spares_the_rest(queue: JobQueue) -> None:
    canceled, kept = submit(queue, seed=1), submit(queue, seed=2)

    def cancel_at_two(step: int) -> None:
        if step == 2:
            queue.cancel(canceled)

    report = SimulationWorker(queue, FadeRunner(during_step=cancel_at_two), "w1").run_once()
    assert report.canceled == [canceled] and report.succeeded == [kept]
    job = queue.get(canceled)
    assert job.status is JobStatus.CANCELED and job.progress_step == 2 and job.error.code == "canceled"
    assert queue.read_video(canceled) is None
    assert queue.get(kept).status is JobStatus.SUCCEEDED


def test_canceling_every_row_stops_the_batch(queue: JobQueue) -> None:
    job_id = submit(queue)
    runner = FadeRunner(during_step=lambda step: queue.cancel(job_id) if step == 3 else None)
    report = SimulationWorker(queue, runner, "w1").run_once()
    assert report.canceled == [job_id] and len(report.step_s) == 3  # steps 4 and 5 never ran
    assert queue.get(job_id).status is JobStatus.CANCELED


def test_poison_job_fails_after_the_cap_and_its_batch_mates_finish(make_queue) -> None:
    queue = make_queue(max_attempts=2)
    good = [submit(queue, seed=1), submit(queue, seed=2)]
    poison = submit(queue, seed=POISON_SEED)
    later = submit(queue, seed=3)
    worker = SimulationWorker(queue, FadeRunner(), "w1", WorkerOptions(max_batch=4))
    first = worker.run_once()
    assert first.failed == [*good, poison, later]  # the whole batch raised: every job goes back
    assert all(queue.get(job_id).status is JobStatus.QUEUED for job_id in first.failed)
    while worker.run_once().claimed:
        pass
    assert [queue.get(job_id).status for job_id in [*good, later]] == [JobStatus.SUCCEEDED] * 3
    failed = queue.get(poison)
    assert failed.status is JobStatus.FAILED and failed.attempts == 2
    assert failed.error.code == ErrorCode.RUNNER_ERROR.value
    assert failed.error.message == "RuntimeError: poison input"


def test_stop_releases_a_batch_that_cannot_finish_in_time(queue: JobQueue) -> None:
    ids = [submit(queue, seed=i) for i in range(2)]
    worker = SimulationWorker(queue, FadeRunner(), "w1", WorkerOptions(drain_timeout_s=0.0))
    worker_runner = worker.runner
    worker_runner.during_step = lambda step: worker.request_stop() if step == 2 else None
    report = worker.run_once()
    assert report.released == ids and len(report.step_s) == 2
    for job_id in ids:
        job = queue.get(job_id)
        assert job.status is JobStatus.QUEUED and job.attempts == 0
    assert worker.stopping


def test_stop_finishes_a_batch_that_can(queue: JobQueue) -> None:
    job_id = submit(queue)
    worker = SimulationWorker(queue, FadeRunner(), "w1", WorkerOptions(drain_timeout_s=30.0))
    worker.runner.during_step = lambda step: worker.request_stop() if step == 1 else None
    assert worker.run_once().succeeded == [job_id]
    worker.run()  # stopping: returns at once without claiming
    assert queue.get(job_id).status is JobStatus.SUCCEEDED


def test_corrupt_payload_fails_readably(backend: str, queue: JobQueue) -> None:
    job_id = submit(queue)
    if backend == "sqlite":
        queue._connection().execute("UPDATE jobs SET payload = x'00ff' WHERE id = ?", (job_id,))
    else:
        queue.redis.hset(queue.keys.job(job_id), "payload", b"\x00\xff")
    report = SimulationWorker(queue, FadeRunner(), "w1").run_once()
    assert report.failed == [job_id]
    job = queue.get(job_id)
    assert job.status is JobStatus.FAILED and job.error.code == ErrorCode.BAD_PAYLOAD.value
