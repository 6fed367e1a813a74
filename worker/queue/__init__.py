"""The simulation job queue: one interface (:mod:`worker.queue.base`), two backends.

* :class:`SQLiteJobQueue` (:mod:`worker.queue.sqlite`): a lease queue in one SQLite file, no server
  needed, the default of ``worlddrive serve``;
* :class:`RedisJobQueue` (:mod:`worker.queue.redis`): Redis Streams consumer groups, for any number
  of API processes and workers; its state changes are the Lua scripts in ``lua/``.

:func:`open_queue` picks one from a URL, :func:`open_queue_from_settings` from the shared settings.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from worker.queue.base import (
    IdempotencyConflictError,
    JobQueue,
    OwnerQueueFullError,
    QueueConfig,
    QueueStats,
    QueueUnavailableError,
)
from worker.queue.redis import CLUSTER_SCHEMES, RedisJobQueue
from worker.queue.redis_keys import DEFAULT_PREFIX
from worker.queue.sqlite import SQLiteJobQueue

if TYPE_CHECKING:  # the settings module stays out of the queue's imports (and of `worlddrive --help`)
    from worlddrive.settings import Settings

__all__ = [
    "IdempotencyConflictError",
    "JobQueue",
    "OwnerQueueFullError",
    "QueueConfig",
    "QueueStats",
    "QueueUnavailableError",
    "RedisJobQueue",
    "SQLiteJobQueue",
    "open_queue",
    "open_queue_from_settings",
]

REDIS_SCHEMES = ("redis://", "rediss://", "unix://", *CLUSTER_SCHEMES)


def open_queue(
    url: str | None,
    data_dir: str | Path,
    config: QueueConfig | None = None,
    redis_prefix: str | None = None,
) -> JobQueue:
    """The backend named by ``url``: ``redis://`` / ``rediss://`` / ``unix://`` for Redis Streams
    (keys under ``redis_prefix``), ``redis+cluster://`` / ``rediss+cluster://`` for Redis Cluster,
    ``sqlite:///path/to/jobs.db`` for a given file, and None or ``""`` for SQLite in ``data_dir``."""
    config = config or QueueConfig()
    if url and url.startswith(REDIS_SCHEMES):
        return RedisJobQueue(url, config, prefix=redis_prefix or DEFAULT_PREFIX)
    if not url:
        return SQLiteJobQueue(Path(data_dir) / "jobs.db", Path(data_dir) / "videos", config)
    if url.startswith("sqlite:///"):
        path = Path(url.removeprefix("sqlite:///"))
        return SQLiteJobQueue(path, path.parent / "videos", config)
    raise ValueError(f"unsupported queue URL {url!r}; use redis://host:6379/0 or sqlite:///path/jobs.db")


def open_queue_from_settings(settings: Settings) -> JobQueue:
    """The queue the settings name (``queue_url``, ``data_dir``, ``queue_key_prefix``, ``simulation_*``)."""
    config = QueueConfig(
        lease_s=settings.simulation_lease_s,
        max_attempts=settings.simulation_max_attempts,
        retention_s=settings.simulation_retention_s,
    )
    return open_queue(settings.queue_url, settings.data_dir, config, settings.queue_key_prefix)
