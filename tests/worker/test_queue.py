"""One suite over both queue backends: delivery, leases, fencing, batching, attempts, cancel, expiry."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import redis

from tests.worker.conftest import REDIS_BACKENDS
from tools.testkit import sample_input
from worker.jobs import ANONYMOUS, ErrorCode, JobSpec, JobStatus, WebhookStatus
from worker.queue import (
    IdempotencyConflictError,
    JobQueue,
    OwnerQueueFullError,
    QueueConfig,
    QueueUnavailableError,
    open_queue,
)
from worker.queue.redis import RedisJobQueue
from worker.queue.redis_keys import glob_escape

SPEC = JobSpec(preset="cpu", height=16, width=24, steps=4, seed=0, fps=2.0)


@pytest.fixture(params=["sqlite", *REDIS_BACKENDS])
def backend(request: pytest.FixtureRequest) -> str:
    """Every test here runs on SQLite and on each Redis variant (conftest.REDIS_BACKENDS)."""
    return request.param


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


# The job table as the first two releases wrote it (release 2 added request_id), kept verbatim: a
# file written by either must open, its jobs readable by the anonymous owner.
FIRST_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    status TEXT NOT NULL,
    preset TEXT NOT NULL,
    height INTEGER NOT NULL,
    width INTEGER NOT NULL,
    steps INTEGER NOT NULL,
    seed INTEGER NOT NULL,
    fps REAL NOT NULL,
    payload BLOB,
    idempotency_key TEXT UNIQUE,
    fingerprint TEXT NOT NULL DEFAULT '',
    created_at REAL NOT NULL,
    started_at REAL,
    finished_at REAL,
    expires_at REAL,
    progress_step INTEGER NOT NULL DEFAULT 0,
    progress_total INTEGER NOT NULL DEFAULT 0,
    attempts INTEGER NOT NULL DEFAULT 0,
    reclaims INTEGER NOT NULL DEFAULT 0,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    lease_token TEXT,
    lease_expires_at REAL,
    worker_id TEXT,
    error_code TEXT,
    error_message TEXT,
    video_bytes INTEGER
);
CREATE INDEX IF NOT EXISTS jobs_claim ON jobs (preset, status, seq);
CREATE INDEX IF NOT EXISTS jobs_expiry ON jobs (status, expires_at);
"""
SECOND_SCHEMA = FIRST_SCHEMA.replace(
    "    video_bytes INTEGER\n", "    video_bytes INTEGER,\n    request_id TEXT\n"
)


@pytest.mark.parametrize("old_schema", [FIRST_SCHEMA, SECOND_SCHEMA], ids=["first", "with-request-id"])
def test_a_job_table_of_an_earlier_version_is_migrated(tmp_path, old_schema: str) -> None:
    import sqlite3

    from worker.jobs import ANONYMOUS
    from worker.queue.sqlite import SCHEMA_VERSION, SQLiteJobQueue

    payload = sample_input(16, 24).to_bytes()
    with sqlite3.connect(tmp_path / "jobs.db") as connection:
        connection.executescript(old_schema)
        connection.execute(
            "INSERT INTO jobs (id, status, preset, height, width, steps, seed, fps, payload, "
            "idempotency_key, fingerprint, created_at, progress_total) "
            "VALUES ('sim_old', 'queued', 'cpu', 16, 24, 4, 0, 2.0, ?, 'retry-1', 'fp', ?, 4)",
            (payload, time.time()),
        )
        connection.execute(
            "INSERT INTO jobs (id, status, preset, height, width, steps, seed, fps, created_at, "
            "progress_total, finished_at, expires_at, video_bytes) "
            "VALUES ('sim_done', 'succeeded', 'cpu', 16, 24, 4, 0, 2.0, 1.0, 4, 2.0, ?, 5)",
            (time.time() + 3600,),
        )
        (tmp_path / "videos").mkdir()
        (tmp_path / "videos" / "sim_done.mp4").write_bytes(b"old!!")
    queue = SQLiteJobQueue(tmp_path / "jobs.db", tmp_path / "videos")
    old = queue.get("sim_old", owner=ANONYMOUS)
    assert old is not None and old.status is JobStatus.QUEUED and old.request_id is None
    assert old.owner == ANONYMOUS and old.webhook_url is None
    assert queue.get("sim_old", owner="tenant-b") is None
    assert queue.read_video("sim_done", owner=ANONYMOUS) == b"old!!"
    assert [job.id for job in queue.list_jobs(10, owner=ANONYMOUS)[0]] == ["sim_done", "sim_old"]
    assert queue.list_jobs(10, owner="tenant-b") == ([], None)
    # Its idempotency key still replays for the anonymous owner, and is free for any other.
    again, created = queue.submit(SPEC, sample_input(16, 24), "retry-1", "fp")
    assert not created and again.id == "sim_old"
    other, created = queue.submit(SPEC, sample_input(16, 24), "retry-1", "fp", owner="tenant-b")
    assert created and other.id != "sim_old" and other.owner == "tenant-b"
    # The file now has the current version (and opens again); new jobs sort after the old ones.
    (lease,) = queue.claim("w1", "cpu", 1)
    assert lease.job_id == "sim_old" and lease.owner == ANONYMOUS
    assert queue.load_input(lease).frames.shape == (4, 16, 24, 3)
    queue.close()
    with sqlite3.connect(tmp_path / "jobs.db") as connection:
        assert connection.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        seqs = dict(connection.execute("SELECT id, seq FROM jobs"))
    assert seqs[other.id] > seqs["sim_old"] and seqs[other.id] > seqs["sim_done"]
    reopened = SQLiteJobQueue(tmp_path / "jobs.db", tmp_path / "videos")
    assert reopened.get("sim_old").status is JobStatus.RUNNING
    reopened.close()


