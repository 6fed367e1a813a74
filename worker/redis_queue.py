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
token (fencing). The scripts build key names from the prefix, so this targets one Redis server (or
a primary with replicas), not Redis Cluster.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence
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
from worker.queue import IdempotencyConflictError, JobQueue, QueueConfig, QueueStats, QueueUnavailableError

GROUP = "workers"
DEFAULT_PREFIX = "worlddrive:sim:"

# Shared Lua helpers. ARGV[1] is always the key prefix.
_LUA_PRELUDE = """
local P = ARGV[1]
local function transition(key, id, new_status)
  local f = redis.call('HMGET', key, 'status', 'preset', 'seq')
  local old, preset, seq = f[1], f[2], f[3]
  if old == 'queued' then redis.call('ZREM', P .. 'queued:' .. preset, id) end
  if old == 'running' then redis.call('ZREM', P .. 'running:' .. preset, id) end
  if new_status == 'queued' then redis.call('ZADD', P .. 'queued:' .. preset, seq, id) end
  if new_status == 'running' then redis.call('ZADD', P .. 'running:' .. preset, seq, id) end
  redis.call('HSET', key, 'status', new_status)
end
local function finish(key, id, new_status, now, expires_at, record_ttl_s, code, message)
  transition(key, id, new_status)
  redis.call('HSET', key, 'finished_at', now, 'expires_at', expires_at)
  if code ~= '' then redis.call('HSET', key, 'error_code', code, 'error_message', message) end
  redis.call('HDEL', key, 'payload', 'lease_token')
  local s = redis.call('HMGET', key, 'stream', 'entry_id')
  redis.call('XACK', s[1], 'workers', s[2])
  redis.call('XDEL', s[1], s[2])
  redis.call('EXPIRE', key, record_ttl_s)
end
local function holds(key, token)
  local f = redis.call('HMGET', key, 'status', 'lease_token')
  return f[1] == 'running' and f[2] == token
end
"""

# KEYS: job, idem ('' when none). ARGV: P, id, fingerprint, idem_ttl_ms, stream, then field/value pairs.
_SUBMIT = (
    _LUA_PRELUDE
    + """
if KEYS[2] ~= '' then
  local existing = redis.call('GET', KEYS[2])
  if existing then
    local fingerprint = redis.call('HGET', P .. 'job:' .. existing, 'fingerprint')
    if fingerprint then
      if fingerprint ~= ARGV[3] then return {'conflict', existing} end
      return {'existing', existing}
    end
  end
end
local id, stream = ARGV[2], ARGV[5]
local seq = redis.call('INCR', P .. 'seq')
redis.call('HSET', KEYS[1], unpack(ARGV, 6))
local preset = redis.call('HGET', KEYS[1], 'preset')
if redis.call('SADD', P .. 'streams:' .. preset, stream) == 1 or redis.call('EXISTS', stream) == 0 then
  pcall(redis.call, 'XGROUP', 'CREATE', stream, 'workers', '0', 'MKSTREAM')
end
local entry = redis.call('XADD', stream, '*', 'job', id)
redis.call('HSET', KEYS[1], 'seq', seq, 'entry_id', entry, 'stream', stream)
redis.call('ZADD', P .. 'queued:' .. preset, seq, id)
redis.call('ZADD', P .. 'jobs', seq, id)
if KEYS[2] ~= '' then redis.call('SET', KEYS[2], id, 'PX', ARGV[4]) end
return {'created', id}
"""
)

# KEYS: job. ARGV: P, id, token, worker, now, lease_expires_at, max_attempts, stream, entry_id,
# expires_at, record_ttl_s.
_CLAIM = (
    _LUA_PRELUDE
    + """
local key, id = KEYS[1], ARGV[2]
local f = redis.call('HMGET', key, 'status', 'attempts', 'error_message')
if f[1] ~= 'queued' and f[1] ~= 'running' then
  redis.call('XACK', ARGV[8], 'workers', ARGV[9])
  redis.call('XDEL', ARGV[8], ARGV[9])
  return {'skip'}
end
local attempts = tonumber(f[2])
if attempts >= tonumber(ARGV[7]) then
  local last = ''
  if f[3] then last = ' (last error: ' .. f[3] .. ')' end
  finish(key, id, 'failed', ARGV[5], ARGV[10], ARGV[11], 'attempts_exhausted',
    'gave up after ' .. attempts ..
    ' attempts: its worker stopped or failed before finishing each time' .. last)
  return {'exhausted'}
end
if f[1] == 'running' then redis.call('HINCRBY', key, 'reclaims', 1) end
transition(key, id, 'running')
redis.call('HINCRBY', key, 'attempts', 1)
redis.call('HSET', key, 'lease_token', ARGV[3], 'worker_id', ARGV[4], 'lease_expires_at', ARGV[6],
  'progress_step', 0)
redis.call('HSETNX', key, 'started_at', ARGV[5])
local s = redis.call('HMGET', key, 'preset', 'height', 'width', 'steps', 'seed', 'fps', 'attempts',
  'request_id')
return {'claimed', s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[8]}
"""
)

