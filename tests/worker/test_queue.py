"""One suite over both queue backends: delivery, leases, fencing, batching, attempts, cancel, expiry."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from tools.testkit import sample_input
from worker.jobs import ErrorCode, JobSpec, JobStatus
from worker.queue import IdempotencyConflictError, JobQueue, QueueUnavailableError, open_queue
from worker.queue.redis import RedisJobQueue

SPEC = JobSpec(preset="cpu", height=16, width=24, steps=4, seed=0, fps=2.0)


def spec(**changes: object) -> JobSpec:
    return JobSpec(**{**SPEC.__dict__, **changes})


def submit(queue: JobQueue, **changes: object) -> str:
    job, created = queue.submit(spec(**changes), sample_input(16, 24, seed=int(changes.get("seed", 0))))
    assert created
    return job.id


def test_submit_get_and_queue_position(queue: JobQueue) -> None:
    first, second = submit(queue), submit(queue, seed=1)
    job = queue.get(second)
    assert job is not None and job.status is JobStatus.QUEUED
    assert job.spec == spec(seed=1)
    assert (job.progress_step, job.progress_total, job.attempts) == (0, 4, 0)
    assert queue.get(first).queue_position == 0 and job.queue_position == 1
    assert job.started_at is None and job.finished_at is None and job.expires_at is None
    assert queue.get("sim_unknown") is None


def test_job_ids_are_unguessable(queue: JobQueue) -> None:
    ids = {submit(queue) for _ in range(20)}
    assert len(ids) == 20
    assert all(job_id.startswith("sim_") and len(job_id) >= 4 + 22 for job_id in ids)  # 128 random bits


def test_input_round_trip(queue: JobQueue) -> None:
    job_id = submit(queue, seed=3)
    (lease,) = queue.claim("w1", "cpu", 4)
    assert lease.job_id == job_id
    stored = queue.load_input(lease)
    expected = sample_input(16, 24, seed=3)
    np.testing.assert_array_equal(stored.frames, expected.frames)
    np.testing.assert_array_equal(stored.trajectory, expected.trajectory)


def test_the_request_id_is_stored_with_the_job_and_its_lease(queue: JobQueue) -> None:
    job, _ = queue.submit(SPEC, sample_input(16, 24), request_id="req-42")
    anonymous = submit(queue, seed=1)
    assert job.request_id == "req-42" and queue.get(job.id).request_id == "req-42"
    assert queue.get(anonymous).request_id is None
    first, second = queue.claim("w1", "cpu", 2)
    assert (first.job_id, first.request_id) == (job.id, "req-42")
    assert (second.job_id, second.request_id) == (anonymous, None)


def test_idempotency_key_returns_the_same_job(queue: JobQueue) -> None:
    payload = sample_input(16, 24)
    job, created = queue.submit(SPEC, payload, idempotency_key="key-1", fingerprint="abc")
    again, created_again = queue.submit(SPEC, payload, idempotency_key="key-1", fingerprint="abc")
    assert created and not created_again and again.id == job.id
    with pytest.raises(IdempotencyConflictError):
        queue.submit(SPEC, payload, idempotency_key="key-1", fingerprint="different")
    other, created_other = queue.submit(SPEC, payload, idempotency_key="key-2", fingerprint="abc")
    assert created_other and other.id != job.id


def test_claim_batches_only_compatible_jobs_oldest_first(queue: JobQueue) -> None:
    a = submit(queue)
    b = submit(queue, steps=8)
    c = submit(queue, seed=5)
    d = submit(queue, preset="paper")
    e = submit(queue, height=32)
    batch = queue.claim("w1", "cpu", 4)
    assert [lease.job_id for lease in batch] == [a, c]
    assert all(lease.attempt == 1 and lease.spec.batch_key == SPEC.batch_key for lease in batch)
    assert [lease.job_id for lease in queue.claim("w1", "cpu", 4)] == [b]
    assert [lease.job_id for lease in queue.claim("w1", "cpu", 4)] == [e]
    assert queue.claim("w1", "cpu", 4) == []
    assert [lease.job_id for lease in queue.claim("w2", "paper", 4)] == [d]
    running = queue.get(a)
    assert running.status is JobStatus.RUNNING and running.started_at is not None
    assert running.queue_position is None


def test_claim_respects_max_jobs(queue: JobQueue) -> None:
    ids = [submit(queue, seed=i) for i in range(5)]
    assert [lease.job_id for lease in queue.claim("w1", "cpu", 2)] == ids[:2]
    assert [lease.job_id for lease in queue.claim("w1", "cpu", 2)] == ids[2:4]
    assert [lease.job_id for lease in queue.claim("w1", "cpu", 2)] == ids[4:]


def test_progress_and_completion_with_the_current_lease(queue: JobQueue) -> None:
    job_id = submit(queue)
    (lease,) = queue.claim("w1", "cpu", 1)
    assert queue.report_progress([lease], 2, 4) == set()
    job = queue.get(job_id)
    assert (job.progress_step, job.progress_total) == (2, 4)
    assert queue.complete(lease, b"mp4 bytes")
    done = queue.get(job_id)
    assert done.status is JobStatus.SUCCEEDED and done.progress_step == 4 and done.video_bytes == 9
    assert done.finished_at is not None and done.expires_at == pytest.approx(done.finished_at + 24 * 3600)
    assert queue.read_video(job_id) == b"mp4 bytes"
    # Terminal: a second completion and late progress are refused.
    assert not queue.complete(lease, b"other")
    assert queue.report_progress([lease], 3, 4) == {job_id}
    assert queue.read_video(job_id) == b"mp4 bytes"


def test_expired_lease_is_reclaimed_and_the_stale_worker_is_fenced(make_queue) -> None:
    queue = make_queue(lease_s=0.3)
    job_id = submit(queue)
    (stale,) = queue.claim("dead-worker", "cpu", 1)
    assert queue.claim("w2", "cpu", 1) == []  # still leased
    time.sleep(0.45)
    (fresh,) = queue.claim("w2", "cpu", 1)
    assert fresh.job_id == job_id and fresh.attempt == 2 and fresh.token != stale.token
    assert queue.heartbeat([stale]) == set()
    assert queue.report_progress([stale], 1, 4) == {job_id}
    assert not queue.complete(stale, b"from the stale worker")
    assert not queue.fail(stale, "runner_error", "late", retry=False)
    assert queue.complete(fresh, b"from the new owner")
    job = queue.get(job_id)
    assert job.status is JobStatus.SUCCEEDED and job.reclaims == 1 and job.attempts == 2
    assert queue.read_video(job_id) == b"from the new owner"


def test_heartbeats_keep_a_long_job(make_queue) -> None:
    queue = make_queue(lease_s=0.4)
    job_id = submit(queue)
    (lease,) = queue.claim("w1", "cpu", 1)
    for _ in range(5):
        time.sleep(0.15)
        assert queue.heartbeat([lease]) == {job_id}
        assert queue.claim("w2", "cpu", 1) == []
    assert queue.complete(lease, b"ok")


def test_a_retried_job_is_claimed_alone(make_queue) -> None:
    queue = make_queue(lease_s=0.3)
    first, second = submit(queue), submit(queue, seed=1)
    assert len(queue.claim("dead-worker", "cpu", 4)) == 2
    time.sleep(0.45)
    third = submit(queue, seed=2)
    (alone,) = queue.claim("w2", "cpu", 4)
    assert alone.job_id == first
    (alone_too,) = queue.claim("w2", "cpu", 4)
    assert alone_too.job_id == second
    assert [lease.job_id for lease in queue.claim("w2", "cpu", 4)] == [third]


def test_poison_job_fails_after_the_attempts_cap_without_blocking_others(make_queue) -> None:
    queue = make_queue(lease_s=0.25, max_attempts=2)
    poison = submit(queue)
    for attempt in (1, 2):
        (lease,) = queue.claim(f"crashing-{attempt}", "cpu", 1)
        assert lease.job_id == poison and lease.attempt == attempt
        time.sleep(0.35)  # the worker "died": no heartbeat, no completion
    healthy = submit(queue, seed=1)
    (lease,) = queue.claim("w3", "cpu", 1)
    assert lease.job_id == healthy
    failed = queue.get(poison)
    assert failed.status is JobStatus.FAILED
    assert failed.error.code == ErrorCode.ATTEMPTS_EXHAUSTED.value
    assert "gave up after 2 attempts" in failed.error.message
    assert failed.finished_at is not None


def test_fail_with_retry_requeues_until_the_cap(make_queue) -> None:
    queue = make_queue(max_attempts=2)
    job_id = submit(queue)
    (lease,) = queue.claim("w1", "cpu", 1)
    assert queue.fail(lease, ErrorCode.RUNNER_ERROR.value, "RuntimeError: out of memory", retry=True)
    job = queue.get(job_id)
    assert job.status is JobStatus.QUEUED and job.queue_position == 0 and job.error is None
    (lease,) = queue.claim("w1", "cpu", 1)
    assert lease.attempt == 2
    assert queue.fail(lease, ErrorCode.RUNNER_ERROR.value, "RuntimeError: out of memory", retry=True)
    job = queue.get(job_id)
    assert job.status is JobStatus.FAILED
    assert job.error.code == "runner_error" and "out of memory" in job.error.message
    assert queue.claim("w1", "cpu", 1) == []


def test_cancel_queued_is_immediate(queue: JobQueue) -> None:
    job_id, other = submit(queue), submit(queue, seed=1)
    canceled = queue.cancel(job_id)
    assert canceled.status is JobStatus.CANCELED and canceled.finished_at is not None
    assert queue.get(other).queue_position == 0
    assert [lease.job_id for lease in queue.claim("w1", "cpu", 4)] == [other]
    assert queue.cancel(job_id).status is JobStatus.CANCELED  # idempotent
    assert queue.cancel("sim_unknown") is None


def test_cancel_running_is_seen_at_the_next_step(queue: JobQueue) -> None:
    job_id, other = submit(queue), submit(queue, seed=1)
    leases = queue.claim("w1", "cpu", 4)
    assert queue.report_progress(leases, 1, 4) == set()
    job = queue.cancel(job_id)
    assert job.status is JobStatus.RUNNING and job.cancel_requested
    assert queue.report_progress(leases, 2, 4) == {job_id}
    assert queue.mark_canceled(leases[0])
    assert queue.get(job_id).status is JobStatus.CANCELED
    assert queue.complete(leases[1], b"video")
    assert queue.get(other).status is JobStatus.SUCCEEDED


def test_release_returns_the_job_without_counting_the_attempt(queue: JobQueue) -> None:
    job_id = submit(queue)
    (lease,) = queue.claim("w1", "cpu", 1)
    assert queue.release(lease)
    job = queue.get(job_id)
    assert job.status is JobStatus.QUEUED and job.attempts == 0
    (again,) = queue.claim("w2", "cpu", 1)
    assert again.job_id == job_id and again.attempt == 1
    assert not queue.complete(lease, b"stale")
    assert queue.complete(again, b"ok")


def test_list_is_newest_first_with_pagination(queue: JobQueue) -> None:
    ids = [submit(queue, seed=i) for i in range(5)]
    page, cursor = queue.list_jobs(2)
    assert [job.id for job in page] == ids[:2:-1] and cursor is not None
    page2, cursor2 = queue.list_jobs(2, cursor)
    assert [job.id for job in page2] == [ids[2], ids[1]] and cursor2 is not None
    page3, cursor3 = queue.list_jobs(2, cursor2)
    assert [job.id for job in page3] == [ids[0]] and cursor3 is None
    everything, end = queue.list_jobs(10)
    assert len(everything) == 5 and end is None


def test_results_expire_after_retention(make_queue) -> None:
    queue = make_queue(retention_s=0.3)
    job_id = submit(queue)
    (lease,) = queue.claim("w1", "cpu", 1)
    assert queue.complete(lease, b"video")
    assert queue.read_video(job_id) == b"video"
    time.sleep(0.45)
    assert queue.get(job_id).status is JobStatus.EXPIRED
    assert queue.read_video(job_id) is None
    assert queue.purge_expired() == 1
    assert queue.get(job_id).status is JobStatus.EXPIRED  # the record stays for the 410


def test_stats(queue: JobQueue) -> None:
    submit(queue)
    submit(queue, seed=1)
    submit(queue, preset="paper")
    queue.claim("w1", "cpu", 1)
    stats = queue.stats("cpu")
    assert (stats.queued, stats.running) == (1, 1)
    assert stats.oldest_queued_age_s is not None and stats.oldest_queued_age_s >= 0
    everything = queue.stats()
    assert (everything.queued, everything.running) == (2, 1)


def test_concurrent_claims_never_share_a_job(make_queue) -> None:
    first = make_queue()
    ids = {submit(first, seed=i) for i in range(24)}
    queues = [first, make_queue(), make_queue()]
    claimed: list[str] = []
    lock = threading.Lock()

    def drain(queue: JobQueue, name: str) -> None:
        while leases := queue.claim(name, "cpu", 3):
            with lock:
                claimed.extend(lease.job_id for lease in leases)
            for lease in leases:
                assert queue.complete(lease, b"v")

    threads = [threading.Thread(target=drain, args=(q, f"w{i}")) for i, q in enumerate(queues)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert sorted(claimed) == sorted(ids)
    assert all(first.get(job_id).status is JobStatus.SUCCEEDED for job_id in ids)


def test_state_survives_reopening(make_queue) -> None:
    queue = make_queue()
    finished, waiting = submit(queue), submit(queue, steps=8)
    (lease,) = queue.claim("w1", "cpu", 1)
    assert lease.job_id == finished
    queue.release(lease)
    (lease,) = queue.claim("w1", "cpu", 1)
    assert queue.complete(lease, b"done")
    queue.close()
    reopened = make_queue()
    assert reopened.get(waiting).status is JobStatus.QUEUED
    assert reopened.get(finished).status is JobStatus.SUCCEEDED
    assert reopened.read_video(finished) == b"done"


def test_a_job_table_of_an_earlier_version_is_migrated(tmp_path) -> None:
    import sqlite3

    from worker.queue.sqlite import ADDED_COLUMNS, SCHEMA, SQLiteJobQueue

    old_schema = SCHEMA.replace(",\n    request_id TEXT", "")
    assert "request_id" not in old_schema and set(ADDED_COLUMNS) == {"request_id"}
    with sqlite3.connect(tmp_path / "jobs.db") as connection:
        connection.executescript(old_schema)
        connection.execute(
            "INSERT INTO jobs (id, status, preset, height, width, steps, seed, fps, created_at, "
            "progress_total) VALUES ('sim_old', 'queued', 'cpu', 16, 24, 4, 0, 2.0, 1.0, 4)"
        )
    queue = SQLiteJobQueue(tmp_path / "jobs.db", tmp_path / "videos")
    old = queue.get("sim_old")
    assert old is not None and old.status is JobStatus.QUEUED and old.request_id is None
    job, _ = queue.submit(SPEC, sample_input(16, 24), request_id="req-new")
    assert queue.get(job.id).request_id == "req-new"
    queue.close()


def test_unreachable_redis_raises_queue_unavailable() -> None:
    queue = RedisJobQueue("redis://127.0.0.1:1/0")
    with pytest.raises(QueueUnavailableError):
        queue.ping()
    with pytest.raises(QueueUnavailableError):
        queue.submit(SPEC, sample_input(16, 24))
    with pytest.raises(QueueUnavailableError):
        queue.get("sim_x")


def test_open_queue_picks_the_backend(tmp_path) -> None:
    from worker.queue.sqlite import SQLiteJobQueue

    assert isinstance(open_queue(None, tmp_path), SQLiteJobQueue)
    assert isinstance(open_queue("redis://127.0.0.1:6379/15", tmp_path), RedisJobQueue)
    with pytest.raises(ValueError, match="unsupported queue URL"):
        open_queue("amqp://x", tmp_path)


def test_every_observed_transition_is_in_the_table(make_queue) -> None:
    from worker.jobs import TRANSITIONS, can_transition

    queue = make_queue(lease_s=0.2, retention_s=0.3)
    job_id = submit(queue)
    seen = [queue.get(job_id).status]

    def record() -> None:
        status = queue.get(job_id).status
        assert can_transition(seen[-1], status) or status is seen[-1], f"{seen[-1]} -> {status}"
        seen.append(status)

    (lease,) = queue.claim("w1", "cpu", 1)
    record()
    queue.release(lease)
    record()
    queue.claim("w1", "cpu", 1)
    record()
    time.sleep(0.3)
    (lease,) = queue.claim("w2", "cpu", 1)  # reclaimed: running -> running
    record()
    queue.fail(lease, "runner_error", "boom", retry=True)
    record()
    (lease,) = queue.claim("w2", "cpu", 1)
    record()
    queue.complete(lease, b"v")
    record()
    time.sleep(0.4)
    queue.purge_expired()
    record()
    assert [status.value for status in seen] == [
        "queued", "running", "queued", "running", "running", "queued", "running", "succeeded", "expired"
    ]  # fmt: skip
    assert all(
        not TRANSITIONS[status] for status in (JobStatus.FAILED, JobStatus.CANCELED, JobStatus.EXPIRED)
    )


def test_the_redis_scripts_are_lua_files_shipped_as_package_data() -> None:
    import fnmatch
    import tomllib
    from pathlib import Path

    from worker.queue.redis import SCRIPT_NAMES, SCRIPTS

    root = Path(__file__).parents[2]
    patterns = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["*"]
    lua = sorted((root / "worker" / "queue" / "lua").glob("*.lua"))
    assert {path.stem for path in lua} == {"prelude", *SCRIPT_NAMES}
    assert all(any(fnmatch.fnmatch(path.name, pattern) for pattern in patterns) for path in lua)
    assert all(
        script.startswith("-- Shared helpers") and "redis.call" in script for script in SCRIPTS.values()
    )
