"""Fixtures: the same queue tests run over the SQLite and the Redis backend."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from tools.testkit import delete_prefix, redis_test_url, unique_prefix
from worker.queue import JobQueue, QueueConfig
from worker.queue.redis import RedisJobQueue
from worker.queue.sqlite import SQLiteJobQueue

QueueFactory = Callable[..., JobQueue]


@pytest.fixture(params=["sqlite", "redis"])
def backend(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture
def make_queue(backend: str, tmp_path) -> Iterator[QueueFactory]:
    """Build queues of the parametrised backend that share one store (one file, or one key prefix)."""
    queues: list[JobQueue] = []
    url = redis_test_url() if backend == "redis" else ""
    prefix = unique_prefix()

    def factory(**config: float) -> JobQueue:
        queue_config = QueueConfig(**config)
        if backend == "redis":
            queue: JobQueue = RedisJobQueue(url, queue_config, prefix=prefix)
        else:
            queue = SQLiteJobQueue(tmp_path / "jobs.db", tmp_path / "videos", queue_config)
        queues.append(queue)
        return queue

    yield factory
    for queue in queues:
        queue.close()
    if backend == "redis":
        delete_prefix(url, prefix)


@pytest.fixture
def queue(make_queue: QueueFactory) -> JobQueue:
    return make_queue()
