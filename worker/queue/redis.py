"""The scale-out backend: Redis Streams consumer groups, job state in hashes, videos with a TTL.

The key layout is :mod:`worker.queue.redis_keys` (every name built by one :class:`RedisKeys`). With
the default prefix ``{worlddrive:sim}:`` every key of the queue has the same hash tag, so the queue
lives in one slot and runs on Redis Cluster too (``redis+cluster://host:port``; Redis 7 or newer).

An entry stays in its stream's pending list (PEL) until the job is terminal (then ``XACK`` and
``XDEL``). Workers renew their entries' idle time with ``XCLAIM ... JUSTID`` as a heartbeat, so
``XAUTOCLAIM`` with ``min-idle-time = lease`` reclaims only jobs of workers that stopped
heartbeating. Released and retried jobs stay pending with their idle time pushed past the lease, so
the next ``claim`` reclaims them first. Each worker is a consumer of every stream it reads;
:meth:`RedisJobQueue.prune_workers` deletes consumers idle beyond the lease that own no entry (their
workers stopped), so the group does not grow with every worker ever started.

Every state change is one Lua script that checks the lease token (fencing); the scripts are the
``lua/*.lua`` files beside this module (each runs after ``lua/prelude.lua``, its shared helpers),
read once at import. A script touches only the keys it is given in KEYS, which Python names here:
a key that depends on a job (its stream, its owner's sets) is computed from the lease or from the
job's immutable fields, never built inside Lua.

A queue written by the previous layout (no owners; the default prefix without a hash tag) is
migrated the first time a process of this version uses it; see :meth:`RedisJobQueue._migrate`.
"""

from __future__ import annotations

import functools
import logging
import secrets
import threading
import time
from collections.abc import Callable, Sequence
from importlib import resources
from typing import Any, TypeVar

import redis
import redis.cluster
import redis.exceptions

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
from worker.queue.redis_keys import DEFAULT_PREFIX, RedisKeys, glob_escape, untagged

log = logging.getLogger(__name__)

GROUP = "workers"
CLUSTER_SCHEMES = ("redis+cluster://", "rediss+cluster://")
LAYOUT_VERSION = b"2"  # 1: keys without owners (and, by default, without a hash tag)
MIGRATION_LOCK_MS = 120_000
MIGRATION_WAIT_S = 150.0
EXPIRE_BATCH = 100

_LUA_DIR = resources.files("worker.queue").joinpath("lua")
_PRELUDE = _LUA_DIR.joinpath("prelude.lua").read_text()


def _script(name: str) -> str:
    """``lua/<name>.lua`` after the shared prelude (each file's header says its KEYS and ARGV). The
    ``#!lua`` line makes Redis 7 refuse, in a cluster, any key outside the declared keys' slot."""
    return "#!lua\n" + _PRELUDE + _LUA_DIR.joinpath(f"{name}.lua").read_text()


SCRIPT_NAMES = (
    "submit", "claim", "renew", "complete", "finish", "release", "cancel", "expire",
    "webhook_claim", "webhook_done", "prune",
)  # fmt: skip
SCRIPTS: dict[str, str] = {name: _script(name) for name in SCRIPT_NAMES}

T = TypeVar("T")


def _reachable(method: Callable[..., T]) -> Callable[..., T]:
    """Turn connection failures into QueueUnavailableError (the API's 503); bring the key layout up
    to date before the first operation."""

    @functools.wraps(method)
    def wrapper(self: RedisJobQueue, *args: Any, **kwargs: Any) -> T:
        try:
            self._ensure_layout()
            return method(self, *args, **kwargs)
        except (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError) as error:
            raise QueueUnavailableError(f"Redis is unreachable: {error}") from error
        except redis.exceptions.ClusterError as error:
            raise QueueUnavailableError(f"Redis Cluster is unavailable: {error}") from error

    return wrapper


def _text(value: bytes | str | None) -> str | None:
    return value.decode() if isinstance(value, bytes) else value


def _float(value: bytes | None) -> float | None:
    return None if value is None or value == b"" else float(value)


