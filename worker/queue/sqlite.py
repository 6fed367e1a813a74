"""The embedded backend: a lease queue in one SQLite file (WAL), videos as files beside it.

No server is needed, so ``worlddrive serve`` works on a laptop. Every write is one short
``BEGIN IMMEDIATE`` transaction; claims, heartbeats and completions compare the lease token
(fencing), so a worker whose lease expired cannot overwrite the job's new owner.
"""

from __future__ import annotations

import contextlib
import os
import sqlite3
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

from worker.jobs import (
    ANONYMOUS,
    ErrorCode,
    Job,
    JobError,
    JobSpec,
    JobStatus,
    Lease,
    SimulationInput,
    WebhookStatus,
    check_owner,
    new_job_id,
    new_lease_token,
)
from worker.queue.base import (
    IdempotencyConflictError,
    JobQueue,
    OwnerQueueFullError,
    QueueConfig,
    QueueStats,
    QueueUnavailableError,
)

# The job table and its indexes as this version writes them (``PRAGMA user_version`` = SCHEMA_VERSION).
# Version 2 added the owner (idempotency keys became unique per owner, which needs a table rebuild:
# SQLite cannot drop a column's UNIQUE) and the webhook columns; earlier files are migrated on open.
SCHEMA_VERSION = 2
TABLE = """
CREATE TABLE jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    owner TEXT NOT NULL DEFAULT 'anonymous',
    status TEXT NOT NULL,
    preset TEXT NOT NULL,
    height INTEGER NOT NULL,
    width INTEGER NOT NULL,
    steps INTEGER NOT NULL,
    seed INTEGER NOT NULL,
    fps REAL NOT NULL,
    payload BLOB,
    idempotency_key TEXT,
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
    video_bytes INTEGER,
    request_id TEXT,
    webhook_url TEXT,
    webhook_status TEXT,
    webhook_attempts INTEGER NOT NULL DEFAULT 0,
    webhook_next_at REAL,
    webhook_error TEXT,
    UNIQUE (owner, idempotency_key)
)
"""
INDEXES = (
    "CREATE INDEX IF NOT EXISTS jobs_claim ON jobs (preset, status, seq)",
    "CREATE INDEX IF NOT EXISTS jobs_expiry ON jobs (status, expires_at)",
    "CREATE INDEX IF NOT EXISTS jobs_owner ON jobs (owner, seq)",
    "CREATE INDEX IF NOT EXISTS jobs_owner_status ON jobs (owner, status)",
    "CREATE INDEX IF NOT EXISTS jobs_webhooks ON jobs (webhook_next_at) WHERE webhook_status = 'pending'",
)

_COLUMNS = (
    "id, owner, status, preset, height, width, steps, seed, fps, created_at, started_at, finished_at, "
    "expires_at, progress_step, progress_total, attempts, reclaims, cancel_requested, error_code, "
    "error_message, video_bytes, worker_id, request_id, webhook_url, webhook_status, webhook_attempts, "
    "webhook_error, seq"
)
_CLAIMABLE = "(status = 'queued' OR (status = 'running' AND lease_expires_at < :now))"
_TERMINAL = "('succeeded', 'failed', 'canceled', 'expired')"


def _spec(row: sqlite3.Row) -> JobSpec:
    return JobSpec(row["preset"], row["height"], row["width"], row["steps"], row["seed"], row["fps"])