def test_a_job_table_of_a_newer_version_is_refused(tmp_path) -> None:
    import sqlite3

    from worker.queue.sqlite import SCHEMA_VERSION, SQLiteJobQueue

    SQLiteJobQueue(tmp_path / "jobs.db", tmp_path / "videos").close()
    with sqlite3.connect(tmp_path / "jobs.db") as connection:
        connection.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    with pytest.raises(QueueUnavailableError, match="newer than this code"):
        SQLiteJobQueue(tmp_path / "jobs.db", tmp_path / "videos")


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
        script.startswith("#!lua\n-- Shared helpers") and "redis.call" in script
        for script in SCRIPTS.values()
    )


def test_no_script_builds_a_key_name() -> None:
    """Redis Cluster runs a script on the node of its declared KEYS; a key built inside Lua (from a
    prefix argument or a field's value) may live elsewhere, so every key is named in Python."""
    import re

    from worker.queue.redis import SCRIPTS

    for name, script in SCRIPTS.items():
        assert not re.search(r"'[a-z_]+:'", script), f"{name}.lua builds a key from a literal like 'job:'"
        assert ".. id" not in script and "P .." not in script, name


# --- owners ---------------------------------------------------------------------------------------


def test_an_owner_sees_only_its_own_jobs(queue: JobQueue) -> None:
    mine, _ = queue.submit(SPEC, sample_input(16, 24), owner="tenant-a")
    theirs, _ = queue.submit(spec(seed=1), sample_input(16, 24), owner="tenant-b")
    anonymous = submit(queue, seed=2)
    assert queue.get(mine.id, owner="tenant-a").owner == "tenant-a"
    assert queue.get(mine.id, owner="tenant-b") is None
    assert queue.get(mine.id).owner == "tenant-a"  # no owner: the workers' view
    assert queue.get(anonymous, owner=ANONYMOUS).owner == ANONYMOUS
    assert [job.id for job in queue.list_jobs(10, owner="tenant-a")[0]] == [mine.id]
    assert [job.id for job in queue.list_jobs(10, owner="tenant-b")[0]] == [theirs.id]
    assert [job.id for job in queue.list_jobs(10)[0]] == [anonymous]
    # Another owner's cancel changes nothing and answers as for an unknown job.
    assert queue.cancel(mine.id, owner="tenant-b") is None
    assert queue.get(mine.id).status is JobStatus.QUEUED
    assert queue.cancel(mine.id, owner="tenant-a").status is JobStatus.CANCELED
    assert queue.get(theirs.id).queue_position == 0  # positions count every owner's queued jobs
    (lease,) = queue.claim("w1", "cpu", 1)
    assert (lease.job_id, lease.owner) == (theirs.id, "tenant-b")
    assert queue.complete(lease, b"video of b")
    assert queue.read_video(theirs.id, owner="tenant-a") is None
    assert queue.read_video(theirs.id, owner="tenant-b") == b"video of b"
    counts = queue.queued_by_owner(["tenant-a", "tenant-b", ANONYMOUS, "nobody"])
    assert counts == {"tenant-a": 0, "tenant-b": 0, ANONYMOUS: 1, "nobody": 0}