class RedisJobQueue(JobQueue):
    """Jobs in Redis at ``url``; any number of API processes and workers may share it.

    ``url`` is a redis-py URL (``redis://``, ``rediss://``, ``unix://``), or ``redis+cluster://`` /
    ``rediss+cluster://`` for Redis Cluster (which needs a ``prefix`` with a hash tag)."""

    def __init__(self, url: str, config: QueueConfig | None = None, prefix: str = DEFAULT_PREFIX) -> None:
        self.config = config or QueueConfig()
        self.keys = RedisKeys(prefix)
        self.prefix = prefix
        self.cluster = url.startswith(CLUSTER_SCHEMES)
        options: dict[str, Any] = {"socket_timeout": 5.0, "socket_connect_timeout": 2.0}
        # Replies are bytes (decode_responses off); redis-py types them as the union of every reply
        # type of every configuration, which no call site here can narrow without a cast each.
        self.redis: Any
        if self.cluster:
            if not self.keys.cluster_safe:
                raise ValueError(
                    f"Redis Cluster needs a key prefix with a hash tag, e.g. {DEFAULT_PREFIX!r}; "
                    f"{prefix!r} would spread the queue over several slots"
                )
            self.redis = redis.cluster.RedisCluster.from_url(url.replace("+cluster", "", 1), **options)
        else:
            self.redis = redis.Redis.from_url(url, health_check_interval=30, **options)
        register = self.redis.register_script
        self._scripts = {name: register(source) for name, source in SCRIPTS.items()}
        self._layout_ready = False
        self._layout_lock = threading.Lock()

    # --- keys and records -----------------------------------------------------------------------

    def _job_keys(self, job_id: str, stream: str, preset: str, owner: str) -> list[str]:
        """The six keys every script about one job takes first (``lua/prelude.lua``)."""
        keys = self.keys
        return [
            keys.job(job_id),
            stream,
            keys.queued(preset),
            keys.running(preset),
            keys.owner_queued(owner),
            keys.webhooks(),
        ]

    def _lease_keys(self, lease: Lease) -> list[str]:
        return self._job_keys(lease.job_id, self.keys.stream(lease.spec), lease.spec.preset, lease.owner)

    @property
    def _lease_ms(self) -> int:
        return max(1, int(self.config.lease_s * 1000))

    @property
    def _released_idle_ms(self) -> int:
        return self._lease_ms * 10 + 3_600_000  # well past the lease: reclaimed by the next claim

    def _record_ttl_s(self) -> int:
        return int(self.config.retention_s + self.config.record_retention_s) + 1

    def _job(self, job_id: str, fields: dict[bytes, bytes], now: float) -> Job:
        def get(name: str) -> bytes | None:
            return fields.get(name.encode())

        status = JobStatus(_text(get("status")) or "")  # callers pass records that have a status
        expires_at = _float(get("expires_at"))
        if status is JobStatus.SUCCEEDED and expires_at is not None and expires_at <= now:
            status = JobStatus.EXPIRED
        code = _text(get("error_code"))
        spec = JobSpec(
            preset=_text(get("preset")) or "",
            height=int(get("height") or 0),
            width=int(get("width") or 0),
            steps=int(get("steps") or 0),
            seed=int(get("seed") or 0),
            fps=float(get("fps") or 0),
        )
        webhook_status = _text(get("webhook_status"))
        job = Job(
            id=job_id,
            spec=spec,
            status=status,
            created_at=float(get("created_at") or 0),
            progress_step=int(get("progress_step") or 0),
            progress_total=int(get("progress_total") or 0),
            attempts=int(get("attempts") or 0),
            reclaims=int(get("reclaims") or 0),
            started_at=_float(get("started_at")),
            finished_at=_float(get("finished_at")),
            expires_at=expires_at,
            error=JobError(code, _text(get("error_message")) or "") if code else None,
            cancel_requested=get("cancel_requested") == b"1",
            video_bytes=int(video_bytes) if (video_bytes := get("video_bytes")) else None,
            worker_id=_text(get("worker_id")),
            request_id=_text(get("request_id")),
            owner=_text(get("owner")) or ANONYMOUS,  # a record of the first layout has none
            webhook_url=_text(get("webhook_url")),
            webhook_status=WebhookStatus(webhook_status) if webhook_status else None,
            webhook_attempts=int(get("webhook_attempts") or 0),
            webhook_error=_text(get("webhook_error")),
        )
        if status is JobStatus.QUEUED:
            job.queue_position = self.redis.zrank(self.keys.queued(spec.preset), job_id)
        return job

    # --- API side -------------------------------------------------------------------------------

    @_reachable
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
        keys = self.keys
        job_id = new_job_id()
        fields: dict[str, Any] = {
            "id": job_id,
            "owner": owner,
            "status": JobStatus.QUEUED.value,
            "preset": spec.preset,
            "height": spec.height,
            "width": spec.width,
            "steps": spec.steps,
            "seed": spec.seed,
            "fps": repr(float(spec.fps)),
            "fingerprint": fingerprint,
            "created_at": repr(time.time()),
            "progress_step": 0,
            "progress_total": spec.steps,
            "attempts": 0,
            "reclaims": 0,
            "cancel_requested": 0,
            "payload": payload.to_bytes(),
        }
        if request_id is not None:
            fields["request_id"] = request_id
        if webhook_url is not None:
            fields.update(webhook_url=webhook_url, webhook_status=WebhookStatus.PENDING.value)
        flat: list[Any] = [item for pair in fields.items() for item in pair]
        script_keys = [
            *self._job_keys(job_id, keys.stream(spec), spec.preset, owner),
            keys.seq(),
            keys.streams(spec.preset),
            keys.presets(),
            keys.owner_jobs(owner),
            keys.owners(),
        ]
        if idempotency_key is not None:
            script_keys.append(keys.idempotency(owner, idempotency_key))
        stale = ""
        for _ in range(2):
            outcome, value = self._scripts["submit"](
                keys=script_keys,
                args=[
                    job_id,
                    owner,
                    spec.preset,
                    fingerprint,
                    int(self.config.idempotency_ttl_s * 1000),
                    "" if max_owner_queued is None else max_owner_queued,
                    stale,
                    *flat,
                ],
            )
            if outcome == b"full":
                raise OwnerQueueFullError(owner, int(value), max_owner_queued or 0)
            existing_id = value.decode()
            if outcome == b"conflict":
                raise IdempotencyConflictError(idempotency_key or "", existing_id)
            job = self.get(existing_id)
            if job is not None:
                return job, outcome == b"created"
            stale = existing_id  # the key names a job whose record is gone: it may be used again
        raise RuntimeError(f"submit of {job_id} found neither a new nor an existing job")

    @_reachable
    def get(self, job_id: str, *, owner: str | None = None) -> Job | None:
        fields = self.redis.hgetall(self.keys.job(job_id))
        if not fields.get(b"status"):
            return None
        job = self._job(job_id, fields, time.time())
        return job if owner is None or job.owner == owner else None

    @_reachable
    def list_jobs(
        self, limit: int, cursor: str | None = None, *, owner: str = ANONYMOUS
    ) -> tuple[list[Job], str | None]:
        index = self.keys.owner_jobs(owner)
        found: list[tuple[Job, int]] = []
        upper = f"({int(cursor)}" if cursor else "+inf"
        now = time.time()
        while len(found) <= limit:
            page = self.redis.zrevrangebyscore(
                index, upper, "-inf", start=0, num=limit + 1 - len(found), withscores=True
            )
            if not page:
                break
            pipeline = self.redis.pipeline(transaction=False)
            for member, _ in page:
                pipeline.hgetall(self.keys.job(member.decode()))
            for (member, score), fields in zip(page, pipeline.execute(), strict=True):
                if fields.get(b"status"):
                    found.append((self._job(member.decode(), fields, now), int(score)))
                else:  # the record reached its TTL: drop it from the index
                    self.redis.zrem(index, member)
            upper = f"({int(page[-1][1])}"
        next_cursor = str(found[limit - 1][1]) if len(found) > limit else None
        return [job for job, _ in found[:limit]], next_cursor

    @_reachable
    def cancel(self, job_id: str, *, owner: str | None = None) -> Job | None:
        # The keys of the job's stream and sets follow from fields that never change after submit.
        preset, height, width, steps, stored_owner = self.redis.hmget(
            self.keys.job(job_id), "preset", "height", "width", "steps", "owner"
        )
        record_owner = _text(stored_owner) or ANONYMOUS
        if preset is None or (owner is not None and record_owner != owner):
            return None
        spec = JobSpec(preset.decode(), int(height), int(width), int(steps), 0, 0.0)
        now = time.time()
        self._scripts["cancel"](
            keys=self._job_keys(job_id, self.keys.stream(spec), spec.preset, record_owner),
            args=[job_id, owner or "", repr(now), repr(now + self.config.retention_s), self._record_ttl_s()],
        )
        return self.get(job_id, owner=owner)

    @_reachable
    def read_video(self, job_id: str, *, owner: str | None = None) -> bytes | None:
        job = self.get(job_id, owner=owner)
        if job is None or job.status is not JobStatus.SUCCEEDED:
            return None
        return self.redis.get(self.keys.video(job_id))

    @_reachable
    def queued_by_owner(self, owners: Sequence[str]) -> dict[str, int]:
        pipeline = self.redis.pipeline(transaction=False)
        for owner in owners:
            pipeline.zcard(self.keys.owner_queued(owner))
        return {owner: int(count) for owner, count in zip(owners, pipeline.execute(), strict=True)}

    # --- worker side ----------------------------------------------------------------------------

    def _claim_entry(
        self, stream: str, preset: str, entry_id: bytes, job_id: str, owner: str, worker_id: str
    ) -> Lease | None:
        for _ in range(2):  # a second try only if the entry named another owner than the record
            now = time.time()
            token = new_lease_token()
            reply = self._scripts["claim"](
                keys=self._job_keys(job_id, stream, preset, owner),
                args=[
                    job_id,
                    owner,
                    token,
                    worker_id,
                    repr(now),
                    repr(now + self.config.lease_s),
                    self.config.max_attempts,
                    entry_id,
                    repr(now + self.config.retention_s),
                    self._record_ttl_s(),
                ],
            )
            if reply[0] == b"owner":
                owner = reply[1].decode()
                continue
            if reply[0] != b"claimed":
                return None
            preset_, height, width, steps, seed, fps, attempts, request_id = reply[1:]
            spec = JobSpec(preset_.decode(), int(height), int(width), int(steps), int(seed), float(fps))
            return Lease(job_id, token, spec, int(attempts), _text(request_id), owner)
        return None

    @staticmethod
    def _entry_job(fields: dict[bytes, bytes]) -> tuple[str, str]:
        """(job id, owner) of a stream entry; an entry of the first layout names no owner."""
        return fields[b"job"].decode(), _text(fields.get(b"owner")) or ANONYMOUS

    def _oldest_waiting_stream(self, streams: list[str]) -> str | None:
        """The stream whose next undelivered entry is the oldest, so batches are served FIFO."""
        best: tuple[tuple[int, int], str] | None = None
        for stream in streams:
            try:
                groups = self.redis.xinfo_groups(stream)
            except redis.exceptions.ResponseError:
                continue  # the stream or its group is gone
            last = next((g["last-delivered-id"] for g in groups if g["name"] == GROUP.encode()), b"0-0")
            head = self.redis.xrange(stream, min=f"({last.decode()}", count=1)
            if head:
                milliseconds, sequence = head[0][0].decode().split("-")
                order = (int(milliseconds), int(sequence))
                if best is None or order < best[0]:
                    best = (order, stream)
        return None if best is None else best[1]

    @_reachable
    def claim(self, worker_id: str, preset: str, max_jobs: int) -> list[Lease]:
        streams = sorted(member.decode() for member in self.redis.smembers(self.keys.streams(preset)))
        # 1. A job whose worker stopped heartbeating (or that was released) is reclaimed first, alone.
        for stream in streams:
            while True:
                try:
                    reply = self.redis.xautoclaim(
                        stream, GROUP, worker_id, min_idle_time=self._lease_ms, start_id="0-0", count=1
                    )
                except redis.exceptions.ResponseError:
                    break  # no such group yet
                entries = reply[1]
                if not entries:
                    break
                entry_id, fields = entries[0]
                job_id, owner = self._entry_job(fields)
                lease = self._claim_entry(stream, preset, entry_id, job_id, owner, worker_id)
                if lease is not None:
                    return [lease]
        # 2. Otherwise up to max_jobs new entries of the stream with the oldest waiting job.
        while (stream := self._oldest_waiting_stream(streams)) is not None:
            reply = self.redis.xreadgroup(GROUP, worker_id, {stream: ">"}, count=max_jobs)
            leases = [
                lease
                for _, entries in reply
                for entry_id, fields in entries
                if (lease := self._claim_entry(stream, preset, entry_id, *self._entry_job(fields), worker_id))
            ]
            if leases:
                return leases
        return []

    @_reachable
    def load_input(self, lease: Lease) -> SimulationInput:
        data = self.redis.hget(self.keys.job(lease.job_id), "payload")
        if data is None:
            raise ValueError(f"job {lease.job_id} has no stored input")
        return SimulationInput.from_bytes(data)

    def _renew_all(self, leases: Sequence[Lease], step: int | None, total: int) -> dict[str, int]:
        expires = repr(time.time() + self.config.lease_s)
        renew = self._scripts["renew"]
        calls = [
            (self._lease_keys(lease), [lease.token, expires, "" if step is None else step, total])
            for lease in leases
        ]
        if self.cluster:  # a cluster pipeline does not load a script a node lacks (NOSCRIPT): one by one
            codes = [renew(keys=keys, args=args) for keys, args in calls]
        else:
            pipeline = self.redis.pipeline(transaction=False)
            for keys, args in calls:
                renew(keys=keys, args=args, client=pipeline)
            codes = pipeline.execute()
        return {lease.job_id: int(code) for lease, code in zip(leases, codes, strict=True)}

    @_reachable
    def heartbeat(self, leases: Sequence[Lease]) -> set[str]:
        return {job_id for job_id, code in self._renew_all(leases, None, 0).items() if code}

    @_reachable
    def report_progress(self, leases: Sequence[Lease], step: int, total: int) -> set[str]:
        return {job_id for job_id, code in self._renew_all(leases, step, total).items() if code != 1}

    @_reachable
    def complete(self, lease: Lease, video: bytes) -> bool:
        now = time.time()
        return bool(
            self._scripts["complete"](
                keys=[*self._lease_keys(lease), self.keys.video(lease.job_id), self.keys.expiring()],
                args=[
                    lease.job_id,
                    lease.token,
                    repr(now),
                    repr(now + self.config.retention_s),
                    self._record_ttl_s(),
                    int(self.config.retention_s * 1000),
                    video,
                ],
            )
        )

    def _end(self, lease: Lease, status: JobStatus, code: str, message: str, retry: bool) -> bool:
        now = time.time()
        return bool(
            self._scripts["finish"](
                keys=self._lease_keys(lease),
                args=[
                    lease.job_id,
                    lease.token,
                    repr(now),
                    repr(now + self.config.retention_s),
                    self._record_ttl_s(),
                    status.value,
                    code,
                    message,
                    self.config.max_attempts,
                    "1" if retry else "0",
                    self._released_idle_ms,
                ],
            )
        )

    @_reachable
    def fail(self, lease: Lease, code: str, message: str, retry: bool) -> bool:
        return self._end(lease, JobStatus.FAILED, code, message, retry)

    @_reachable
    def mark_canceled(self, lease: Lease) -> bool:
        return self._end(lease, JobStatus.CANCELED, ErrorCode.CANCELED.value, "canceled while running", False)

    @_reachable
    def release(self, lease: Lease) -> bool:
        return bool(
            self._scripts["release"](
                keys=self._lease_keys(lease), args=[lease.job_id, lease.token, self._released_idle_ms]
            )
        )

    # --- webhooks -------------------------------------------------------------------------------

    @_reachable
    def claim_webhooks(self, now: float, limit: int, hold_s: float) -> list[Job]:
        ids = self._scripts["webhook_claim"](
            keys=[self.keys.webhooks()], args=[repr(now), repr(now + hold_s), limit]
        )
        jobs = []
        for member in ids:
            job = self.get(member.decode())
            if job is None:  # the record reached its TTL first
                self.redis.zrem(self.keys.webhooks(), member)
            else:
                jobs.append(job)
        return jobs

    @_reachable
    def finish_webhook(self, job_id: str, delivered: bool, error: str | None, retry_at: float | None) -> None:
        if delivered:
            status = WebhookStatus.DELIVERED
        else:
            status = WebhookStatus.PENDING if retry_at is not None else WebhookStatus.FAILED
        self._scripts["webhook_done"](
            keys=[self.keys.job(job_id), self.keys.webhooks()],
            args=[job_id, status.value, repr(retry_at or 0.0), "" if delivered else (error or "")],
        )

    # --- housekeeping ---------------------------------------------------------------------------

    @_reachable
    def purge_expired(self) -> int:
        keys = self.keys
        now = time.time()
        expired = 0
        while True:  # in batches, each script declaring its jobs' keys
            ids = [
                member.decode()
                for member in self.redis.zrangebyscore(
                    keys.expiring(), "-inf", now, start=0, num=EXPIRE_BATCH
                )
            ]
            if not ids:
                break
            script_keys = [keys.expiring(), *(key for i in ids for key in (keys.job(i), keys.video(i)))]
            expired += int(self._scripts["expire"](keys=script_keys, args=[repr(now), *ids]))
            if len(ids) < EXPIRE_BATCH:
                break
        # Drop index entries of records that reached their TTL, oldest first, per owner.
        for owner in self.redis.smembers(keys.owners()):
            index = keys.owner_jobs(owner.decode())
            oldest = self.redis.zrange(index, 0, 99)
            pipeline = self.redis.pipeline(transaction=False)
            for member in oldest:
                pipeline.exists(keys.job(member.decode()))
            gone = [member for member, exists in zip(oldest, pipeline.execute(), strict=True) if not exists]
            if gone:
                self.redis.zrem(index, *gone)
        return expired

    @_reachable
    def prune_workers(self) -> int:
        """Delete, in every stream, the consumers idle beyond the lease that own no pending entry: their
        workers stopped (a live worker tries to claim from each stream of its preset at every poll,
        which resets its idle time, and renews the entries it owns). A consumer deleted while its
        worker lives is harmless: the worker's next read creates it again."""
        removed = 0
        for preset in self.redis.smembers(self.keys.presets()):
            for stream in self.redis.smembers(self.keys.streams(preset.decode())):
                try:
                    deleted = self._scripts["prune"](keys=[stream.decode()], args=[GROUP, self._lease_ms])
                except redis.exceptions.ResponseError:
                    continue  # the stream or its group is gone
                for name in deleted:
                    log.info("removed stopped worker %s from %s", name.decode(), stream.decode())
                removed += len(deleted)
        return removed

    @_reachable
    def stats(self, preset: str | None = None) -> QueueStats:
        if preset is None:
            presets = {member.decode() for member in self.redis.smembers(self.keys.presets())}
        else:
            presets = {preset}
        queued = running = 0
        oldest: float | None = None
        for name in presets:
            queued += self.redis.zcard(self.keys.queued(name))
            running += self.redis.zcard(self.keys.running(name))
            head = self.redis.zrange(self.keys.queued(name), 0, 0)
            if head:
                created = _float(self.redis.hget(self.keys.job(head[0].decode()), "created_at"))
                if created is not None:
                    age = max(0.0, time.time() - created)
                    oldest = age if oldest is None else max(oldest, age)
        return QueueStats(queued, running, oldest)

    def ping(self) -> None:
        try:
            self.redis.ping()
        except (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError) as error:
            raise QueueUnavailableError(f"Redis is unreachable: {error}") from error
        except redis.exceptions.ClusterError as error:
            raise QueueUnavailableError(f"Redis Cluster is unavailable: {error}") from error

    def close(self) -> None:
        self.redis.close()

    # --- the key layout -------------------------------------------------------------------------

    def _ensure_layout(self) -> None:
        if self._layout_ready:
            return
        with self._layout_lock:
            if not self._layout_ready:
                self._migrate()
                self._layout_ready = True

    def _migrate(self) -> None:
        """Bring a queue of the first layout to this one, once, under a lock (``P migrating``) that
        every other process opening the queue waits for:

        1. with a prefix that has a hash tag, move a queue found under the same prefix without the
           braces (``worlddrive:sim:``, the old default, to ``{worlddrive:sim}:``) by ``RENAME``: a
           queue of the old layout was never on a cluster, so every key is on one server;
        2. give every job without an owner the owner ``anonymous`` (the one who could read it before),
           index the jobs per owner, register the presets, and move the idempotency keys to the
           anonymous owner's, keeping their TTL.

        Every step can run again (a process that died half way leaves nothing the next one trips
        on). Processes of the old version must be stopped first: they would keep writing old keys."""
        keys, client = self.keys, self.redis
        if client.get(keys.schema()) == LAYOUT_VERSION:
            return
        token = secrets.token_hex(8)
        deadline = time.monotonic() + MIGRATION_WAIT_S
        while not client.set(keys.migrating(), token, nx=True, px=MIGRATION_LOCK_MS):
            if client.get(keys.schema()) == LAYOUT_VERSION:
                return
            if time.monotonic() > deadline:
                raise QueueUnavailableError(f"another process holds {keys.migrating()} for too long")
            time.sleep(0.1)
        try:
            if client.get(keys.schema()) != LAYOUT_VERSION:
                old_prefix = untagged(self.prefix)
                if old_prefix is not None and not self.cluster:
                    self._move_keys(old_prefix)
                if client.exists(keys.seq()):  # a queue that has had jobs: give them owners
                    self._add_owners()
                client.set(keys.schema(), LAYOUT_VERSION)
        finally:
            if client.get(keys.migrating()) == token.encode():
                client.delete(keys.migrating())

    def _move_keys(self, old_prefix: str) -> None:
        """Step 1 of :meth:`_migrate`: every key under ``old_prefix`` renamed under this prefix, and
        the stream names stored in the streams sets rewritten."""
        client = self.redis
        if not client.exists(old_prefix + "seq"):
            return
        old_keys = [key.decode() for key in client.scan_iter(match=glob_escape(old_prefix) + "*", count=1000)]
        for key in old_keys:
            client.rename(key, self.prefix + key[len(old_prefix) :])
        log.warning("moved %d keys of the job queue from %r to %r", len(old_keys), old_prefix, self.prefix)
        for key in client.scan_iter(match=self.keys.legacy_streams_pattern()):
            for member in client.smembers(key):
                name = member.decode()
                if name.startswith(old_prefix):
                    client.srem(key, member)
                    client.sadd(key, self.prefix + name[len(old_prefix) :])

    def _add_owners(self) -> None:
        """Step 2 of :meth:`_migrate` (see there)."""
        keys, client = self.keys, self.redis
        streams_prefix = keys.streams("")
        for key in client.scan_iter(match=keys.legacy_streams_pattern()):
            client.sadd(keys.presets(), key.decode()[len(streams_prefix) :])
        legacy = keys.legacy_jobs()
        for member, seq in client.zscan_iter(legacy):
            job_id = member.decode()
            status, owner, stream = client.hmget(keys.job(job_id), "status", "owner", "stream")
            if status is None:
                continue  # the record reached its TTL
            name = _text(owner) or ANONYMOUS
            pipeline = client.pipeline(transaction=False)
            pipeline.hsetnx(keys.job(job_id), "owner", name)
            pipeline.zadd(keys.owner_jobs(name), {job_id: seq})
            pipeline.sadd(keys.owners(), name)
            if status == b"queued":
                pipeline.zadd(keys.owner_queued(name), {job_id: seq})
            if stream is not None and not stream.decode().startswith(self.prefix):
                old = stream.decode()
                pipeline.hset(keys.job(job_id), "stream", self.prefix + old[old.index("stream:") :])
            pipeline.execute()
        legacy_idem = len(self.prefix + "idem:")
        for key in list(client.scan_iter(match=keys.legacy_idempotency_pattern())):
            value, ttl_ms = client.get(key), client.pttl(key)
            if value is not None and ttl_ms > 0:
                fingerprint = client.hget(keys.job(value.decode()), "fingerprint") or b""
                target = keys.idempotency(ANONYMOUS, key.decode()[legacy_idem:])
                client.set(target, value + b"|" + fingerprint, px=ttl_ms, nx=True)
            client.delete(key)
        client.delete(legacy)