class SQLiteJobQueue(JobQueue):
    """Jobs in ``db_path``; videos in ``video_dir/<id>.mp4``."""

    def __init__(self, db_path: str | Path, video_dir: str | Path, config: QueueConfig | None = None) -> None:
        self.config = config or QueueConfig()
        self.db_path = Path(db_path)
        self.video_dir = Path(video_dir)
        self.db_path.parent.mkdir(parents=True, exist_ok=True)
        self.video_dir.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        self._connections: list[sqlite3.Connection] = []
        self._lock = threading.Lock()
        try:
            self._open_schema()
        except sqlite3.Error as error:
            raise QueueUnavailableError(f"cannot create the job table in {self.db_path}: {error}") from error

    def _open_schema(self) -> None:
        """Create the job table, or bring one written by an earlier version up to SCHEMA_VERSION.

        One ``BEGIN IMMEDIATE`` transaction: of several processes opening the file at once (the API
        and its workers), the first migrates and the others find the current version. A file of a
        newer version is refused rather than written in a layout this code does not know."""
        with self._write() as connection:
            version = connection.execute("PRAGMA user_version").fetchone()[0]
            exists = connection.execute(
                "SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'jobs'"
            ).fetchone()
            if version > SCHEMA_VERSION:
                raise QueueUnavailableError(
                    f"{self.db_path} has job schema version {version}, newer than this code's "
                    f"{SCHEMA_VERSION}; run the newer worlddrive"
                )
            if exists is None:
                connection.execute(TABLE)
            elif version < SCHEMA_VERSION:
                self._rebuild(connection)
            for statement in INDEXES:
                connection.execute(statement)
            connection.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")

    @staticmethod
    def _rebuild(connection: sqlite3.Connection) -> None:
        """Copy an earlier version's job table into the current layout (SQLite's documented way to
        change constraints: new table, copy, drop, rename). Columns the old table lacks take their
        defaults: every old job's owner is ``anonymous``, which is who could read it before."""
        old = [row["name"] for row in connection.execute("PRAGMA table_info(jobs)")]
        connection.execute(TABLE.replace("CREATE TABLE jobs", "CREATE TABLE jobs_migrating", 1))
        new = {row["name"] for row in connection.execute("PRAGMA table_info(jobs_migrating)")}
        columns = ", ".join(name for name in old if name in new)
        connection.execute(f"INSERT INTO jobs_migrating ({columns}) SELECT {columns} FROM jobs")
        sequence = connection.execute("SELECT seq FROM sqlite_sequence WHERE name = 'jobs'").fetchone()
        connection.execute("DROP TABLE jobs")
        connection.execute("ALTER TABLE jobs_migrating RENAME TO jobs")
        if sequence is not None:  # keep AUTOINCREMENT past every sequence number ever handed out
            connection.execute(
                "UPDATE sqlite_sequence SET seq = MAX(seq, ?) WHERE name = 'jobs'", (sequence["seq"],)
            )

    # --- connections ----------------------------------------------------------------------------

    def _connection(self) -> sqlite3.Connection:
        connection = getattr(self._local, "connection", None)
        if connection is None:
            try:
                connection = sqlite3.connect(self.db_path, isolation_level=None, timeout=30.0)
                connection.execute("PRAGMA journal_mode=WAL")
                connection.execute("PRAGMA synchronous=NORMAL")
                connection.execute("PRAGMA busy_timeout=30000")
            except sqlite3.Error as error:
                raise QueueUnavailableError(f"cannot open {self.db_path}: {error}") from error
            connection.row_factory = sqlite3.Row
            self._local.connection = connection
            with self._lock:
                self._connections.append(connection)
        return connection

    @contextlib.contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        connection = self._connection()
        try:
            connection.execute("BEGIN IMMEDIATE")
        except sqlite3.Error as error:
            raise QueueUnavailableError(f"cannot write {self.db_path}: {error}") from error
        try:
            yield connection
        except BaseException:
            connection.execute("ROLLBACK")
            raise
        connection.execute("COMMIT")

    def _read(self, sql: str, parameters: dict | tuple = ()) -> list[sqlite3.Row]:
        try:
            return self._connection().execute(sql, parameters).fetchall()
        except sqlite3.Error as error:
            raise QueueUnavailableError(f"cannot read {self.db_path}: {error}") from error

    def _video_path(self, job_id: str) -> Path:
        return self.video_dir / f"{job_id}.mp4"

    # --- rows -> jobs ---------------------------------------------------------------------------

    def _job(self, row: sqlite3.Row, now: float) -> Job:
        status = JobStatus(row["status"])
        if status is JobStatus.SUCCEEDED and row["expires_at"] is not None and row["expires_at"] <= now:
            status = JobStatus.EXPIRED  # clients see it expired before purge_expired deletes the file
        error = JobError(row["error_code"], row["error_message"]) if row["error_code"] else None
        job = Job(
            id=row["id"],
            spec=_spec(row),
            status=status,
            created_at=row["created_at"],
            progress_step=row["progress_step"],
            progress_total=row["progress_total"],
            attempts=row["attempts"],
            reclaims=row["reclaims"],
            started_at=row["started_at"],
            finished_at=row["finished_at"],
            expires_at=row["expires_at"],
            error=error,
            cancel_requested=bool(row["cancel_requested"]),
            video_bytes=row["video_bytes"],
            worker_id=row["worker_id"],
            request_id=row["request_id"],
            owner=row["owner"],
            webhook_url=row["webhook_url"],
            webhook_status=WebhookStatus(row["webhook_status"]) if row["webhook_status"] else None,
            webhook_attempts=row["webhook_attempts"],
            webhook_error=row["webhook_error"],
        )
        if status is JobStatus.QUEUED:
            ahead = self._read(
                "SELECT COUNT(*) FROM jobs WHERE preset = ? AND status = 'queued' AND seq < ?",
                (row["preset"], row["seq"]),
            )
            job.queue_position = int(ahead[0][0])
        return job

    # --- API side -------------------------------------------------------------------------------

    def submit(
        self,
        spec: JobSpec,
        payload: SimulationInput,
        idempotency_key: str | None = None,
        fingerprint: str = "",
        request_id: str | None = None,
        *,
        owner: str = ANONYMOUS,
        webhook_url: str | None = None,
        max_owner_queued: int | None = None,
    ) -> tuple[Job, bool]:
        check_owner(owner)
        now = time.time()
        job_id = new_job_id()
        created = True
        with self._write() as connection:
            if idempotency_key is not None:
                existing = connection.execute(
                    "SELECT id, fingerprint, created_at FROM jobs WHERE owner = ? AND idempotency_key = ?",
                    (owner, idempotency_key),
                ).fetchone()
                if existing is not None and existing["created_at"] + self.config.idempotency_ttl_s > now:
                    if existing["fingerprint"] != fingerprint:
                        raise IdempotencyConflictError(idempotency_key, existing["id"])
                    job_id, created = existing["id"], False
                elif existing is not None:  # the key's window passed: it may be used again
                    connection.execute(
                        "UPDATE jobs SET idempotency_key = NULL WHERE id = ?", (existing["id"],)
                    )
            if created and max_owner_queued is not None:
                queued = connection.execute(
                    "SELECT COUNT(*) FROM jobs WHERE owner = ? AND status = 'queued'", (owner,)
                ).fetchone()[0]
                if queued >= max_owner_queued:
                    raise OwnerQueueFullError(owner, int(queued), max_owner_queued)
            if created:
                connection.execute(
                    "INSERT INTO jobs (id, owner, status, preset, height, width, steps, seed, fps, payload, "
                    "idempotency_key, fingerprint, created_at, progress_total, request_id, webhook_url, "
                    "webhook_status, webhook_next_at) "
                    "VALUES (?, ?, 'queued', ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, 0)",
                    (
                        job_id,
                        owner,
                        spec.preset,
                        spec.height,
                        spec.width,
                        spec.steps,
                        spec.seed,
                        spec.fps,
                        payload.to_bytes(),
                        idempotency_key,
                        fingerprint,
                        now,
                        spec.steps,
                        request_id,
                        webhook_url,
                        None if webhook_url is None else WebhookStatus.PENDING.value,
                    ),
                )
        job = self.get(job_id)
        assert job is not None
        return job, created

    @staticmethod
    def _owned(owner: str | None) -> tuple[str, tuple[str, ...]]:
        """The SQL condition and parameters that restrict a statement to ``owner`` (None: any)."""
        return ("", ()) if owner is None else (" AND owner = ?", (owner,))

    def get(self, job_id: str, *, owner: str | None = None) -> Job | None:
        condition, parameters = self._owned(owner)
        rows = self._read(f"SELECT {_COLUMNS} FROM jobs WHERE id = ?{condition}", (job_id, *parameters))
        return self._job(rows[0], time.time()) if rows else None

    def list_jobs(
        self, limit: int, cursor: str | None = None, *, owner: str = ANONYMOUS
    ) -> tuple[list[Job], str | None]:
        before = int(cursor) if cursor else 2**62
        rows = self._read(
            f"SELECT {_COLUMNS} FROM jobs WHERE owner = ? AND seq < ? ORDER BY seq DESC LIMIT ?",
            (owner, before, limit + 1),
        )
        now = time.time()
        jobs = [self._job(row, now) for row in rows[:limit]]
        next_cursor = str(rows[limit - 1]["seq"]) if len(rows) > limit else None
        return jobs, next_cursor

    def cancel(self, job_id: str, *, owner: str | None = None) -> Job | None:
        now = time.time()
        condition, parameters = self._owned(owner)
        with self._write() as connection:
            connection.execute(
                "UPDATE jobs SET status = 'canceled', finished_at = ?, expires_at = ?, "
                "payload = NULL, error_code = 'canceled', error_message = 'canceled before it started' "
                f"WHERE id = ? AND status = 'queued'{condition}",
                (now, now + self.config.retention_s, job_id, *parameters),
            )
            connection.execute(
                f"UPDATE jobs SET cancel_requested = 1 WHERE id = ? AND status = 'running'{condition}",
                (job_id, *parameters),
            )
        return self.get(job_id, owner=owner)

    def read_video(self, job_id: str, *, owner: str | None = None) -> bytes | None:
        job = self.get(job_id, owner=owner)
        if job is None or job.status is not JobStatus.SUCCEEDED:
            return None
        try:
            return self._video_path(job_id).read_bytes()
        except FileNotFoundError:
            return None

    def queued_by_owner(self, owners: Sequence[str]) -> dict[str, int]:
        counts = dict.fromkeys(owners, 0)
        if owners:
            marks = ", ".join("?" for _ in owners)
            for row in self._read(
                f"SELECT owner, COUNT(*) FROM jobs WHERE status = 'queued' AND owner IN ({marks}) "
                "GROUP BY owner",
                tuple(owners),
            ):
                counts[row[0]] = int(row[1])
        return counts

    # --- worker side ----------------------------------------------------------------------------

    def claim(self, worker_id: str, preset: str, max_jobs: int) -> list[Lease]:
        now = time.time()
        leases: list[Lease] = []
        with self._write() as connection:
            while True:
                head = connection.execute(
                    f"SELECT * FROM jobs WHERE preset = :preset AND {_CLAIMABLE} ORDER BY seq LIMIT 1",
                    {"preset": preset, "now": now},
                ).fetchone()
                if head is None:
                    return []
                if head["attempts"] >= self.config.max_attempts:
                    self._fail_exhausted(connection, head, now)
                    continue
                break
            rows = [head]
            if head["attempts"] == 0 and max_jobs > 1:  # a retried job runs alone
                rows += connection.execute(
                    f"SELECT * FROM jobs WHERE preset = :preset AND {_CLAIMABLE} AND attempts = 0 "
                    "AND height = :height AND width = :width AND steps = :steps AND seq > :seq "
                    "ORDER BY seq LIMIT :limit",
                    {
                        "preset": preset,
                        "now": now,
                        "height": head["height"],
                        "width": head["width"],
                        "steps": head["steps"],
                        "seq": head["seq"],
                        "limit": max_jobs - 1,
                    },
                ).fetchall()
            for row in rows:
                token = new_lease_token()
                connection.execute(
                    "UPDATE jobs SET status = 'running', lease_token = ?, lease_expires_at = ?, "
                    "worker_id = ?, attempts = attempts + 1, reclaims = reclaims + ?, "
                    "started_at = COALESCE(started_at, ?), progress_step = 0 WHERE id = ?",
                    (
                        token,
                        now + self.config.lease_s,
                        worker_id,
                        int(row["status"] == "running"),
                        now,
                        row["id"],
                    ),
                )
                leases.append(
                    Lease(row["id"], token, _spec(row), row["attempts"] + 1, row["request_id"], row["owner"])
                )
        return leases

    def _fail_exhausted(self, connection: sqlite3.Connection, row: sqlite3.Row, now: float) -> None:
        last = f" (last error: {row['error_message']})" if row["error_message"] else ""
        message = (
            f"gave up after {row['attempts']} attempts: its worker stopped or failed before finishing "
            f"each time{last}"
        )
        connection.execute(
            "UPDATE jobs SET status = 'failed', finished_at = ?, expires_at = ?, payload = NULL, "
            "lease_token = NULL, error_code = ?, error_message = ? WHERE id = ?",
            (now, now + self.config.retention_s, ErrorCode.ATTEMPTS_EXHAUSTED.value, message, row["id"]),
        )

    def load_input(self, lease: Lease) -> SimulationInput:
        rows = self._read("SELECT payload FROM jobs WHERE id = ?", (lease.job_id,))
        if not rows or rows[0]["payload"] is None:
            raise ValueError(f"job {lease.job_id} has no stored input")
        return SimulationInput.from_bytes(rows[0]["payload"])

    def heartbeat(self, leases: Sequence[Lease]) -> set[str]:
        held: set[str] = set()
        expires = time.time() + self.config.lease_s
        with self._write() as connection:
            for lease in leases:
                cursor = connection.execute(
                    "UPDATE jobs SET lease_expires_at = ? "
                    "WHERE id = ? AND lease_token = ? AND status = 'running'",
                    (expires, lease.job_id, lease.token),
                )
                if cursor.rowcount:
                    held.add(lease.job_id)
        return held

    def report_progress(self, leases: Sequence[Lease], step: int, total: int) -> set[str]:
        stop: set[str] = set()
        expires = time.time() + self.config.lease_s
        with self._write() as connection:
            for lease in leases:
                cursor = connection.execute(
                    "UPDATE jobs SET progress_step = ?, progress_total = ?, lease_expires_at = ? "
                    "WHERE id = ? AND lease_token = ? AND status = 'running' RETURNING cancel_requested",
                    (step, total, expires, lease.job_id, lease.token),
                )
                row = cursor.fetchone()
                if row is None or row[0]:
                    stop.add(lease.job_id)
        return stop

    def complete(self, lease: Lease, video: bytes) -> bool:
        now = time.time()
        final = self._video_path(lease.job_id)
        partial = final.with_name(f"{final.name}.{lease.token}.partial")
        partial.write_bytes(video)
        try:
            with self._write() as connection:
                cursor = connection.execute(
                    "UPDATE jobs SET status = 'succeeded', finished_at = ?, expires_at = ?, payload = NULL, "
                    "lease_token = NULL, progress_step = progress_total, video_bytes = ?, error_code = NULL, "
                    "error_message = NULL WHERE id = ? AND lease_token = ? AND status = 'running'",
                    (now, now + self.config.retention_s, len(video), lease.job_id, lease.token),
                )
                if cursor.rowcount:
                    os.replace(partial, final)  # inside the write lock: no other worker can race this
                    return True
            return False
        finally:
            partial.unlink(missing_ok=True)

    def fail(self, lease: Lease, code: str, message: str, retry: bool) -> bool:
        now = time.time()
        with self._write() as connection:
            row = connection.execute(
                "SELECT attempts FROM jobs WHERE id = ? AND lease_token = ? AND status = 'running'",
                (lease.job_id, lease.token),
            ).fetchone()
            if row is None:
                return False
            if retry and row["attempts"] < self.config.max_attempts:
                connection.execute(
                    "UPDATE jobs SET status = 'queued', lease_token = NULL, lease_expires_at = NULL, "
                    "progress_step = 0, error_message = ? WHERE id = ?",
                    (message, lease.job_id),
                )
            else:
                connection.execute(
                    "UPDATE jobs SET status = 'failed', finished_at = ?, expires_at = ?, payload = NULL, "
                    "lease_token = NULL, error_code = ?, error_message = ? WHERE id = ?",
                    (now, now + self.config.retention_s, code, message, lease.job_id),
                )
        return True

    def release(self, lease: Lease) -> bool:
        with self._write() as connection:
            cursor = connection.execute(
                "UPDATE jobs SET status = 'queued', lease_token = NULL, lease_expires_at = NULL, "
                "progress_step = 0, attempts = MAX(attempts - 1, 0) "
                "WHERE id = ? AND lease_token = ? AND status = 'running'",
                (lease.job_id, lease.token),
            )
            return bool(cursor.rowcount)

    def mark_canceled(self, lease: Lease) -> bool:
        now = time.time()
        with self._write() as connection:
            cursor = connection.execute(
                "UPDATE jobs SET status = 'canceled', finished_at = ?, expires_at = ?, payload = NULL, "
                "lease_token = NULL, error_code = 'canceled', error_message = ? "
                "WHERE id = ? AND lease_token = ? AND status = 'running'",
                (
                    now,
                    now + self.config.retention_s,
                    "canceled while running",
                    lease.job_id,
                    lease.token,
                ),
            )
            return bool(cursor.rowcount)

    # --- webhooks -------------------------------------------------------------------------------

    def claim_webhooks(self, now: float, limit: int, hold_s: float) -> list[Job]:
        with self._write() as connection:
            rows = connection.execute(
                f"SELECT {_COLUMNS} FROM jobs WHERE webhook_status = 'pending' AND webhook_next_at <= ? "
                f"AND status IN {_TERMINAL} ORDER BY webhook_next_at LIMIT ?",
                (now, limit),
            ).fetchall()
            for row in rows:
                connection.execute(
                    "UPDATE jobs SET webhook_next_at = ? WHERE id = ?", (now + hold_s, row["id"])
                )
            return [self._job(row, now) for row in rows]

    def finish_webhook(self, job_id: str, delivered: bool, error: str | None, retry_at: float | None) -> None:
        if delivered:
            status, next_at = WebhookStatus.DELIVERED.value, None
        elif retry_at is not None:
            status, next_at = WebhookStatus.PENDING.value, retry_at
        else:
            status, next_at = WebhookStatus.FAILED.value, None
        with self._write() as connection:
            connection.execute(
                "UPDATE jobs SET webhook_status = ?, webhook_next_at = ?, webhook_error = ?, "
                "webhook_attempts = webhook_attempts + 1 WHERE id = ? AND webhook_status = 'pending'",
                (status, next_at, None if delivered else error, job_id),
            )

    # --- housekeeping ---------------------------------------------------------------------------

    def purge_expired(self) -> int:
        now = time.time()
        with self._write() as connection:
            expired = [
                row["id"]
                for row in connection.execute(
                    "SELECT id FROM jobs WHERE status = 'succeeded' AND expires_at <= ?", (now,)
                )
            ]
            connection.execute(
                "UPDATE jobs SET status = 'expired' WHERE status = 'succeeded' AND expires_at <= ?", (now,)
            )
            gone = [
                row["id"]
                for row in connection.execute(
                    "SELECT id FROM jobs WHERE finished_at IS NOT NULL AND expires_at + ? <= ?",
                    (self.config.record_retention_s, now),
                )
            ]
            connection.execute(
                "DELETE FROM jobs WHERE finished_at IS NOT NULL AND expires_at + ? <= ?",
                (self.config.record_retention_s, now),
            )
        for job_id in expired + gone:
            self._video_path(job_id).unlink(missing_ok=True)
        return len(expired)

    def stats(self, preset: str | None = None) -> QueueStats:
        where, parameters = ("AND preset = ?", (preset,)) if preset else ("", ())
        row = self._read(
            "SELECT SUM(status = 'queued'), SUM(status = 'running'), MIN(CASE WHEN status = 'queued' "
            f"THEN created_at END) FROM jobs WHERE status IN ('queued', 'running') {where}",
            parameters,
        )[0]
        oldest = None if row[2] is None else max(0.0, time.time() - row[2])
        return QueueStats(int(row[0] or 0), int(row[1] or 0), oldest)

    def ping(self) -> None:
        self._read("SELECT 1")

    def close(self) -> None:
        with self._lock:
            for connection in self._connections:
                with contextlib.suppress(sqlite3.Error):
                    connection.close()
            self._connections.clear()
        self._local = threading.local()