def test_idempotency_keys_are_per_owner(queue: JobQueue) -> None:
    payload = sample_input(16, 24)
    first, _ = queue.submit(SPEC, payload, "same-key", "fp-a", owner="tenant-a")
    second, created = queue.submit(SPEC, payload, "same-key", "fp-b", owner="tenant-b")
    assert created and second.id != first.id and second.owner == "tenant-b"
    replay, created = queue.submit(SPEC, payload, "same-key", "fp-a", owner="tenant-a")
    assert not created and replay.id == first.id
    with pytest.raises(IdempotencyConflictError):
        queue.submit(SPEC, payload, "same-key", "fp-a", owner="tenant-b")


def test_an_owner_cap_refuses_new_jobs_but_not_replays(queue: JobQueue) -> None:
    payload = sample_input(16, 24)
    first, _ = queue.submit(SPEC, payload, "k1", "fp", owner="tenant-a", max_owner_queued=2)
    queue.submit(spec(seed=1), payload, owner="tenant-a", max_owner_queued=2)
    with pytest.raises(OwnerQueueFullError) as full:
        queue.submit(spec(seed=2), payload, owner="tenant-a", max_owner_queued=2)
    assert (full.value.queued, full.value.limit) == (2, 2)
    replay, created = queue.submit(SPEC, payload, "k1", "fp", owner="tenant-a", max_owner_queued=2)
    assert not created and replay.id == first.id
    queue.submit(SPEC, payload, owner="tenant-b", max_owner_queued=2)  # other owners are not held up
    (lease,) = queue.claim("w1", "cpu", 1)  # a running job no longer waits: room for one more
    assert lease.job_id == first.id
    queue.submit(spec(seed=3), payload, owner="tenant-a", max_owner_queued=2)
    assert queue.queued_by_owner(["tenant-a", "tenant-b"]) == {"tenant-a": 2, "tenant-b": 1}


def test_the_owner_cap_holds_under_concurrent_submits(make_queue) -> None:
    queues = [make_queue() for _ in range(4)]
    accepted: list[str] = []
    lock = threading.Lock()

    def submit_many(queue: JobQueue) -> None:
        for seed in range(5):
            try:
                job, _ = queue.submit(
                    spec(seed=seed), sample_input(16, 24), owner="greedy", max_owner_queued=7
                )
            except OwnerQueueFullError:
                continue
            with lock:
                accepted.append(job.id)

    threads = [threading.Thread(target=submit_many, args=(queue,)) for queue in queues]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(accepted) == 7 and queues[0].queued_by_owner(["greedy"]) == {"greedy": 7}


def test_owner_names_are_checked(queue: JobQueue) -> None:
    for bad in ("", "a:b", "{tag}", "with space", "x" * 65):
        with pytest.raises(ValueError, match="owner"):
            queue.submit(SPEC, sample_input(16, 24), owner=bad)


# --- webhooks -------------------------------------------------------------------------------------


def test_a_webhook_is_due_once_the_job_is_terminal_and_held_while_sent(queue: JobQueue) -> None:
    job, _ = queue.submit(SPEC, sample_input(16, 24), owner="tenant-a", webhook_url="http://hooks.test/a")
    plain = submit(queue, seed=1)
    assert job.webhook_url == "http://hooks.test/a" and job.webhook_status is WebhookStatus.PENDING
    assert queue.get(plain).webhook_status is None
    assert queue.claim_webhooks(time.time(), 10, 5.0) == []  # queued: nothing to say yet
    leases = queue.claim("w1", "cpu", 2)
    assert queue.claim_webhooks(time.time(), 10, 5.0) == []  # running
    assert all(queue.complete(lease, b"v") for lease in leases)
    (due,) = queue.claim_webhooks(time.time(), 10, 5.0)
    assert due.id == job.id and due.status is JobStatus.SUCCEEDED and due.webhook_attempts == 0
    assert queue.claim_webhooks(time.time(), 10, 5.0) == []  # held by the first dispatcher
    queue.finish_webhook(job.id, False, "HTTP 500", retry_at=time.time() + 0.2)
    failed_once = queue.get(job.id)
    assert failed_once.webhook_attempts == 1 and failed_once.webhook_error == "HTTP 500"
    assert queue.claim_webhooks(time.time(), 10, 5.0) == []  # not due before retry_at
    time.sleep(0.3)
    (again,) = queue.claim_webhooks(time.time(), 10, 5.0)
    assert again.webhook_attempts == 1
    queue.finish_webhook(job.id, True, None, None)
    delivered = queue.get(job.id)
    assert delivered.webhook_status is WebhookStatus.DELIVERED and delivered.webhook_attempts == 2
    assert delivered.webhook_error is None
    queue.finish_webhook(job.id, False, "late", None)  # after delivery: nothing changes
    assert queue.get(job.id).webhook_status is WebhookStatus.DELIVERED
    assert queue.claim_webhooks(time.time() + 3600, 10, 5.0) == []


