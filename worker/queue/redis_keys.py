"""Every Redis key name of one job queue, built in one place: :class:`RedisKeys`.

All keys of a queue start with its prefix, and a prefix with a hash tag (``{worlddrive:sim}:``, the
default) puts them all in one Redis Cluster slot, so every Lua script, which declares each key it
touches in KEYS, runs on one node. A prefix without a hash tag still works on one Redis server (or a
primary with replicas), not on a cluster; :attr:`RedisKeys.cluster_safe` says which.

Layout (``P`` is the prefix):

- ``P job:<id>``: hash with the job record (``owner`` among its fields), its payload until it
  finishes, and its stream entry; ``P video:<id>``: the MP4, with a TTL of the retention;
- ``P stream:<preset>:<H>x<W>:<steps>``: one stream per batch key, consumer group ``workers``;
  ``P streams:<preset>``: the set of those streams; ``P presets``: the presets that have streams;
- ``P queued:<preset>`` / ``P running:<preset>``: sorted sets (score = submission sequence) for queue
  positions and gauges; ``P seq``: the sequence; ``P expiring``: succeeded jobs by ``expires_at``;
- ``P owner:<owner>:jobs``: one owner's jobs by sequence (listing); ``P owner:<owner>:queued``: its
  queued jobs (its cap); ``P owner:<owner>:idem:<key>``: its idempotency keys; ``P owners``: the owners;
- ``P webhooks``: jobs with a pending webhook delivery, by the time it is due;
- ``P schema``: the layout version; ``P migrating``: the lock of the migration to it.
"""

from __future__ import annotations

from dataclasses import dataclass

from worker.jobs import JobSpec

DEFAULT_PREFIX = "{worlddrive:sim}:"


def hash_tag(key: str) -> str | None:
    """The part of ``key`` that Redis Cluster hashes: the text between the first ``{`` and the next
    ``}`` when it is not empty, else None (then the whole key is hashed)."""
    start = key.find("{")
    if start < 0:
        return None
    end = key.find("}", start + 1)
    if end < 0 or end == start + 1:
        return None
    return key[start + 1 : end]


def untagged(prefix: str) -> str | None:
    """``prefix`` without its hash tag's braces (``{worlddrive:sim}:`` -> ``worlddrive:sim:``, the
    default before keys had a tag), or None if it has no tag. A queue of the first layout found
    there is moved under ``prefix``, so wrapping an old prefix in braces keeps its jobs."""
    if hash_tag(prefix) is None:
        return None
    start = prefix.index("{")
    end = prefix.index("}", start + 1)
    return prefix[:start] + prefix[start + 1 : end] + prefix[end + 1 :]


@dataclass(frozen=True)
class RedisKeys:
    """The key names of the queue under ``prefix``."""

    prefix: str

    def __post_init__(self) -> None:
        if not self.prefix:
            raise ValueError("the Redis key prefix must not be empty")
        if "{" in self.prefix and hash_tag(self.prefix) is None:
            raise ValueError(
                f"Redis key prefix {self.prefix!r} has a '{{' but no hash tag: write it as "
                "{name}: (e.g. {worlddrive:sim}:), or leave braces out"
            )

    @property
    def cluster_safe(self) -> bool:
        """Whether every key of this queue hashes to one slot (the prefix has a hash tag)."""
        return hash_tag(self.prefix) is not None

    def _key(self, *parts: str) -> str:
        return self.prefix + ":".join(parts)

    # --- one job ---
    def job(self, job_id: str) -> str:
        return self._key("job", job_id)

    def video(self, job_id: str) -> str:
        return self._key("video", job_id)

    # --- streams and states, per preset ---
    def stream(self, spec: JobSpec) -> str:
        return self._key("stream", spec.preset, f"{spec.height}x{spec.width}", str(spec.steps))

    def streams(self, preset: str) -> str:
        return self._key("streams", preset)

    def presets(self) -> str:
        return self._key("presets")

    def queued(self, preset: str) -> str:
        return self._key("queued", preset)

    def running(self, preset: str) -> str:
        return self._key("running", preset)

    def seq(self) -> str:
        return self._key("seq")

    def expiring(self) -> str:
        return self._key("expiring")

    # --- owners ---
    def owner_jobs(self, owner: str) -> str:
        return self._key("owner", owner, "jobs")

    def owner_queued(self, owner: str) -> str:
        return self._key("owner", owner, "queued")

    def idempotency(self, owner: str, key: str) -> str:
        return self._key("owner", owner, "idem", key)

    def owners(self) -> str:
        return self._key("owners")

    # --- webhooks and the layout itself ---
    def webhooks(self) -> str:
        return self._key("webhooks")

    def schema(self) -> str:
        return self._key("schema")

    def migrating(self) -> str:
        return self._key("migrating")

    # --- the layout before owners (read only by the migration) ---
    def legacy_jobs(self) -> str:
        """The one index of every job that version 1 kept (now one per owner)."""
        return self._key("jobs")

    def legacy_idempotency_pattern(self) -> str:
        """SCAN pattern of version 1's idempotency keys, ``P idem:<key>`` (now per owner)."""
        return glob_escape(self.prefix) + "idem:*"

    def legacy_streams_pattern(self) -> str:
        return glob_escape(self.prefix) + "streams:*"


def glob_escape(text: str) -> str:
    """``text`` as a literal in a SCAN MATCH pattern."""
    return "".join(f"\\{char}" if char in "*?[]\\" else char for char in text)