# KEYS: job. ARGV: P, token, lease_expires_at, step ('' for a plain heartbeat), total.
# Returns 0 (lease lost), 1 (held), 2 (held, cancellation requested).
_RENEW = (
    _LUA_PRELUDE
    + """
local key = KEYS[1]
if not holds(key, ARGV[2]) then return 0 end
local s = redis.call('HMGET', key, 'stream', 'entry_id', 'worker_id', 'cancel_requested')
redis.call('XCLAIM', s[1], 'workers', s[3], 0, s[2], 'JUSTID')
redis.call('HSET', key, 'lease_expires_at', ARGV[3])
if ARGV[4] ~= '' then redis.call('HSET', key, 'progress_step', ARGV[4], 'progress_total', ARGV[5]) end
if s[4] == '1' then return 2 end
return 1
"""
)

# KEYS: job, video. ARGV: P, id, token, now, expires_at, record_ttl_s, retention_ms, video.
_COMPLETE = (
    _LUA_PRELUDE
    + """
local key = KEYS[1]
if not holds(key, ARGV[3]) then return 0 end
redis.call('SET', KEYS[2], ARGV[8], 'PX', ARGV[7])
local total = redis.call('HGET', key, 'progress_total')
redis.call('HSET', key, 'video_bytes', string.len(ARGV[8]), 'progress_step', total)
redis.call('HDEL', key, 'error_code', 'error_message')
finish(key, ARGV[2], 'succeeded', ARGV[4], ARGV[5], ARGV[6], '', '')
redis.call('ZADD', P .. 'expiring', ARGV[5], ARGV[2])
return 1
"""
)

# KEYS: job. ARGV: P, id, token, now, expires_at, record_ttl_s, status, code, message, max_attempts,
# retry ('1' or '0'), idle_ms. A retried job goes back to 'queued' and stays pending, made idle.
_FINISH = (
    _LUA_PRELUDE
    + """
local key, id = KEYS[1], ARGV[2]
if not holds(key, ARGV[3]) then return 0 end
local attempts = tonumber(redis.call('HGET', key, 'attempts'))
if ARGV[11] == '1' and attempts < tonumber(ARGV[10]) then
  transition(key, id, 'queued')
  redis.call('HSET', key, 'error_message', ARGV[9], 'progress_step', 0)
  redis.call('HDEL', key, 'lease_token')
  local s = redis.call('HMGET', key, 'stream', 'entry_id', 'worker_id')
  redis.call('XCLAIM', s[1], 'workers', s[3], 0, s[2], 'IDLE', ARGV[12], 'JUSTID')
  return 1
end
finish(key, id, ARGV[7], ARGV[4], ARGV[5], ARGV[6], ARGV[8], ARGV[9])
return 1
"""
)

# KEYS: job. ARGV: P, id, token, idle_ms. Back to the queue without counting the attempt.
_RELEASE = (
    _LUA_PRELUDE
    + """
local key, id = KEYS[1], ARGV[2]
if not holds(key, ARGV[3]) then return 0 end
transition(key, id, 'queued')
local attempts = tonumber(redis.call('HGET', key, 'attempts'))
if attempts > 0 then redis.call('HSET', key, 'attempts', attempts - 1) end
redis.call('HSET', key, 'progress_step', 0)
redis.call('HDEL', key, 'lease_token')
local s = redis.call('HMGET', key, 'stream', 'entry_id', 'worker_id')
redis.call('XCLAIM', s[1], 'workers', s[3], 0, s[2], 'IDLE', ARGV[4], 'JUSTID')
return 1
"""
)

# KEYS: job. ARGV: P, id, now, expires_at, record_ttl_s.
_CANCEL = (
    _LUA_PRELUDE
    + """
local key, id = KEYS[1], ARGV[2]
local status = redis.call('HGET', key, 'status')
if status == 'queued' then
  finish(key, id, 'canceled', ARGV[3], ARGV[4], ARGV[5], 'canceled', 'canceled before it started')
elseif status == 'running' then
  redis.call('HSET', key, 'cancel_requested', 1)
end
return status
"""
)

# ARGV: P, now. Succeeded jobs past expires_at become 'expired' (their video key has timed out).
_EXPIRE = (
    _LUA_PRELUDE
    + """
local ids = redis.call('ZRANGEBYSCORE', P .. 'expiring', '-inf', ARGV[2])
for _, id in ipairs(ids) do
  local key = P .. 'job:' .. id
  if redis.call('HGET', key, 'status') == 'succeeded' then redis.call('HSET', key, 'status', 'expired') end
  redis.call('DEL', P .. 'video:' .. id)
  redis.call('ZREM', P .. 'expiring', id)
end
return #ids
"""
)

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
        self.redis = redis.Redis.from_url(
            url, socket_timeout=5.0, socket_connect_timeout=2.0, health_check_interval=30
        )
        register = self.redis.register_script
        self._submit, self._claim, self._renew = register(_SUBMIT), register(_CLAIM), register(_RENEW)
        self._complete, self._finish = register(_COMPLETE), register(_FINISH)
        self._release = register(_RELEASE)
        self._cancel, self._expire = register(_CANCEL), register(_EXPIRE)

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

        status = JobStatus(_text(get("status")))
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
            video_bytes=int(get("video_bytes")) if get("video_bytes") else None,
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