def test_canceled_and_failed_jobs_call_their_webhooks_until_the_last_try(make_queue) -> None:
    queue = make_queue(max_attempts=1)
    canceled, _ = queue.submit(SPEC, sample_input(16, 24), webhook_url="http://hooks.test/c")
    failing, _ = queue.submit(spec(steps=8), sample_input(16, 24), webhook_url="http://hooks.test/f")
    queue.cancel(canceled.id)
    (lease,) = queue.claim("w1", "cpu", 1)
    assert lease.job_id == failing.id
    queue.fail(lease, "runner_error", "boom", retry=True)  # its last attempt: failed for good
    due = {job.id: job.status for job in queue.claim_webhooks(time.time(), 10, 5.0)}
    assert due == {canceled.id: JobStatus.CANCELED, failing.id: JobStatus.FAILED}
    queue.finish_webhook(canceled.id, False, "connection refused", None)
    gave_up = queue.get(canceled.id)
    assert gave_up.webhook_status is WebhookStatus.FAILED and gave_up.webhook_error == "connection refused"
    assert [job.id for job in queue.claim_webhooks(time.time() + 3600, 10, 5.0)] == [failing.id]


# --- Redis only -----------------------------------------------------------------------------------


def redis_queue(queue: JobQueue) -> RedisJobQueue:
    assert isinstance(queue, RedisJobQueue)
    return queue


def test_a_prefix_has_a_hash_tag_or_says_it_is_not_cluster_safe() -> None:
    from worker.queue.redis_keys import DEFAULT_PREFIX, RedisKeys, hash_tag, untagged

    assert RedisKeys(DEFAULT_PREFIX).cluster_safe and hash_tag(DEFAULT_PREFIX) == "worlddrive:sim"
    assert untagged(DEFAULT_PREFIX) == "worlddrive:sim:"  # the old default, moved on first use
    assert not RedisKeys("worlddrive:sim:").cluster_safe and untagged("worlddrive:sim:") is None
    for broken in ("a{b:", "a{}b:", ""):  # a brace without a tag (an empty one is none) is a mistake
        with pytest.raises(ValueError):
            RedisKeys(broken)
    with pytest.raises(ValueError, match="hash tag"):
        RedisJobQueue("redis+cluster://127.0.0.1:1", prefix="worlddrive:sim:")


@pytest.mark.parametrize("backend", ["redis-hash-tag", "redis-cluster"])
def test_every_key_of_a_hash_tagged_queue_is_in_one_slot(backend: str, make_queue) -> None:
    from redis.crc import key_slot

    queue = redis_queue(make_queue(lease_s=0.2, retention_s=0.3))
    assert queue.keys.cluster_safe
    for seed in range(3):
        queue.submit(
            spec(seed=seed), sample_input(16, 24), f"key-{seed}", owner=f"t{seed}", webhook_url="http://h/x"
        )
    leases = queue.claim("w1", "cpu", 3)
    queue.complete(leases[0], b"v")
    queue.release(leases[1])
    queue.cancel(leases[2].job_id)
    queue.claim_webhooks(time.time(), 10, 1.0)
    time.sleep(0.4)
    queue.purge_expired()
    queue.prune_workers()
    names = [key.decode() for key in queue.redis.scan_iter(match=glob_escape(queue.prefix) + "*")]
    assert len(names) > 10 and all(name.startswith(queue.prefix) for name in names)
    assert len({key_slot(name.encode()) for name in names}) == 1, names


