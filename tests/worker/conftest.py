"""Fixtures: the same tests run over the SQLite and the Redis backend. The queue suite
(test_queue.py) runs the Redis backend three ways (:data:`REDIS_BACKENDS`): a prefix without a hash
tag (one server), one with a hash tag (every key of the queue in one cluster slot), and a real Redis
Cluster (a one-node cluster started for the session, where Redis itself refuses a script that
touches a key outside its declared keys' slot)."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import redis

from tools.testkit import delete_prefix, redis_test_url, unique_prefix
from worker.queue import JobQueue, QueueConfig
from worker.queue.redis import RedisJobQueue
from worker.queue.sqlite import SQLiteJobQueue

QueueFactory = Callable[..., JobQueue]
REDIS_BACKENDS = ("redis", "redis-hash-tag", "redis-cluster")


def cluster_ports() -> int:
    """A free port whose cluster bus port (+10000) is free too (and below 65536)."""
    import random
    import socket

    for _ in range(200):
        port = random.randint(20000, 50000)
        with contextlib.ExitStack() as probes:
            try:
                for candidate in (port, port + 10000):
                    probe = probes.enter_context(socket.socket())
                    probe.bind(("127.0.0.1", candidate))
            except OSError:
                continue
        return port
    raise RuntimeError("no free pair of ports for the Redis Cluster node")


@contextlib.contextmanager
def one_node_cluster() -> Iterator[str]:
    """A Redis Cluster of one node holding every slot, on a free local port; yields its
    ``redis+cluster://`` URL. Skipped (failed with WORLDDRIVE_REQUIRE_REDIS=1) without redis-server."""
    binary = shutil.which("redis-server")
    if binary is None:
        reason = "redis-server is not installed: the Redis Cluster tests need it"
        if os.environ.get("WORLDDRIVE_REQUIRE_REDIS") == "1":
            pytest.fail(reason + " [WORLDDRIVE_REQUIRE_REDIS=1]")
        pytest.skip(reason)
    port = cluster_ports()
    with tempfile.TemporaryDirectory(prefix="worlddrive-cluster-") as directory:
        server = subprocess.Popen(
            [
                binary, "--port", str(port), "--bind", "127.0.0.1", "--cluster-enabled", "yes",
                "--cluster-config-file", f"{directory}/nodes.conf", "--dir", directory,
                "--save", "", "--appendonly", "no", "--logfile", f"{directory}/redis.log",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )  # fmt: skip
        try:
            node = redis.Redis(host="127.0.0.1", port=port)
            deadline = time.monotonic() + 20
            while True:
                try:
                    node.ping()
                    break
                except redis.exceptions.ConnectionError as error:
                    if time.monotonic() > deadline or server.poll() is not None:
                        log = Path(directory, "redis.log")
                        reason = log.read_text()[-2000:] if log.exists() else "no log"
                        raise RuntimeError(f"the Redis Cluster node did not start: {reason}") from error
                    time.sleep(0.05)
            node.execute_command("CLUSTER", "ADDSLOTSRANGE", 0, 16383)
            while b"cluster_state:ok" not in node.execute_command("CLUSTER", "INFO"):
                if time.monotonic() > deadline:
                    raise RuntimeError("the one-node Redis Cluster did not become ready")
                time.sleep(0.05)
            node.close()
            yield f"redis+cluster://127.0.0.1:{port}"
        finally:
            server.terminate()
            server.wait(timeout=10)


@pytest.fixture(scope="session")
def cluster_url() -> Iterator[str]:
    with one_node_cluster() as url:
        yield url


def redis_queue_store(request: pytest.FixtureRequest, backend: str) -> tuple[str, str]:
    """(url, prefix) of a fresh store of a Redis ``backend``."""
    if backend == "redis-cluster":
        return request.getfixturevalue("cluster_url"), unique_prefix(hash_tag=True)
    return redis_test_url(), unique_prefix(hash_tag=backend == "redis-hash-tag")


@pytest.fixture(params=["sqlite", "redis"])
def backend(request: pytest.FixtureRequest) -> str:
    """The backend of the worker tests; test_queue.py widens it to every Redis variant."""
    return request.param


@pytest.fixture
def make_queue(backend: str, tmp_path, request: pytest.FixtureRequest) -> Iterator[QueueFactory]:
    """Build queues of the parametrised backend that share one store (one file, or one key prefix)."""
    queues: list[JobQueue] = []
    url, prefix = redis_queue_store(request, backend) if backend != "sqlite" else ("", "")

    def factory(**config: float) -> JobQueue:
        queue_config = QueueConfig(**config)
        if backend == "sqlite":
            queue: JobQueue = SQLiteJobQueue(tmp_path / "jobs.db", tmp_path / "videos", queue_config)
        else:
            queue = RedisJobQueue(url, queue_config, prefix=prefix)
        queues.append(queue)
        return queue

    yield factory
    for queue in queues:
        queue.close()
    if backend != "sqlite":
        delete_prefix(url, prefix)


@pytest.fixture
def queue(make_queue: QueueFactory) -> JobQueue:
    return make_queue()
