"""The scale-out backend: Redis Streams consumer groups, job state in hashes, videos with a TTL.

Layout (``P`` is the key prefix, default ``worlddrive:sim:``):

- ``P job:<id>``: hash with the job record, its payload until it finishes, and its stream entry;
- ``P stream:<preset>:<H>x<W>:<steps>``: one stream per batch key, consumer group ``workers``; a
  worker ``XREADGROUP``s up to B entries of one stream, so a batch is always compatible;
- ``P streams:<preset>``: the set of those streams; ``P queued:<preset>`` / ``P running:<preset>``:
  sorted sets (score = submission sequence) for queue positions and gauges; ``P jobs``: every job
  by sequence, for listing; ``P expiring``: succeeded jobs by ``expires_at``;
- ``P video:<id>``: the MP4, stored with ``SET ... PX retention``; ``P idem:<key>``: idempotency keys.

An entry stays in its stream's pending list (PEL) until the job is terminal (then ``XACK`` and
``XDEL``). Workers renew their entries' idle time with ``XCLAIM ... JUSTID`` as a heartbeat, so
``XAUTOCLAIM`` with ``min-idle-time = lease`` reclaims only jobs of workers that stopped
heartbeating. Released and retried jobs stay pending with their idle time pushed past the lease, so
the next ``claim`` reclaims them first. Every state change is one Lua script that checks the lease
token (fencing); the scripts are the ``lua/*.lua`` files beside this module (each runs after
``lua/prelude.lua``, its shared helpers), read once at import. The scripts build key names from the
prefix, so this targets one Redis server (or a primary with replicas), not Redis Cluster.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence
from importlib import resources
from typing import Any, TypeVar

import redis
import redis.exceptions

from worker.jobs import (
    ErrorCode,
    Job,
    JobError,
    JobSpec,
    JobStatus,
    Lease,
    SimulationInput,
    new_job_id,
    new_lease_token,
)
from worker.queue.base import (
    IdempotencyConflictError,
    JobQueue,
    QueueConfig,
    QueueStats,
    QueueUnavailableError,
)

GROUP = "workers"
DEFAULT_PREFIX = "worlddrive:sim:"

_LUA_DIR = resources.files("worker.queue").joinpath("lua")
_PRELUDE = _LUA_DIR.joinpath("prelude.lua").read_text()


def _script(name: str) -> str:
    """``lua/<name>.lua`` after the shared prelude (each file's header says its KEYS and ARGV)."""
    return _PRELUDE + _LUA_DIR.joinpath(f"{name}.lua").read_text()


SCRIPT_NAMES = ("submit", "claim", "renew", "complete", "finish", "release", "cancel", "expire")
SCRIPTS: dict[str, str] = {name: _script(name) for name in SCRIPT_NAMES}

T = TypeVar("T")


def _reachable(method: Callable[..., T]) -> Callable[..., T]:
    """Turn connection failures into QueueUnavailableError (the API's 503)."""

    @functools.wraps(method)
    def wrapper(*args: Any, **kwargs: Any) -> T:
        try:
            return method(*args, **kwargs)
        except (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError) as error:
            raise QueueUnavailableError(f"Redis is unreachable: {error}") from error

    return wrapper


def _text(value: bytes | str | None) -> str | None:
    return value.decode() if isinstance(value, bytes) else value


def _float(value: bytes | None) -> float | None:
    return None if value is None or value == b"" else float(value)


class RedisJobQueue(JobQueue):
    """Jobs in Redis at ``url``; any number of API processes and workers may share it."""

    def __init__(self, url: str, config: QueueConfig | None = None, prefix: str = DEFAULT_PREFIX) -> None:
        self.config = config or QueueConfig()
        self.prefix = prefix
        # Replies are bytes (decode_responses off); redis-py types them as the union of every reply
        # type of every configuration, which no call site here can narrow without a cast each.
        self.redis: Any = redis.Redis.from_url(
            url, socket_timeout=5.0, socket_connect_timeout=2.0, health_check_interval=30
        )
        register = self.redis.register_script
        self._submit, self._claim = register(SCRIPTS["submit"]), register(SCRIPTS["claim"])
        self._renew, self._complete = register(SCRIPTS["renew"]), register(SCRIPTS["complete"])
        self._finish, self._release = register(SCRIPTS["finish"]), register(SCRIPTS["release"])
        self._cancel, self._expire = register(SCRIPTS["cancel"]), register(SCRIPTS["expire"])

    # --- keys and records -----------------------------------------------------------------------

    def _key(self, *parts: str) -> str:
        return self.prefix + ":".join(parts)

    def _stream(self, spec: JobSpec) -> str:
        return self._key("stream", spec.preset, f"{spec.height}x{spec.width}", str(spec.steps))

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
        )
        if status is JobStatus.QUEUED:
            job.queue_position = self.redis.zrank(self._key("queued", spec.preset), job_id)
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
    ) -> tuple[Job, bool]:
        job_id = new_job_id()
        fields = {
            "id": job_id,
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
        flat: list[Any] = [item for pair in fields.items() for item in pair]
        idem_key = self._key("idem", idempotency_key) if idempotency_key is not None else ""
        outcome, existing_id = self._submit(
            keys=[self._key("job", job_id), idem_key],
            args=[
                self.prefix,
                job_id,
                fingerprint,
                int(self.config.idempotency_ttl_s * 1000),
                self._stream(spec),
                *flat,
            ],
        )
        existing_id = existing_id.decode()
        if outcome == b"conflict":
            raise IdempotencyConflictError(idempotency_key or "", existing_id)
        job = self.get(existing_id)
        assert job is not None
        return job, outcome == b"created"

    @_reachable
    def get(self, job_id: str) -> Job | None:
        fields = self.redis.hgetall(self._key("job", job_id))
        return self._job(job_id, fields, time.time()) if fields.get(b"status") else None

    @_reachable
    def list_jobs(self, limit: int, cursor: str | None = None) -> tuple[list[Job], str | None]:
        found: list[tuple[Job, int]] = []
        upper = f"({int(cursor)}" if cursor else "+inf"
        now = time.time()
        while len(found) <= limit:
            page = self.redis.zrevrangebyscore(
                self._key("jobs"), upper, "-inf", start=0, num=limit + 1 - len(found), withscores=True
            )
            if not page:
                break
            pipeline = self.redis.pipeline(transaction=False)
            for member, _ in page:
                pipeline.hgetall(self._key("job", member.decode()))
            for (member, score), fields in zip(page, pipeline.execute(), strict=True):
                if fields.get(b"status"):
                    found.append((self._job(member.decode(), fields, now), int(score)))
                else:  # the record reached its TTL: drop it from the index
                    self.redis.zrem(self._key("jobs"), member)
            upper = f"({int(page[-1][1])}"
        next_cursor = str(found[limit - 1][1]) if len(found) > limit else None
        return [job for job, _ in found[:limit]], next_cursor

    @_reachable
    def cancel(self, job_id: str) -> Job | None:
        now = time.time()
        self._cancel(
            keys=[self._key("job", job_id)],
            args=[self.prefix, job_id, repr(now), repr(now + self.config.retention_s), self._record_ttl_s()],
        )
        return self.get(job_id)

    @_reachable
    def read_video(self, job_id: str) -> bytes | None:
        job = self.get(job_id)
        if job is None or job.status is not JobStatus.SUCCEEDED:
            return None
        return self.redis.get(self._key("video", job_id))

    # --- worker side ----------------------------------------------------------------------------

    def _claim_entry(self, stream: str, entry_id: bytes, job_id: str, worker_id: str) -> Lease | None:
        now = time.time()
        token = new_lease_token()
        reply = self._claim(
            keys=[self._key("job", job_id)],
            args=[
                self.prefix,
                job_id,
                token,
                worker_id,
                repr(now),
                repr(now + self.config.lease_s),
                self.config.max_attempts,
                stream,
                entry_id,
                repr(now + self.config.retention_s),
                self._record_ttl_s(),
            ],
        )
        if reply[0] != b"claimed":
            return None
        preset, height, width, steps, seed, fps, attempts, request_id = reply[1:]
        spec = JobSpec(preset.decode(), int(height), int(width), int(steps), int(seed), float(fps))
        return Lease(job_id, token, spec, int(attempts), _text(request_id))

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
        streams = sorted(member.decode() for member in self.redis.smembers(self._key("streams", preset)))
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
                lease = self._claim_entry(stream, entry_id, fields[b"job"].decode(), worker_id)
                if lease is not None:
                    return [lease]
        # 2. Otherwise up to max_jobs new entries of the stream with the oldest waiting job.
        while (stream := self._oldest_waiting_stream(streams)) is not None:
            reply = self.redis.xreadgroup(GROUP, worker_id, {stream: ">"}, count=max_jobs)
            leases = [
                lease
                for _, entries in reply
                for entry_id, fields in entries
                if (lease := self._claim_entry(stream, entry_id, fields[b"job"].decode(), worker_id))
            ]
            if leases:
                return leases
        return []

    @_reachable
    def load_input(self, lease: Lease) -> SimulationInput:
        data = self.redis.hget(self._key("job", lease.job_id), "payload")
        if data is None:
            raise ValueError(f"job {lease.job_id} has no stored input")
        return SimulationInput.from_bytes(data)

    def _renew_all(self, leases: Sequence[Lease], step: int | None, total: int) -> dict[str, int]:
        expires = repr(time.time() + self.config.lease_s)
        pipeline = self.redis.pipeline(transaction=False)
        for lease in leases:
            self._renew(
                keys=[self._key("job", lease.job_id)],
                args=[self.prefix, lease.token, expires, "" if step is None else step, total],
                client=pipeline,
            )
        return {lease.job_id: int(code) for lease, code in zip(leases, pipeline.execute(), strict=True)}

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
            self._complete(
                keys=[self._key("job", lease.job_id), self._key("video", lease.job_id)],
                args=[
                    self.prefix,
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
            self._finish(
                keys=[self._key("job", lease.job_id)],
                args=[
                    self.prefix,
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
            self._release(
                keys=[self._key("job", lease.job_id)],
                args=[self.prefix, lease.job_id, lease.token, self._released_idle_ms],
            )
        )

    # --- housekeeping ---------------------------------------------------------------------------

    @_reachable
    def purge_expired(self) -> int:
        expired = int(self._expire(keys=[], args=[self.prefix, repr(time.time())]))
        # Drop index entries of records that reached their TTL, oldest first.
        oldest = self.redis.zrange(self._key("jobs"), 0, 99)
        pipeline = self.redis.pipeline(transaction=False)
        for member in oldest:
            pipeline.exists(self._key("job", member.decode()))
        gone = [member for member, exists in zip(oldest, pipeline.execute(), strict=True) if not exists]
        if gone:
            self.redis.zrem(self._key("jobs"), *gone)
        return expired

    @_reachable
    def stats(self, preset: str | None = None) -> QueueStats:
        if preset is None:
            presets = {
                key.decode().removeprefix(self._key("streams", ""))
                for key in self.redis.scan_iter(match=self._key("streams", "*"))
            }
        else:
            presets = {preset}
        queued = running = 0
        oldest: float | None = None
        for name in presets:
            queued += self.redis.zcard(self._key("queued", name))
            running += self.redis.zcard(self._key("running", name))
            head = self.redis.zrange(self._key("queued", name), 0, 0)
            if head:
                created = _float(self.redis.hget(self._key("job", head[0].decode()), "created_at"))
                if created is not None:
                    age = max(0.0, time.time() - created)
                    oldest = age if oldest is None else max(oldest, age)
        return QueueStats(queued, running, oldest)

    @_reachable
    def ping(self) -> None:
        self.redis.ping()

    def close(self) -> None:
        self.redis.close()