@pytest.mark.parametrize("backend", REDIS_BACKENDS)
def test_a_job_hash_without_an_owner_reads_as_anonymous(backend: str, queue: JobQueue) -> None:
    queue = redis_queue(queue)
    job_id = submit(queue)
    queue.redis.hdel(queue.keys.job(job_id), "owner")  # as the first layout wrote it
    job = queue.get(job_id, owner=ANONYMOUS)
    assert job is not None and job.owner == ANONYMOUS
    assert queue.get(job_id, owner="tenant-a") is None
    assert queue.cancel(job_id, owner="tenant-a") is None
    assert queue.cancel(job_id, owner=ANONYMOUS).status is JobStatus.CANCELED


@pytest.mark.parametrize("backend", REDIS_BACKENDS)
def test_stopped_workers_are_removed_from_the_consumer_group(backend: str, make_queue) -> None:
    queue = redis_queue(make_queue(lease_s=0.3))
    first, second = queue.keys.stream(SPEC), queue.keys.stream(spec(steps=8))
    submit(queue)
    submit(queue, steps=8)
    (dead,) = queue.claim("dead-worker", "cpu", 1)  # a consumer of the first stream, owning an entry
    (finished,) = queue.claim("finished-worker", "cpu", 1)  # of the second, done with its entry
    assert queue.complete(finished, b"v")

    def consumers() -> dict[str, set[str]]:
        return {
            stream: {c["name"].decode() for c in queue.redis.xinfo_consumers(stream, "workers")}
            for stream in (first, second)
        }

    assert consumers() == {first: {"dead-worker"}, second: {"finished-worker"}}
    assert queue.prune_workers() == 0  # nobody idle past the lease yet
    time.sleep(0.4)
    # Idle and owning nothing: removed. dead-worker still owns its job's entry, so it stays.
    assert queue.prune_workers() == 1
    assert consumers() == {first: {"dead-worker"}, second: set()}
    (reclaimed,) = queue.claim("live-worker", "cpu", 1)
    assert reclaimed.job_id == dead.job_id and queue.complete(reclaimed, b"v")
    time.sleep(0.4)
    assert queue.prune_workers() == 2  # dead-worker, and live-worker, idle now too
    assert consumers() == {first: set(), second: set()}
    submit(queue, seed=1)  # a removed consumer comes back when it reads again
    (lease,) = queue.claim("live-worker", "cpu", 1)
    assert consumers() == {first: {"live-worker"}, second: set()} and queue.complete(lease, b"v")


def write_first_layout(client: redis.Redis, prefix: str) -> dict[str, str]:
    """Three jobs as the first Redis layout stored them (no owners, one ``P jobs`` index,
    ``P idem:<key>`` holding a bare id), command for command: one queued with an idempotency key,
    one running on a worker that then died, one succeeded with its video. Returns their ids."""
    stream = f"{prefix}stream:cpu:16x24:4"
    client.xgroup_create(stream, "workers", id="0", mkstream=True)
    client.sadd(f"{prefix}streams:cpu", stream)
    ids = {}
    now = time.time()
    for name in ("succeeded", "running", "queued"):
        job_id = f"sim_legacy_{name}"
        ids[name] = job_id
        seq = client.incr(f"{prefix}seq")
        key = f"{prefix}job:{job_id}"
        client.hset(key, mapping={
            "id": job_id, "status": "queued", "preset": "cpu", "height": 16, "width": 24, "steps": 4,
            "seed": seq, "fps": "2.0", "fingerprint": f"fp-{name}", "created_at": repr(now - 10 + seq),
            "progress_step": 0, "progress_total": 4, "attempts": 0, "reclaims": 0, "cancel_requested": 0,
            "payload": sample_input(16, 24, seed=seq).to_bytes(),
        })  # fmt: skip
        entry = client.xadd(stream, {"job": job_id})
        client.hset(key, mapping={"seq": seq, "entry_id": entry, "stream": stream})
        client.zadd(f"{prefix}queued:cpu", {job_id: seq})
        client.zadd(f"{prefix}jobs", {job_id: seq})
        client.set(f"{prefix}idem:retry-{name}", job_id, px=3_600_000)
    # A worker of the old version reads the two oldest; it finishes one and dies holding the other.
    delivered = client.xreadgroup("workers", "old-worker", {stream: ">"}, count=2)[0][1]
    for (entry_id, _), name in zip(delivered, ("succeeded", "running"), strict=True):
        key = f"{prefix}job:{ids[name]}"
        client.zrem(f"{prefix}queued:cpu", ids[name])
        client.zadd(f"{prefix}running:cpu", {ids[name]: int(client.hget(key, "seq"))})
        client.hset(key, mapping={
            "status": "running", "attempts": 1, "lease_token": "old-token", "worker_id": "old-worker",
            "started_at": repr(now), "lease_expires_at": repr(now),
        })  # fmt: skip
        if name == "succeeded":
            client.set(f"{prefix}video:{ids[name]}", b"old video", px=3_600_000)
            client.zrem(f"{prefix}running:cpu", ids[name])
            client.hset(key, mapping={
                "status": "succeeded", "video_bytes": 9, "progress_step": 4, "finished_at": repr(now),
                "expires_at": repr(now + 3600),
            })  # fmt: skip
            client.hdel(key, "payload", "lease_token")
            client.xack(stream, "workers", entry_id)
            client.xdel(stream, entry_id)
            client.zadd(f"{prefix}expiring", {ids[name]: now + 3600})
    return ids


@pytest.mark.parametrize("move", [True, False], ids=["to-a-hash-tag", "same-prefix"])
def test_a_queue_of_the_first_redis_layout_is_migrated(move: bool) -> None:
    from redis.crc import key_slot

    from tools.testkit import delete_prefix, redis_test_url, unique_prefix

    url = redis_test_url()
    new_prefix = unique_prefix(hash_tag=move)
    old_prefix = new_prefix.replace("{", "").replace("}", "")
    client = redis.Redis.from_url(url)
    try:
        ids = write_first_layout(client, old_prefix)
        queue = RedisJobQueue(url, prefix=new_prefix, config=QueueConfig(lease_s=0.2))
        queued = queue.get(ids["queued"], owner=ANONYMOUS)
        assert queued is not None and queued.owner == ANONYMOUS and queued.queue_position == 0
        if move:
            assert list(client.scan_iter(match=glob_escape(old_prefix) + "*")) == []
            names = [key.decode() for key in client.scan_iter(match=glob_escape(new_prefix) + "*")]
            assert len({key_slot(name.encode()) for name in names}) == 1
        assert queue.get(ids["queued"], owner="tenant-b") is None
        assert [job.id for job in queue.list_jobs(10, owner=ANONYMOUS)[0]] == [
            ids["queued"], ids["running"], ids["succeeded"]
        ]  # fmt: skip
        assert queue.list_jobs(10, owner="tenant-b") == ([], None)
        assert queue.read_video(ids["succeeded"], owner=ANONYMOUS) == b"old video"
        stats = queue.stats("cpu")
        assert (stats.queued, stats.running) == (1, 1)
        # The anonymous owner's idempotency keys still replay (and conflict); other owners' are free.
        again, created = queue.submit(SPEC, sample_input(16, 24), "retry-queued", "fp-queued")
        assert not created and again.id == ids["queued"]
        with pytest.raises(IdempotencyConflictError):
            queue.submit(SPEC, sample_input(16, 24), "retry-queued", "other")
        fresh, created = queue.submit(SPEC, sample_input(16, 24), "retry-queued", "fp-queued", owner="b")
        assert created and fresh.id not in ids.values()
        assert queue.queued_by_owner([ANONYMOUS, "b"]) == {ANONYMOUS: 1, "b": 1}
        # The dead old worker's job is reclaimed; the queued one and the new one run after it.
        time.sleep(0.3)  # its entry idles past the lease
        (reclaimed,) = queue.claim("new-worker", "cpu", 4)
        assert (reclaimed.job_id, reclaimed.owner, reclaimed.attempt) == (ids["running"], ANONYMOUS, 2)
        assert queue.complete(reclaimed, b"new video")
        batch = queue.claim("new-worker", "cpu", 4)
        assert [lease.job_id for lease in batch] == [ids["queued"], fresh.id]
        assert [lease.owner for lease in batch] == [ANONYMOUS, "b"]
        assert queue.cancel(ids["queued"], owner="b") is None
        assert all(queue.complete(lease, b"v") for lease in batch)
        assert queue.prune_workers() >= 1  # the old worker owns nothing any more
        queue.close()
        reopened = RedisJobQueue(url, prefix=new_prefix)  # a second process finds the layout current
        assert reopened.get(ids["queued"]).status is JobStatus.SUCCEEDED
        reopened.close()
    finally:
        delete_prefix(url, old_prefix)
        delete_prefix(url, new_prefix)
        client.close()
